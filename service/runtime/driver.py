"""The thin Ray driver: executes the scheduler's actions as Ray calls and feeds back what Ray reports.

    list (task) -> prepare = decode [+ correspond] (task, CPU) -> infer [+ correspond on GPU] (replica actor)
                -> finish (task, CPU) -> commit (a committer actor per open shard, reused across shards)

Every decision (what to open, feed, batch, retry, quarantine) is `service.runtime.scheduler`'s;
this module only submits, waits (one `ray.wait` per loop over everything in flight), and turns
results and errors into scheduler events. Replicas follow the cluster: `resources.model_replicas`
(a number or `auto`) is re-evaluated against the live nodes every few seconds, more replicas start
when nodes with their resources join, and the wish is sent to the autoscaler
(`ray.autoscaler.sdk.request_resources`) so e.g. KubeRay can grow the GPU group.
"""

from __future__ import annotations

import collections
import concurrent.futures
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import ray

from egomono4d import commit
from egomono4d import io as eio
from egomono4d.io import ClipFailure, shard_id
from egomono4d.io.shard_codec import ShardFormatError
from egomono4d.io.shards import list_shards
from jobs.spec import ReconstructJob
from service.runtime import feeder_dispatch as fd
from service.runtime import scheduler as sch
from service.runtime.errors import (
    JobError,
    SpecChangedError,
    UnschedulableError,
    describe_exception,
    root_cause,
)
from service.runtime.kinds import correspond_on_replica, get_kind
from service.runtime.metrics import DriverMetrics
from service.runtime.pool import WarmPool, new_committer, new_replica, replica_options
from service.runtime.tasks import finish_task, list_task, prepare_task

CLUSTER_CHECK_S = 2.0


@dataclass
class JobSummary:
    output: str
    spec_hash: str
    shards_total: int = 0
    shards_skipped: int = 0
    shards_committed: int = 0
    shards_quarantined: int = 0
    shard_retries: int = 0
    clip_retries: int = 0
    clips_readded: int = 0
    clips_ok: int = 0
    clips_failed: int = 0
    frames: int = 0
    wall_s: float = 0.0
    replica_busy_fraction: float = 0.0
    replicas_started: int = 0
    quarantined: list[str] = field(default_factory=list)
    duplicate_clips: list[dict] = field(default_factory=list)
    shards_redone: list[dict] = field(default_factory=list)
    ray_calls: dict = field(default_factory=dict)  # the driver's Ray calls by kind (control-plane cost)
    dispatch: str = "single"  # "single": one driver loop; "hierarchical": feeders (service.runtime.feeder)
    feeders: list[dict] = field(default_factory=list)  # hierarchical: per feeder {index, shards, clips, cpu_s, ...}
    driver_cpu_s: float = 0.0  # CPU seconds of the driver process inside its loop (control-plane cost)
    driver_busy_cpu_s: float = 0.0  # of which in loop turns that did something (decided, submitted or collected)
    exchange_poll: dict = field(default_factory=dict)  # hierarchical: top CPU of turns with only empty exchanges

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        d = dict(vars(self))
        d["frames_per_s"] = round(self.frames_per_s, 3)
        d["status"] = "quarantined" if self.shards_quarantined else "ok"
        return d


def open_job_sink(spec: ReconstructJob, hash_: str, prov: dict):
    """The job's `egomono4d.commit.OutputSink` (spec-change policy, single-writer lease, job.json, sweep of
    leftovers). Every reason the output cannot be used is a one-line `JobError`."""
    try:
        return commit.open_sink(spec.output.url, spec_hash=hash_, spec=spec.model_dump(mode="json"),
                             on_spec_change=spec.output.on_spec_change, job=spec.name, provenance=prov)
    except commit.SpecChangedError as exc:
        raise SpecChangedError(str(exc)) from exc
    except (commit.LeaseHeldError, commit.OutputNotWritableError) as exc:
        raise JobError(str(exc)) from exc
    except OSError as exc:
        raise JobError(f"output.url {spec.output.url!r} is not writable: {type(exc).__name__}: {exc}") from exc


def resolve_output_root(spec: ReconstructJob, hash_: str) -> str:
    """The resolved output root of `spec` (opens and closes the sink: lease taken and released)."""
    sink = open_job_sink(spec, hash_, get_kind(spec).provenance(spec))
    sink.close()
    return sink.root


