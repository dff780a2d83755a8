"""The job runtime on Ray Core: stage tasks, long-lived model replicas, per-shard committers.

    list (task) -> decode (task, CPU) -> correspond (task, CPU/GPU) -> infer (replica actor)
                -> finish (task, CPU) -> commit (a committer actor per open shard, reused across shards)

Ray schedules every task and actor on its declared resources; this driver only decides what
to submit next (bounded: `max_shards_in_flight` shards and `max_clips_in_flight` clips, so
memory is flat in the number of shards), batches windows of several ready clips into one
replica call, and applies the commit protocol (egomono4d.io.output_writer): skip committed
shards, retry a failed shard attempt, quarantine after `retries.max_attempts`.
"""

from __future__ import annotations

import collections
import json
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import fsspec
import ray

from egomono4d.io.output_writer import ShardOutputWriter, join_url, read_manifest, write_json_atomic
from egomono4d.io.outputs import JOB_FILE, QUARANTINE_DIR, SUMMARY_FILE
from egomono4d.io.shard_codec import SampleRef, ShardFormatError, list_shard
from jobs.spec import ReconstructJob, spec_hash
from service import stages
from service.shards import list_shards, shard_id


def _last_line(exc: BaseException) -> str:
    lines = [ln for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else repr(exc)


class SpecChangedError(RuntimeError):
    """The output root holds results of a different spec (hash); refusing to mix."""


# ----------------------------------------------------------------------------- remote stages


@ray.remote(max_retries=2)
def _list_task(url: str) -> list[SampleRef]:
    return list_shard(url)


@ray.remote(num_returns=2, max_retries=3)
def _decode_correspond_status(spec: ReconstructJob, shard: str, url: str, ref: SampleRef):
    """decode + correspond in one task when they share resources (saves one object-store trip)."""
    t0 = time.perf_counter()
    out = stages.correspond_stage(spec, stages.decode_stage(spec, shard, url, ref))
    _record_latency("decode_correspond", time.perf_counter() - t0)
    return _status(out), out


@ray.remote(max_retries=3)
def _decode_task(spec: ReconstructJob, shard: str, url: str, ref: SampleRef):
    t0 = time.perf_counter()
    out = stages.decode_stage(spec, shard, url, ref)
    _record_latency("decode", time.perf_counter() - t0)
    return out


@ray.remote(num_returns=2, max_retries=3)
def _correspond_task(spec: ReconstructJob, prepared):
    t0 = time.perf_counter()
    out = stages.correspond_stage(spec, prepared)
    _record_latency("correspond", time.perf_counter() - t0)
    return _status(out), out


@ray.remote(max_retries=3)
def _finish_task(spec: ReconstructJob, hash_: str, prepared, windows):
    t0 = time.perf_counter()
    try:
        out = stages.finish_stage(spec, hash_, prepared, windows)
    except Exception as exc:  # a clip the library cannot reconstruct fails alone, with the reason
        failed = stages.ClipFailed(prepared.shard_id, prepared.key, f"reconstruction: {type(exc).__name__}: {exc}",
                                   prepared.metadata)
        return stages.failure_row(hash_, failed, spec)
    _record_latency("finish", time.perf_counter() - t0)
    return out


def _status(out) -> dict:
    if isinstance(out, stages.ClipFailed):
        return {"ok": False, "key": out.key, "reason": out.reason}
    return {"ok": True, "key": out.key, "windows": len(out.windows), "frames": out.num_frames}


_METRICS: dict = {}


def _metric(kind: str, name: str, description: str, tag_keys=()):
    if name not in _METRICS:
        from ray.util import metrics

        cls = {"counter": metrics.Counter, "gauge": metrics.Gauge, "histogram": metrics.Histogram}[kind]
        kwargs = {"boundaries": [0.01, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60]} if kind == "histogram" else {}
        _METRICS[name] = cls(name, description=description, tag_keys=tuple(tag_keys), **kwargs)
    return _METRICS[name]


def _record_latency(stage: str, seconds: float) -> None:
    try:
        _metric("histogram", "egomono4d_stage_latency_s", "per-clip latency of a pipeline stage", ("stage",)).observe(
            seconds, tags={"stage": stage}
        )
    except Exception:  # metrics must never break the pipeline
        pass


class _ForwardOrder:
    """Replica calls forward in arrival order: call k's forwards wait until every earlier call has made
    all its forwards (or returned). One call's host-side work (window tensors before, output copies
    after) then overlaps the other call's forwards, instead of two calls sharing the accelerator in
    lockstep and preparing at the same moments (when the accelerator would idle)."""

    def __init__(self):
        import threading

        self._cond = threading.Condition()
        self._next = 0
        self._remaining: dict[int, int] = {}  # ticket -> forwards still to make

    def open(self, forwards: int) -> int:
        with self._cond:
            ticket = self._next
            self._next += 1
            self._remaining[ticket] = max(1, forwards)
            return ticket

    def wait_turn(self, ticket: int) -> None:
        with self._cond:
            self._cond.wait_for(lambda: min(self._remaining, default=ticket) >= ticket)

    def forwarded(self, ticket: int) -> None:
        with self._cond:
            if ticket in self._remaining:
                self._remaining[ticket] -= 1
                if self._remaining[ticket] <= 0:
                    del self._remaining[ticket]
                    self._cond.notify_all()

    def close(self, ticket: int) -> None:
        with self._cond:
            if self._remaining.pop(ticket, None) is not None:
                self._cond.notify_all()


class _TurnPredictor:
    """The replica's predictor as seen by one call: each forward waits for the call's turn."""

    def __init__(self, inner, order: _ForwardOrder, ticket: int):
        self.inner, self.order, self.ticket = inner, order, ticket
        self.name, self.checkpoint_hash = inner.name, inner.checkpoint_hash
        self.device = getattr(inner, "device", None)

    def forward_window(self, *args, **kwargs):
        self.order.wait_turn(self.ticket)
        try:
            return self.inner.forward_window(*args, **kwargs)
        finally:
            self.order.forwarded(self.ticket)


def _forward_calls(clips, batch_windows: int) -> int:
    """Forwards `stages.infer_clips` makes for clips: windows grouped by window length, batch_windows each."""
    per_length = collections.Counter()
    for c in clips:
        windows = getattr(c, "windows", None) or [(0, 1)]
        per_length[windows[0][1] - windows[0][0]] += len(windows)
    return sum(-(-n // max(1, batch_windows)) for n in per_length.values())


@ray.remote(max_restarts=-1, max_task_retries=2, max_concurrency=2)
class ModelReplica:
    """A long-lived inference actor: builds its predictor (loads weights) once, then serves
    `infer(*prepared_clips)` calls, batching windows of all given clips per forward.

    Two calls run at once (threads) so that one call's host-side work (window tensors, output
    copies) overlaps the other's forwards; forwards are serialized by a lock, as on one
    accelerator, and taken call by call in arrival order (`_ForwardOrder`)."""

    def __init__(self, spec: ReconstructJob, index: int):
        from egomono4d.reconstruction import predict_windows  # noqa: F401  (imports paid at start-up, not in a job)
        from service.predictors import SerializedPredictor, get_predictor

        self.spec = spec
        self.index = index
        self.predictor = SerializedPredictor(get_predictor(spec))
        self.order = _ForwardOrder()
        self.started = time.perf_counter()
        self.busy_s = 0.0
        self.clips = 0

    def pid(self) -> int:
        return os.getpid()

    def infer(self, *clips):
        t0 = time.perf_counter()
        batch_windows = self.spec.model.batch_windows
        ticket = self.order.open(_forward_calls(clips, batch_windows))
        try:
            out = stages.infer_clips(_TurnPredictor(self.predictor, self.order, ticket), list(clips), batch_windows)
        finally:
            self.order.close(ticket)
        dt = time.perf_counter() - t0
        self.busy_s = self.predictor.busy_s
        self.clips += len(clips)
        try:
            _record_latency("infer", dt)
            _metric("gauge", "egomono4d_replica_busy_fraction", "fraction of time a replica spends in forward",
                    ("replica",)).set(self.busy_s / max(1e-9, time.perf_counter() - self.started),
                                      tags={"replica": str(self.index)})
        except Exception:
            pass
        return out[0] if len(out) == 1 else tuple(out)

    def stats(self) -> dict:
        return {"busy_s": self.busy_s, "alive_s": time.perf_counter() - self.started, "clips": self.clips}


@ray.remote(max_restarts=0)
class ShardCommitter:
    """Writes one shard attempt's Parquet files as its clips finish, then commits (manifest last).
    Reused for the next shard after a commit (`begin`), so shards cost no process start-up."""

    def __init__(self):
        self.writer = None
        self.url = None

    def pid(self) -> int:
        return os.getpid()

    def begin(self, root: str, shard: str, url: str, hash_: str, depth_units: str, include_points: bool) -> None:
        if self.writer is not None:
            self.writer.abort()
        self.url = url
        self.writer = None
        try:
            self.writer = ShardOutputWriter(root, shard, spec_hash=hash_, depth_units=depth_units,
                                            include_points=include_points)
            self.begin_error = None
        except Exception as exc:  # e.g. an unwritable output: reported by the next add/commit
            self.begin_error = f"cannot open the output files of {shard} under {root}: {type(exc).__name__}: {exc}"
            raise

    def _writer(self) -> ShardOutputWriter:
        if self.writer is None:
            raise RuntimeError(getattr(self, "begin_error", None) or "committer used before begin()")
        return self.writer

    def add(self, finished) -> dict:
        if isinstance(finished, dict):  # a failure row
            self._writer().add_failure(finished)
            return {"ok": False, "frames": 0}
        result, row = finished
        self._writer().add_clip(result, row)
        return {"ok": True, "frames": int(result.depths.shape[0])}

    def commit(self, extra: dict) -> dict:
        manifest = self._writer().commit(dict(extra, input_url=self.url))
        self.writer = None
        return manifest

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()
            self.writer = None


# ----------------------------------------------------------------------------- replica pool


def replica_key(spec: ReconstructJob) -> str:
    """What a replica depends on: the spec without its inputs, output, retries and queue limits."""
    r = spec.resources
    return json.dumps(
        {
            "content": spec.model_dump(mode="json", exclude={"inputs", "output", "retries", "resources", "name"}),
            "resources": [r.cpus_per_replica, r.gpus_per_replica],
        },
        sort_keys=True,
    )


class WarmPool:
    """Warm actors — model replicas and shard committers — kept alive across `run_job` calls, so a
    service (or a benchmark) that runs several jobs pays the actors' start-up (process, imports,
    weights) once instead of inside every job.

    `run_job(spec, warm_pool=pool)` takes idle replicas built for the same `replica_key(spec)`
    (creating the missing ones) and idle committers, and hands the healthy ones back at the end;
    replicas of other keys stay parked. The caller owns the pool: `shutdown()` kills every parked
    actor (parked replicas keep their resources, e.g. a GPU). Without a pool, `run_job` starts and
    kills its own actors."""

    def __init__(self):
        self._idle: dict[str, list] = {}
        self.committers: list = []

    def take(self, spec: ReconstructJob) -> object | None:
        idle = self._idle.get(replica_key(spec))
        return idle.pop() if idle else None

    def give(self, spec: ReconstructJob, actor) -> None:
        self._idle.setdefault(replica_key(spec), []).append(actor)

    def warm(self, spec: ReconstructJob, count: int | None = None, timeout_s: float = 300) -> float:
        """Make `count` (default: spec.resources.model_replicas) replicas for spec ready; returns seconds taken."""
        t0 = time.perf_counter()
        count = spec.resources.model_replicas if count is None else count
        key = replica_key(spec)
        idle = self._idle.setdefault(key, [])
        r = spec.resources
        seq = len(idle)
        while len(idle) < count:
            seq += 1
            idle.append(ModelReplica.options(num_cpus=r.cpus_per_replica, num_gpus=r.gpus_per_replica).remote(spec, seq))
        while len(self.committers) < spec.resources.max_shards_in_flight + 1:
            self.committers.append(ShardCommitter.options(num_cpus=0).remote())
        ray.get([a.pid.remote() for a in idle[:count] + self.committers], timeout=timeout_s)
        return time.perf_counter() - t0

    def shutdown(self) -> None:
        for actors in [*self._idle.values(), self.committers]:
            for actor in actors:
                try:
                    ray.kill(actor, no_restart=True)
                except Exception:
                    pass
        self._idle.clear()
        self.committers = []

    def __len__(self) -> int:
        return sum(len(v) for v in self._idle.values()) + len(self.committers)


# ----------------------------------------------------------------------------- driver


@dataclass
class ClipTask:
    """One clip of a shard attempt: state preparing -> queued (for a replica) -> finishing -> acked."""

    key: str
    state: str = "preparing"
    status_ref: object = None
    prepared_ref: object = None
    ack_ref: object = None
    windows: int = 0


@dataclass
class ShardRun:
    url: str
    shard: str
    attempt: int = 1
    list_ref: object = None
    refs: list[SampleRef] | None = None
    next_sample: int = 0
    committer: object = None
    clips: dict[str, ClipTask] = field(default_factory=dict)
    acked: int = 0
    commit_ref: object = None
    started: float = field(default_factory=time.perf_counter)


@dataclass
class JobSummary:
    output: str
    spec_hash: str
    shards_total: int = 0
    shards_skipped: int = 0
    shards_committed: int = 0
    shards_quarantined: int = 0
    shard_retries: int = 0
    clips_ok: int = 0
    clips_failed: int = 0
    frames: int = 0
    wall_s: float = 0.0
    replica_busy_fraction: float = 0.0
    quarantined: list[str] = field(default_factory=list)

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        d = dict(vars(self))
        d["frames_per_s"] = round(self.frames_per_s, 3)
        d["status"] = "quarantined" if self.shards_quarantined else "ok"
        return d


def resolve_output_root(spec: ReconstructJob, hash_: str) -> str:
    """The output root for this spec; writes `job.json` on first use. A different spec's output
    refuses (`SpecChangedError`) or, with `on_spec_change: new_version`, goes to `<url>/v-<hash>`."""
    root = spec.output.url.rstrip("/")
    fs, path = fsspec.core.url_to_fs(join_url(root, JOB_FILE))
    if fs.exists(path):
        with fs.open(path, "rb") as f:
            existing = json.loads(f.read())
        if existing.get("spec_hash") != hash_:
            if spec.output.on_spec_change == "new_version":
                return resolve_output_root(
                    spec.model_copy(update={"output": spec.output.model_copy(update={"url": f"{root}/v-{hash_}",
                                                                                     "on_spec_change": "refuse"})}),
                    hash_,
                )
            raise SpecChangedError(
                f"output.url {root!r} holds outputs of spec hash {existing.get('spec_hash')} but this spec hashes to "
                f"{hash_}: refusing to mix (use a new output.url, or output.on_spec_change: new_version)"
            )
        return root
    write_json_atomic(join_url(root, JOB_FILE), {"spec_hash": hash_, "spec": spec.model_dump(mode="json")})
    return root


class _Metrics:
    """Driver-side metrics (ray.util.metrics; shown by the Ray dashboard / Prometheus)."""

    def __init__(self):
        self.ok = True
        try:
            self.clips = _metric("counter", "egomono4d_clips_total", "clips finished", ("status",))
            self.shards = _metric("counter", "egomono4d_shards_total", "shards finished", ("status",))
            self.frames = _metric("counter", "egomono4d_frames_total", "frames committed")
            self.fps = _metric("gauge", "egomono4d_frames_per_second", "committed frames per second")
            self.queue = _metric("gauge", "egomono4d_queue_depth", "items waiting per stage", ("stage",))
        except Exception:
            self.ok = False

    def inc(self, name: str, value: float = 1.0, **tags) -> None:
        if self.ok and value > 0:
            getattr(self, name).inc(value, tags=tags or None)

    def set(self, name: str, value: float, **tags) -> None:
        if self.ok:
            getattr(self, name).set(value, tags=tags or None)


def run_job(
    spec: ReconstructJob,
    *,
    progress: bool = False,
    on_event: Callable[[str, dict], None] | None = None,
    poll_s: float = 0.05,
    warm_pool: WarmPool | None = None,
) -> JobSummary:
    """Run a reconstruct job on the connected Ray cluster; returns the summary (also `summary.json`).

    warm_pool: reuse (and hand back) warm model replicas and committers across jobs (`WarmPool`)."""
    if not ray.is_initialized():
        raise RuntimeError("run_job needs a connected Ray cluster (ray.init(...) first)")
    return _Driver(spec, progress=progress, on_event=on_event, poll_s=poll_s, warm_pool=warm_pool).run()


class _Driver:
    def __init__(self, spec: ReconstructJob, *, progress: bool, on_event, poll_s: float,
                 warm_pool: WarmPool | None = None):
        self.spec = spec
        self.pool = warm_pool
        self.hash = spec_hash(spec)
        self.root = resolve_output_root(spec, self.hash)
        self.summary = JobSummary(output=self.root, spec_hash=self.hash)
        self.on_event = on_event or (lambda kind, info: None)
        self.poll_s = poll_s
        self.progress = progress
        self.metrics = _Metrics()
        self.spec_ref = ray.put(spec)
        r = spec.resources
        self.fused = spec.flow.device == "cpu" and r.cpus_per_decode == r.cpus_per_correspond
        self.ready: collections.deque[tuple[ShardRun, ClipTask]] = collections.deque()
        self.replicas: list[dict] = []
        self.replica_seq = 0
        self.busy_total = 0.0
        self.alive_total = 0.0
        self._inflight_calls: list[tuple[dict, object]] = []
        self.idle_committers: list = list(warm_pool.committers) if warm_pool is not None else []
        if warm_pool is not None:
            warm_pool.committers = []  # this job's now; the healthy ones go back at the end
        self._idle_polls = 0
        self.summary_live = {"clips": 0, "frames": 0}

    # -- replicas
    def _new_replica(self, *, from_pool: bool = False) -> dict:
        r = self.spec.resources
        self.replica_seq += 1
        actor = self.pool.take(self.spec) if from_pool and self.pool is not None else None
        base = {"busy_s": 0.0, "alive_s": 0.0}
        if actor is not None:
            try:  # a parked replica: count only this job's share of its busy/alive time
                base = ray.get(actor.stats.remote(), timeout=30)
            except Exception:
                actor = None
        if actor is None:
            # the spec by value (small): a restarted replica must not depend on this driver's object refs
            actor = ModelReplica.options(
                num_cpus=r.cpus_per_replica, num_gpus=r.gpus_per_replica, name=None,
            ).remote(self.spec, self.replica_seq)
        return {"actor": actor, "index": self.replica_seq, "inflight": 0, "clips": 0, "draining": False,
                "base": base}

    def _retire(self, rep: dict, *, park: bool = False) -> None:
        try:
            st = ray.get(rep["actor"].stats.remote(), timeout=30)
            self.busy_total += st["busy_s"] - rep["base"]["busy_s"]
            self.alive_total += st["alive_s"] - rep["base"]["alive_s"]
        except Exception:
            park = False  # an unresponsive replica is not handed back
        if park and self.pool is not None and not rep["draining"]:
            self.pool.give(self.spec, rep["actor"])
            return
        ray.kill(rep["actor"], no_restart=True)

    # -- events
    def _emit(self, kind: str, **info) -> None:
        try:
            self.on_event(kind, dict(info, summary=self.summary, driver=self))
        except Exception:
            traceback.print_exc()

    def run(self) -> JobSummary:
        t0 = time.perf_counter()
        urls = list_shards(list(self.spec.inputs.shards))
        pending: collections.deque[ShardRun] = collections.deque()
        self.summary.shards_total = len(urls)
        for url in urls:
            sid = shard_id(url)
            if read_manifest(self.root, sid) is not None:
                self.summary.shards_skipped += 1
                continue
            pending.append(ShardRun(url=url, shard=sid))
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=len(urls), initial=self.summary.shards_skipped, unit="shard", desc="egomono4d run")
        self.replicas = (
            [self._new_replica(from_pool=True) for _ in range(self.spec.resources.model_replicas)] if pending else []
        )
        active: list[ShardRun] = []
        self.active_runs = active  # visible to on_event hooks (tests, progress UIs)
        try:
            while pending or active:
                while pending and self._may_start_shard(active):
                    run = pending.popleft()
                    self._start_shard(run)
                    active.append(run)
                self._feed_clips(active)
                self._dispatch_inference()
                done_shards = self._poll(active)
                for run, outcome in done_shards:
                    active.remove(run)
                    if outcome == "retry":
                        pending.appendleft(run)
                    if bar is not None and outcome != "retry":
                        bar.update(1)
                        fps = self.summary_live["frames"] / max(1e-9, time.perf_counter() - t0)
                        bar.set_postfix(clips=self.summary_live["clips"], quarantined=self.summary.shards_quarantined,
                                        fps=f"{fps:.1f}")
                self.summary.wall_s = time.perf_counter() - t0
                self.metrics.set("fps", self.summary.frames_per_s)
                self.metrics.set("queue", len(self.ready), stage="infer")
                states = collections.Counter(t.state for r in active for t in r.clips.values())
                self.metrics.set("queue", states["preparing"], stage="decode_correspond")
                self.metrics.set("queue", states["finishing"], stage="finish_commit")
                self.metrics.set("queue", sum(1 for r in active if r.commit_ref is not None), stage="commit")
        finally:
            for rep in self.replicas:
                self._retire(rep, park=True)
            for committer in [r.committer for r in active if r.committer is not None]:
                ray.kill(committer, no_restart=True)  # mid-attempt: its writer state belongs to this job
            if self.pool is not None:
                self.pool.committers.extend(self.idle_committers)
            else:
                for committer in self.idle_committers:
                    ray.kill(committer, no_restart=True)
            if bar is not None:
                bar.close()
        self.summary.wall_s = time.perf_counter() - t0
        self.summary.replica_busy_fraction = self.busy_total / self.alive_total if self.alive_total else 0.0
        write_json_atomic(join_url(self.root, SUMMARY_FILE), self.summary.to_dict())
        self._emit("done")
        return self.summary

    # -- shards
    def _start_shard(self, run: ShardRun) -> None:
        self._clean_staging(run.shard)
        run.list_ref = _list_task.remote(run.url)
        run.refs = None
        run.next_sample = 0
        run.clips = {}
        run.acked = 0
        run.commit_ref = None
        run.committer = self.idle_committers.pop() if self.idle_committers else ShardCommitter.options(num_cpus=0).remote()
        run.committer.begin.remote(self.root, run.shard, run.url, self.hash, self.spec.depth_units,
                                   self.spec.products.points)

    def _clean_staging(self, shard: str) -> None:
        fs, path = fsspec.core.url_to_fs(join_url(self.root, "_staging"))
        if fs.isdir(path):
            for p in fs.ls(path, detail=False):
                if os.path.basename(p).startswith(shard + "."):
                    fs.rm(p, recursive=True)

    def _may_start_shard(self, active: list[ShardRun]) -> bool:
        """Open another shard while fewer than `max_shards_in_flight` are still feeding clips (shards
        whose clips are all submitted only wait for their last clips and commit), with a hard cap
        of 4x that many open shards. Memory is bounded by `max_clips_in_flight` either way."""
        limit = self.spec.resources.max_shards_in_flight
        feeding = sum(1 for r in active if r.refs is None or r.next_sample < len(r.refs))
        return feeding < limit and len(active) < 4 * limit

    def _clips_in_flight(self, active: list[ShardRun]) -> int:
        return sum(len(r.clips) for r in active)  # acked clips leave `clips`



    def _feed_clips(self, active: list[ShardRun]) -> None:
        limit = self.spec.resources.max_clips_in_flight
        for run in active:
            if run.refs is None:
                continue
            while run.next_sample < len(run.refs) and self._clips_in_flight(active) < limit:
                ref = run.refs[run.next_sample]
                run.next_sample += 1
                task = ClipTask(key=ref.key)
                if self.fused:
                    task.status_ref, task.prepared_ref = _decode_correspond_status.options(
                        num_cpus=self.spec.resources.cpus_per_decode
                    ).remote(self.spec_ref, run.shard, run.url, ref)
                else:
                    decoded = _decode_task.options(num_cpus=self.spec.resources.cpus_per_decode).remote(
                        self.spec_ref, run.shard, run.url, ref
                    )
                    task.status_ref, task.prepared_ref = _correspond_task.options(
                        num_cpus=self.spec.resources.cpus_per_correspond,
                        num_gpus=1 if self.spec.flow.device == "cuda" else 0,
                    ).remote(self.spec_ref, decoded)
                if task.key in run.clips:
                    raise AssertionError(f"duplicate key {task.key} in listing of {run.url}")
                run.clips[task.key] = task

    def _dispatch_inference(self) -> None:
        batch_windows = self.spec.model.batch_windows
        for rep in list(self.replicas):
            if rep["draining"] and rep["inflight"] == 0:
                self._retire(rep)
                self.replicas.remove(rep)
                self.replicas.append(self._new_replica())
        while self.ready:
            candidates = [r for r in self.replicas if not r["draining"] and r["inflight"] < 2]
            if not candidates:
                return
            rep = min(candidates, key=lambda r: r["inflight"])
            group: list[tuple[ShardRun, ClipTask]] = []
            windows = 0
            while self.ready and (windows < batch_windows or not group):
                item = self.ready.popleft()
                group.append(item)
                windows += item[1].windows
            refs = [t.prepared_ref for _, t in group]
            outs = rep["actor"].infer.options(num_returns=len(refs)).remote(*refs)
            if len(refs) == 1:
                outs = [outs]
            rep["inflight"] += 1
            rep["clips"] += len(group)
            if rep["clips"] >= self.spec.resources.recycle_replica_after_clips:
                rep["draining"] = True
            self._inflight_calls.append((rep, outs[-1]))
            for (run, task), out in zip(group, outs):
                finished = _finish_task.options(num_cpus=self.spec.resources.cpus_per_finish).remote(
                    self.spec_ref, self.hash, task.prepared_ref, out
                )
                task.ack_ref = run.committer.add.remote(finished)
                task.state = "finishing"

    def _poll(self, active: list[ShardRun]) -> list[tuple[ShardRun, str]]:
        watch = []
        for run in active:
            if run.list_ref is not None:
                watch.append(run.list_ref)
            if run.commit_ref is not None:
                watch.append(run.commit_ref)
            for t in run.clips.values():
                if t.state == "preparing":
                    watch.append(t.status_ref)
                elif t.state == "finishing":
                    watch.append(t.ack_ref)
        watch.extend(ref for _, ref in self._inflight_calls)
        if not watch:
            self._idle_polls += 1
            if self._idle_polls > max(100, int(30 / self.poll_s)) and not self.ready:
                state = [(r.shard, {t.key: t.state for t in r.clips.values()}) for r in active]
                raise RuntimeError(f"pipeline stalled: nothing in flight for 30 s; state {state}")
            time.sleep(self.poll_s)
            return []
        self._idle_polls = 0
        ready, _ = ray.wait(watch, num_returns=len(watch), timeout=self.poll_s, fetch_local=False)
        ready_set = set(ready)
        # replica calls that finished free a slot
        still = []
        for rep, ref in self._inflight_calls:
            if ref in ready_set:
                rep["inflight"] -= 1
            else:
                still.append((rep, ref))
        self._inflight_calls = still
        finished: list[tuple[ShardRun, str]] = []
        for run in list(active):
            try:
                outcome = self._advance(run, ready_set)
            except ShardFormatError as exc:
                outcome = self._quarantine(run, exc, retryable=False)
            except Exception as exc:  # any stage/actor failure fails this shard attempt
                outcome = self._attempt_failed(run, exc)
            if outcome:
                finished.append((run, outcome))
        return finished

    def _advance(self, run: ShardRun, ready: set) -> str | None:
        if run.list_ref is not None and run.list_ref in ready:
            try:
                run.refs = ray.get(run.list_ref)
            except ray.exceptions.RayTaskError as exc:
                cause = exc.as_instanceof_cause()
                if isinstance(cause, ShardFormatError):
                    raise ShardFormatError(_last_line(cause)) from exc
                raise
            run.list_ref = None
            self._emit("listed", shard=run.shard, clips=len(run.refs))
        acked_now = []
        for task in run.clips.values():
            if task.state == "preparing" and task.status_ref in ready:
                status = ray.get(task.status_ref)
                task.status_ref = None
                if status["ok"]:
                    task.windows = status["windows"]
                    task.state = "queued"
                    self.ready.append((run, task))
                else:
                    failed = stages.ClipFailed(run.shard, task.key, status["reason"])
                    task.ack_ref = run.committer.add.remote(stages.failure_row(self.hash, failed, self.spec))
                    task.prepared_ref = None
                    task.state = "finishing"
            elif task.state == "finishing" and task.ack_ref in ready:
                ack = ray.get(task.ack_ref)
                task.state = "acked"
                task.prepared_ref = task.ack_ref = None
                run.acked += 1
                acked_now.append(task.key)
                self.summary_live["clips"] += 1
                self.summary_live["frames"] += ack["frames"]
                self._emit("clip", shard=run.shard, key=task.key, ok=ack["ok"])
        for key in acked_now:  # done clips leave the attempt's table: per-poll work stays O(clips in flight)
            del run.clips[key]
        if run.commit_ref is not None and run.commit_ref in ready:
            manifest = ray.get(run.commit_ref)
            self.idle_committers.append(run.committer)  # healthy: reuse it for the next shard
            run.committer = None
            self.summary.shards_committed += 1
            self.summary.clips_ok += len(manifest["clips_ok"])
            self.summary.clips_failed += len(manifest["clips_failed"])
            self.summary.frames += manifest["num_frames"]
            self.metrics.inc("shards", status="committed")
            self.metrics.inc("clips", len(manifest["clips_ok"]), status="ok")
            self.metrics.inc("clips", len(manifest["clips_failed"]), status="failed")
            self.metrics.inc("frames", manifest["num_frames"])
            self._remove_quarantine(run.shard)
            self._emit("committed", shard=run.shard, manifest=manifest)
            return "committed"
        if (
            run.refs is not None
            and run.commit_ref is None
            and run.next_sample == len(run.refs)
            and not run.clips
        ):
            extra = {"attempt_number": run.attempt, "wall_s": time.perf_counter() - run.started}
            run.commit_ref = run.committer.commit.remote(extra)
        return None

    def _drop_attempt(self, run: ShardRun) -> None:
        """Forget this attempt's work: its queued clips and its committer (staging removed on restart)."""
        self.ready = collections.deque(item for item in self.ready if item[0] is not run)
        try:
            if run.committer is not None:
                ray.kill(run.committer, no_restart=True)
        except Exception:
            pass
        run.committer = None

    def _attempt_failed(self, run: ShardRun, exc: BaseException) -> str:
        info = stages.describe_exception(exc)
        self._drop_attempt(run)
        self._emit("attempt_failed", shard=run.shard, attempt=run.attempt, error=info["error"])
        if run.attempt >= self.spec.retries.max_attempts:
            return self._quarantine(run, exc, retryable=True, info=info)
        run.attempt += 1
        self.summary.shard_retries += 1
        return "retry"

    def _quarantine(self, run: ShardRun, exc: BaseException, *, retryable: bool, info: dict | None = None) -> str:
        info = info or stages.describe_exception(exc)
        if not retryable:
            self._drop_attempt(run)
        record = {
            "shard_id": run.shard,
            "input_url": run.url,
            "attempts": run.attempt,
            "error": info["error"],
            "traceback": info["traceback"],
            "spec_hash": self.hash,
            "time": time.time(),
        }
        write_json_atomic(join_url(self.root, QUARANTINE_DIR, f"{run.shard}.json"), record)
        self.summary.shards_quarantined += 1
        self.summary.quarantined.append(run.url)
        self.metrics.inc("shards", status="quarantined")
        self._emit("quarantined", shard=run.shard, error=info["error"])
        return "quarantined"

    def _remove_quarantine(self, shard: str) -> None:
        fs, path = fsspec.core.url_to_fs(join_url(self.root, QUARANTINE_DIR, f"{shard}.json"))
        if fs.exists(path):
            fs.rm(path)
