"""Job kinds: what differs between a reconstruct job and a pseudo-label job, said once.

The runtime (`service.runtime`: Ray-free scheduler, driver, replicas, committers, the sink's lease,
manifests, quarantine, retries, clip-level isolation, resume, metrics) is shared by every kind; a kind
says only

    spec type        `ReconstructJob` | `PseudoLabelJob` (its `kind:` field picks it: `get_kind(spec)`)
    identity         `spec_hash(spec)`, `provenance(spec)` (job.json, every manifest)
    prepare          one sample -> a prepared clip (decode [+ flow on CPU]) or its `ClipFailure`, in a CPU task;
                     `units(prepared)` is what the scheduler batches (windows | frames), up to `scheduler_batch`
    worker           built once per replica (`build_worker(spec)`): `process(list[prepared]) -> list[out | ClipFailure]`
                     (reconstruct: windows -> `ClipWindows`; pseudolabel: prior [+ flow on GPU] -> `PriorOutput`)
    finish           (prepared, out) -> (result, row) or a failure row, in a CPU task
                     (reconstruct: `ClipResult` + `clips` row; pseudolabel: `PseudoLabels` + {"key", "status"})
    writer           `open_writer(sink, shard_id, ...)` with add_clip / add_failure / commit / abort
                     (reconstruct: the Parquet `ShardOutputWriter`; pseudolabel: the side-car `LabelShardWriter`,
                     both committed by the sink's `ShardAttempt` protocol, manifest last)
    metrics          the names of its clip/shard counters and their extra tags

Each kind lives in its own package (`service.reconstruct.kind.ReconstructKind`,
`service.pseudolabel.kind.PseudoLabelKind`); this module holds what they share: the `JobKind` interface and
the registry. A new kind is one subclass in its package + one `KIND_MODULES` entry (flowmap style:
`name: Literal`, `KINDS`, `get_kind`). The registry imports a kind's package when the kind is first asked for,
so the runtime never imports a job kind's stages (nor their torch/model code) unless a job of that kind runs.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from typing import ClassVar

from egomono4d.io import ClipFailure, ClipLimits


class JobKind:
    """The per-kind part of a job (see the module doc). Subclasses set `name` and `spec_type`."""

    name: ClassVar[str]
    spec_type: ClassVar[type]
    # DriverMetrics attribute ("clips" | "shards") -> the kind's own counter (`service.runtime.metrics.MetricSpec`,
    # declared only here); absent: the runtime's default
    metric_names: ClassVar[dict] = {}

    def spec_hash(self, spec) -> str:
        raise NotImplementedError

    def provenance(self, spec) -> dict:
        raise NotImplementedError

    def scheduler_batch(self, spec) -> int:
        """`SchedulerConfig.batch_windows`: units (`units(prepared)`) gathered into one replica call."""
        raise NotImplementedError

    def prepare(self, spec, shard_id: str, url: str, ref, correspond: bool):
        raise NotImplementedError

    def units(self, prepared) -> int:
        raise NotImplementedError

    def build_worker(self, spec):
        raise NotImplementedError

    def finish(self, spec, hash_: str, prepared, out):
        raise NotImplementedError

    def failure_row(self, hash_: str, failed: ClipFailure, spec, shard_id: str | None = None) -> dict:
        raise NotImplementedError

    def writer_options(self, spec) -> dict:
        """Small, picklable arguments the committer passes to `open_writer` (besides sink/shard/url/fingerprint)."""
        return {}

    def open_writer(self, sink, shard_id: str, *, input_url: str, fingerprint: str, **options):
        raise NotImplementedError

    def num_frames(self, result) -> int:
        raise NotImplementedError

    def metric_tags(self, spec) -> dict[str, str]:
        return {}


# name -> "module:class" of each job kind (module doc)
KIND_MODULES: dict[str, str] = {
    "reconstruct": "service.reconstruct.kind:ReconstructKind",
    "pseudolabel": "service.pseudolabel.kind:PseudoLabelKind",
}


class _Registry(Mapping):
    """`KINDS[name]`: the one instance of a kind, its module imported on first use (`KIND_MODULES`)."""

    def __init__(self, modules: dict[str, str]):
        self._modules = modules
        self._kinds: dict[str, JobKind] = {}

    def __getitem__(self, name: str) -> JobKind:
        if name not in self._kinds:
            module, cls = self._modules[name].split(":")
            self._kinds[name] = getattr(importlib.import_module(module), cls)()
        return self._kinds[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._modules)

    def __len__(self) -> int:
        return len(self._modules)


KINDS: Mapping[str, JobKind] = _Registry(KIND_MODULES)


def kind_named(name: str) -> JobKind:
    if name not in KIND_MODULES:
        raise ValueError(f"unknown job kind {name!r}; expected one of {sorted(KINDS)}")
    return KINDS[name]


def get_kind(spec) -> JobKind:
    """The kind of a spec (its `kind` field; a spec without one is a reconstruct spec)."""
    kind = kind_named(getattr(spec, "kind", "reconstruct"))
    if not isinstance(spec, kind.spec_type):
        raise TypeError(f"spec of kind {kind.name!r} is a {type(spec).__name__}, expected {kind.spec_type.__name__}")
    return kind


def correspond_on_replica(spec) -> bool:
    """Correspondence on a GPU runs inside the model replica (which holds the GPU), unless the spec
    declares a GPU fraction for separate correspondence tasks (`resources.gpus_per_correspond`)."""
    return spec.flow.device == "cuda" and spec.resources.gpus_per_correspond is None


def limits_of(spec) -> ClipLimits:
    """The decode limits of a spec's `limits` section (every kind decodes with them)."""
    return ClipLimits(**spec.limits.model_dump())