def request_replica_resources(spec: ReconstructJob) -> None:
    """Ask the autoscaler (KubeRay) once for the job's fixed replica count (`model_replicas: N`); no-op for
    `auto` or a replica that asks for nothing, and when no autoscaler runs."""
    want = spec.resources.model_replicas
    bundle = {k: v for k, v in {"CPU": spec.resources.cpus_per_replica,
                                "GPU": spec.resources.gpus_per_replica,
                                **spec.resources.replica_resources}.items() if v}
    if want != "auto" and bundle:
        try:
            from ray.autoscaler.sdk import request_resources

            request_resources(bundles=[bundle] * want)
        except Exception:
            pass


def wait_ready(watch: dict, poll_s: float, ray_calls) -> list[tuple[object, object, BaseException | None]]:
    """One `ray.wait` over the watched refs, then ONE `ray.get` for all that are ready (one by one only when
    one of them failed): [(ref, value, error)]; [] when nothing became ready within poll_s seconds.
    `ray_calls` (a Counter) counts the calls made."""
    refs = list(watch)
    ready, _ = ray.wait(refs, num_returns=len(refs), timeout=poll_s, fetch_local=False)
    ray_calls["wait"] += 1
    if not ready:
        return []
    try:
        results = list(zip(ready, ray.get(ready), [None] * len(ready)))
        ray_calls["get"] += 1
    except Exception:
        results = []
        for ref in ready:
            try:
                results.append((ref, ray.get(ref), None))
            except Exception as exc:
                results.append((ref, None, exc))
            ray_calls["get"] += 1
    return results


def listing_failure(shard, error: BaseException) -> tuple[str, bool, dict]:
    """A shard's listing failed: (one-line reason naming the shard URL, permanent?, described exception).
    A malformed shard (`ShardFormatError`) is permanent; anything else may be retried. Keeps the traceback
    in `shard.data["traceback"]` for the quarantine record."""
    info = describe_exception(error)
    shard.data["traceback"] = info["traceback"]
    reason = info["error"] if shard.url in info["error"] else f"{shard.url}: {info['error']}"
    return reason, isinstance(root_cause(error), ShardFormatError), info


def listed_twice(url: str, keys: list[str]) -> str | None:
    """The reason a shard's listing is refused when it lists a clip key more than once (None: keys unique)."""
    counts = collections.Counter(keys)
    dup = sorted(k for k, n in counts.items() if n > 1)
    return f"{url}: clip keys listed twice in the shard: {dup[:5]}" if dup else None


def run_job(
    spec: ReconstructJob,
    *,
    progress: bool = False,
    on_event: Callable[[str, dict], None] | None = None,
    poll_s: float = 0.05,
    warm_pool: WarmPool | None = None,
) -> JobSummary:
    """Run a reconstruct job on the connected Ray cluster; returns the summary (also `summary.json`).

    warm_pool: reuse (and hand back) warm model replicas and committers across jobs (`WarmPool`).
    Raises `JobError` (one line) when the job cannot run at all."""
    if not ray.is_initialized():
        raise RuntimeError("run_job needs a connected Ray cluster (ray.init(...) first)")
    return Driver(spec, progress=progress, on_event=on_event, poll_s=poll_s, warm_pool=warm_pool).run()


def feeder_count(spec, replicas: int) -> int:
    """Feeders a job runs with `replicas` model replicas: 1 (the single driver loop) up to
    `resources.replicas_per_feeder` replicas, else one feeder per that many (`feeder_dispatch`)."""
    return fd.feeder_count(replicas, spec.resources.replicas_per_feeder)


def _as_ray_error(exc: BaseException) -> str:
    return describe_exception(exc)["error"]


