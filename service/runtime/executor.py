"""The executor: runs one scheduler loop's actions as Ray calls and turns what Ray reports into scheduler events.

    list (task) -> prepare = decode [+ correspond] (task, CPU) -> infer [+ correspond on GPU] (replica actor)
                -> finish (task, CPU) -> commit (a committer actor per open shard, reused across shards)

Every decision (what to open, feed, batch, retry, quarantine) is `service.runtime.scheduler`'s; the executor
only submits, waits (one `ray.wait` per turn over everything in flight) and reports. What it waits for is a
typed pending record per object ref (`Probe`, `Call`, `Listing`, `Preparing`, `Acks`, `Ack`, `Committing`).
Its replicas are a `ReplicaFleet`, what it tells the outside a `Reporter`. The same executor runs the single
driver loop and each feeder's loop (`service.runtime.feeder`: a `ShardFeed` hands it shards).
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from typing import Protocol

import ray

from egomono4d import commit
from egomono4d.io import ClipFailure
from egomono4d.io.shard_codec import ShardFormatError
from service.runtime import scheduler as sch
from service.runtime.context import JobContext
from service.runtime.errors import JobError, describe_exception, root_cause
from service.runtime.fleet import Replica, ReplicaFleet
from service.runtime.pool import new_committer
from service.runtime.records import ClipAck, ClipRetry, Prepared
from service.runtime.reporter import Reporter
from service.runtime.tasks import finish_task, list_task, prepare_task


# ----------------------------------------------------------------------------- what a ref is awaited for
@dataclass(frozen=True, slots=True)
class Probe:
    replica: Replica  # `where()`: answers once the replica runs


@dataclass(frozen=True, slots=True)
class Call:
    replica: Replica  # the last output of an `infer` call: the call returned (or the replica died)


@dataclass(frozen=True, slots=True)
class Listing:
    shard: sch.Shard


@dataclass(frozen=True, slots=True)
class Preparing:
    clip: sch.Clip  # the prepare task's status


@dataclass(frozen=True, slots=True)
class Acks:
    clips: tuple[sch.Clip, ...]  # one committer `add_many` for clips of one shard
    attempt: int  # the shard attempt whose committer answers


@dataclass(frozen=True, slots=True)
class Ack:
    clip: sch.Clip  # one committer `add` (a failure row, a re-added result)
    attempt: int


@dataclass(frozen=True, slots=True)
class Committing:
    shard: sch.Shard


Pending = Probe | Call | Listing | Preparing | Acks | Ack | Committing


def attempt_of(p: Pending) -> sch.Shard | None:
    """The shard whose current attempt a pending record belongs to (dropped with that attempt: a committer's
    acks in flight go with it, so the next attempt never takes them for its own); None: the replica's."""
    if isinstance(p, (Listing, Committing)):
        return p.shard
    if isinstance(p, (Preparing, Ack)):
        return p.clip.shard
    if isinstance(p, Acks):
        return p.clips[0].shard  # one add_many holds clips of one shard
    return None


# ----------------------------------------------------------------------------- shared helpers
def wait_ready(watch: dict, poll_s: float, ray_calls, *, first: bool = False,
               ) -> list[tuple[object, object, BaseException | None]]:
    """One `ray.wait` over the watched refs, then ONE `ray.get` for all that are ready (one by one only when
    one of them failed): [(ref, value, error)]; [] when nothing became ready within poll_s seconds.
    `ray_calls` (a Counter) counts the calls made.

    first=False: the wait lasts poll_s unless every ref is ready (a loop that batches what a turn collects);
    first=True: it ends at the first ready ref, and a second, zero-timeout wait sweeps up the others (a loop
    that should sleep until something happens: the top driver, whose feeders' `run` calls never end early)."""
    refs = list(watch)
    if first:
        ready, _ = ray.wait(refs, num_returns=1, timeout=poll_s, fetch_local=False)
        ray_calls["wait"] += 1
        if ready and len(refs) > 1:
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0, fetch_local=False)
            ray_calls["wait"] += 1
    else:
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


