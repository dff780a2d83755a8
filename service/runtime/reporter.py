"""What a job tells the outside while it runs and when it ends: events, progress, the summary, metrics,
quarantine records, and why it stalled. One `Reporter` per job loop (the top driver's, each feeder's).

Hooks (the interface a front end builds on; `run_job(spec, on_event=..., progress=...)`):

    on_event(kind, info)   called for every event, never allowed to break the job (its exceptions are
                           printed). `info` always holds `summary` (the live `JobSummary`), `live`
                           ({"clips", "frames"} finished so far in this loop, committed or not) and
                           `driver` (the loop object: the `Executor` of a single loop, the `Driver` under
                           hierarchical dispatch), plus the event's own fields:
        listed          shard, clips                 a shard's clips are known
        clip            shard, key, ok               a clip's row reached its committer
        clip_retry      shard, key, error            a clip is redone (transient error)
        clip_refused    shard, key, reason           the committer refused a clip's row
        attempt_failed  shard, attempt, error        a shard attempt failed; it is retried
        committed       shard, manifest | record     a shard committed
        quarantined     shard, error                 a shard gave up (its record is in <root>/quarantine/)
        manifest_corrupt | manifest_changed  shard, reason   a committed shard is redone
        feeder_started  feeder, replicas             (hierarchical dispatch)
        feeder_lost     feeder, error, recovered, reassigned
        done                                          the summary is final (also <root>/summary.json)
    progress=True          THE per-clip bar (`service.runtime.progress.JobProgress`, driven by these events
                           before `on_event` sees them; quiet when stderr is not a terminal)

The summary (`JobSummary`) is what `run_job` returns and writes to `<root>/summary.json`.
"""

from __future__ import annotations

import collections
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

from service.runtime import scheduler as sch
from service.runtime.errors import JobError, UnschedulableError
from service.runtime.metrics import DriverMetrics
from service.runtime.plan import _fits, _fmt, cluster_of_ray, stage_demands
from service.runtime.pool import replica_options
from service.runtime.progress import ClipProgress, JobProgress, progress_enabled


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
    replicas_lost: int = 0  # replicas whose actor or node died under running work (their clips were retried)
    replicas: list[dict] = field(default_factory=list)  # per replica {index, node, clips_sent, clips_processed, lost}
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


