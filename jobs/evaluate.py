"""The evaluate job spec (pydantic v2): reconstruct outputs + ground-truth shards → the paper's tables.

Load with `load_evaluate_spec(path_or_dict)`; errors name the field and the value (the
same `SpecError` and message format as the reconstruct spec, `jobs.spec`). Relative local
paths are resolved against the spec file's folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from jobs.spec import SpecError, format_validation_error, read_spec_source


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DatasetSpec(_Section):
    """One dataset row group of the tables: a reconstruct job's output root and the shards with its
    ground truth (`{key}.gt.npz`: extrinsics, depth, intrinsics; clips are matched by key).
    `ground_truth` takes URLs, globs (`/data/gt/*.tar`) and brace ranges, like `inputs.shards`."""

    name: str = Field(min_length=1)
    outputs: str = Field(min_length=1)
    ground_truth: list[str] = Field(min_length=1)

    def ground_truth_urls(self) -> list[str]:
        """`ground_truth` expanded like `inputs.shards` (globs `*.tar` listed through fsspec, brace ranges
        `gt-{000..009}.tar`), sorted per pattern, de-duplicated. `FileNotFoundError` names the dataset and
        the pattern that matches no file."""
        from egomono4d.io.shards import list_shards

        try:
            return list_shards(self.ground_truth)
        except FileNotFoundError as error:
            raise FileNotFoundError(str(error).replace("inputs.shards", f"datasets[{self.name}].ground_truth")) from None


class PointCloudMetricsSpec(_Section):
    """Point clouds: one scaled SE(3) over the whole clip aligns prediction to ground truth, then per-frame
    Chamfer distance (mean of the two directions' mean nearest-neighbour distances, metres, **not squared**)
    and F-scores at `f_thresholds_m`. `max_points` per frame (uniform subsample, deterministic)."""

    enabled: bool = True
    f_thresholds_m: list[float] = Field(default=[0.01, 0.025, 0.05], min_length=1)
    max_points: int = Field(default=20000, ge=100)


class Flow3DMetricsSpec(_Section):
    """3D flow: the output's 3D tracks against the same 2D tracks lifted with ground-truth depth and poses;
    scaled SE(3) on frame 0; ADE, FDE (metres), P_δ at `thresholds_m`; tracks visible in all frames only."""

    enabled: bool = True
    thresholds_m: list[float] = Field(default=[0.05, 0.10], min_length=1)


class CameraMetricsSpec(_Section):
    """Cameras: Sim(3) (Umeyama on positions), ATE, RPE translation (mm) and rotation (deg) at Δ = 1 frame.
    `statistic`: `mean` (the reference's) or `rmse` (the peers')."""

    enabled: bool = True
    statistic: Literal["mean", "rmse"] = "mean"


class DepthMetricsSpec(_Section):
    """Video depth: one least-squares scale and shift per clip; AbsRel and δ < `delta_thresholds`."""

    enabled: bool = True
    delta_thresholds: list[float] = Field(default=[1.025, 1.05, 1.1, 1.25], min_length=1)

    @field_validator("delta_thresholds")
    @classmethod
    def _above_one(cls, values: list[float]) -> list[float]:
        if any(v <= 1.0 for v in values):
            raise ValueError(f"every δ threshold must be > 1, got {values}")
        return values


class MetricsSpec(_Section):
    point_cloud: PointCloudMetricsSpec = PointCloudMetricsSpec()
    flow3d: Flow3DMetricsSpec = Flow3DMetricsSpec()
    camera: CameraMetricsSpec = CameraMetricsSpec()
    depth: DepthMetricsSpec = DepthMetricsSpec()


class ReportSpec(_Section):
    """Where the tables go: `<url>/<table>.csv` and `<url>/<table>.md`, a per-clip CSV and `evaluation.json`."""

    url: str = Field(min_length=1)
    formats: list[Literal["csv", "markdown"]] = Field(default=["csv", "markdown"], min_length=1)


class EvaluateJob(_Section):
    """An evaluate job: per dataset, outputs + ground truth → point-cloud, 3D-flow, camera and depth tables."""

    kind: Literal["evaluate"] = "evaluate"
    version: Literal[1] = 1
    name: str = "evaluate"
    datasets: list[DatasetSpec] = Field(min_length=1)
    metrics: MetricsSpec = MetricsSpec()
    report: ReportSpec

    @field_validator("datasets")
    @classmethod
    def _unique_names(cls, datasets: list[DatasetSpec]) -> list[DatasetSpec]:
        names = [d.name for d in datasets]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"dataset names must be unique, repeated: {', '.join(duplicates)}")
        return datasets


def _resolve(url: str, base: Path) -> str:
    if "://" in url or url.startswith("/") or url.startswith("{"):
        return url
    return str((base / url).resolve())


def load_evaluate_spec(source: str | Path | dict[str, Any]) -> EvaluateJob:
    """Load and validate an evaluate spec from YAML/JSON or a dict; `SpecError` names field and value."""
    data, base = read_spec_source(source, "evaluate spec")
    data = dict(data)
    if isinstance(data.get("datasets"), list):
        fixed = []
        for item in data["datasets"]:
            if isinstance(item, dict):
                item = dict(item)
                if isinstance(item.get("outputs"), str):
                    item["outputs"] = _resolve(item["outputs"], base)
                if isinstance(item.get("ground_truth"), list):
                    item["ground_truth"] = [_resolve(u, base) if isinstance(u, str) else u for u in item["ground_truth"]]
            fixed.append(item)
        data["datasets"] = fixed
    if isinstance(data.get("report"), dict) and isinstance(data["report"].get("url"), str):
        data["report"] = dict(data["report"], url=_resolve(data["report"]["url"], base))
    try:
        return EvaluateJob.model_validate(data)
    except ValidationError as error:
        raise SpecError(format_validation_error(error).replace("invalid job spec", "invalid evaluate spec")) from error