def release_committers(pool, idle: list, open_shards) -> None:
    """A loop's end: the committers of still-open shard attempts killed (mid-attempt, their writer state
    belongs to this job), the idle ones back to the warm `pool` (killed when there is none)."""
    for s in open_shards:
        c = s.data.get("committer")
        if c is not None:
            ray.kill(c, no_restart=True)
    if pool is not None:
        pool.committers.extend(idle)
    else:
        for committer in idle:
            ray.kill(committer, no_restart=True)


class ShardFeed(Protocol):
    """Where a loop's shards come from besides its start (a feeder's inbox)."""

    def intake(self) -> None: ...  # hand newly arrived shards to the executor's scheduler
    def wait_for_work(self) -> bool: ...  # the scheduler is done: wait for more (False: the loop ends)
    def finished(self, record: dict) -> None: ...  # a shard committed or was quarantined


class _NoFeed:
    def intake(self) -> None:
        return None

    def wait_for_work(self) -> bool:
        return False

    def finished(self, record: dict) -> None:
        return None


class Executor:
    """One scheduler loop on Ray (module doc). `run(todo, known_keys)` runs it over the given shards;
    a feeder calls `start`, `loop` and `teardown` itself. Figures: `ray_calls`, `loop_cpu_s`, `busy_cpu_s`
    (loop turns that did something). Open shards: `active_runs` (what event hooks may look at)."""

    def __init__(self, ctx: JobContext, reporter: Reporter, fleet: ReplicaFleet, feed: ShardFeed | None = None):
        self.ctx, self.reporter, self.fleet = ctx, reporter, fleet
        self.feed = feed or _NoFeed()
        self.sched: sch.Scheduler | None = None
        self.watch: dict[object, Pending] = {}
        self.idle_committers: list = list(ctx.pool.committers) if ctx.pool is not None else []
        if ctx.pool is not None:
            ctx.pool.committers = []  # this job's now; the healthy ones go back at the end
        self.active_runs: list[sch.Shard] = []
        self.listings: dict[str, list] = {}  # feeder: listings handed in by the top driver (no list task)
        self.ray_calls = collections.Counter()
        self.loop_cpu_s = 0.0
        self.busy_cpu_s = 0.0
        self._last_ready = 0
        reporter.owner = self  # events carry the executor as info["driver"]
        self.summary_live = reporter.live

    # -- the loop
    def run(self, todo: list[tuple[str, str]], known_keys: dict[str, str]) -> None:
        """The single driver loop over every shard of `todo`, with this loop's replicas and committers."""
        self.start(sch.Scheduler(self.ctx.cfg, known_keys=known_keys))
        for sid, url in todo:
            self.sched.add_shard(sid, url)
        try:
            if not self.sched.done:
                self.fleet.follow_cluster(time.monotonic())
            self.loop()
        finally:
            self.teardown()
        self.reporter.loop_ended(self.sched, self.fleet.busy_fraction)

    def start(self, sched: sch.Scheduler) -> None:
        self.sched = sched
        self.fleet.attach(sched)
        self.watch = {}

    def loop(self) -> None:
        """Follow the cluster, execute decisions, collect results, check stalls, until the scheduler is done."""
        c0 = time.process_time()
        try:
            while True:
                self.feed.intake()
                if self.sched.done and not self.feed.wait_for_work():
                    break
                turn = time.process_time()
                now = time.monotonic()
                self.fleet.follow_cluster(now)
                actions = self.sched.step(now)
                for action in actions:
                    self._execute(action)
                self.fleet.recycle()
                self._poll()
                if actions or self._last_ready:
                    self.busy_cpu_s += time.process_time() - turn
                if not self.sched.done:
                    self.reporter.check_stall(self.sched, self.ctx.cfg.stall_s, self.ctx.spec, self.fleet.replicas)
                self.reporter.tick(len(self.sched.queued))
        finally:
            self.loop_cpu_s += time.process_time() - c0

    def teardown(self) -> None:
        """Replicas parked or killed; committers of open attempts killed, idle ones back to the pool."""
        self.fleet.teardown()
        release_committers(self.ctx.pool, self.idle_committers, self.sched.open)
        self.idle_committers = []

    # -- actions -> Ray calls
    def _submit(self, ref, pending: Pending, call: str) -> None:
        self.ray_calls[call] += 1
        self.watch[ref] = pending

    def _execute(self, a: sch.Action) -> None:
        ctx = self.ctx
        match a:
            case sch.Prepare(clip):
                ref = clip.shard.data["refs"][clip.key]
                answer, prepared = prepare_task.options(**ctx.prepare_opts).remote(
                    ctx.spec_ref, clip.shard.id, clip.shard.url, ref, ctx.correspond_in_task)
                clip.data["prepared"] = prepared
                self._submit(answer, Preparing(clip), "prepare")
            case sch.Infer(index, clips):
                self._infer(self.fleet.by_index[index], clips)
            case sch.ListShard(shard):
                self._open(shard)
            case sch.AddFailure(clip, reason):
                failed = ClipFailure(clip.key, reason, shard_id=clip.shard.id)
                ref = clip.shard.data["committer"].add.remote(ctx.kind.failure_row(ctx.hash, failed, ctx.spec))
                clip.data.pop("prepared", None)
                self._submit(ref, Ack(clip, clip.shard.attempt), "add")
            case sch.Readd(clip):
                self._submit(clip.shard.data["committer"].add.remote([clip.data["finished"]]),
                             Ack(clip, clip.shard.attempt), "add")
            case sch.Commit(shard):
                extra = {"attempt_number": shard.attempt, "wall_s": time.perf_counter() - shard.data["started"],
                         "provenance": ctx.provenance}
                self._submit(shard.data["committer"].commit.remote(extra), Committing(shard), "commit")
            case sch.DropAttempt(shard):
                self._drop_attempt(shard)
            case sch.Quarantine(shard, error):
                self.reporter.quarantine(shard, error)
                self.active_runs[:] = self.sched.open
                self.feed.finished({"shard_id": shard.id, "status": "quarantined", "url": shard.url, "error": error,
                                    "attempt": shard.attempt})

    def _open(self, s: sch.Shard) -> None:
        ctx = self.ctx
        s.data["started"] = time.perf_counter()
        listing = self.listings.get(s.id)
        if listing is None:
            self._submit(list_task.remote(s.url), Listing(s), "list")
        committer = self.idle_committers.pop() if self.idle_committers else new_committer()
        s.data["committer"] = committer
        s.data["begin"] = committer.begin.remote(ctx.sink_ref, s.id, ctx.canonical.get(s.id, s.url),
                                                 ctx.fingerprint.get(s.id, ""), ctx.kind.name,
                                                 ctx.kind.writer_options(ctx.spec))
        self.ray_calls["begin"] += 1
        self.active_runs[:] = self.sched.open
        if listing is not None:  # listed (and its keys checked job-wide) by the top driver
            self._listed(s, listing, None)

    def _infer(self, rep: Replica, clips: tuple[sch.Clip, ...]) -> None:
        ctx = self.ctx
        refs = [c.data["prepared"] for c in clips]
        outs = rep.actor.infer.options(num_returns=len(refs)).remote(*refs)
        self.ray_calls["infer"] += 1
        if len(refs) == 1:
            outs = [outs]
        self.fleet.sent(rep, len(clips))
        self.watch[outs[-1]] = Call(rep)
        by_shard: dict[int, list[sch.Clip]] = {}
        for c, out in zip(clips, outs):
            c.data["finished"] = finish_task.options(**ctx.finish_opts).remote(ctx.spec_ref, ctx.hash,
                                                                              c.data["prepared"], out)
            self.ray_calls["finish"] += 1
            by_shard.setdefault(id(c.shard), []).append(c)
        for group in by_shard.values():  # one committer call (and one ack list) per shard of the call
            acks = group[0].shard.data["committer"].add_many.remote([c.data["finished"] for c in group])
            self._submit(acks, Acks(tuple(group), group[0].shard.attempt), "add")

    def _drop_attempt(self, s: sch.Shard) -> None:
        """Forget a failed attempt's machinery: its in-flight refs and its committer (staging is
        removed when the shard reopens). Clips finished in it keep their results (`Clip.kept`)."""
        for ref, pending in list(self.watch.items()):
            if attempt_of(pending) is s:
                del self.watch[ref]
        c = s.data.pop("committer", None)
        if c is not None:
            try:
                ray.kill(c, no_restart=True)
            except Exception:
                pass
        self.active_runs[:] = self.sched.open

    # -- results -> scheduler events
    def _poll(self) -> int:
        for rep in self.fleet.probes():
            if rep.probe not in self.watch:
                self.watch[rep.probe] = Probe(rep)
        self._last_ready = 0
        if not self.watch:
            time.sleep(self.ctx.poll_s)
            return 0
        results = wait_ready(self.watch, self.ctx.poll_s, self.ray_calls)
        self._last_ready = len(results)
        finished_shards = 0
        for ref, value, error in results:
            pending = self.watch.pop(ref, None)
            if pending is not None:  # None: dropped meanwhile (its shard attempt failed earlier in this batch)
                finished_shards += self._on_result(pending, value, error)
        return finished_shards

    def _on_result(self, pending: Pending, value, error: BaseException | None) -> int:
        """Feed one result to the scheduler; returns the shards it finished (0 or 1, or several for acks)."""
        match pending:
            case Probe(rep):
                self._probed(rep, value, error)
            case Call(rep):
                self.sched.call_done(rep.index)
                if error is not None:  # the replica died mid-call: its clips are retried (their acks say so)
                    self.sched.replica_lost(rep.index)
                    if rep.probe is None:  # one loss per death, however many of its calls failed with it
                        rep.lost += 1
                        self.reporter.summary.replicas_lost += 1
                    rep.probe = rep.actor.where.remote()  # ready again once restarted
            case Listing(shard):
                return self._listed(shard, value, error)
            case Preparing(clip):
                if error is not None:
                    self._clip_error(clip, f"prepare: {describe_exception(error)['error']}")
                elif isinstance(value, Prepared):
                    self.sched.prepared(clip, value.windows)
                else:  # PrepareFailed: the library refused the clip
                    clip.data.pop("prepared", None)
                    self.sched.clip_invalid(clip, value.reason)
            case Acks(clips, attempt):
                if error is not None:
                    return self._attempt_failed(clips[0].shard, error)
                return sum(self._acked(clip, v, attempt) for clip, v in zip(clips, value))
            case Ack(clip, attempt):
                if error is not None:  # the committer itself failed: the shard attempt fails
                    return self._attempt_failed(clip.shard, error)
                return self._acked(clip, value, attempt)
            case Committing(shard):
                return self._committed(shard, value, error)
        return 0

    def _probed(self, rep: Replica, where, error: BaseException | None) -> None:
        rep.probe = None
        if error is None:
            self.fleet.ready(rep, where)
            self.reporter.metrics.set("replicas", self.fleet.running(), state="ready")
        elif not rep.started:  # it failed to start (e.g. bad weights): a job error for every clip
            raise JobError(f"model replica {rep.index} failed to start: {describe_exception(error)['error']}")
        else:  # restarting after a lost node: ask again (answers once it runs again)
            time.sleep(min(0.2, self.ctx.poll_s))
            rep.probe = rep.actor.where.remote()

    def _listed(self, s: sch.Shard, value, error: BaseException | None) -> int:
        if error is not None:
            reason, permanent, info = listing_failure(s, error)
            self.sched.shard_failed(s, reason, permanent=permanent)
            if permanent or s.attempt > self.ctx.cfg.max_attempts:
                return 1
            self.reporter.emit("attempt_failed", shard=s.id, attempt=s.attempt - 1, error=info["error"])
            return 0
        s.data["refs"] = {r.key: r for r in value}
        keys = [r.key for r in value]
        twice = listed_twice(s.url, keys)
        if twice:
            self.sched.shard_failed(s, twice, permanent=True)
            return 1
        self.sched.listed(s, keys)
        self.reporter.emit("listed", shard=s.id, clips=len(keys))
        return 0

    def _clip_error(self, clip: sch.Clip, reason: str, *, attempt: int | None = None) -> None:
        """A transient clip failure: the scheduler retries it (or fails it after `clip_attempts`); counted in
        `summary.clip_retries` and on the dashboard as `retries{unit="clip"}` (the same count)."""
        self.sched.clip_error(clip, reason, attempt=attempt)
        self.reporter.metrics.inc("retries", unit="clip")

    def _acked(self, clip: sch.Clip, value: ClipAck | ClipRetry, attempt: int) -> int:
        """A committer's answer for one clip of shard attempt `attempt`; one of an earlier attempt (its
        committer dropped with it) is ignored here and by the scheduler."""
        if attempt != clip.shard.attempt:
            return 0
        if isinstance(value, ClipRetry):
            clip.data.pop("finished", None)
            self._clip_error(clip, value.error, attempt=attempt)
            self.reporter.emit("clip_retry", shard=clip.shard.id, key=clip.key, error=value.error)
            return 0
        self.sched.acked(clip, value.ok, keep="finished" in clip.data, attempt=attempt)
        if value.refused:
            self.reporter.emit("clip_refused", shard=clip.shard.id, key=clip.key, reason=value.refused)
        clip.data.pop("prepared", None)
        self.reporter.clip_done(value.frames)
        self.reporter.emit("clip", shard=clip.shard.id, key=clip.key, ok=value.ok)
        return 0

    def _committed(self, s: sch.Shard, manifest, error: BaseException | None) -> int:
        if error is not None:
            cause = root_cause(error)
            if isinstance(cause, commit.LeaseLostError):
                raise JobError(f"lost the output lease of {self.ctx.root}: {describe_exception(error)['error']}")
            if isinstance(cause, commit.DuplicateClipError):  # never retried: the same keys clash again
                return self._attempt_failed(s, error, permanent=True)
            return self._attempt_failed(s, error)
        self.idle_committers.append(s.data.pop("committer"))  # healthy: reuse it for the next shard
        self.sched.committed(s)
        self.ctx.sink.committed(s.id, manifest)
        self.reporter.committed(s.id, manifest)
        self.active_runs[:] = self.sched.open
        self.feed.finished({"shard_id": s.id, "status": "committed", "clips_ok": len(manifest["clips_ok"]),
                            "clips_failed": len(manifest["clips_failed"]), "frames": manifest["num_frames"],
                            "attempt": s.attempt})
        return 1

    def _attempt_failed(self, s: sch.Shard, error: BaseException, *, permanent: bool = False) -> int:
        if s.state not in sch.OPEN_SHARD:
            return 0
        info = describe_exception(error)
        s.data["traceback"] = info["traceback"]
        attempt = s.attempt
        self.sched.shard_failed(s, info["error"], permanent=permanent)
        self.reporter.metrics.inc("retries", unit="shard")
        self.reporter.emit("attempt_failed", shard=s.id, attempt=attempt, error=info["error"])
        for action in self.sched.step():  # DropAttempt (and Quarantine) now: the committer is gone
            self._execute(action)
        return 1 if s.state == sch.ShardState.QUARANTINED else 0
