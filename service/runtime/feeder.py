"""Hierarchical dispatch: feeder actors, each running the ordinary driver loop over handed-out shards.

    top driver (Driver._run_hierarchical -> FeederSet)            feeders (actors, SPREAD over nodes)
      list shards (list tasks), job-wide duplicate-key check  ->  Feeder: a `FeederLoop` (an `Executor`:
      `feeder_dispatch.Dispatcher` decides what to hand out        scheduler, prepare/finish tasks, its own
      one `exchange(new shards)` call per feeder at a time    <-    replicas and committers) + per-shard records
      follows the cluster (feeders up to the replica wish)

Per clip the top driver makes no Ray call; per shard it makes about two (a list task, its share of one
batched get) plus its share of the feeders' `exchange` long-polls. Each feeder pays the single loop's
per-clip calls for its own replicas only (`egomono4d bench control-plane` measures both levels).

The lease: only the top driver holds (and heartbeats) the output's single-writer lease. Feeders get
a pickled copy of its `OutputSink`, which carries the lease owner's id but neither heartbeats nor
releases; every commit (`ShardAttempt.commit`) re-reads the lease file and refuses unless its owner
is still the top driver (`LeaseLostError` -> the job stops with a `JobError`). Feeders thus commit as
delegates of the driver's lease, and a second job on the output still refuses (or, after taking an
expired lease over, makes every commit of the first job's feeders fail).

A feeder that dies (node lost, OOM, killed) takes its replicas and committers with it (they are its
actors); the top driver reads the manifests of the shards it had handed it — committed ones count
once and are never redone — and hands the rest to a live or a fresh feeder.
"""

from __future__ import annotations

import collections
import os
import threading
import time

import ray

from service.runtime import feeder_dispatch as fd
from service.runtime import scheduler as sch
from service.runtime.context import JobContext
from service.runtime.errors import JobError, describe_exception, root_cause
from service.runtime.executor import Executor, listed_twice, listing_failure, wait_ready
from service.runtime.fleet import ReplicaFleet, request_replica_resources, target_replicas
from service.runtime.metrics import DriverMetrics
from service.runtime.pool import WarmPool
from service.runtime.reporter import JobSummary, Reporter
from service.runtime.tasks import list_task

EXCHANGE_WAIT_S = 0.5  # a feeder's `exchange` answers at once when a shard finished, else after this
TOP_WAIT_S = 0.5  # the top loop sleeps until a list / exchange / run call answers, or this long (the retry
# backoffs and the cluster check are 1-2 s; every feeder's long-poll answers within EXCHANGE_WAIT_S anyway)
FORWARDED = ("clip", "clip_retry", "clip_refused")  # a feeder's events its top driver re-emits (batched per exchange)
CLUSTER_CHECK_S = 2.0


