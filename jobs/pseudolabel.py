"""The pseudo-label job spec (`kind: pseudolabel`): per clip, the offline labels training needs.

Per input clip (side-car outputs keyed like the inputs, `egomono4d.pseudolabel`): the prior's
depth (float16) and normalized intrinsics per frame, non-flying masks, static masks. Reuses the
reconstruct spec's sections where they are the same concept (inputs, output, flow, resolution,
retries, limits); `prior` and `static` are the library's own configs' fields.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from jobs.spec import (
    FlowSpec,
    InputsSpec,
    LimitsSpec,
    OutputSpec,
    ResolutionSpec,
    ResourcesSpec,
    RetriesSpec,
    SpecError,
    _resolve_relative,
    _Section,
    apply_overrides,
    format_validation_error,
    read_spec_source,
)


class PriorSpec(_Section):
    """Where the per-frame depth/intrinsics prior comes from (`egomono4d.pseudolabel.PriorConfig`).

    source: `unidepth` (a UniDepth V2 `weights` `.bin`/`.safetensors` + its `config` `.json`, default: beside
    the weights) or `provided` (each clip's own `{key}.depth.npy` and JSON intrinsics — RGB-D rigs,
    synthetic clips; a clip without them fails alone). device: where UniDepth runs (`auto`: cuda if the
    task has a GPU); batch_frames: frames per UniDepth forward.
    """

    source: Literal["unidepth", "provided"] = "unidepth"
    weights: str | None = None
    config: str | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"
    batch_frames: int = Field(default=8, ge=1, le=1024)

    @model_validator(mode="after")
    def _check(self) -> PriorSpec:
        if self.source == "unidepth" and not self.weights:
            raise ValueError("prior.weights: the unidepth prior needs a UniDepth V2 .bin (prior.source='unidepth')")
        return self


class StaticMaskSpec(_Section):
    """Static masks (`egomono4d.pseudolabel.StaticMaskConfig`): the reference's epipolar rule on the `flow`
    provider's flow (LMedS fundamental matrix per neighbour, squared Sampson error zeroed below its
    `quantile`, dynamic above H·W / `binary_open_value`, binary opening). supplied: how a clip's
    `{key}.dynamic.npy` masks combine with it — `prefer` (the reference on Epic-Kitchens: a frame's supplied
    mask where it marks any pixel, the epipolar mask otherwise), `union`, or `ignore`.
    flying_threshold: |∇ prior depth| above which a pixel is flying (reference: 0.05)."""

    method: Literal["epipolar", "none"] = "epipolar"
    quantile: float = Field(default=0.8, gt=0.0, lt=1.0)
    binary_open_value: float = Field(default=5000.0, gt=0.0)
    supplied: Literal["prefer", "union", "ignore"] = "prefer"
    flying_threshold: float = Field(default=0.05, gt=0.0)


class PseudoLabelJob(_Section):
    """A pseudo-label job: clip shards → side-car label shards (`<output>/labels/<shard>.tar`).

    `resources`: the reconstruct job's section; `cpus_per_decode` CPUs (and `gpus_per_replica` GPUs for a
    `unidepth` prior on `cuda`) per shard task, `max_shards_in_flight` shards at once."""

    kind: Literal["pseudolabel"] = "pseudolabel"
    version: Literal[1] = 1
    name: str = "pseudolabel"
    inputs: InputsSpec
    output: OutputSpec
    prior: PriorSpec = PriorSpec(source="provided")
    static: StaticMaskSpec = StaticMaskSpec()
    flow: FlowSpec = FlowSpec()
    resolution: ResolutionSpec = ResolutionSpec()
    resources: ResourcesSpec = ResourcesSpec()
    retries: RetriesSpec = RetriesSpec()
    limits: LimitsSpec = LimitsSpec()

    @model_validator(mode="after")
    def _check(self) -> PseudoLabelJob:
        if self.flow.name == "none" and self.static.method == "epipolar":
            raise ValueError("flow.name='none': the epipolar static masks need a flow provider")
        if self.flow.name == "gmflow" and not self.flow.weights:
            raise ValueError("flow.weights: GMFlow needs a weights file (flow.name='gmflow', weights=None)")
        return self


PSEUDOLABEL_HASHED = ("kind", "version", "prior", "static", "flow", "resolution", "limits")


def pseudolabel_hash(spec: PseudoLabelJob) -> str:
    """SHA-256 (16 hex) of what determines the labels (not inputs/output/resources/retries/devices)."""
    data = spec.model_dump(mode="json")
    content = {k: data[k] for k in PSEUDOLABEL_HASHED}
    content["prior"] = {k: v for k, v in content["prior"].items() if k not in ("device", "batch_frames")}
    content["flow"] = {k: v for k, v in content["flow"].items() if k != "device"}
    blob = json.dumps(content, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _resolve_prior_paths(data: dict, base: Path) -> dict:
    prior = data.get("prior")
    if isinstance(prior, dict):
        prior = dict(prior)
        for key in ("weights", "config"):
            value = prior.get(key)
            if isinstance(value, str) and "://" not in value and not value.startswith("/"):
                prior[key] = str((base / value).resolve())
        data = dict(data, prior=prior)
    return data


def load_pseudolabel_spec(
    source: str | Path | dict[str, Any], overrides: dict[str, Any] | None = None
) -> PseudoLabelJob:
    """Load and validate a pseudo-label spec (YAML/JSON file or dict); `SpecError` names field and value."""
    data, base = read_spec_source(source, "pseudolabel spec")
    apply_overrides(data, overrides, "pseudolabel spec")
    data = _resolve_prior_paths(_resolve_relative(data, base), base)
    try:
        return PseudoLabelJob.model_validate(data)
    except ValidationError as exc:
        raise SpecError(format_validation_error(exc)) from exc
