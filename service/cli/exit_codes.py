"""The exit codes of every `egomono4d` command (one table: docs/operations.md "Exit codes").

    0  OK                  every clip (every shard) of the job is ok; a command that is not a job did its work
    1  SHARDS_QUARANTINED  the job finished, but at least one shard was quarantined (`<output>/quarantine/`)
    2  CANNOT_RUN          the job could not run: bad spec, flags or inputs, an unwritable output, an output of
                           another spec, a plan the cluster cannot schedule, a missing extra — one line on stderr
    3  CLIPS_FAILED        the job finished, every shard committed, but clips failed (more than
                           `--allow-failed-clips` allows); stderr names how many and the top reasons

A quarantined shard outranks failed clips (1 before 3): the shard's clips were never tried.
"""

from __future__ import annotations

import collections
import warnings
from dataclasses import dataclass

OK = 0
SHARDS_QUARANTINED = 1
CANNOT_RUN = 2
CLIPS_FAILED = 3


@dataclass(frozen=True)
class FailedClipsAllowance:
    """How many failed clips a job may have and still exit 0: `fraction` of its clips (0 = none)."""

    fraction: float = 0.0

    @classmethod
    def parse(cls, text: str | None) -> FailedClipsAllowance:
        """`--allow-failed-clips` values: "5%", "0.05", "all" (any number), none given = "all"."""
        if text is None:
            return cls(0.0)
        t = str(text).strip().lower()
        if t in ("", "all"):
            return cls(1.0)
        try:
            value = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
        except ValueError:
            raise ValueError(f"--allow-failed-clips {text!r}: expected a fraction (0.05), a percentage (5%) or 'all'") \
                from None
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"--allow-failed-clips {text!r}: must be between 0 and 1 (0% and 100%)")
        return cls(value)

    def allows(self, failed: int, total: int) -> bool:
        return failed == 0 or (total > 0 and failed <= self.fraction * total + 1e-9)


def job_exit_code(clips_ok: int, clips_failed: int, shards_quarantined: int,
                  allowance: FailedClipsAllowance | None = None) -> int:
    """The exit code of a job that finished (see the module docstring)."""
    if shards_quarantined:
        return SHARDS_QUARANTINED
    if not (allowance or FailedClipsAllowance()).allows(clips_failed, clips_ok + clips_failed):
        return CLIPS_FAILED
    return OK


def without_key(key: str, reason: str) -> str:
    """A clip's failure reason without its leading `"<key>: "` (so clips failing alike group together)."""
    reason = reason or ""
    return reason[len(key) + 2:] if key and reason.startswith(f"{key}: ") else reason


def top_reasons(reasons: list[str], n: int = 3) -> list[tuple[str, int]]:
    """The `n` most common failure reasons, [(reason, count)], most common first (ties: first seen)."""
    return collections.Counter(r or "(no reason recorded)" for r in reasons).most_common(n)


def failed_clip_reasons(output: str) -> list[str]:
    """The recorded reason of every failed clip of an output (the `clips` table's `error`); [] if unreadable."""
    try:
        from egomono4d.io import open_output  # torch / pyarrow (seconds): only once a job has run

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = open_output(output)
            table = reader.dataset("clips").to_table(columns=["clip_key", "status", "error"])
    except Exception:
        return []
    return [without_key(k, e) for k, s, e in zip(table["clip_key"].to_pylist(), table["status"].to_pylist(),
                                                 table["error"].to_pylist()) if s != "ok"]


def output_clip_counts(output: str) -> tuple[int, int] | None:
    """(ok, failed) clips of every committed shard of an output (a rerun skips committed shards but its exit
    code still says whether every clip of the output is ok); None when the output cannot be read."""
    try:
        from egomono4d.io import open_output  # torch / pyarrow (seconds): only once a job has run

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = open_output(output)
            return len(reader.keys()), len(reader.failed_keys())
    except Exception:
        return None
