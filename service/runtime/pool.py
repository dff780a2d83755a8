"""Warm actors kept across jobs (`WarmPool`), and the constructors of replicas and committers."""

from __future__ import annotations

import json
import time

import ray

from jobs.spec import ReconstructJob
from service.runtime.committer import COMMITTER_MEMORY, ShardCommitter
from service.runtime.replica import ModelReplica


def replica_options(spec) -> dict:
    r = spec.resources
    opts = {"num_cpus": r.cpus_per_replica, "num_gpus": r.gpus_per_replica}
    if r.replica_resources:
        opts["resources"] = dict(r.replica_resources)
    return opts


def new_replica(spec, index: int):
    # the spec by value (small): a restarted replica must not depend on this driver's object refs
    return ModelReplica.options(**replica_options(spec)).remote(spec, index)


def new_committer():
    return ShardCommitter.options(num_cpus=0, memory=COMMITTER_MEMORY).remote()


def replica_key(spec: ReconstructJob) -> str:
    """What a replica depends on: the spec without its inputs, output, retries and queue limits."""
    r = spec.resources
    return json.dumps(
        {
            "content": spec.model_dump(mode="json", exclude={"inputs", "output", "retries", "resources", "name"}),
            "resources": [r.cpus_per_replica, r.gpus_per_replica, sorted(r.replica_resources.items())],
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
        if count is None:
            count = spec.resources.model_replicas if spec.resources.model_replicas != "auto" else 1
        key = replica_key(spec)
        idle = self._idle.setdefault(key, [])
        seq = len(idle)
        while len(idle) < count:
            seq += 1
            idle.append(new_replica(spec, seq))
        while len(self.committers) < spec.resources.max_shards_in_flight + 1:
            self.committers.append(new_committer())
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


