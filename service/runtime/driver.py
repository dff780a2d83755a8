"""The job's top driver: `run_job(spec)`.

It opens the output (`OutputSink`: spec-change policy, single-writer lease, job.json), lists the input shards,
skips the committed ones (manifest + fingerprint), and runs the rest either in one loop (`Executor`: the
scheduler's actions as Ray calls, its replicas a `ReplicaFleet`) or, with more replicas than
`resources.replicas_per_feeder`, through feeders (`service.runtime.feeder.FeederSet`: hierarchical dispatch).
What the job tells the outside (events, progress, summary, metrics, quarantine records, stalls) is its
`Reporter` (`service.runtime.reporter`).
"""

from __future__ import annotations

import concurrent.futures
import time
from collections.abc import Callable

import ray

from egomono4d import commit
from egomono4d import io as eio
from egomono4d.io import shard_id
from egomono4d.io.shards import list_shards
from jobs.spec import ReconstructJob
from service.runtime import feeder_dispatch as fd
from service.runtime.context import JobContext
from service.runtime.errors import JobError
from service.runtime.executor import Executor
from service.runtime.feeder import FeederSet
from service.runtime.fleet import ReplicaFleet, target_replicas
from service.runtime.kinds import get_kind
from service.runtime.metrics import DriverMetrics
from service.runtime.pool import WarmPool
from service.runtime.reporter import JobSummary, Reporter

__all__ = ["Driver", "JobSummary", "feeder_count", "open_job_sink", "resolve_output_root", "run_job"]


def open_job_sink(spec: ReconstructJob, hash_: str, prov: dict):
    """The job's `egomono4d.commit.OutputSink` (spec-change policy, single-writer lease, job.json, sweep of
    leftovers). Every reason the output cannot be used is a one-line `JobError` (`SpecChangedError` is one)."""
    try:
        return commit.open_sink(spec.output.url, spec_hash=hash_, spec=spec.model_dump(mode="json"),
                                on_spec_change=spec.output.on_spec_change, job=spec.name, provenance=prov)
    except (commit.LeaseHeldError, commit.OutputNotWritableError) as exc:
        raise JobError(str(exc)) from exc
    except OSError as exc:
        raise JobError(f"output.url {spec.output.url!r} is not writable: {type(exc).__name__}: {exc}") from exc


def resolve_output_root(spec: ReconstructJob, hash_: str) -> str:
    """The resolved output root of `spec` (opens and closes the sink: lease taken and released)."""
    sink = open_job_sink(spec, hash_, get_kind(spec).provenance(spec))
    sink.close()
    return sink.root


def run_job(
    spec: ReconstructJob,
    *,
    progress: bool = False,
    on_event: Callable[[str, dict], None] | None = None,
    poll_s: float = 0.05,
    warm_pool: WarmPool | None = None,
) -> JobSummary:
    """Run a job of any kind on the connected Ray cluster; returns the summary (also `summary.json`).

    on_event / progress: the `Reporter`'s hooks (its module doc lists the events). warm_pool: reuse (and
    hand back) warm model replicas and committers across jobs (`WarmPool`). Raises `JobError` (one line)
    when the job cannot run at all."""
    if not ray.is_initialized():
        raise RuntimeError("run_job needs a connected Ray cluster (ray.init(...) first)")
    return Driver(spec, progress=progress, on_event=on_event, poll_s=poll_s, warm_pool=warm_pool).run()


def feeder_count(spec, replicas: int) -> int:
    """Feeders a job runs with `replicas` model replicas: 1 (the single driver loop) up to
    `resources.replicas_per_feeder` replicas, else one feeder per that many (`feeder_dispatch`)."""
    return fd.feeder_count(replicas, spec.resources.replicas_per_feeder)


def fingerprints(urls: list[str]) -> list[str]:
    """Each input's size + mtime/ETag, stat'ed in parallel (a 100k-shard job on an object store starts in
    seconds, not hours). An input that cannot be stat'ed gets "" (its listing reports it)."""
    def fp(url):
        try:
            return eio.shard_fingerprint(url)
        except Exception:
            return ""

    if len(urls) <= 4:
        return [fp(u) for u in urls]
    with concurrent.futures.ThreadPoolExecutor(max_workers=64) as ex:
        return list(ex.map(fp, urls))


