"""`JobContext`: the facts of one running job that every part of its loop reads — the spec and its kind, the
spec hash and provenance, the output sink, the scheduler's configuration and the actors' task options — built
once (`JobContext.build`) by the top driver, and again inside each feeder from what the driver hands it."""

from __future__ import annotations

from dataclasses import dataclass, field

import ray

from service.runtime import scheduler as sch
from service.runtime.kinds import JobKind, correspond_on_replica, get_kind
from service.runtime.pool import WarmPool


@dataclass
class JobContext:
    """spec: the job spec; kind: its `JobKind`; hash / provenance: `kind.spec_hash(spec)` /
    `kind.provenance(spec)`; sink: the job's `OutputSink` (the top driver's, or a feeder's copy of it);
    spec_ref / sink_ref: the same in the object store (tasks and committers get them by reference);
    cfg: the scheduler's configuration; prepare_opts / finish_opts: the CPU tasks' Ray options;
    correspond_in_task: correspondence runs in the prepare task (else on the replica); pool: warm actors
    (`WarmPool`) or None; poll_s: one `ray.wait`'s timeout. canonical / fingerprint: shard id -> the
    input's canonical URL / `shard_fingerprint` (recorded in manifests)."""

    spec: object
    kind: JobKind
    hash: str
    provenance: dict
    sink: object
    spec_ref: object
    sink_ref: object
    cfg: sch.SchedulerConfig
    prepare_opts: dict
    finish_opts: dict
    correspond_in_task: bool
    pool: WarmPool | None
    poll_s: float
    canonical: dict[str, str] = field(default_factory=dict)
    fingerprint: dict[str, str] = field(default_factory=dict)

    @property
    def root(self) -> str:
        return self.sink.root

    @classmethod
    def build(cls, spec, sink, hash_: str, provenance: dict, *, pool: WarmPool | None, poll_s: float) -> JobContext:
        kind = get_kind(spec)
        r, rt = spec.resources, spec.retries
        cfg = sch.SchedulerConfig(
            max_shards_in_flight=r.max_shards_in_flight, max_clips_in_flight=r.max_clips_in_flight,
            batch_windows=kind.scheduler_batch(spec), max_attempts=rt.max_attempts, clip_attempts=rt.clip_attempts,
            backoff_s=rt.backoff_s, backoff_max_s=rt.backoff_max_s, jitter=rt.jitter, stall_s=rt.stall_s,
        )
        in_task = not correspond_on_replica(spec)
        prepare_opts = {"num_cpus": r.cpus_per_decode if not in_task else max(r.cpus_per_decode, r.cpus_per_correspond)}
        if in_task and spec.flow.device == "cuda":
            prepare_opts["num_gpus"] = r.gpus_per_correspond or 0.0
        return cls(spec=spec, kind=kind, hash=hash_, provenance=provenance, sink=sink, spec_ref=ray.put(spec),
                   sink_ref=ray.put(sink),  # a copy for the committers: fences each commit on the lease
                   cfg=cfg, prepare_opts=prepare_opts, finish_opts={"num_cpus": r.cpus_per_finish},
                   correspond_in_task=in_task, pool=pool, poll_s=poll_s)
