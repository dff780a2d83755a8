"""egomono4d.io: the clip-shard sample codec + validation, the Parquet output format and its readers.

Input (webdataset tar shards, one clip per sample): `Clip`, `ClipShardWriter`,
`write_clip_sample`, `read_shard` / `iter_shard` (-> `Clip` | `ClipFailure`),
`ShardFormatError` for files that are not (complete) tars; `list_shards(patterns)` (brace ranges, globs).
Output (per-shard Parquet `frames`, `tracks3d`, `clips`): the schemas (`outputs`), `open_output(url)` and
`read_manifest` (committed shards only). Writing an output (lease, job.json, manifests, quarantine, the
shard writers) is the commit protocol, `egomono4d.commit` (`open_sink`), which builds on this package.
Identity: `canonical_url`, `shard_id`, `shard_fingerprint`, `file_sha256`. One failure type:
`ClipFailure`. See docs/formats.md.
"""

from egomono4d.io.clip import Clip, ClipLimits, ClipMetadata, GroundTruth
from egomono4d.io.failures import ClipFailure, ClipValidationError, clean_reason, describe_error
from egomono4d.io.identity import canonical_url, dedupe_shard_urls, file_sha256, shard_fingerprint, shard_id
from egomono4d.io.manifests import read_manifest
from egomono4d.io.output_reader import OutputReader, open_output
from egomono4d.io.outputs import SCHEMA_VERSION, ClipResult, Tracks3D, clip_row
from egomono4d.io.shard_codec import (
    ClipShardWriter,
    SampleRef,
    ShardFormatError,
    decode_clip,
    iter_shard,
    list_shard,
    load_sample,
    read_shard,
    write_clip_sample,
)
from egomono4d.io.shards import expand_braces, list_shards

__all__ = [
    "SCHEMA_VERSION",
    "Clip",
    "ClipFailure",
    "ClipLimits",
    "ClipMetadata",
    "ClipResult",
    "ClipShardWriter",
    "ClipValidationError",
    "GroundTruth",
    "OutputReader",
    "SampleRef",
    "ShardFormatError",
    "Tracks3D",
    "canonical_url",
    "clean_reason",
    "clip_row",
    "decode_clip",
    "dedupe_shard_urls",
    "describe_error",
    "expand_braces",
    "file_sha256",
    "iter_shard",
    "list_shard",
    "list_shards",
    "load_sample",
    "open_output",
    "read_manifest",
    "read_shard",
    "shard_fingerprint",
    "shard_id",
    "write_clip_sample",
]


def __getattr__(name: str):
    """`FlowLabelDataset` (egomono4d.io.flow_labels, a torch IterableDataset) is imported on first use."""
    if name == "FlowLabelDataset":
        from egomono4d.io.flow_labels import FlowLabelDataset  # torch: only for a caller that reads labels

        return FlowLabelDataset
    raise AttributeError(f"module 'egomono4d.io' has no attribute {name!r}")
