"""The Ray Train worker loop of a `kind: train` job (`train_loop_per_worker`), run on every rank.

Per rank: build the network where the spec starts it (`egomono4d.training.optim.init_model`), freeze the
encoder, restore the newest checkpoint if there is one (`ray.train.get_checkpoint()`: a restarted worker
group or a rerun of the same command), wrap in DDP (gloo on CPU, NCCL on GPU; the process group is Ray
Train's), then for each remaining step: the batch for (seed, epoch, rank, step) → `train_step` (the
non-finite guard decides on all ranks together) → metrics → validation every N steps (rank 0) →
checkpoint every N steps through `ray.train.report` (every rank reports; rank 0 attaches the folder).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import fsspec
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from egomono4d.correspondence import TrackConfig
from egomono4d.io.shards import list_shards
from egomono4d.losses import losses_on_batch
from egomono4d.training.checkpoint import FILES, load_train_checkpoint, save_train_checkpoint
from egomono4d.training.data import Prefetcher, TrainDataConfig, TrainingData
from egomono4d.training.optim import freeze_for_training, init_model, make_optimizer, trainable_parameters
from egomono4d.training.sampling import SamplingConfig
from egomono4d.training.step import NonFiniteGuard, train_step
from egomono4d.training.validation import is_better, validate
from jobs.train import TrainJob
from service.train.metrics import TrainMetricsSink
from service.train.progress import flush_steps, report_step


class _DDPForward:
    """What `losses_on_batch` calls: `forward_window` goes through the DDP wrapper (so its gradient hooks
    and buffer broadcast run); everything else (parameters(), cfg) is the bare network's."""

    def __init__(self, wrapped: nn.Module, bare: nn.Module):
        self._wrapped, self._bare = wrapped, bare
        self.last_focal = float("nan")

    def forward_window(self, videos, flows_forward, flows_backward):
        out = self._wrapped(videos, flows_forward, flows_backward)
        self.last_focal = float(out.intrinsics[..., 0, 0].detach().float().mean())
        return out

    def __getattr__(self, name):
        return getattr(self._bare, name)


def make_training_data(d, shards: list[str], labels_url: str, augment: bool | None = None):
    """The training data (`egomono4d.training.data.TrainingData`) of the spec's `data` section over `shards`
    (patterns expanded) and the pseudo-labels at `labels_url`; `augment=False` for held-out clips."""
    augment = d.augment if augment is None else augment
    off = {} if augment else {"p_reverse": 0.0, "p_flip": 0.0, "jitter": 0.0}
    cfg = TrainDataConfig(
        sampling=SamplingConfig(frames=d.frames, max_interval=d.max_interval, **off),
        flow=d.flow.config(num_threads=1),
        tracker=TrackConfig(name="flow_chain", grid_size=d.track_grid, query_frame=0),
    )  # fmt: skip
    return TrainingData(cfg, list_shards(list(shards)), labels_url)


def iterate_batches(data, seed: int, rank: int, world: int, batch_size: int, start: int, stop: int):
    """(step, batch, skipped, wait_s) for global steps [start, stop): step s is epoch s // steps_per_epoch,
    position s % steps_per_epoch of it; prepared ahead (`egomono4d.training.data.Prefetcher`)."""
    per_epoch = data.steps_per_epoch(world, batch_size)

    step = start
    while step < stop:
        epoch, local = divmod(step, per_epoch)
        local_stop = min(per_epoch, local + (stop - step))
        with Prefetcher(data, seed=seed, epoch=epoch, rank=rank, world_size=world, batch_size=batch_size,
                        start_step=local, stop_step=local_stop) as pre:  # fmt: skip
            for i, (local_step, batch, skipped) in enumerate(pre):
                yield epoch * per_epoch + local_step, batch, skipped, pre.wait_s[i]
        step = epoch * per_epoch + local_stop


def run_fs(url: str):
    """(fsspec filesystem, path) of a storage URL or local path."""
    return fsspec.core.url_to_fs(url)


def run_url(spec) -> str:
    return spec.checkpoints.storage.rstrip("/") + "/" + spec.name


def _put_dir(local: Path, url: str) -> None:
    fs, path = run_fs(url)
    fs.makedirs(path, exist_ok=True)
    for p in sorted(local.iterdir()):
        if p.is_file():
            fs.put_file(str(p), f"{path}/{p.name}")