class Driver:
    """The top of one job (module doc). After `run()`: `executor` (single loop) or `feeder_set` and
    `dispatch` (hierarchical) hold what ran; `reporter.summary` is the summary."""

    def __init__(self, spec: ReconstructJob, *, progress: bool, on_event, poll_s: float,
                 warm_pool: WarmPool | None = None):
        kind = get_kind(spec)  # what differs between job kinds (service.runtime.kinds)
        hash_, prov = kind.spec_hash(spec), kind.provenance(spec)
        sink = open_job_sink(spec, hash_, prov)
        self.ctx = JobContext.build(spec, sink, hash_, prov, pool=warm_pool, poll_s=poll_s)
        self.progress = progress
        self.reporter = Reporter(JobSummary(output=sink.root, spec_hash=hash_), sink=sink, spec_hash=hash_,
                                 metrics=DriverMetrics(kind.metric_names, kind.metric_tags(spec)), on_event=on_event)
        self.reporter.owner = self
        self.executor: Executor | None = None
        self.feeder_set: FeederSet | None = None
        self.dispatch: fd.Dispatcher | None = None

    @property
    def summary(self) -> JobSummary:
        return self.reporter.summary

    def run(self) -> JobSummary:
        try:
            return self._run()
        finally:
            self.ctx.sink.close()  # releases the lease (idempotent)

    def _run(self) -> JobSummary:
        ctx, sm, rep = self.ctx, self.summary, self.reporter
        t0 = time.perf_counter()
        rep.t0 = t0
        try:
            urls = list_shards(list(ctx.spec.inputs.shards))
        except (FileNotFoundError, ValueError) as exc:
            raise JobError(str(exc)) from exc
        ids = [shard_id(u) for u in urls]
        sm.shards_total = len(urls)
        ctx.fingerprint.update(zip(ids, fingerprints(urls)))
        ctx.canonical.update({sid: eio.canonical_url(u) for sid, u in zip(ids, urls)})
        states = ctx.sink.manifest_states(dict(ctx.fingerprint))
        known_keys = dict(ctx.sink.committed_keys())
        for sid, st in states.items():
            if st.status in (commit.ShardStatus.CORRUPT, commit.ShardStatus.CHANGED):
                rep.emit("manifest_" + st.status.name.lower(), shard=sid, reason=st.reason)
                sm.shards_redone.append({"shard_id": sid, "reason": st.reason})
                for key in [k for k, owner in known_keys.items() if owner == sid]:
                    del known_keys[key]  # the shard is redone: its keys are its own again
        todo = []
        for url, sid in zip(urls, ids):
            if states[sid].committed:
                sm.shards_skipped += 1
                continue
            todo.append((sid, url))
        if self.progress:
            rep.start_progress(ctx.kind.name, len(todo))
        feeders = feeder_count(ctx.spec, target_replicas(ctx.spec) if todo else 1)
        try:
            if feeders > 1:
                self._run_hierarchical(todo, known_keys, feeders)
            else:
                self._run_single(todo, known_keys)
        finally:
            rep.close_progress()
        sm.wall_s = time.perf_counter() - t0
        return rep.finish()

    def _run_single(self, todo: list[tuple[str, str]], known_keys: dict[str, str]) -> None:
        """One loop (the scheduler) over every shard, with the job's replicas and committers."""
        fleet = ReplicaFleet(self.ctx.spec, self.ctx.pool)
        ex = self.executor = Executor(self.ctx, self.reporter, fleet)
        try:
            ex.run(todo, known_keys)
        finally:
            self.summary.replicas_started += fleet.started
            self.summary.replicas = list(fleet.records)
        self.summary.ray_calls = dict(ex.ray_calls)
        self.summary.driver_cpu_s = ex.loop_cpu_s
        self.summary.driver_busy_cpu_s = ex.busy_cpu_s

    def _run_hierarchical(self, todo: list[tuple[str, str]], known_keys: dict[str, str], feeders: int) -> None:
        """The top driver lists shards and hands them to feeders (`service.runtime.feeder`)."""
        r, rt = self.ctx.spec.resources, self.ctx.spec.retries
        self.dispatch = fd.Dispatcher(fd.DispatchConfig(
            backlog=2 * r.max_shards_in_flight + 1, listing=max(4, feeders), max_attempts=rt.max_attempts,
            backoff_s=rt.backoff_s, backoff_max_s=rt.backoff_max_s, jitter=rt.jitter), known_keys=known_keys)
        for sid, url in todo:
            self.dispatch.add_shard(sid, url)
        sm = self.summary
        sm.dispatch = "hierarchical"
        fs = self.feeder_set = FeederSet(self.ctx, self.reporter, self.dispatch, feeders)
        try:
            fs.run()
        finally:
            fs.teardown()
        c = self.dispatch.counters
        sm.shard_retries += c["shard_retries"] + c["shards_reassigned"]
        sm.duplicate_clips = list(self.dispatch.duplicates)
        sm.ray_calls = dict(fs.ray_calls)
        sm.driver_cpu_s, sm.driver_busy_cpu_s = fs.loop_cpu_s, fs.busy_cpu_s
        sm.exchange_poll = {"cpu_s": fs.poll_cpu_s, "empty_exchanges": fs.empty_exchanges}