class FeederLoop:
    """A feeder's loop: an `Executor` (scheduler, prepare/finish tasks, its own replicas and committers) whose
    shards arrive from the top driver (listed, keys checked job-wide) and whose results leave as one record
    per finished shard. It is the executor's `ShardFeed`."""

    def __init__(self, spec, sink, hash_: str, prov: dict, index: int, replicas: list, poll_s: float):
        pool = WarmPool()
        for handle in replicas:  # warm replicas handed down by the top driver's WarmPool
            pool.give(spec, handle)
        self.pool = pool
        ctx = JobContext.build(spec, sink, hash_, prov, pool=pool, poll_s=poll_s)
        summary = JobSummary(output=sink.root, spec_hash=hash_)
        reporter = Reporter(summary, sink=sink, spec_hash=hash_, rates=False, on_event=self._clip_event,
                            metrics=DriverMetrics(ctx.kind.metric_names, ctx.kind.metric_tags(spec)))
        self.fleet = ReplicaFleet(spec, pool, request=False)  # the top driver talks to the autoscaler
        self.executor = Executor(ctx, reporter, self.fleet, feed=self)
        self.ctx = ctx
        self.index = index
        self.cond = threading.Condition()
        self.inbox: list[dict] = []
        self.outbox: list[dict] = []
        self.stopping = False
        self.finished_loop = False
        self.error: str | None = None
        self.shards_done = 0
        self.clips_done = 0
        self.clip_events: list[dict] = []  # this loop's clip events since the last exchange (FORWARDED)
        self._frames_seen = 0

    # -- the clip events the top driver re-emits (its progress bar moves per clip, not per shard)
    def _clip_event(self, kind: str, info: dict) -> None:
        if kind not in FORWARDED:
            return
        event = {k: info[k] for k in ("shard", "key", "ok", "error", "reason") if k in info}
        if kind == "clip":
            frames = info["live"]["frames"]
            event["frames"], self._frames_seen = frames - self._frames_seen, frames
        with self.cond:
            self.clip_events.append(dict(event, event=kind))

    # -- the executor's ShardFeed
    def intake(self) -> None:
        with self.cond:
            items, self.inbox = self.inbox, []
        ex = self.executor
        for item in items:
            sid = item["id"]
            ex.listings[sid] = item["refs"]
            self.ctx.canonical[sid] = item["canonical"]
            self.ctx.fingerprint[sid] = item["fingerprint"]
            ex.sched.add_shard(sid, item["url"])
        if items:
            ex.sched.last_progress = ex.sched.clock()  # waiting for work is not a stall

    def wait_for_work(self) -> bool:
        with self.cond:
            if self.stopping and not self.inbox:
                return False
            self.cond.wait_for(lambda: self.inbox or self.stopping, timeout=self.ctx.poll_s * 4)
            return True

    def finished(self, record: dict) -> None:
        self.executor.listings.pop(record["shard_id"], None)
        self.shards_done += 1
        self.clips_done += record.get("clips_ok", 0) + record.get("clips_failed", 0)
        with self.cond:
            self.outbox.append(dict(record, feeder=self.index))
            self.cond.notify_all()

    def stats(self) -> dict:
        """Cumulative figures (read from the `exchange` thread while the loop runs: copies retried)."""
        for _ in range(5):
            try:
                return self._stats()
            except RuntimeError:  # a counter dict grew while being copied
                time.sleep(0.001)
        return {"index": self.index}

    def _stats(self) -> dict:
        ex, fleet = self.executor, self.fleet
        c = dict(ex.sched.counters) if ex.sched is not None else {}
        return {"index": self.index, "shards": self.shards_done, "clips": self.clips_done,
                "loop_cpu_s": ex.loop_cpu_s, "busy_cpu_s": ex.busy_cpu_s,
                "ray_calls": dict(ex.ray_calls), "shard_retries": c.get("shard_retries", 0),
                "clip_retries": c.get("clip_retries", 0), "clips_readded": c.get("clips_readded", 0),
                "replicas_started": fleet.started, "busy_s": fleet.busy_total,
                "replicas_lost": ex.reporter.summary.replicas_lost, "replica_records": list(fleet.records),
                "alive_s": fleet.alive_total, "replicas": len(fleet.replicas)}

    def run_feeder(self) -> dict:
        ex = self.executor
        ex.start(sch.Scheduler(self.ctx.cfg))
        try:
            self.fleet.follow_cluster(time.monotonic())  # replicas start before the first shard arrives
            ex.loop()
        except BaseException as exc:
            with self.cond:
                self.error = f"feeder {self.index}: {describe_exception(exc)['error'] if not isinstance(exc, JobError) else exc}"
                self.cond.notify_all()
            raise
        finally:
            ex.teardown()
            with self.cond:
                self.finished_loop = True
                self.cond.notify_all()
        out = self.stats()
        out["parked"] = [h for handles in self.pool._idle.values() for h in handles]  # back to the top's pool
        return out