def newest_complete_checkpoint(url: str) -> str | None:
    """The run folder's checkpoint with the most steps among those holding every file (path), or None."""
    fs, path = run_fs(url)
    if not fs.isdir(path):
        return None
    best, best_step = None, -1
    for p in fs.ls(path, detail=False):
        name = p.rstrip("/").rsplit("/", 1)[-1]
        if not name.startswith("checkpoint_") or not all(fs.exists(f"{p}/{f}") for f in FILES):
            continue
        try:
            with fs.open(f"{p}/state.json", "rb") as f:
                step = int(json.loads(f.read())["step"])
        except (ValueError, KeyError, OSError):
            continue
        if step > best_step:
            best, best_step = p, step
    return best


def read_history(url: str) -> list[dict]:
    """Every step's record of a run (`<run>/history/*.json`; a step redone after a restart: the later record)."""
    fs, path = run_fs(url)
    by_step: dict[int, dict] = {}
    if fs.isdir(f"{path}/history"):
        for p in sorted(fs.ls(f"{path}/history", detail=False)):
            with fs.open(p, "rb") as f:
                for rec in json.loads(f.read()):
                    by_step[int(rec["step"])] = rec
    return [by_step[k] for k in sorted(by_step)]


def train_loop_per_worker(config: dict) -> None:
    import ray.train  # Ray Train (about a second to import) only inside a training worker

    spec = TrainJob.model_validate(config["spec"])
    progress = config.get("progress")  # the driver's StepChannel (service.train.progress) or None: quiet
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    torch.set_num_threads(max(1, int(spec.scaling.cpus_per_worker)))
    torch.manual_seed(spec.seed)
    device = torch.device("cpu")
    if spec.scaling.use_gpu:
        import ray.train.torch as ray_torch  # with `import ray.train` above: only in a GPU worker

        device = ray_torch.get_device()
    m = spec.model
    bare = init_model(m.preset, m.init, m.weights, m.unidepth_config)
    freeze_for_training(bare)
    bare.decoder_checkpoint_frames = m.decoder_checkpoint_frames
    bare.to(device)
    optimizer = make_optimizer(bare, spec.optim.lr)
    state = {"step": 0, "nonfinite_steps": 0, "best_val_loss": None, "skipped_clips": 0, "restarts": 0}
    checkpoint = ray.train.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as directory:
            state = load_train_checkpoint(directory, bare, optimizer)
        state["restarts"] = state.get("restarts", 0) + 1
    else:
        newest = newest_complete_checkpoint(run_url(spec))
        if newest is not None:  # uploaded, but the driver died before Ray recorded it in its run snapshot
            with tempfile.TemporaryDirectory() as tmp:
                fs, _ = run_fs(run_url(spec))
                fs.get(newest + "/", tmp + "/", recursive=True)
                state = load_train_checkpoint(tmp, bare, optimizer)
            state["restarts"] = state.get("restarts", 0) + 1
    wrapped = (
        DistributedDataParallel(bare, device_ids=[device.index] if device.type == "cuda" else None)
        if world > 1 else bare
    )  # fmt: skip
    model_for_loss = _DDPForward(wrapped, bare)
    params = trainable_parameters(bare)
    data = make_training_data(spec.data, spec.data.shards, spec.data.labels)
    val_data = (make_training_data(spec.data, spec.data.val_shards, spec.data.val_labels, augment=False)
                if spec.data.val_shards else None)  # fmt: skip
    root = run_url(spec)
    tb_dir = None
    if rank == 0:
        fs, path = run_fs(root)
        local = type(fs).__name__ == "LocalFileSystem"
        tb_dir = Path(path) / "tensorboard" if local else Path(tempfile.mkdtemp(prefix="egomono4d-tb-"))
    sink = TrainMetricsSink(spec.name, rank, tb_dir)
    autocast = torch.bfloat16 if (m.autocast == "bf16" and device.type == "cuda") else None
    skipped_log: list[dict] = [{"key": k, "reason": r, "step": state["step"]} for k, r in data.excluded.items()]
    guard = NonFiniteGuard(spec.optim.max_nonfinite_in_row, state.get("nonfinite_steps", 0))
    history: list[dict] = []  # rank 0: every step's losses of this attempt (`<run>/history/<first step>.json`)
    first_step = state["step"]
    samples_per_step = spec.optim.batch_size * world
    bare.train()
    t_window, data_window, steps_window = time.perf_counter(), 0.0, 0
    last_put = None  # rank 0: the last step record sent to the driver's bar
    batches = iterate_batches(data, spec.seed, rank, world, spec.optim.batch_size, state["step"], spec.optim.steps)
    for step, batch, skipped, wait_s in batches:
        f = spec.faults
        if f.inject_kill_rank == rank and f.inject_kill_at_step == step:
            fs, path = run_fs(root)
            marker = f"{path}/faults/killed-rank{rank}-step{step}"
            if not fs.exists(marker):
                fs.makedirs(f"{path}/faults", exist_ok=True)
                fs.pipe_file(marker, b"killed\n")
                os._exit(1)  # a worker dies mid-run (test hook)
        skipped_log += [{"key": k, "reason": r, "step": step} for k, r in skipped]
        batch = batch.to(device)
        outcome = train_step(lambda b=batch: losses_on_batch(model_for_loss, b), optimizer, params,
                             spec.optim.grad_clip, autocast, device.type)  # fmt: skip
        state["step"] = step + 1
        if not outcome.applied:
            sink.ray.inc("egomono4d_train_nonfinite_steps")
        guard.update(outcome, step)  # raises NonFiniteLossError after max_nonfinite_in_row in a row
        state["nonfinite_steps"] = guard.total
        t2 = time.perf_counter()
        data_window += wait_s
        steps_window += 1
        elapsed = t2 - t_window
        scalars = {
            "grad_norm": outcome.grad_norm,
            "samples_per_s": samples_per_step * steps_window / max(elapsed, 1e-9),
            "data_wait_fraction": data_window / max(elapsed, 1e-9),
            "s_per_step": elapsed / steps_window,
            "focal": model_for_loss.last_focal,
        }
        sink.log_step(step + 1, outcome.losses, scalars)
        if rank == 0:
            last_put = report_step(progress, step + 1, outcome.losses, scalars)  # the driver's bar; never waits
        report = {"step": step + 1, **outcome.losses, **scalars, "applied": outcome.applied}
        if rank == 0:
            history.append(dict(report))
        if skipped:
            sink.ray.inc("egomono4d_train_skipped_clips", len(skipped))
        state["skipped_clips"] = len(skipped_log)
        if val_data is not None and (step + 1) % spec.validation.every_steps == 0:
            if rank == 0:
                val = validate(bare, val_data, losses_on_batch, seed=spec.seed + 7919,
                               max_clips=spec.validation.max_clips, device=device)  # fmt: skip
                sink.log_validation(step + 1, val)
                report.update({f"val_{k}": v for k, v in val.items()})
                history[-1].update({f"val_{k}": v for k, v in val.items()})
                state["val_loss"] = val["loss_total"]
                by = spec.validation.best_by
                if by not in val:
                    raise ValueError(f"validation.best_by={by!r}, but the held-out clips gave no {by} (it needs "
                                     "ground truth in their shards: {key}.gt.npz depth / poses / intrinsics)")
                best = state.get("best_val") if state.get("best_by", "loss_total") == by else None
                if by == "loss_total" and "best_val" not in state:  # a checkpoint of an older version
                    best = state.get("best_val_loss")
                if is_better(by, val[by], best):
                    state["best_val"], state["best_by"] = val[by], by
                    if by == "loss_total":
                        state["best_val_loss"] = val[by]
                    with tempfile.TemporaryDirectory() as tmp:
                        save_train_checkpoint(tmp, bare, optimizer, dict(state))
                        _put_dir(Path(tmp), root + "/best")
        last = step + 1 == spec.optim.steps
        if (step + 1) % spec.checkpoints.every_steps == 0 or last:
            sink.flush()
            fs, path = run_fs(root)
            fs.makedirs(f"{path}/skipped", exist_ok=True)
            fs.pipe_file(f"{path}/skipped/rank{rank}.json", json.dumps(skipped_log, indent=1).encode())
            if rank == 0:
                fs.makedirs(f"{path}/history", exist_ok=True)
                fs.pipe_file(f"{path}/history/{first_step:09d}.json", json.dumps(history).encode())
            if rank == 0:
                with tempfile.TemporaryDirectory() as tmp:
                    save_train_checkpoint(tmp, bare, optimizer, dict(state))
                    if last:
                        _put_dir(Path(tmp), root + "/final")
                    if tb_dir is not None and not str(tb_dir).startswith(str(path)):
                        _put_dir(tb_dir, root + "/tensorboard")
                    ray.train.report(report, checkpoint=ray.train.Checkpoint.from_directory(tmp))
            else:
                ray.train.report(report)
            t_window, data_window, steps_window = time.perf_counter(), 0.0, 0
    flush_steps(last_put)  # the driver's last drain sees the last step
    sink.close()
