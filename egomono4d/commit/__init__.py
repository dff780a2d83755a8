"""egomono4d.commit: the job commit protocol — how a job writes its output root, with no Ray in it.

    storage    atomic writes and fsyncs on any fsspec filesystem
    lease      the single-writer lease of an output root (heartbeat, stale-owner takeover)
    attempt    `ShardAttempt`: one shard's files staged, then published, the manifest last
    output_writer  `ShardOutputWriter`: a shard's Parquet tables through a `ShardAttempt`
    sink       `open_sink(url, ...)` -> `OutputSink`: spec-change policy, lease, job.json, sweep,
               manifest states, clip-key uniqueness, quarantine records, summary

The formats it writes and their readers are `egomono4d.io` (schemas, `open_output`, manifests).
Layout and guarantees per filesystem: docs/formats.md ("Output layout", "Commit protocol").
"""

from egomono4d.commit.attempt import ShardAttempt
from egomono4d.commit.lease import LeaseHeldError, LeaseLostError
from egomono4d.commit.output_writer import ShardOutputWriter
from egomono4d.commit.sink import (
    DuplicateClipError,
    JobError,
    ManifestState,
    OutputNotWritableError,
    OutputSink,
    ShardStatus,
    SpecChangedError,
    check_spec_owner,
    check_writable,
    open_sink,
)
from egomono4d.commit.storage import write_json_atomic

__all__ = [
    "DuplicateClipError",
    "JobError",
    "LeaseHeldError",
    "LeaseLostError",
    "ManifestState",
    "OutputNotWritableError",
    "OutputSink",
    "ShardAttempt",
    "ShardOutputWriter",
    "ShardStatus",
    "SpecChangedError",
    "check_spec_owner",
    "check_writable",
    "open_sink",
    "write_json_atomic",
]
