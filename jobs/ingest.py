"""The ingest spec (`kind: ingest`): a dataset as its publisher ships it → clip shards, the spec form of
`egomono4d shards make ROOT --dataset …` (docs/datasets.md). Run with `egomono4d shards make --spec FILE`.

    kind: ingest
    dataset: {name: epic-kitchens-100 | ego4d | hoi4d, root, annotations: [...], participants: [...],
              videos: [...], source: narrations | fho, passes: [...], window: [before_s, after_s],
              canonical_clips: false}
    clips:   {context: [before_s, after_s], target_fps, max_seconds, overlap_seconds, min_frames}
    shards:  {output, frame_format: jpg | png | mp4, target_shard_mb, preprocessing: reference | native}

Relative paths (dataset.root, dataset.annotations, shards.output) resolve against the spec file's folder
(THE PATH RULE, jobs/spec.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from jobs.errors import SpecError
from jobs.spec import apply_overrides, format_validation_error, read_spec_source

__all__ = ["INGEST_PATH_FIELDS", "IngestSpec", "load_ingest_spec"]

INGEST_PATH_FIELDS = ("dataset.root", "dataset.annotations", "shards.output")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DatasetSection(_Section):
    """Which dataset, where, which annotations (EPIC: CSVs; Ego4D: narrations or FHO; HOI4D: none)."""

    name: Literal["epic-kitchens-100", "ego4d", "hoi4d"]
    root: str
    annotations: list[str] = Field(default_factory=list)
    participants: list[str] = Field(default_factory=list)
    videos: list[str] = Field(default_factory=list)
    source: Literal["narrations", "fho"] = "narrations"
    passes: list[str] = Field(default_factory=lambda: ["narration_pass_1"])
    window: tuple[float, float] = (1.0, 1.0)
    canonical_clips: bool = False


class ClipsSection(_Section):
    """How segments become clips (egomono4d.datasets.plan.SegmentPlanConfig)."""

    context: tuple[float, float] = (0.0, 0.0)
    target_fps: float | None = None
    max_seconds: float | None = None
    overlap_seconds: float = 0.5
    min_frames: int = 4


class ShardsSection(_Section):
    output: str
    frame_format: Literal["jpg", "png", "mp4"] = "jpg"
    target_shard_mb: float = 256.0
    preprocessing: Literal["reference", "native"] = "reference"


class IngestSpec(_Section):
    kind: Literal["ingest"] = "ingest"
    version: Literal[1] = 1
    name: str = ""
    dataset: DatasetSection
    clips: ClipsSection = Field(default_factory=ClipsSection)
    shards: ShardsSection


def load_ingest_spec(source: str | Path | dict[str, Any], overrides: dict[str, Any] | None = None) -> IngestSpec:
    """Load and validate an ingest spec (YAML/JSON file or dict); SpecError naming the field and value."""
    what = "ingest spec"
    data, base = read_spec_source(source, what)
    where = f"{what} {str(source)!r}" if not isinstance(source, dict) else what
    kind = data.get("kind")
    if kind != "ingest":
        run = {"reconstruct": "egomono4d run", "pseudolabel": "egomono4d pseudolabel", "train": "egomono4d train",
               "evaluate": "egomono4d eval"}.get(kind)  # fmt: skip
        hint = f" — it is a `kind: {kind}` spec, run it with `{run} SPEC`" if run else ""
        raise SpecError(f"{where}: kind: value {kind!r}: `egomono4d shards make --spec` needs `kind: ingest`{hint}")
    data = _resolve_paths(data, base)
    cwd = Path.cwd()
    apply_overrides(data, {k: _resolve(v, cwd) if k in INGEST_PATH_FIELDS else v for k, v in (overrides or {}).items()},
                    what)  # fmt: skip
    try:
        return IngestSpec.model_validate(data)
    except ValidationError as error:
        raise SpecError(format_validation_error(error).replace("job spec", what, 1)) from None


def _resolve(value: Any, base: Path) -> Any:
    """A relative local path (or each of a list) against `base`; URLs and absolute paths unchanged."""
    if isinstance(value, list):
        return [_resolve(v, base) for v in value]
    if not isinstance(value, str) or not value or "://" in value or value.startswith("/"):
        return value
    return str((base / value).resolve())


def _resolve_paths(data: dict, base: Path) -> dict:
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for dotted in INGEST_PATH_FIELDS:
        section, leaf = dotted.split(".")
        if isinstance(data.get(section), dict) and leaf in data[section]:
            data[section][leaf] = _resolve(data[section][leaf], base)
    return data
