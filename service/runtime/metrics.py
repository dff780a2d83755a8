"""Metrics a dashboard can show (ray.util.metrics -> Ray dashboard / Prometheus); never break the job."""

from __future__ import annotations

from typing import NamedTuple


class MetricSpec(NamedTuple):
    """One declared metric: name in code (`egomono4d_*`), kind, description, tag keys. Prometheus sees
    `ray_<name>_1` (counters `ray_<name without _total>_1_total`, histograms `_1_bucket/_sum/_count`):
    docs/operations.md "Metrics"; tests/service/cli/test_metrics_export.py checks it on a live head."""

    name: str
    kind: str  # "counter" | "gauge" | "histogram"
    description: str
    tag_keys: tuple[str, ...] = ()


# Every metric the runtime emits (the Grafana dashboard deploy/grafana/egomono4d.json and the docs use these).
DECLARED_METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("egomono4d_clips_total", "counter", "clips finished", ("status",)),
    MetricSpec("egomono4d_shards_total", "counter", "shards finished", ("status",)),
    MetricSpec("egomono4d_frames_total", "counter", "frames committed"),
    MetricSpec("egomono4d_retries_total", "counter", "retries", ("unit",)),
    MetricSpec("egomono4d_frames_per_second", "gauge", "committed frames per second"),
    MetricSpec("egomono4d_queue_depth", "gauge", "items waiting per stage", ("stage",)),
    MetricSpec("egomono4d_replicas", "gauge", "model replicas", ("state",)),
    MetricSpec("egomono4d_replica_busy_fraction", "gauge", "fraction of time a replica spends in forward", ("replica",)),
    MetricSpec("egomono4d_stage_latency_s", "histogram", "per-clip latency of a pipeline stage", ("stage",)),
)

_DECLARED = {m.name: m for m in DECLARED_METRICS}
_METRICS: dict = {}


def metric(kind: str, name: str, description: str, tag_keys=()):
    if name not in _METRICS:
        from ray.util import metrics

        cls = {"counter": metrics.Counter, "gauge": metrics.Gauge, "histogram": metrics.Histogram}[kind]
        kwargs = {"boundaries": [0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60]} if kind == "histogram" else {}
        _METRICS[name] = cls(name, description=description, tag_keys=tuple(tag_keys), **kwargs)
    return _METRICS[name]


def declared(name: str):
    """The Ray metric of one of `DECLARED_METRICS` (kind, description and tag keys as declared there)."""
    spec = _DECLARED[name]
    return metric(spec.kind, spec.name, spec.description, spec.tag_keys)


def record_latency(stage: str, seconds: float) -> None:
    try:
        declared("egomono4d_stage_latency_s").observe(seconds, tags={"stage": stage})
    except Exception:  # metrics must never break the pipeline
        pass


# The label values each driver counter is incremented with (DriverMetrics.inc): exported at 0 at job start.
COUNTER_LABELS: dict[str, tuple[dict[str, str], ...]] = {
    "clips": ({"status": "ok"}, {"status": "failed"}),
    "shards": ({"status": "committed"}, {"status": "quarantined"}),
    "frames": ({},),
    "retries": ({"unit": "shard"}, {"unit": "clip"}),
}


class DriverMetrics:
    """Driver-side metrics: clips/shards by status, frames, fps, queue depth per stage, retries, replicas."""

    def __init__(self, names: dict | None = None, tags: dict[str, str] | None = None):
        """names: {"clips" | "shards": `MetricSpec`} of a job kind that counts its
        clips/shards under its own names (`service.runtime.kinds.JobKind.metric_names`); tags: values of
        those extra tag keys (e.g. {"job": spec.name})."""
        self.ok = True
        self.extra_tags: dict[str, dict[str, str]] = {}
        try:
            self.clips = declared("egomono4d_clips_total")
            self.shards = declared("egomono4d_shards_total")
            for attr, spec in (names or {}).items():
                setattr(self, attr, metric(spec.kind, spec.name, spec.description, spec.tag_keys))
                self.extra_tags[attr] = {k: v for k, v in (tags or {}).items() if k in spec.tag_keys}
            self.frames = declared("egomono4d_frames_total")
            self.retries = declared("egomono4d_retries_total")
            self.fps = declared("egomono4d_frames_per_second")
            self.queue = declared("egomono4d_queue_depth")
            self.replicas = declared("egomono4d_replicas")
        except Exception:
            self.ok = False
        self.export_zeros()

    def export_zeros(self) -> None:
        """Export every counter at 0 for each label value the job will use, when the job starts: Ray exports a
        counter only once it has moved, so Prometheus' first sample would already be 1 and `increase()` /
        `rate()` (the dashboard's panels) would never count the first retry, shard or commit of a job."""
        if not self.ok:
            return
        for name, label_sets in COUNTER_LABELS.items():
            for tags in label_sets:
                try:
                    getattr(self, name)._record(0.0, tags={**self.extra_tags.get(name, {}), **tags} or None)
                except Exception:  # metrics must never break the job
                    pass

    def inc(self, name: str, value: float = 1.0, **tags) -> None:
        if self.ok and value > 0:
            tags = {**self.extra_tags.get(name, {}), **tags}
            try:
                getattr(self, name).inc(value, tags=tags or None)
            except Exception:
                pass

    def set(self, name: str, value: float, **tags) -> None:
        if self.ok:
            try:
                getattr(self, name).set(value, tags=tags or None)
            except Exception:
                pass
