"""Ingestion: frame folders and video files → clip shards in the service's input format.

`discover` finds sequences, `make_shards` plans clips/shards deterministically and writes
them with the io codec on Ray tasks; `Preprocessing` (re-exported from `egomono4d.io.preprocess`)
is the reference resize + crop. Datasets as their publishers ship them (EPIC-KITCHENS-100, Ego4D,
HOI4D: one clip per annotated action) go through `service.ingest.datasets.get_dataset_plan` →
`make_shards(clips=...)` (docs/datasets.md).
"""

from egomono4d.io.preprocess import Preprocessing
from service.ingest.make import (
    ClipPlan,
    IngestConfig,
    IngestReport,
    ShardPlan,
    clip_key,
    make_shards,
    plan_clips,
    plan_shards,
    read_index,
)
from service.ingest.sources import Sequence, UnreadableInput, discover, load_intrinsics

__all__ = [
    "ClipPlan",
    "IngestConfig",
    "IngestReport",
    "Preprocessing",
    "Sequence",
    "ShardPlan",
    "UnreadableInput",
    "clip_key",
    "discover",
    "load_intrinsics",
    "make_shards",
    "plan_clips",
    "plan_shards",
    "read_index",
]
