"""egomono4d.io: the clip-shard sample codec + validation, and the Parquet output format.

Input (webdataset tar shards, one clip per sample): `Clip`, `ClipShardWriter`,
`write_clip_sample`, `read_shard` / `iter_shard` (-> `Clip` | `ClipFailure`),
`ShardFormatError` for files that are not (complete) tars.
Output (per-shard Parquet `frames`, `tracks3d`, `clips`): `ShardOutputWriter`,
`open_output(url)`. See docs/formats.md.
"""

from egomono4d.io.clip import Clip, ClipFailure, ClipLimits, ClipMetadata, ClipValidationError, GroundTruth
from egomono4d.io.output_reader import OutputReader, open_output
from egomono4d.io.output_writer import ShardOutputWriter, read_manifest, write_json_atomic
from egomono4d.io.outputs import SCHEMA_VERSION, ClipResult, Tracks3D, clip_row
from egomono4d.io.shard_codec import (
    ClipShardWriter,
    ShardFormatError,
    decode_clip,
    iter_shard,
    read_shard,
    write_clip_sample,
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
    "GroundTruth",
    "OutputReader",
    "ShardFormatError",
    "ShardOutputWriter",
    "Tracks3D",
    "clip_row",
    "decode_clip",
    "iter_shard",
    "open_output",
    "read_manifest",
    "read_shard",
    "write_clip_sample",
    "write_json_atomic",
]