class Driver:
    role = "driver"

    def __init__(self, spec: ReconstructJob, *, progress: bool, on_event, poll_s: float,
                 warm_pool: WarmPool | None = None, sink=None, hash_: str | None = None, prov: dict | None = None):
        """sink / hash_ / prov: given by a feeder (`service.runtime.feeder`): the top driver's sink copy
        (it commits as the lease owner's delegate), spec hash and provenance; otherwise the sink is opened
        here (lease taken)."""
        self.spec = spec
        self.kind = get_kind(spec)  # what differs between job kinds (service.runtime.kinds)
        self.pool = warm_pool
        self.hash = hash_ or self.kind.spec_hash(spec)
        self.provenance = prov if prov is not None else self.kind.provenance(spec)
        self.sink = sink if sink is not None else open_job_sink(spec, self.hash, self.provenance)
        self.root = self.sink.root
        self.sink_ref = ray.put(self.sink)  # a copy for the committers: fences each commit on the lease
        self.summary = JobSummary(output=self.root, spec_hash=self.hash)
        self.on_event = on_event or (lambda kind, info: None)
        self.poll_s = poll_s
        self.progress = progress
        self.metrics = DriverMetrics(self.kind.metric_names, self.kind.metric_tags(spec))
        self.spec_ref = ray.put(spec)
        r, rt = spec.resources, spec.retries
        self.cfg = sch.SchedulerConfig(
            max_shards_in_flight=r.max_shards_in_flight, max_clips_in_flight=r.max_clips_in_flight,
            batch_windows=self.kind.scheduler_batch(spec), max_attempts=rt.max_attempts, clip_attempts=rt.clip_attempts,
            backoff_s=rt.backoff_s, backoff_max_s=rt.backoff_max_s, jitter=rt.jitter, stall_s=rt.stall_s,
        )
        self.correspond_in_task = not correspond_on_replica(spec)
        prepare_cpus = r.cpus_per_decode if not self.correspond_in_task else max(r.cpus_per_decode,
                                                                                   r.cpus_per_correspond)
        self.prepare_opts = {"num_cpus": prepare_cpus}
        if self.correspond_in_task and spec.flow.device == "cuda":
            self.prepare_opts["num_gpus"] = r.gpus_per_correspond or 0.0
        self.finish_opts = {"num_cpus": r.cpus_per_finish}
        self.replicas: list[dict] = []  # {"actor", "index", "clips", "draining", "base", "probe", "node"}
        self.replica_seq = 0
        self.busy_total = 0.0
        self.alive_total = 0.0
        self.idle_committers: list = list(warm_pool.committers) if warm_pool is not None else []
        if warm_pool is not None:
            warm_pool.committers = []  # this job's now; the healthy ones go back at the end
        self.summary_live = {"clips": 0, "frames": 0}
        self.active_runs: list[sch.Shard] = []  # open shards (visible to on_event hooks: tests, progress UIs)
        self.ray_calls = collections.Counter()
        self.listings: dict[str, list] = {}  # feeder: listings handed in by the top driver (no list task)
        self.canonical: dict[str, str] = {}
        self.fingerprint: dict[str, str] = {}
        self.loop_cpu_s = 0.0
        self.busy_cpu_s = 0.0  # loop turns that did something (the cost a saturated loop pays per clip)
        self._last_ready = 0

    # -- events
    def _emit(self, kind: str, **info) -> None:
        try:
            self.on_event(kind, dict(info, summary=self.summary, driver=self))
        except Exception:
            traceback.print_exc()

    # -- replicas
    def _target_replicas(self) -> int:
        from service.runtime.plan import cluster_of_ray, place_replicas

        n = self.spec.resources.model_replicas
        try:
            cluster = cluster_of_ray()
            fit, _ = place_replicas(self.spec, cluster)
        except Exception:
            return 1 if n == "auto" else n
        if n == "auto":
            return max(1, fit)
        return n

    def _add_replica(self, *, from_pool: bool = True) -> dict:
        self.replica_seq += 1
        actor = self.pool.take(self.spec) if from_pool and self.pool is not None else None
        base = {"busy_s": 0.0, "alive_s": 0.0}
        if actor is not None:
            try:  # a parked replica: count only this job's share of its busy/alive time
                base = ray.get(actor.stats.remote(), timeout=30)
            except Exception:
                actor = None
        if actor is None:
            actor = new_replica(self.spec, self.replica_seq)
            self.summary.replicas_started += 1
        rep = {"actor": actor, "index": self.replica_seq, "clips": 0, "draining": False, "base": base,
               "probe": actor.where.remote(), "node": None}
        self.replicas.append(rep)
        self.sched.add_replica(rep["index"])
        self.by_index[rep["index"]] = rep
        return rep

    def _retire(self, rep: dict, *, park: bool = False) -> None:
        try:
            st = ray.get(rep["actor"].stats.remote(), timeout=10)
            self.busy_total += st["busy_s"] - rep["base"]["busy_s"]
            self.alive_total += st["alive_s"] - rep["base"]["alive_s"]
        except Exception:
            park = False  # an unresponsive replica is not handed back
        if park and self.pool is not None and not rep["draining"]:
            self.pool.give(self.spec, rep["actor"])
            return
        try:
            ray.kill(rep["actor"], no_restart=True)
        except Exception:
            pass

    def _follow_cluster(self, now: float) -> None:
        """Start replicas up to the target (nodes joined), ask the autoscaler for the rest."""
        if now < self._next_cluster_check:
            return
        self._next_cluster_check = now + CLUSTER_CHECK_S
        live = [r for r in self.replicas if not r["draining"]]
        target = self._target_replicas() if self.spec.resources.model_replicas == "auto" else \
            self.spec.resources.model_replicas
        for _ in range(max(0, target - len(live))):
            self._add_replica()
        if not self._requested:
            self._requested = True
            request_replica_resources(self.spec)

    # -- the loop
    def run(self) -> JobSummary:
        try:
            return self._run()
        finally:
            self.sink.close()  # releases the lease (idempotent)

    def _run(self) -> JobSummary:
        t0 = time.perf_counter()
        try:
            urls = list_shards(list(self.spec.inputs.shards))
        except (FileNotFoundError, ValueError) as exc:
            raise JobError(str(exc)) from exc
        ids = [shard_id(u) for u in urls]
        self.summary.shards_total = len(urls)
        fingerprints = self._fingerprints(urls)
        self.fingerprint = dict(zip(ids, fingerprints))
        self.canonical = {sid: eio.canonical_url(u) for sid, u in zip(ids, urls)}
        states = self.sink.manifest_states(dict(self.fingerprint))
        known_keys = {k: sid for k, sid in self.sink.committed_keys().items()}
        for sid, st in states.items():
            if st.status in (commit.ShardStatus.CORRUPT, commit.ShardStatus.CHANGED):
                self._emit("manifest_" + st.status.name.lower(), shard=sid, reason=st.reason)
                self.summary.shards_redone.append({"shard_id": sid, "reason": st.reason})
                for key in [k for k, owner in known_keys.items() if owner == sid]:
                    del known_keys[key]  # the shard is redone: its keys are its own again
        todo = []
        for url, sid in zip(urls, ids):
            if states[sid].committed:
                self.summary.shards_skipped += 1
                continue
            todo.append((sid, url))
        self._next_cluster_check = 0.0
        self._requested = False
        self.bar = None
        if self.progress:
            from tqdm import tqdm

            self.bar = tqdm(total=len(urls), initial=self.summary.shards_skipped, unit="shard", desc=f"egomono4d {self.kind.name}")
        self.t0 = t0
        feeders = feeder_count(self.spec, self._replica_wish() if todo else 1)
        try:
            if feeders > 1:
                self._run_hierarchical(todo, known_keys, feeders)
            else:
                self._run_single(todo, known_keys)
        finally:
            if self.bar is not None:
                self.bar.close()
        self.summary.ray_calls = dict(self.ray_calls)
        self.summary.driver_cpu_s = self.loop_cpu_s
        self.summary.driver_busy_cpu_s = self.busy_cpu_s
        self.summary.wall_s = time.perf_counter() - t0
        self.sink.write_summary(self.summary.to_dict())
        self._emit("done")
        return self.summary

    def _replica_wish(self) -> int:
        n = self.spec.resources.model_replicas
        return self._target_replicas() if n == "auto" else n

    def _run_single(self, todo: list[tuple[str, str]], known_keys: dict[str, str]) -> None:
        """One driver loop (the scheduler) over every shard, with the job's replicas and committers."""
        self.sched = sch.Scheduler(self.cfg, known_keys=known_keys)
        self.by_index: dict[int, dict] = {}
        for sid, url in todo:
            self.sched.add_shard(sid, url)
        self.watch: dict = {}  # in flight: ObjectRef -> (kind, payload)
        try:
            if not self.sched.done:
                self._follow_cluster(time.monotonic())
            self._loop()
        finally:
            self._teardown()
        c = self.sched.counters
        self.summary.shard_retries = c["shard_retries"]
        self.summary.clip_retries = c["clip_retries"]
        self.summary.clips_readded = c["clips_readded"]
        self.summary.duplicate_clips = list(self.sched.duplicates)
        self.summary.replica_busy_fraction = self.busy_total / self.alive_total if self.alive_total else 0.0

    def _loop(self) -> None:
        """The scheduler loop: follow the cluster, execute decisions, collect results, check stalls."""
        c0 = time.process_time()
        try:
            while True:
                self._intake()
                if self.sched.done and not self._wait_for_work():
                    break
                turn = time.process_time()
                now = time.monotonic()
                self._follow_cluster(now)
                actions = self.sched.step(now)
                for action in actions:
                    self._execute(action)
                self._recycle()
                finished = self._poll()
                if actions or self._last_ready:
                    self.busy_cpu_s += time.process_time() - turn
                if self.bar is not None and finished:
                    self.bar.update(finished)
                    fps = self.summary_live["frames"] / max(1e-9, time.perf_counter() - self.t0)
                    self.bar.set_postfix(clips=self.summary_live["clips"],
                                         quarantined=self.summary.shards_quarantined, fps=f"{fps:.1f}")
                if not self.sched.done:
                    self._check_stall()
                if self.role == "driver":
                    self.summary.wall_s = time.perf_counter() - self.t0
                    self.metrics.set("fps", self.summary.frames_per_s)
                    self.metrics.set("queue", len(self.sched.queued), stage="infer")
        finally:
            self.loop_cpu_s += time.process_time() - c0

    # feeder hooks (service.runtime.feeder): new shards from the top driver; wait while there are none
    def _intake(self) -> None:
        return None

    def _wait_for_work(self) -> bool:
        return False

    def _shard_finished(self, record: dict) -> None:
        return None

    def _teardown(self) -> None:
        for rep in self.replicas:
            self._retire(rep, park=True)
        for s in self.sched.open:
            c = s.data.get("committer")
            if c is not None:
                ray.kill(c, no_restart=True)  # mid-attempt: its writer state belongs to this job
        if self.pool is not None:
            self.pool.committers.extend(self.idle_committers)
        else:
            for committer in self.idle_committers:
                ray.kill(committer, no_restart=True)
        self.idle_committers = []

    # -- hierarchical dispatch: the top driver lists shards and hands them to feeders
    def _run_hierarchical(self, todo: list[tuple[str, str]], known_keys: dict[str, str], feeders: int) -> None:
        from service.runtime.feeder import FeederSet

        r, rt = self.spec.resources, self.spec.retries
        self.dispatch = fd.Dispatcher(fd.DispatchConfig(
            backlog=2 * r.max_shards_in_flight + 1, listing=max(4, feeders), max_attempts=rt.max_attempts,
            backoff_s=rt.backoff_s, backoff_max_s=rt.backoff_max_s, jitter=rt.jitter), known_keys=known_keys)
        for sid, url in todo:
            self.dispatch.add_shard(sid, url)
        self.summary.dispatch = "hierarchical"
        fs = self.feeder_set = FeederSet(self, feeders)  # visible to on_event hooks (tests)
        try:
            fs.run()
        finally:
            fs.teardown()
        c = self.dispatch.counters
        self.summary.shard_retries += c["shard_retries"] + c["shards_reassigned"]
        self.summary.duplicate_clips = list(self.dispatch.duplicates)
        self.loop_cpu_s = fs.loop_cpu_s
        self.busy_cpu_s = fs.busy_cpu_s
        self.summary.exchange_poll = {"cpu_s": fs.poll_cpu_s, "empty_exchanges": fs.empty_exchanges}

    @staticmethod
    def _fingerprints(urls: list[str]) -> list[str]:
        """Each input's size + mtime/ETag, stat'ed in parallel (a 100k-shard job on an object store
        starts in seconds, not hours). An input that cannot be stat'ed gets "" (its listing reports it)."""
        def fp(url):
            try:
                return eio.shard_fingerprint(url)
            except Exception:
                return ""

        if len(urls) <= 4:
            return [fp(u) for u in urls]
        with concurrent.futures.ThreadPoolExecutor(max_workers=64) as ex:
            return list(ex.map(fp, urls))

    # -- actions -> Ray calls
    def _execute(self, a) -> None:
        if isinstance(a, sch.Prepare):
            self._prepare(a.clip)
        elif isinstance(a, sch.Infer):
            self._infer(a.replica, a.clips)
        elif isinstance(a, sch.ListShard):
            self._open(a.shard)
        elif isinstance(a, sch.AddFailure):
            s = a.clip.shard
            failed = ClipFailure(a.clip.key, a.reason, shard_id=s.id)
            ref = s.data["committer"].add.remote(self.kind.failure_row(self.hash, failed, self.spec))
            self.ray_calls["add"] += 1
            a.clip.data.pop("prepared", None)
            self.watch[ref] = ("ack", a.clip)
        elif isinstance(a, sch.Readd):
            s = a.clip.shard
            ref = s.data["committer"].add.remote([a.clip.data["finished"]])
            self.ray_calls["add"] += 1
            self.watch[ref] = ("ack", a.clip)
        elif isinstance(a, sch.Commit):
            s = a.shard
            extra = {"attempt_number": s.attempt, "wall_s": time.perf_counter() - s.data["started"],
                     "provenance": self.provenance}
            ref = s.data["committer"].commit.remote(extra)
            self.ray_calls["commit"] += 1
            self.watch[ref] = ("commit", s)
        elif isinstance(a, sch.DropAttempt):
            self._drop_attempt(a.shard)
        elif isinstance(a, sch.Quarantine):
            self._quarantine(a.shard, a.error)

    def _open(self, s: sch.Shard) -> None:
        s.data["started"] = time.perf_counter()
        listing = self.listings.get(s.id)
        if listing is None:
            ref = list_task.remote(s.url)
            self.ray_calls["list"] += 1
            self.watch[ref] = ("list", s)
        committer = self.idle_committers.pop() if self.idle_committers else new_committer()
        s.data["committer"] = committer
        s.data["begin"] = committer.begin.remote(self.sink_ref, s.id, self.canonical.get(s.id, s.url),
                                                 self.fingerprint.get(s.id, ""), self.kind.name,
                                                 self.kind.writer_options(self.spec))
        self.ray_calls["begin"] += 1
        self.active_runs[:] = self.sched.open
        if listing is not None:  # listed (and its keys checked job-wide) by the top driver
            self._on_result("list", s, listing, None)

    def _prepare(self, clip: sch.Clip) -> None:
        ref = clip.shard.data["refs"][clip.key]
        status, prepared = prepare_task.options(**self.prepare_opts).remote(
            self.spec_ref, clip.shard.id, clip.shard.url, ref, self.correspond_in_task)
        self.ray_calls["prepare"] += 1
        clip.data["prepared"] = prepared
        self.watch[status] = ("prepared", clip)

    def _infer(self, index: int, clips: tuple[sch.Clip, ...]) -> None:
        rep = self.by_index[index]
        refs = [c.data["prepared"] for c in clips]
        outs = rep["actor"].infer.options(num_returns=len(refs)).remote(*refs)
        self.ray_calls["infer"] += 1
        if len(refs) == 1:
            outs = [outs]
        rep["clips"] += len(clips)
        if rep["clips"] >= self.spec.resources.recycle_replica_after_clips:
            rep["draining"] = True
            self.sched.drain_replica(index)
        self.watch[outs[-1]] = ("call", rep)
        by_shard: dict[int, list[sch.Clip]] = {}
        for c, out in zip(clips, outs):
            finished = finish_task.options(**self.finish_opts).remote(self.spec_ref, self.hash, c.data["prepared"], out)
            c.data["finished"] = finished
            self.ray_calls["finish"] += 1
            by_shard.setdefault(id(c.shard), []).append(c)
        for group in by_shard.values():  # one committer call (and one ack list) per shard of the call
            acks = group[0].shard.data["committer"].add_many.remote([c.data["finished"] for c in group])
            self.ray_calls["add"] += 1
            self.watch[acks] = ("acks", tuple(group))

    def _recycle(self) -> None:
        for index in self.sched.drained_replicas():
            rep = self.by_index.pop(index)
            self.sched.remove_replica(index)
            self.replicas.remove(rep)
            self._retire(rep)
            self._add_replica(from_pool=False)

    def _drop_attempt(self, s: sch.Shard) -> None:
        """Forget a failed attempt's machinery: its in-flight refs and its committer (staging is
        removed when the shard reopens). Clips finished in it keep their results (`Clip.kept`)."""
        for ref, (_kind, obj) in list(self.watch.items()):
            owner = obj.shard if isinstance(obj, sch.Clip) else obj
            if owner is s:
                del self.watch[ref]
        c = s.data.pop("committer", None)
        if c is not None:
            try:
                ray.kill(c, no_restart=True)
            except Exception:
                pass
        self.active_runs[:] = self.sched.open

    def _record_quarantine(self, s, error: str) -> None:
        """Write the shard's quarantine record (sink), count it, tell the dashboard and the listeners.
        `s`: a scheduler `Shard` or the top dispatcher's `TopShard` (id, url, attempt, data)."""
        record = {
            "shard_id": s.id,
            "input_url": s.url,
            "attempts": s.attempt,
            "error": error,
            "traceback": s.data.get("traceback", ""),
            "spec_hash": self.hash,
            "time": time.time(),
        }
        self.sink.quarantine(s.id, record)
        self.summary.shards_quarantined += 1
        self.summary.quarantined.append(s.url)
        self.metrics.inc("shards", status="quarantined")
        self._emit("quarantined", shard=s.id, error=error)

    def _quarantine(self, s: sch.Shard, error: str) -> None:
        self._record_quarantine(s, error)
        self.active_runs[:] = self.sched.open
        self._shard_finished({"shard_id": s.id, "status": "quarantined", "url": s.url, "error": error,
                              "attempt": s.attempt})

    # -- results -> scheduler events
    def _poll(self) -> int:
        for rep in self.replicas:
            if rep["probe"] is not None and rep["probe"] not in self.watch:
                self.watch[rep["probe"]] = ("probe", rep)
        self._last_ready = 0
        if not self.watch:
            time.sleep(self.poll_s)
            return 0
        results = wait_ready(self.watch, self.poll_s, self.ray_calls)
        self._last_ready = len(results)
        if not results:
            return 0
        finished_shards = 0
        for ref, value, error in results:
            entry = self.watch.pop(ref, None)
            if entry is None:  # dropped meanwhile (its shard attempt failed earlier in this batch)
                continue
            kind, obj = entry
            finished_shards += self._on_result(kind, obj, value, error)
        return finished_shards

    def _on_result(self, kind: str, obj, value, error: BaseException | None) -> int:
        if kind == "probe":
            rep = obj
            rep["probe"] = None
            if error is None:
                rep["node"] = value.get("node_id")
                rep["started"] = True
                self.sched.replica_ready(rep["index"])
                self.metrics.set("replicas", sum(1 for r in self.replicas if r["probe"] is None), state="ready")
            elif not rep.get("started"):  # it failed to start (e.g. bad weights): a job error for every clip
                self._replica_failed(rep, error)
            else:  # restarting after a lost node: ask again (answers once it runs again)
                time.sleep(min(0.2, self.poll_s))
                rep["probe"] = rep["actor"].where.remote()
            return 0
        if kind == "call":
            rep = obj
            self.sched.call_done(rep["index"])
            if error is not None:  # the replica died mid-call: its clips are retried (their acks say so)
                self.sched.replica_lost(rep["index"])
                rep["probe"] = rep["actor"].where.remote()  # ready again once restarted
            return 0
        if kind == "list":
            s = obj
            if error is not None:
                reason, permanent, info = listing_failure(s, error)
                self.sched.shard_failed(s, reason, permanent=permanent)
                if permanent or s.attempt > self.cfg.max_attempts:
                    return 1
                self._emit("attempt_failed", shard=s.id, attempt=s.attempt - 1, error=info["error"])
                return 0
            s.data["refs"] = {r.key: r for r in value}
            keys = [r.key for r in value]
            twice = listed_twice(s.url, keys)
            if twice:
                self.sched.shard_failed(s, twice, permanent=True)
                return 1
            self.sched.listed(s, keys)
            self._emit("listed", shard=s.id, clips=len(keys))
            return 0
        if kind == "prepared":
            clip = obj
            if error is not None:
                self.sched.clip_error(clip, f"prepare: {_as_ray_error(error)}")
            elif value["ok"]:
                self.sched.prepared(clip, value["windows"])
            else:
                clip.data.pop("prepared", None)
                self.sched.clip_invalid(clip, value["reason"])
            return 0
        if kind == "acks":
            if error is not None:
                return self._attempt_failed(obj[0].shard, error)
            return sum(self._on_result("ack", clip, v, None) for clip, v in zip(obj, value))
        if kind == "ack":
            clip = obj
            if error is not None:  # the committer itself failed: the shard attempt fails
                return self._attempt_failed(clip.shard, error)
            if "retry" in value:
                clip.data.pop("finished", None)
                self.sched.clip_error(clip, value["retry"])
                self._emit("clip_retry", shard=clip.shard.id, key=clip.key, error=value["retry"])
                return 0
            self.sched.acked(clip, value["ok"], keep="finished" in clip.data)
            if value.get("reason"):
                self._emit("clip_refused", shard=clip.shard.id, key=clip.key, reason=value["reason"])
            clip.data.pop("prepared", None)
            self.summary_live["clips"] += 1
            self.summary_live["frames"] += value["frames"]
            self._emit("clip", shard=clip.shard.id, key=clip.key, ok=value["ok"])
            return 0
        if kind == "commit":
            s = obj
            if error is not None:
                cause = root_cause(error)
                if isinstance(cause, commit.LeaseLostError):
                    raise JobError(f"lost the output lease of {self.root}: {_as_ray_error(error)}")
                if isinstance(cause, commit.DuplicateClipError):  # never retried: the same keys clash again
                    return self._attempt_failed(s, error, permanent=True)
                return self._attempt_failed(s, error)
            manifest = value
            self.idle_committers.append(s.data.pop("committer"))  # healthy: reuse it for the next shard
            self.sched.committed(s)
            self.sink.committed(s.id, manifest)
            self.summary.shards_committed += 1
            self.summary.clips_ok += len(manifest["clips_ok"])
            self.summary.clips_failed += len(manifest["clips_failed"])
            self.summary.frames += manifest["num_frames"]
            self.metrics.inc("shards", status="committed")
            self.metrics.inc("clips", len(manifest["clips_ok"]), status="ok")
            self.metrics.inc("clips", len(manifest["clips_failed"]), status="failed")
            self.metrics.inc("frames", manifest["num_frames"])
            self._remove_quarantine(s.id)
            self._emit("committed", shard=s.id, manifest=manifest)
            self.active_runs[:] = self.sched.open
            self._shard_finished({"shard_id": s.id, "status": "committed", "clips_ok": len(manifest["clips_ok"]),
                                  "clips_failed": len(manifest["clips_failed"]), "frames": manifest["num_frames"],
                                  "attempt": s.attempt})
            return 1
        return 0

    def _attempt_failed(self, s: sch.Shard, error: BaseException, *, permanent: bool = False) -> int:
        if s.state not in sch.OPEN_SHARD:
            return 0
        info = describe_exception(error)
        s.data["traceback"] = info["traceback"]
        attempt = s.attempt
        self.sched.shard_failed(s, info["error"], permanent=permanent)
        self.metrics.inc("retries", unit="shard")
        self._emit("attempt_failed", shard=s.id, attempt=attempt, error=info["error"])
        for action in self.sched.step():  # DropAttempt (and Quarantine) now: the committer is gone
            self._execute(action)
        return 1 if s.state == sch.ShardState.QUARANTINED else 0

    def _replica_failed(self, rep: dict, error: BaseException) -> None:
        msg = _as_ray_error(error)
        raise JobError(f"model replica {rep['index']} failed to start: {msg}")

    def _remove_quarantine(self, shard: str) -> None:
        self.sink.clear_quarantine(shard)

    # -- stalls
    def _check_stall(self) -> None:
        now = time.monotonic()
        if now < getattr(self, "_next_stall_check", 0.0):
            return
        self._next_stall_check = now + 1.0
        quiet = now - self.sched.last_progress
        if quiet < min(self.cfg.stall_s, 10.0):
            return
        blocked = self.unschedulable()
        if blocked and quiet >= min(self.cfg.stall_s, 10.0):
            raise UnschedulableError("work no node can run: " + "; ".join(blocked))
        if self.sched.stalled(now):
            raise JobError(f"pipeline stalled: no progress for {quiet:.0f} s; waiting: "
                           + "; ".join(self.sched.describe()))

    def unschedulable(self) -> list[str]:
        """Pending work whose resource demand no alive node can offer, beside the running replicas."""
        from service.runtime.plan import _fits, _fmt, cluster_of_ray, stage_demands

        try:
            cluster = cluster_of_ray()
        except Exception:
            return []
        d = stage_demands(self.spec)
        free = {n.split("/")[-1]: dict(res) for n, res in cluster.items()}
        for rep in self.replicas:
            node = (rep.get("node") or "")[:8]
            if rep["probe"] is None and node in free:
                for k, v in d["replica"].items():
                    free[node][k] = free[node].get(k, 0.0) - v
        out = []
        states = collections.Counter(c.state for s in self.sched.open for c in (s.clips or []))
        pending_replicas = [r for r in self.replicas if r["probe"] is not None]
        running = len(self.replicas) - len(pending_replicas)
        if pending_replicas and not running and not any(_fits(f, d["replica"]) for f in free.values()):
            out.append(f"{len(pending_replicas)} model replica(s) need {_fmt(d['replica'])} "
                       f"({replica_options(self.spec)}); alive nodes offer {', '.join(_fmt(v) for v in free.values())}")
        if states[sch.ClipState.PREPARING] and not any(_fits(f, d["prepare"]) for f in free.values()):
            out.append(f"{states[sch.ClipState.PREPARING]} prepare task(s) need {_fmt(d['prepare'])}; beside the "
                       f"replicas the nodes have {', '.join(_fmt(v) for v in free.values())}")
        if states[sch.ClipState.INFERRING] and not any(_fits(f, d["finish"]) for f in free.values()):
            out.append(f"{states[sch.ClipState.INFERRING]} finish task(s) need {_fmt(d['finish'])}; beside the "
                       f"replicas the nodes have {', '.join(_fmt(v) for v in free.values())}")
        return out
