"""egomono4d.io: the clip-shard sample codec + validation, and the Parquet output format.

Input (webdataset tar shards, one clip per sample): `Clip`, `ClipShardWriter`,
`write_clip_sample`, `read_shard` / `iter_shard` (-> `Clip` | `ClipFailure`),
`ShardFormatError` for files that are not (complete) tars.
Output (per-shard Parquet `frames`, `tracks3d`, `clips`): `open_sink(url, ...)` -> `OutputSink`
(lease, job.json, manifests, quarantine, `shard_writer(...)` -> `ShardOutputWriter`), `open_output(url)`.
Identity: `canonical_url`, `shard_id`, `shard_fingerprint`, `file_sha256`. One failure type:
`ClipFailure`. See docs/formats.md.
"""

from egomono4d.io.clip import Clip, ClipLimits, ClipMetadata, GroundTruth
from egomono4d.io.failures import ClipFailure, ClipValidationError, clean_reason, describe_error
from egomono4d.io.identity import canonical_url, dedupe_shard_urls, file_sha256, shard_fingerprint, shard_id
from egomono4d.io.lease import LeaseHeldError, LeaseLostError
from egomono4d.io.output_reader import OutputReader, open_output
from egomono4d.io.output_writer import ShardOutputWriter, read_manifest, write_json_atomic
from egomono4d.io.outputs import SCHEMA_VERSION, ClipResult, Tracks3D, clip_row
from egomono4d.io.shard_codec import (
    ClipShardWriter,
    SampleRef,
    ShardFormatError,
    decode_clip,
    iter_shard,
    list_shard,
    load_sample,
    read_shard,
    write_clip_sample,
)
from egomono4d.io.sink import (
    DuplicateClipError,
    ManifestState,
    OutputNotWritableError,
    OutputSink,
    ShardStatus,
    SpecChangedError,
    check_writable,
    open_sink,
)

__all__ = [
    "SCHEMA_VERSION",
    "Clip",
    "ClipFailure",
    "ClipLimits",
    "ClipMetadata",
    "ClipResult",
    "ClipShardWriter",
    "ClipValidationError",
    "DuplicateClipError",
    "GroundTruth",
    "LeaseHeldError",
    "LeaseLostError",
    "ManifestState",
    "OutputNotWritableError",
    "OutputReader",
    "OutputSink",
    "SampleRef",
    "ShardFormatError",
    "ShardOutputWriter",
    "ShardStatus",
    "SpecChangedError",
    "Tracks3D",
    "canonical_url",
    "check_writable",
    "clean_reason",
    "clip_row",
    "decode_clip",
    "dedupe_shard_urls",
    "describe_error",
    "file_sha256",
    "iter_shard",
    "list_shard",
    "load_sample",
    "open_output",
    "open_sink",
    "read_manifest",
    "read_shard",
    "shard_fingerprint",
    "shard_id",
    "write_clip_sample",
    "write_json_atomic",
]


def __getattr__(name: str):
    """`LabelDataset` (egomono4d.io.labels, a torch IterableDataset) is imported on first use."""
    if name == "LabelDataset":
        from egomono4d.io.labels import LabelDataset

        return LabelDataset
    raise AttributeError(f"module 'egomono4d.io' has no attribute {name!r}")
