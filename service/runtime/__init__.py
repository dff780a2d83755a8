"""The job runtime on Ray Core (package): a Ray-free scheduler and a thin driver around it.

    scheduler  the decisions, as a state machine with no Ray in it (unit-tested alone)
    driver     executes the scheduler's actions as Ray calls; `run_job`
    tasks      list / prepare / finish tasks          replica    model replicas (batched, clip-isolated)
    committer  per-shard committers                   pool       `WarmPool`, actor constructors
    metrics    dashboard metrics                      errors     `JobError` and friends (exit code 2)
    kinds      what differs between job kinds (reconstruct, pseudolabel): `get_kind(spec)`
"""

from service.runtime.committer import ShardCommitter
from service.runtime.driver import Driver, JobSummary, resolve_output_root, run_job
from service.runtime.errors import JobError, SpecChangedError, UnschedulableError
from service.runtime.pool import WarmPool, replica_key
from service.runtime.replica import ModelReplica, _forward_calls, _ForwardOrder, _TurnPredictor

__all__ = [
    "Driver",
    "JobError",
    "JobSummary",
    "ModelReplica",
    "ShardCommitter",
    "SpecChangedError",
    "UnschedulableError",
    "WarmPool",
    "_ForwardOrder",
    "_TurnPredictor",
    "_forward_calls",
    "replica_key",
    "resolve_output_root",
    "run_job",
]
