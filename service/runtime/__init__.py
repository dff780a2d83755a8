"""The job runtime on Ray Core (package): what every job kind shares — a Ray-free scheduler, the executor
that runs its actions as Ray calls, replicas, committers, metrics, feeders.

    scheduler  one loop's decisions, a state machine with no Ray in it (unit-tested alone)
    feeder_dispatch  the top driver's decisions under hierarchical dispatch (no Ray either)
    lifecycle  the shard lifecycle both share (queue, retry with backoff, quarantine, key claims)
    driver     the top of a job: `run_job`, `Driver` (output, shard listing, one executor or feeders)
    executor   one loop's actions as Ray calls (typed pending records)   feeder   feeders (hierarchical)
    fleet      a loop's model replicas            reporter   events, progress, `JobSummary`, stalls
    context    `JobContext` (spec, kind, sink, scheduler config, task options)
    tasks      list / prepare / finish tasks          replica    model replicas (batched, clip-isolated)
    committer  per-shard committers                   pool       `WarmPool`, actor constructors
    metrics    dashboard metrics                      errors     `JobError` and friends (exit code 2)
    kinds      the `JobKind` interface + registry: `get_kind(spec)` (the kinds live in `service.reconstruct`,
               `service.pseudolabel`)
    plan       resource demands, replica placement, feasibility, the dry run

Importing the package imports none of them: each name below is loaded from its module on first use, so
`import service.runtime.scheduler` needs neither Ray nor torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Driver": "service.runtime.driver",
    "JobSummary": "service.runtime.driver",
    "resolve_output_root": "service.runtime.driver",
    "run_job": "service.runtime.driver",
    "JobError": "service.runtime.errors",
    "SpecChangedError": "service.runtime.errors",
    "UnschedulableError": "service.runtime.errors",
    "ModelReplica": "service.runtime.replica",
    "ShardCommitter": "service.runtime.committer",
    "WarmPool": "service.runtime.pool",
    "replica_key": "service.runtime.pool",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'service.runtime' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
