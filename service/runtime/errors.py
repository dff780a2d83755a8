"""Job-level errors: the job cannot run at all (exit code 2, one line), as opposed to a quarantined shard."""

from __future__ import annotations


class JobError(RuntimeError):
    """The job cannot run: unwritable output, a spec the output refuses, work no node can schedule."""


class SpecChangedError(JobError):
    """The output root holds results of a different spec (hash); refusing to mix."""


class UnschedulableError(JobError):
    """Some stage's resource demand cannot be met by any node of the cluster (named in the message)."""
