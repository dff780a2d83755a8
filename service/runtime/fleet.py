"""The model replicas of one job loop (`ReplicaFleet`): started (or taken warm from a `WarmPool`), probed
until they run, recycled after `resources.recycle_replica_after_clips` clips, grown with the cluster
(`resources.model_replicas`: a number or `auto`, re-evaluated against the live nodes every few seconds; the
wish goes once to the autoscaler, `ray.autoscaler.sdk.request_resources`, so e.g. KubeRay grows the GPU
group), and retired (parked back in the pool, or killed) at the end."""

from __future__ import annotations

from dataclasses import dataclass, field

import ray

from service.runtime import scheduler as sch
from service.runtime.plan import cluster_of_ray, place_replicas
from service.runtime.pool import WarmPool, new_replica

CLUSTER_CHECK_S = 2.0


@dataclass(eq=False)
class Replica:
    """One replica actor as the loop sees it. index: its scheduler handle; clips: clips sent to it;
    draining: no new calls (to be recycled); base: its busy/alive seconds before this job (a warm one);
    probe: the pending `where()` call until it runs (None: running); node: its node id; started: it ran once."""

    actor: object
    index: int
    base: dict = field(default_factory=lambda: {"busy_s": 0.0, "alive_s": 0.0})
    clips: int = 0
    draining: bool = False
    probe: object = None
    node: str | None = None
    started: bool = False
    lost: int = 0  # times its actor or node died under a call (the executor counts them)


def target_replicas(spec) -> int:
    """The replicas the job wants now: `model_replicas`, or with `auto` as many as the live cluster places."""
    n = spec.resources.model_replicas
    if n != "auto":
        return n
    try:
        fit, _ = place_replicas(spec, cluster_of_ray())
    except Exception:
        return 1
    return max(1, fit)


def request_replica_resources(spec) -> None:
    """Ask the autoscaler (KubeRay) once for the job's fixed replica count (`model_replicas: N`); no-op for
    `auto` or a replica that asks for nothing, and when no autoscaler runs."""
    want = spec.resources.model_replicas
    bundle = {k: v for k, v in {"CPU": spec.resources.cpus_per_replica,
                                "GPU": spec.resources.gpus_per_replica,
                                **spec.resources.replica_resources}.items() if v}
    if want != "auto" and bundle:
        try:
            from ray.autoscaler.sdk import (
                request_resources,  # 0.3 s to import: only when there is a wish to send
            )

            request_resources(bundles=[bundle] * want)
        except Exception:
            pass


class ReplicaFleet:
    """The replicas of one loop and their accounting (busy / alive seconds, replicas started).

    sched: the loop's scheduler (replicas are its handles); request: ask the autoscaler (the top loop
    does; a feeder's top driver asks for the whole job)."""

    def __init__(self, spec, pool: WarmPool | None, *, request: bool = True):
        self.spec = spec
        self.pool = pool
        self.sched: sch.Scheduler | None = None
        self.replicas: list[Replica] = []
        self.by_index: dict[int, Replica] = {}
        self.seq = 0
        self.started = 0  # replicas started by this loop (not taken warm)
        self.busy_total = 0.0
        self.alive_total = 0.0
        self.records: list[dict] = []  # one per retired replica: JobSummary.replicas
        self._requested = not request
        self._next_check = 0.0

    def attach(self, sched: sch.Scheduler) -> None:
        self.sched = sched
        self.by_index = {}

    def add(self, *, from_pool: bool = True) -> Replica:
        self.seq += 1
        actor = self.pool.take(self.spec) if from_pool and self.pool is not None else None
        base = {"busy_s": 0.0, "alive_s": 0.0}
        if actor is not None:
            try:  # a parked replica: count only this job's share of its busy/alive time
                base = ray.get(actor.stats.remote(), timeout=30)
            except Exception:
                actor = None
        if actor is None:
            actor = new_replica(self.spec, self.seq)
            self.started += 1
        rep = Replica(actor, self.seq, base=base, probe=actor.where.remote())
        self.replicas.append(rep)
        self.sched.add_replica(rep.index)
        self.by_index[rep.index] = rep
        return rep

    def retire(self, rep: Replica, *, park: bool = False) -> None:
        """Account its time and clips (`records`), then park it in the pool (`park`, healthy, not draining) or
        kill it. clips_processed: what the actor says it ran in this job (None: it could not answer)."""
        processed = None
        try:
            st = ray.get(rep.actor.stats.remote(), timeout=10)
            self.busy_total += st["busy_s"] - rep.base["busy_s"]
            self.alive_total += st["alive_s"] - rep.base["alive_s"]
            processed = st.get("clips", 0) - rep.base.get("clips", 0)
        except Exception:
            park = False  # an unresponsive replica is not handed back
        self.records.append({"index": rep.index, "node": rep.node, "clips_sent": rep.clips,
                             "clips_processed": processed, "lost": rep.lost})
        if park and self.pool is not None and not rep.draining:
            self.pool.give(self.spec, rep.actor)
            return
        try:
            ray.kill(rep.actor, no_restart=True)
        except Exception:
            pass

    def follow_cluster(self, now: float) -> None:
        """Start replicas up to the target (nodes joined), ask the autoscaler for the rest (once)."""
        if now < self._next_check:
            return
        self._next_check = now + CLUSTER_CHECK_S
        live = [r for r in self.replicas if not r.draining]
        target = target_replicas(self.spec)
        for _ in range(max(0, target - len(live))):
            self.add()
        if not self._requested:
            self._requested = True
            request_replica_resources(self.spec)

    def sent(self, rep: Replica, clips: int) -> None:
        """`clips` went to `rep`: past `recycle_replica_after_clips` it drains (no new calls)."""
        rep.clips += clips
        if rep.clips >= self.spec.resources.recycle_replica_after_clips:
            rep.draining = True
            self.sched.drain_replica(rep.index)

    def recycle(self) -> None:
        """Replace each drained replica (no call in flight) by a fresh one."""
        for index in self.sched.drained_replicas():
            rep = self.by_index.pop(index)
            self.sched.remove_replica(index)
            self.replicas.remove(rep)
            self.retire(rep)
            self.add(from_pool=False)

    def probes(self) -> list[Replica]:
        """Replicas whose start is still being probed."""
        return [r for r in self.replicas if r.probe is not None]

    def ready(self, rep: Replica, where: dict) -> None:
        rep.probe, rep.node, rep.started = None, where.get("node_id"), True
        self.sched.replica_ready(rep.index)

    def running(self) -> int:
        return sum(1 for r in self.replicas if r.probe is None)

    def teardown(self) -> None:
        for rep in self.replicas:
            self.retire(rep, park=True)

    @property
    def busy_fraction(self) -> float:
        return self.busy_total / self.alive_total if self.alive_total else 0.0