@ray.remote(max_restarts=0, max_task_retries=0, max_concurrency=4)
class Feeder:
    """A feeder actor (module doc): `run()` is the long call that runs the loop until `exchange(stop=True)`
    and the last shard finished (returns its stats); `exchange(shards)` hands in shards and returns the
    records of shards finished since the last exchange (long-polls up to `wait_s`)."""

    def __init__(self, spec, sink, hash_: str, prov: dict, index: int, replicas: list, poll_s: float):
        self.loop = FeederLoop(spec, sink, hash_, prov, index, replicas, poll_s)

    def pid(self) -> int:
        return os.getpid()

    def run(self) -> dict:
        return self.loop.run_feeder()

    def exchange(self, shards: list[dict], stop: bool = False, wait_s: float = EXCHANGE_WAIT_S) -> dict:
        loop = self.loop
        with loop.cond:
            loop.inbox.extend(shards)
            loop.stopping = loop.stopping or stop
            loop.cond.notify_all()
            loop.cond.wait_for(lambda: loop.outbox or loop.error or loop.finished_loop, timeout=wait_s)
            out, loop.outbox = loop.outbox, []
            events, loop.clip_events = loop.clip_events, []
            error = loop.error
        return {"finished": out, "events": events, "error": error, "stats": loop.stats()}


