"""The one error of a bad job spec (every spec module raises it; `jobs.spec.SpecError` is this class)."""

from __future__ import annotations


class SpecError(ValueError):
    """A job spec is invalid; the message lists `field: value: problem` lines."""
