"""The training job spec (`kind: train`): `egomono4d train SPEC` on Ray Train.

Self-supervised fine-tuning / training of EgoMono4D on clip shards + their pseudo-labels
(`kind: pseudolabel` outputs). The reference's optimisation is the default: Adam 5e-5, no
schedule, gradient clip 10 by norm, DINOv2 encoder frozen, 2 samples per worker.
Resume: rerun the same spec (same `checkpoints.storage` and `name`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from egomono4d.correspondence.tracks import DEFAULT_TRACK_GRID
from jobs.spec import (
    FlowSpec,
    LimitsSpec,
    SpecError,
    _Section,
    format_validation_error,
    load_raw_spec,
)


class TrainDataSpec(_Section):
    """Training and held-out clips. `shards` / `val_shards`: clip shards (URLs, globs, brace ranges);
    `labels` / `val_labels`: the pseudo-label outputs (`output.url` of a `kind: pseudolabel` job) covering
    them. Per sample: two `frames`-frame sub-clips of one clip with a random frame interval in
    [1, `max_interval`]; `augment`: the reference's colour jitter / time reversal / horizontal flip;
    `flow`: the online flow (DIS on CPU, GMFlow on GPU); `track_grid`: tracks per side from frame 0."""

    shards: list[str] = Field(min_length=1)
    labels: str = Field(min_length=1)
    val_shards: list[str] = Field(default_factory=list)
    val_labels: str | None = None
    frames: int = Field(default=4, ge=2, le=16)
    max_interval: int = Field(default=4, ge=1, le=16)
    augment: bool = True
    flow: FlowSpec = FlowSpec()
    track_grid: int = Field(default=DEFAULT_TRACK_GRID, ge=2, le=128)
    limits: LimitsSpec = LimitsSpec()

    @model_validator(mode="after")
    def _check(self) -> TrainDataSpec:
        if self.val_shards and not self.val_labels:
            raise ValueError("data.val_labels: held-out shards need their pseudo-labels (data.val_shards given)")
        if self.flow.name == "none":
            raise ValueError("data.flow.name='none': the losses need flow")
        return self


class TrainModelSpec(_Section):
    """The network and where training starts.

    preset: network size. init: `random` (random weights), `released` (the released EgoMono4D Lightning
    `.ckpt`), `unidepth` (a UniDepth V2 `.bin` + `.json` for the backbone, fresh adapters — as the paper),
    `checkpoint` (our own `.safetensors` + `.json`, e.g. a previous run's `final/model.safetensors`).
    weights: the file for `released` / `unidepth` / `checkpoint`; unidepth_config: the UniDepth `.json`
    (default: beside the `.bin`). autocast: `bf16` runs the network under bfloat16 autocast on GPUs
    (losses stay float32); ignored on CPU. decoder_checkpoint_frames: while training, the decoder's depth
    head runs in gradient-checkpointed chunks of this many frames (saves its activations, ~1.6 GB per
    frame for vits14/vitl14, at the cost of recomputing it in the backward pass: about 40 % of a `tiny`
    step on CPU); `null` keeps every activation (fastest; for small networks or big accelerators).
    """

    preset: Literal["tiny", "vits14", "vitl14"] = "vitl14"
    init: Literal["random", "released", "unidepth", "checkpoint"] = "released"
    weights: str | None = None
    unidepth_config: str | None = None
    autocast: Literal["none", "bf16"] = "none"
    decoder_checkpoint_frames: int | None = Field(default=2, ge=1)

    @model_validator(mode="after")
    def _check(self) -> TrainModelSpec:
        if self.init != "random" and not self.weights:
            raise ValueError(f"model.weights: init={self.init!r} needs a weights file")
        return self


class OptimSpec(_Section):
    """Optimisation (the reference's: Adam lr 5e-5, no schedule, clip 10, 2 samples per GPU).

    batch_size: samples per worker per step (each = 2 sub-clips); steps: total optimisation steps;
    max_nonfinite_in_row: a non-finite loss or gradient skips the step (counted); this many in a row stop
    the run with an error."""

    lr: float = Field(default=5e-5, gt=0.0)
    grad_clip: float = Field(default=10.0, gt=0.0)
    batch_size: int = Field(default=2, ge=1, le=256)
    steps: int = Field(default=1000, ge=1)
    max_nonfinite_in_row: int = Field(default=5, ge=1)


class ScalingSpec(_Section):
    """Ray Train workers: `num_workers` DDP ranks (gloo on CPU, NCCL on GPU), each with `cpus_per_worker`
    CPUs and one GPU when `use_gpu`."""

    num_workers: int = Field(default=1, ge=1, le=4096)
    use_gpu: bool = False
    cpus_per_worker: float = Field(default=1.0, gt=0.0)


class CheckpointSpec(_Section):
    """Checkpoints through `ray.train.report` to `<storage>/<name>/` (local path or fsspec URL).

    every_steps: checkpoint period; keep_last: the newest K kept (Ray's `num_to_keep`); the best by
    validation loss is copied to `<storage>/<name>/best/`; the last weights to `<storage>/<name>/final/`
    (`model.safetensors` + `model.json`: what a reconstruct spec's `model.checkpoint` takes)."""

    storage: str = Field(min_length=1)
    every_steps: int = Field(default=500, ge=1)
    keep_last: int = Field(default=2, ge=1)


class ValidationSpec(_Section):
    """Validation on the held-out clips every `every_steps` steps, on at most `max_clips` clips: the
    self-supervised losses and, where a clip's shard carries ground truth (`{key}.gt.npz`), the paper's
    metrics of the network's window predictions (`egomono4d.training.validation`: AbsRel, δ<1.25, RMSE
    after a scale-and-shift fit; ATE / RPE after a Sim(3) fit; point-cloud F-score @ 2.5 cm and Chamfer).
    best_by: the validation value that picks `<run>/best/` (`loss_total`, or a metric: `abs_rel_pct`,
    `delta_1.25_pct`, `rmse_mm`, `ate_mm`, `rpe_trans_mm`, `rpe_rot_deg`, `fscore_2.5cm_pct`, `chamfer_mm`;
    lower is better except δ and F-score); a metric needs ground truth in the held-out clips (else the run
    and `--dry-run` stop before training with an error naming what is missing)."""

    every_steps: int = Field(default=500, ge=1)
    max_clips: int = Field(default=16, ge=1)
    best_by: Literal["loss_total", "abs_rel_pct", "delta_1.25_pct", "rmse_mm", "ate_mm", "rpe_trans_mm",
                     "rpe_rot_deg", "fscore_2.5cm_pct", "chamfer_mm"] = "loss_total"  # fmt: skip


class FaultSpec(_Section):
    """Fault tolerance: a failed worker group restarts from the last checkpoint up to `max_failures` times.
    `inject_kill_rank` / `inject_kill_at_step`: FOR TESTS — that rank kills its own process once, when it
    reaches that step (a marker in the run's storage keeps it from firing again after the restart)."""

    max_failures: int = Field(default=3, ge=0)
    inject_kill_rank: int | None = Field(default=None, ge=0)
    inject_kill_at_step: int | None = Field(default=None, ge=1)


class TrainJob(_Section):
    """A training job: clip shards + pseudo-labels → checkpoints (`egomono4d train SPEC`)."""

    kind: Literal["train"] = "train"
    version: Literal[1] = 1
    name: str = Field(default="train", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    seed: int = 0
    data: TrainDataSpec
    model: TrainModelSpec
    optim: OptimSpec = OptimSpec()
    scaling: ScalingSpec = ScalingSpec()
    checkpoints: CheckpointSpec
    validation: ValidationSpec = ValidationSpec()
    faults: FaultSpec = FaultSpec()

    @model_validator(mode="after")
    def _check(self) -> TrainJob:
        if self.data.flow.name == "gmflow" and not self.data.flow.weights:
            raise ValueError("data.flow.weights: GMFlow needs a weights file (data.flow.name='gmflow')")
        if (self.faults.inject_kill_rank is None) != (self.faults.inject_kill_at_step is None):
            raise ValueError("faults.inject_kill_rank and faults.inject_kill_at_step go together")
        if self.faults.inject_kill_rank is not None and self.faults.inject_kill_rank >= self.scaling.num_workers:
            raise ValueError(f"faults.inject_kill_rank={self.faults.inject_kill_rank} but there are "
                             f"{self.scaling.num_workers} workers")  # fmt: skip
        return self


def load_train_spec(source: str | Path | dict[str, Any], overrides: dict[str, Any] | None = None) -> TrainJob:
    """Load and validate a train spec (YAML/JSON file or dict); `SpecError` names field and value.

    overrides: dotted keys set before validation, e.g. {"optim.steps": 10}."""
    data = load_raw_spec(source, overrides, "train", "train spec")  # THE PATH RULE (jobs/spec.py)
    try:
        return TrainJob.model_validate(data)
    except ValidationError as exc:
        raise SpecError(format_validation_error(exc, TrainJob)) from exc