class FeederSet:
    """The top driver's side of hierarchical dispatch: executes `feeder_dispatch.Dispatcher`'s decisions
    (list tasks, hand-outs through `exchange`), starts feeders (one per `replicas_per_feeder` replicas,
    more when `model_replicas: auto` grows, a fresh one for each lost one), and accounts the records."""

    def __init__(self, ctx: JobContext, reporter: Reporter, dispatch: fd.Dispatcher, feeders: int):
        self.ctx, self.reporter, self.disp = ctx, reporter, dispatch
        self.wanted = feeders
        self.feeders: dict[int, dict] = {}  # index -> {"actor", "run", "exchange", "out": [...], "stats"}
        self.seq = 0
        self.lost = 0
        self.watch: dict = {}
        self.ray_calls = collections.Counter()
        self.loop_cpu_s = 0.0
        self.busy_cpu_s = 0.0  # loop turns that listed, handed out or accounted a shard
        self.poll_cpu_s = 0.0  # loop turns that only collected empty `exchange` answers (F feeders x 2/s)
        self.empty_exchanges = 0
        self._turn_empty = 0
        self._next_check = 0.0
        self._requested = False
        self.replica_wish = target_replicas(ctx.spec)

    # -- feeders
    def _start_feeder(self, replicas: int) -> None:
        ctx = self.ctx
        self.seq += 1
        handles = []
        if ctx.pool is not None:
            for _ in range(replicas):
                h = ctx.pool.take(ctx.spec)
                if h is None:
                    break
                handles.append(h)
        r = ctx.spec.resources
        spec = ctx.spec.model_copy(update={"resources": r.model_copy(update={"model_replicas": replicas})})
        actor = Feeder.options(num_cpus=0, scheduling_strategy="SPREAD").remote(
            spec, ctx.sink, ctx.hash, ctx.provenance, self.seq, handles, ctx.poll_s)
        f = {"actor": actor, "index": self.seq, "exchange": None, "stats": {}, "replicas": replicas,
             "handles": handles}
        f["run"] = actor.run.remote()
        self.ray_calls["feeder"] += 2
        self.watch[f["run"]] = ("run", f)
        self.feeders[self.seq] = f
        self.disp.add_feeder(self.seq)
        self.reporter.emit("feeder_started", feeder=self.seq, replicas=replicas)

    def _follow_cluster(self, now: float) -> None:
        spec = self.ctx.spec
        if now < self._next_check:
            return
        self._next_check = now + CLUSTER_CHECK_S
        if spec.resources.model_replicas == "auto":
            self.replica_wish = max(self.replica_wish, target_replicas(spec))
            self.wanted = max(self.wanted, fd.feeder_count(self.replica_wish, spec.resources.replicas_per_feeder))
        live = len(self.disp.live_feeders)
        if live < self.wanted:
            if self.seq >= self.wanted * (1 + self.ctx.cfg.max_attempts):
                if live == 0:
                    raise JobError(f"lost {self.lost} feeder(s); no feeder left to run the remaining "
                                   f"{self.disp.unfinished()} shard(s)")
                return
            split = fd.split_replicas(self.replica_wish, self.wanted)
            for i in range(live, self.wanted):
                self._start_feeder(split[i])
        if not self._requested:  # the whole job's replicas, asked once (as the single loop does)
            self._requested = True
            request_replica_resources(spec)

    def _lost(self, f: dict, error: BaseException | str) -> None:
        """The feeder died: count what it committed (manifests), hand the rest back."""
        ctx = self.ctx
        if f["index"] not in self.disp.live_feeders:
            return
        self.lost += 1
        reason = error if isinstance(error, str) else describe_exception(error)["error"]
        shards = self.disp.assigned_to(f["index"])
        states = ctx.sink.manifest_states({s.id: ctx.fingerprint.get(s.id, "") for s in shards}) if shards else {}
        committed = {}
        for s in shards:
            st = states.get(s.id)
            if st is not None and st.committed:
                m = st.manifest
                committed[s.id] = {"shard_id": s.id, "status": "committed", "clips_ok": len(m["clips_ok"]),
                                   "clips_failed": len(m["clips_failed"]), "frames": m.get("num_frames", 0),
                                   "feeder": f["index"], "recovered": True}
        for sid, rec in committed.items():
            if self.disp.finished(sid, rec) is not None:
                self._account_counts(rec)
        back = self.disp.feeder_lost(f["index"], {}, reason)
        for ref in [r for r, (_k, o) in self.watch.items() if o is f]:
            del self.watch[ref]
        f["stats"]["lost"] = reason
        self.reporter.emit("feeder_lost", feeder=f["index"], error=reason, recovered=sorted(committed),
                           reassigned=[s.id for s in back])
        try:
            ray.kill(f["actor"], no_restart=True)
        except Exception:
            pass

    # -- accounting
    def _account_counts(self, rec: dict) -> None:
        sm = self.reporter.summary
        sm.shards_committed += 1
        sm.clips_ok += rec.get("clips_ok", 0)
        sm.clips_failed += rec.get("clips_failed", 0)
        sm.frames += rec.get("frames", 0)
        self.reporter.emit("committed", shard=rec["shard_id"], record=rec)

    def _account(self, rec: dict) -> None:
        s = self.disp.finished(rec["shard_id"], rec)
        if s is None:
            return
        if rec["status"] == "quarantined":  # the feeder wrote the quarantine record
            sm = self.reporter.summary
            sm.shards_quarantined += 1
            sm.quarantined.append(rec.get("url", s.url))
            self.reporter.emit("quarantined", shard=s.id, error=rec.get("error", ""))
            return
        self._account_counts(rec)

    def _forward(self, f: dict, event: dict) -> None:
        """A feeder's clip event, re-emitted by the top driver (with `feeder`): what the single loop emits."""
        kind = event.pop("event")
        if kind == "clip":
            self.reporter.clip_done(event.pop("frames", 0))
        self.reporter.emit(kind, feeder=f["index"], **event)

    # -- the loop
    def run(self) -> None:
        c0 = time.process_time()
        try:
            self._follow_cluster(time.monotonic())
            while not self.disp.done:
                turn = time.process_time()
                now = time.monotonic()
                self._follow_cluster(now)
                actions = self.disp.step(now)
                for a in actions:
                    self._execute(a)
                for f in self.feeders.values():
                    if f["exchange"] is None and f["index"] in self.disp.live_feeders:
                        self._exchange(f, f.pop("send", []))
                self._turn_empty = 0
                ready = self._poll()  # stalls: each feeder's own scheduler reports them (a JobError via exchange)
                if actions or ready > self._turn_empty:
                    self.busy_cpu_s += time.process_time() - turn
                elif ready:
                    self.poll_cpu_s += time.process_time() - turn
                self.reporter.tick()
            self._stop()
        finally:
            self.loop_cpu_s = time.process_time() - c0

    def _execute(self, a) -> None:
        ctx = self.ctx
        if isinstance(a, fd.ListShard):
            ref = list_task.remote(a.shard.url)
            self.ray_calls["list"] += 1
            self.watch[ref] = ("list", a.shard)
        elif isinstance(a, fd.Assign):
            f = self.feeders[a.feeder]
            send = f.setdefault("send", [])
            for s in a.shards:
                listing = s.data["listing"]
                own = set(s.keys or [])
                send.append({"id": s.id, "url": s.url, "canonical": ctx.canonical.get(s.id, s.url),
                             "fingerprint": ctx.fingerprint.get(s.id, ""),
                             "refs": [r for r in listing if r.key in own]})
        elif isinstance(a, fd.Quarantine):
            self.reporter.quarantine(a.shard, a.error)

    def _exchange(self, f: dict, shards: list[dict], stop: bool = False) -> None:
        f["exchange"] = f["actor"].exchange.remote(shards, stop)
        self.ray_calls["exchange"] += 1
        self.watch[f["exchange"]] = ("exchange", f)

    def _poll(self) -> int:
        if not self.watch:
            time.sleep(self.ctx.poll_s)
            return 0
        # Not the executor's fixed poll_s turns: the feeders' `run` calls are always watched, so a wait for all
        # refs would last poll_s every turn (20 idle turns a second at 0.05 s); the top wakes on what answers.
        results = wait_ready(self.watch, TOP_WAIT_S, self.ray_calls, first=True)
        for ref, value, error in results:
            entry = self.watch.pop(ref, None)
            if entry is not None:
                self._on_result(*entry, value, error)
        return len(results)

    def _on_result(self, kind: str, obj, value, error) -> None:
        if kind == "list":
            s = obj
            if error is not None:
                reason, permanent, _ = listing_failure(s, error)
                self.disp.list_failed(s, reason, permanent=permanent)
                return
            keys = [r.key for r in value]
            twice = listed_twice(s.url, keys)
            if twice:
                self.disp.list_failed(s, twice, permanent=True)
                return
            s.data["listing"] = value
            self.disp.listed(s, keys)
            self.reporter.emit("listed", shard=s.id, clips=len(keys))
            return
        f = obj
        if kind == "exchange":
            f["exchange"] = None
            if error is not None:
                self._lost(f, error)
                return
            f["stats"] = value["stats"]
            for event in value.get("events", ()):
                self._forward(f, event)
            if not value["finished"]:
                self.empty_exchanges += 1
                self._turn_empty += 1
            for rec in value["finished"]:
                self._account(rec)
            if value.get("error"):
                raise JobError(value["error"])
            return
        if kind == "run":
            if error is None:  # it ran out (stopped): final stats
                f["stats"] = value
                f["done"] = True
                return
            cause = root_cause(error)
            if isinstance(cause, JobError):
                raise JobError(str(cause)) from error
            if isinstance(error, ray.exceptions.RayActorError):
                self._lost(f, error)
                return
            raise JobError(f"feeder {f['index']} failed: {describe_exception(error)['error']}") from error

    def _stop(self) -> None:
        """Every shard finished: stop the live feeders and collect their final stats (and parked replicas)."""
        live = [f for f in self.feeders.values() if f["index"] in self.disp.live_feeders]
        for f in live:
            if f["exchange"] is not None:
                try:
                    ray.get(f["exchange"], timeout=60)
                except Exception:
                    pass
            self._exchange(f, [], stop=True)
        for f in live:
            try:
                f["stats"] = ray.get(f["run"], timeout=120)
                f["done"] = True
            except Exception as exc:
                f["stats"]["lost"] = describe_exception(exc)["error"]

    def teardown(self) -> None:
        ctx, sm = self.ctx, self.reporter.summary
        busy = alive = 0.0
        for f in self.feeders.values():
            st = f["stats"] or {}
            parked = st.pop("parked", [])
            if ctx.pool is not None:
                for h in parked:
                    ctx.pool.give(ctx.spec, h)
            sm.clip_retries += st.get("clip_retries", 0)
            sm.clips_readded += st.get("clips_readded", 0)
            sm.shard_retries += st.get("shard_retries", 0)
            sm.replicas_started += st.get("replicas_started", 0)
            sm.replicas_lost += st.get("replicas_lost", 0)
            sm.replicas += [dict(r, feeder=f["index"]) for r in st.pop("replica_records", [])]
            busy += st.get("busy_s", 0.0)
            alive += st.get("alive_s", 0.0)
            sm.feeders.append(dict(st, index=f["index"], replicas=f["replicas"]))
        sm.replica_busy_fraction = busy / alive if alive else 0.0
        # every feeder's actor goes (finished or not); its replicas and committers go with it
        for f in self.feeders.values():
            try:
                ray.kill(f["actor"], no_restart=True)
            except Exception:
                pass
