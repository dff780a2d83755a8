"""The driver of a `kind: train` job: Ray Train V2 `TorchTrainer` over `scaling.num_workers` ranks.

Storage: `checkpoints.storage` (local path or any fsspec URL, through pyarrow's
`PyFileSystem(FSSpecHandler(fs))`); the run's folder is `<storage>/<name>/`. Resume is rerunning the same
spec: Ray Train V2 finds the run's checkpoints under the same storage path + name and the loop restores the
newest (`ray.train.get_checkpoint()`). A failed worker group restarts from the last checkpoint up to
`faults.max_failures` times (`FailureConfig`).
"""

from __future__ import annotations

import json
import math

import fsspec
from pyarrow.fs import FSSpecHandler, PyFileSystem

from egomono4d.commit import SpecChangedError
from egomono4d.io.shard_codec import list_shard
from egomono4d.io.shards import list_shards
from egomono4d.pseudolabel import LabelStore
from egomono4d.pseudolabel.sidecar import LabelFormatError
from jobs.train import TrainJob
from service.runtime.dry_run import DryRunReport
from service.train import loop
from service.train.progress import TrainProgress

RESUMABLE_CHANGES = ("scaling", "faults", "validation")


def _identity(spec: TrainJob) -> dict:
    data = spec.model_dump(mode="json")
    data["optim"].pop("steps", None)
    data["model"].pop("decoder_checkpoint_frames", None)  # exact either way (memory vs recompute)
    for key in RESUMABLE_CHANGES:
        data.pop(key, None)
    return data


def _storage(spec: TrainJob):
    """(storage_path, storage_filesystem or None) for RunConfig."""
    url = spec.checkpoints.storage
    if "://" not in url or url.startswith("file://"):
        return url.removeprefix("file://"), None
    fs, path = fsspec.core.url_to_fs(url)
    return path, PyFileSystem(FSSpecHandler(fs))


def _check_run_spec(spec: TrainJob) -> None:
    """Write `<run>/train_spec.json` on the first run; refuse a rerun whose spec changed what it trains."""
    fs, path = loop.run_fs(loop.run_url(spec))
    file = f"{path}/train_spec.json"
    if fs.exists(file):
        with fs.open(file, "rb") as f:
            old = json.loads(f.read())
        if old.get("identity") != _identity(spec):
            raise SpecChangedError(  # the run folder holds a run of another spec: refusing to mix
                f"{loop.run_url(spec)} holds a run of a different train spec; only optim.steps, scaling, validation, "
                "faults and model.decoder_checkpoint_frames may change on a rerun (use a new `name` to start another run)"
            )
        return
    fs.makedirs(path, exist_ok=True)
    fs.pipe_file(file, json.dumps({"identity": _identity(spec), "spec": spec.model_dump(mode="json")},
                                  indent=1).encode())  # fmt: skip


def dry_run(spec: TrainJob) -> DryRunReport:
    """Validate the inputs (shards listed, pseudo-labels found), count samples and steps; start nothing.
    The one dry-run report of every kind (`service.runtime.dry_run.DryRunReport`): `facts` and `problems`."""
    report = DryRunReport(shard_job=False)
    skipped: list[tuple[str, str]] = []

    def count(shards, labels_url) -> int:
        try:
            store = LabelStore(labels_url)
        except LabelFormatError as exc:
            report.problems.append(str(exc))
            return 0
        n = 0
        for url in list_shards(list(shards)):
            for ref in list_shard(url):
                if ref.key in store:
                    n += 1
                else:
                    skipped.append((ref.key, store.failed.get(ref.key, "no pseudo-labels")))
        return n

    train_clips = count(spec.data.shards, spec.data.labels)
    val_clips = count(spec.data.val_shards, spec.data.val_labels) if spec.data.val_shards else 0
    if train_clips == 0 and not report.problems:
        report.problems.append("no training clip has pseudo-labels")
    if not report.problems:
        try:
            check_best_by(spec)
        except MissingGroundTruth as exc:
            report.problems.append(str(exc))
    samples = spec.optim.steps * spec.scaling.num_workers * spec.optim.batch_size
    epochs = samples / train_clips if train_clips else math.inf
    report.facts = [
        f"train spec {spec.name!r}: preset {spec.model.preset}, init {spec.model.init}",
        f"training clips with pseudo-labels: {train_clips}; held-out clips: {val_clips}",
        f"steps: {spec.optim.steps} x {spec.scaling.num_workers} worker(s) x {spec.optim.batch_size} sample(s) "
        f"= {samples} samples ({epochs:.2f} epochs)",
        f"checkpoints: every {spec.checkpoints.every_steps} steps to {spec.checkpoints.storage}/{spec.name} "
        f"(keep last {spec.checkpoints.keep_last})",
    ] + [f"skipped clip {k}: {r}" for k, r in skipped[:20]]
    return report


