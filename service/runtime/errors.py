"""Job-level errors: the job cannot run at all (exit code 2, one line), as opposed to a quarantined shard;
and the one-line description of any exception a stage, task or actor raised (`describe_exception`)."""

from __future__ import annotations

import re
import traceback

from egomono4d.commit.sink import JobError, SpecChangedError  # the one definition of each, re-exported

__all__ = ["JobError", "SpecChangedError", "UnschedulableError", "describe_exception", "root_cause"]


class UnschedulableError(JobError):
    """Some stage's resource demand cannot be met by any node of the cluster (named in the message)."""


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def root_cause(exc: BaseException) -> BaseException:
    """The exception a Ray error wraps (`RayTaskError.cause`), else `exc`."""
    seen = 0
    while seen < 8:
        cause = getattr(exc, "cause", None)
        if not isinstance(cause, BaseException) or cause is exc:
            return exc
        exc, seen = cause, seen + 1
    return exc


def describe_exception(exc: BaseException) -> dict:
    """{"error": "Type: message" (one line, no ANSI codes, no doubled "Type: Type:" prefix), "traceback"}."""
    cause = root_cause(exc)
    name = type(cause).__name__
    if name.startswith("RayTaskError(") and name.endswith(")"):
        name = name[len("RayTaskError("):-1]
    lines = [ln.strip() for ln in _ANSI.sub("", str(cause)).splitlines() if ln.strip()]
    message = "; ".join(lines)
    while message.startswith(f"{name}: "):
        message = message[len(name) + 2:]
    tb = _ANSI.sub("", "".join(traceback.format_exception(exc)))
    return {"error": f"{name}: {message}" if message else name, "traceback": tb}
