"""The pseudo-label job spec (`kind: pseudolabel`): per clip, the offline labels training needs.

Per input clip (side-car outputs keyed like the inputs, `egomono4d.pseudolabel`): the prior's
depth (float16) and normalized intrinsics per frame, non-flying masks, static masks. Reuses the
reconstruct spec's sections where they are the same concept (inputs, output, flow, resolution,
resources, retries, limits) and its flow checks (`jobs.spec.check_flow`); `prior` and `static` ARE the
library's configs (`egomono4d.pseudolabel.PriorConfig`, `StaticMaskConfig`). The job runs on the service runtime (`service.runtime.kinds`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import ValidationError, model_validator

from egomono4d.pseudolabel.labels import StaticMaskConfig
from egomono4d.pseudolabel.priors import PriorConfig
from jobs.spec import (
    WEIGHT_FIELDS,
    FlowSpec,
    InputsSpec,
    LimitsSpec,
    OutputSpec,
    ResolutionSpec,
    ResourcesSpec,
    RetriesSpec,
    SpecError,
    _Section,
    check_flow,
    content_hash,
    format_validation_error,
    load_raw_spec,
    provenance,
    without_weight_paths,
)

# The library's configs are the spec's sections (one type each; the old names stay as aliases).
PriorSpec = PriorConfig
StaticMaskSpec = StaticMaskConfig


class FlowCheckpointSpec(_Section):
    """checkpoint: a released EgoMono4D checkpoint; with `flow.name: gmflow` and no `flow.weights`, its GMFlow
    (`flow_predictor.model.*`) computes the static masks' flow, as in a reconstruct job."""

    checkpoint: str | None = None


class PseudoLabelJob(_Section):
    """A pseudo-label job: clip shards → side-car label shards (`<output>/labels/<shard>.tar`), on the service
    runtime like a reconstruction (lease, manifests, resume, clip-level failures, dashboard metrics).

    `resources`: the reconstruct job's section. The prior runs on `model_replicas` long-lived replicas
    (`cpus_per_replica`, `gpus_per_replica` GPUs for a `unidepth` prior on `cuda`; frames of several clips per
    forward, `prior.batch_frames`); decode (+ flow on CPU) in `cpus_per_decode` tasks, masks in
    `cpus_per_finish` tasks; `max_shards_in_flight` / `max_clips_in_flight` bound the queues."""

    kind: Literal["pseudolabel"] = "pseudolabel"
    version: Literal[1] = 1
    name: str = "pseudolabel"
    inputs: InputsSpec
    output: OutputSpec
    prior: PriorConfig = PriorConfig(source="provided")
    static: StaticMaskConfig = StaticMaskConfig()
    flow: FlowSpec = FlowSpec()
    model: FlowCheckpointSpec = FlowCheckpointSpec()
    resolution: ResolutionSpec = ResolutionSpec()
    resources: ResourcesSpec = ResourcesSpec()
    retries: RetriesSpec = RetriesSpec()
    limits: LimitsSpec = LimitsSpec()

    @model_validator(mode="after")
    def _check(self) -> PseudoLabelJob:
        if self.flow.name == "none" and self.static.method == "epipolar":
            raise ValueError("flow.name='none': the epipolar static masks need a flow provider")
        check_flow(self.flow, self.model.checkpoint)
        if self.prior.source == "unidepth" and self.prior.device == "cuda" and not self.resources.gpus_per_replica:
            raise ValueError("prior.device='cuda' but resources.gpus_per_replica=0: the prior runs on the model "
                             "replicas, which would have no GPU (set resources.gpus_per_replica, or prior.device: auto)")
        r = self.resources
        if self.flow.device == "cuda" and not r.gpus_per_replica and r.gpus_per_correspond is None:
            raise ValueError("flow.device='cuda' but neither resources.gpus_per_replica nor gpus_per_correspond gives "
                             "the flow a GPU (it runs on the replicas unless gpus_per_correspond is set)")
        return self


PSEUDOLABEL_HASHED = ("kind", "version", "prior", "static", "flow", "model", "resolution", "limits")
# weight files whose CONTENTS the hash covers (paths excluded): the reconstruct ones + the prior's
PSEUDOLABEL_WEIGHT_FIELDS = (*WEIGHT_FIELDS, ("prior", "weights"), ("prior", "config"))


def pseudolabel_provenance(spec: PseudoLabelJob) -> dict:
    """Weight-file digests (GMFlow / checkpoint / UniDepth) and the package version (job.json, manifests)."""
    return provenance(spec, PSEUDOLABEL_WEIGHT_FIELDS)


def pseudolabel_hash(spec: PseudoLabelJob) -> str:
    """SHA-256 (16 hex) of what determines the labels (not inputs/output/resources/retries/devices): the
    sections, the weight files' contents and the package version (`pseudolabel_provenance`)."""
    data = spec.model_dump(mode="json")
    content = {k: data[k] for k in PSEUDOLABEL_HASHED}
    content["prior"] = {k: v for k, v in content["prior"].items() if k not in ("device", "batch_frames")}
    content["flow"] = {k: v for k, v in content["flow"].items() if k != "device"}
    content = without_weight_paths(content, PSEUDOLABEL_WEIGHT_FIELDS)
    return content_hash(dict(content, provenance=pseudolabel_provenance(spec)))


def load_pseudolabel_spec(
    source: str | Path | dict[str, Any], overrides: dict[str, Any] | None = None
) -> PseudoLabelJob:
    """Load and validate a pseudo-label spec (YAML/JSON file or dict); `SpecError` names field and value."""
    data = load_raw_spec(source, overrides, "pseudolabel", "pseudolabel spec")  # THE PATH RULE (jobs/spec.py)
    try:
        return PseudoLabelJob.model_validate(data)
    except ValidationError as exc:
        raise SpecError(format_validation_error(exc, PseudoLabelJob)) from exc
