"""Job-level errors: the job cannot run at all (exit code 2, one line), as opposed to a quarantined shard."""

from __future__ import annotations


class JobError(RuntimeError):
    """The job cannot run: unwritable output, a spec the output refuses, work no node can schedule."""


try:  # one type for both layers: `except egomono4d.io.SpecChangedError` catches the runtime's too
    from egomono4d.io import SpecChangedError as _IoSpecChanged
except ImportError:  # pragma: no cover
    _IoSpecChanged = RuntimeError


class SpecChangedError(JobError, _IoSpecChanged):
    """The output root holds results of a different spec (hash); refusing to mix."""


class UnschedulableError(JobError):
    """Some stage's resource demand cannot be met by any node of the cluster (named in the message)."""
