"""Training metrics: the declared names (importable without Ray; `MetricSpec` of `service.runtime.metrics`)
and the sink that writes them to the Ray dashboard (`ray.util.metrics`; Prometheus names: a gauge `g` is `ray_g_1`, a counter `c` is `ray_c_1_total`,
see docs/operations.md "Metrics") and to TensorBoard event files
(rank 0 only; needs the `train` extra: `pip install egomono4d[train]`).
"""

from __future__ import annotations

from pathlib import Path

from service.runtime.metrics import MetricSpec, metric

DECLARED_METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("egomono4d_train_loss", "gauge", "training loss of the last step (rank 0), per loss", ("loss", "run")),
    MetricSpec("egomono4d_train_grad_norm", "gauge", "total gradient norm before clipping", ("run",)),
    MetricSpec("egomono4d_train_focal", "gauge", "mean predicted normalized focal length fx of the batch", ("run",)),
    MetricSpec("egomono4d_train_samples_per_s", "gauge", "training samples per second, all workers", ("run",)),
    MetricSpec("egomono4d_train_data_wait_fraction", "gauge", "fraction of step time spent waiting for data",
               ("run",)),
    MetricSpec("egomono4d_train_step", "gauge", "optimisation steps done", ("run",)),
    MetricSpec("egomono4d_train_nonfinite_steps", "counter", "steps skipped for a non-finite loss/gradient",
               ("run",)),
    MetricSpec("egomono4d_train_skipped_clips", "counter", "clips skipped (undecodable / unlabelled)", ("run",)),
    MetricSpec("egomono4d_val_loss", "gauge", "validation loss on the held-out clips, per loss", ("loss", "run")),
    MetricSpec("egomono4d_val_metric", "gauge", "paper metric of the held-out clips' window predictions (where "
               "they have ground truth), per metric: abs_rel_pct, delta_1.25_pct, ate_mm, fscore_2.5cm_pct, ...",
               ("metric", "run")),
)

_BY_NAME = {m.name: m for m in DECLARED_METRICS}


class RayMetrics:
    """`ray.util.metrics` objects for the declared names, created on first use; never raises."""

    def __init__(self, **default_tags: str):
        self.default_tags = default_tags
        self._objects: dict = {}

    def _get(self, name: str):
        if name not in self._objects:
            spec = _BY_NAME[name]
            self._objects[name] = metric(spec.kind, spec.name, spec.description, spec.tag_keys)
        return self._objects[name]

    def set(self, name: str, value: float, **tags: str) -> None:
        try:
            self._get(name).set(float(value), tags={**self.default_tags, **tags})
        except Exception:  # metrics must never break training
            pass

    def inc(self, name: str, value: float = 1.0, **tags: str) -> None:
        if value <= 0:
            return
        try:
            self._get(name).inc(float(value), tags={**self.default_tags, **tags})
        except Exception:
            pass


def tensorboard_writer(log_dir: str | Path):
    """A TensorBoard `SummaryWriter` (clear error naming the extra when tensorboard is missing)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:
        raise ImportError(
            "TensorBoard event files need the `tensorboard` package: pip install 'egomono4d[train]'"
        ) from err
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    return SummaryWriter(log_dir=str(log_dir))


class TrainMetricsSink:
    """Scalars of a step/validation to Ray (every rank's gauges tagged by run) and TensorBoard (rank 0)."""

    def __init__(self, run: str, rank: int, tensorboard_dir: str | Path | None):
        self.ray = RayMetrics(run=run)
        self.rank = rank
        self.writer = tensorboard_writer(tensorboard_dir) if (rank == 0 and tensorboard_dir is not None) else None

    def log_step(self, step: int, losses: dict[str, float], scalars: dict[str, float]) -> None:
        if self.rank == 0:
            for k, v in losses.items():
                self.ray.set("egomono4d_train_loss", v, loss=k)
            for k, v in scalars.items():
                name = f"egomono4d_train_{k}"
                if name in _BY_NAME and _BY_NAME[name].kind == "gauge":
                    self.ray.set(name, v)
            self.ray.set("egomono4d_train_step", step)
        if self.writer is not None:
            for k, v in losses.items():
                self.writer.add_scalar(f"train/{k}", v, step)
            for k, v in scalars.items():
                self.writer.add_scalar(f"train/{k}", v, step)

    def log_validation(self, step: int, values: dict[str, float]) -> None:
        """Validation losses (`loss_*` → `egomono4d_val_loss{loss}`) and metrics (→ `egomono4d_val_metric{metric}`);
        TensorBoard `val/<name>` for both."""
        if self.rank == 0:
            for k, v in values.items():
                if k.startswith("loss_"):
                    self.ray.set("egomono4d_val_loss", v, loss=k)
                else:
                    self.ray.set("egomono4d_val_metric", v, metric=k)
        if self.writer is not None:
            for k, v in values.items():
                self.writer.add_scalar(f"val/{k}", v, step)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