class Reporter:
    """Events, progress bar, summary, metrics, quarantine records and stall diagnosis of one job loop.

    summary: the job's `JobSummary` (counted here); live: clips/frames finished in this loop;
    owner: what rides on events as info["driver"] (set by the loop that reports)."""

    def __init__(self, summary: JobSummary, *, sink, spec_hash: str, metrics: DriverMetrics,
                 on_event: Callable[[str, dict], None] | None = None, rates: bool = True):
        self.summary = summary
        self.sink = sink
        self.spec_hash = spec_hash
        self.metrics = metrics
        self.on_event = on_event or (lambda kind, info: None)
        self.rates = rates  # the top driver's loop sets the job-wide fps / queue gauges; feeders do not
        self.live = {"clips": 0, "frames": 0}
        self.owner: object = None
        self.progress: JobProgress | None = None
        self.t0 = time.perf_counter()
        self._next_stall_check = 0.0

    # -- events and progress
    def emit(self, kind: str, **info) -> None:
        event = dict(info, summary=self.summary, live=self.live, driver=self.owner)
        for hook in (self.progress, self.on_event):
            if hook is None:
                continue
            try:
                hook(kind, event)
            except Exception:
                traceback.print_exc()

    def start_progress(self, label: str, shards_todo: int, *, enabled: bool = True) -> None:
        """The job's per-clip bar (`JobProgress`; drawn only on a terminal): moved by this reporter's events."""
        self.progress = JobProgress(ClipProgress(None, label, enabled=progress_enabled(enabled)), shards_todo)

    def close_progress(self) -> None:
        if self.progress is not None:
            self.progress.bar.close()

    def clip_done(self, frames: int) -> None:
        self.live["clips"] += 1
        self.live["frames"] += frames

    def tick(self, queued: int | None = None) -> None:
        """Once per loop turn: wall time and the rate gauges (top loop only)."""
        if not self.rates:
            return
        self.summary.wall_s = time.perf_counter() - self.t0
        self.metrics.set("fps", self.summary.frames_per_s)
        if queued is not None:
            self.metrics.set("queue", queued, stage="infer")

    def loop_ended(self, sched, replica_busy_fraction: float) -> None:
        """The single loop's figures into the summary: retries (`sched.counters`), duplicate clips, and the
        replicas' busy fraction."""
        c, sm = sched.counters, self.summary
        sm.shard_retries, sm.clip_retries, sm.clips_readded = c["shard_retries"], c["clip_retries"], c["clips_readded"]
        sm.duplicate_clips = list(sched.duplicates)
        sm.replica_busy_fraction = replica_busy_fraction

    # -- shard outcomes
    def committed(self, shard: str, manifest: dict) -> None:
        """A shard committed here (its manifest): summary, metrics, its old quarantine record removed."""
        sm = self.summary
        sm.shards_committed += 1
        sm.clips_ok += len(manifest["clips_ok"])
        sm.clips_failed += len(manifest["clips_failed"])
        sm.frames += manifest["num_frames"]
        self.metrics.inc("shards", status="committed")
        self.metrics.inc("clips", len(manifest["clips_ok"]), status="ok")
        self.metrics.inc("clips", len(manifest["clips_failed"]), status="failed")
        self.metrics.inc("frames", manifest["num_frames"])
        self.sink.clear_quarantine(shard)
        self.emit("committed", shard=shard, manifest=manifest)

    def quarantine(self, shard, error: str) -> None:
        """Write the shard's quarantine record (sink), count it, tell the dashboard and the listeners.
        `shard`: a scheduler `Shard` or the top dispatcher's `TopShard` (id, url, attempt, data)."""
        record = {"shard_id": shard.id, "input_url": shard.url, "attempts": shard.attempt, "error": error,
                  "traceback": shard.data.get("traceback", ""), "spec_hash": self.spec_hash, "time": time.time()}
        self.sink.quarantine(shard.id, record)
        self.summary.shards_quarantined += 1
        self.summary.quarantined.append(shard.url)
        self.metrics.inc("shards", status="quarantined")
        self.emit("quarantined", shard=shard.id, error=error)

    def finish(self) -> JobSummary:
        """The summary is final: write `<root>/summary.json`, emit `done`."""
        self.sink.write_summary(self.summary.to_dict())
        self.emit("done")
        return self.summary

    # -- stalls
    def check_stall(self, sched: sch.Scheduler, stall_s: float, spec, replicas: list) -> None:
        """Raise `UnschedulableError` (work no node can run) or `JobError` (no progress for `stall_s`);
        checked at most once a second."""
        now = time.monotonic()
        if now < self._next_stall_check:
            return
        self._next_stall_check = now + 1.0
        quiet = now - sched.last_progress
        if quiet < min(stall_s, 10.0):
            return
        blocked = unschedulable(spec, sched, replicas)
        if blocked:
            raise UnschedulableError("work no node can run: " + "; ".join(blocked))
        if sched.stalled(now):
            raise JobError(f"pipeline stalled: no progress for {quiet:.0f} s; waiting: " + "; ".join(sched.describe()))


def unschedulable(spec, sched: sch.Scheduler, replicas: list) -> list[str]:
    """Pending work whose resource demand no alive node can offer, beside the running replicas
    (`replicas`: the fleet's `Replica` records)."""
    try:
        cluster = cluster_of_ray()
    except Exception:
        return []
    d = stage_demands(spec)
    free = {n.split("/")[-1]: dict(res) for n, res in cluster.items()}
    for rep in replicas:
        node = (rep.node or "")[:8]
        if rep.probe is None and node in free:
            for k, v in d["replica"].items():
                free[node][k] = free[node].get(k, 0.0) - v
    out = []
    states = collections.Counter(c.state for s in sched.open for c in (s.clips or []))
    pending = [r for r in replicas if r.probe is not None]
    offer = ", ".join(_fmt(v) for v in free.values())
    if pending and len(pending) == len(replicas) and not any(_fits(f, d["replica"]) for f in free.values()):
        out.append(f"{len(pending)} model replica(s) need {_fmt(d['replica'])} ({replica_options(spec)}); "
                   f"alive nodes offer {offer}")
    if states[sch.ClipState.PREPARING] and not any(_fits(f, d["prepare"]) for f in free.values()):
        out.append(f"{states[sch.ClipState.PREPARING]} prepare task(s) need {_fmt(d['prepare'])}; beside the "
                   f"replicas the nodes have {offer}")
    if states[sch.ClipState.INFERRING] and not any(_fits(f, d["finish"]) for f in free.values()):
        out.append(f"{states[sch.ClipState.INFERRING]} finish task(s) need {_fmt(d['finish'])}; beside the "
                   f"replicas the nodes have {offer}")
    return out