class MissingGroundTruth(ValueError):
    """`validation.best_by` names a metric the held-out clips have no ground truth for."""


NEEDS = {"abs_rel_pct": ("depth",), "delta_1.25_pct": ("depth",), "rmse_mm": ("depth",), "ate_mm": ("extrinsics",),
         "rpe_trans_mm": ("extrinsics",), "rpe_rot_deg": ("extrinsics",),
         "fscore_2.5cm_pct": ("depth", "extrinsics", "intrinsics"), "chamfer_mm": ("depth", "extrinsics", "intrinsics")}  # fmt: skip


def check_best_by(spec: TrainJob) -> None:
    """Before starting: a `validation.best_by` metric needs held-out clips and, in at least one of the first
    `validation.max_clips`, the ground truth it is computed from (`MissingGroundTruth` otherwise)."""
    by = spec.validation.best_by
    if by == "loss_total":
        return
    if not spec.data.val_shards:
        raise MissingGroundTruth(f"validation.best_by={by!r} needs held-out clips (data.val_shards)")
    data = loop.make_training_data(spec.data, spec.data.val_shards, spec.data.val_labels, augment=False)
    for i in range(min(spec.validation.max_clips, data.num_clips)):
        gt = data.ground_truth(i)
        if gt is not None and all(getattr(gt, f) is not None for f in NEEDS[by]):
            return
    raise MissingGroundTruth(
        f"validation.best_by={by!r} needs ground-truth {' + '.join(NEEDS[by])} ({{key}}.gt.npz) in the held-out "
        f"clips, and none of the first {spec.validation.max_clips} of data.val_shards has it"
    )


def make_trainer(spec: TrainJob, progress=None):
    """The run's `TorchTrainer`; `progress`: a `service.train.progress.StepChannel` rank 0 reports steps to."""
    from ray.train import (  # Ray Train: ~1 s, only to fit
        CheckpointConfig,
        FailureConfig,
        RunConfig,
        ScalingConfig,
    )
    from ray.train.torch import TorchConfig, TorchTrainer

    storage_path, storage_fs = _storage(spec)
    s = spec.scaling
    return TorchTrainer(
        loop.train_loop_per_worker,
        train_loop_config={"spec": spec.model_dump(mode="json"), "progress": progress},
        torch_config=TorchConfig(backend="nccl" if s.use_gpu else "gloo"),
        scaling_config=ScalingConfig(num_workers=s.num_workers, use_gpu=s.use_gpu,
                                     resources_per_worker={"CPU": s.cpus_per_worker}),
        run_config=RunConfig(
            name=spec.name,
            storage_path=storage_path,
            storage_filesystem=storage_fs,
            failure_config=FailureConfig(max_failures=spec.faults.max_failures),
            checkpoint_config=CheckpointConfig(num_to_keep=spec.checkpoints.keep_last),
        ),
    )


def run_training(spec: TrainJob, *, progress: bool = False) -> dict:
    """Fit (or resume) on the connected Ray cluster; returns {"metrics", "checkpoint", "final"} of the run.
    `progress`: a per-step bar with the loss on stderr (a terminal only; `service.train.progress`)."""
    check_best_by(spec)
    _check_run_spec(spec)
    with TrainProgress(spec.optim.steps, enabled=progress) as bar:
        result = make_trainer(spec, bar.channel).fit()
    if result.error is not None:
        raise result.error
    return {
        "metrics": dict(result.metrics or {}),
        "checkpoint": result.checkpoint.path if result.checkpoint is not None else None,
        "final": loop.run_url(spec) + "/final/model.safetensors",
    }
