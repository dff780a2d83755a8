"""The output format: per-shard Parquet tables `frames`, `tracks3d`, `clips` (docs/formats.md).

Layout of an output root:
    <root>/job.json                     the spec (JSON) and its hash; a changed spec refuses to mix in
    <root>/frames/<shard>.parquet       one row per frame
    <root>/tracks3d/<shard>.parquet     one row per 3D track
    <root>/clips/<shard>.parquet        one row per clip (ok or failed, with the reason)
    <root>/manifests/<shard>.json       written LAST: the shard is committed iff this exists
    <root>/quarantine/<shard>.json      shards that failed N times (error + traceback)
    <root>/summary.json                 the last run's summary

Conventions: depth is z-depth (metres when `depth_units == "metric"`, else up to one scale
per clip); intrinsics are **pixel** intrinsics of the output resolution; extrinsics are
camera-to-world 4×4; world points and 3D tracks are in the clip's world frame (frame 0's
camera = identity unless ground-truth-placed). Arrays are row-major little-endian.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from egomono4d.correspondence.spans import TrackSpans
from egomono4d.correspondence.tracks3d import Tracks3D  # the one 3D-track type (re-exported here)
from egomono4d.io.annotation import ANNOTATION_COLUMNS, Annotation, annotation_row
from egomono4d.io.clip_result import ClipResult  # the stored clip (re-exported here)

_ARROW_TYPES = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64(), "list<string>": pa.list_(pa.string()),
                "list<int64>": pa.list_(pa.int64())}

# 1.1: clips.dynamic_source; 1.2: clips.fit_json, clips.refine_json; 1.3: tracks3d.start_frame;
# 1.4: clips annotation columns (egomono4d.io.annotation.ANNOTATION_COLUMNS: video_id, narration, verb, noun, ...);
# 1.5: tracks3d rows hold each track's span only (start_frame + length frames; xyz lists of length*3) — older
# outputs (dense lists of num_frames*3) still read (`decode_tracks`)
SCHEMA_VERSION = "1.5"
TABLES = ("frames", "tracks3d", "clips")
MANIFEST_DIR = "manifests"
QUARANTINE_DIR = "quarantine"
JOB_FILE = "job.json"
SUMMARY_FILE = "summary.json"

CONVENTIONS = {
    "depth": "z-depth along the optical axis, float16 bytes (H*W, row-major); units in depth_units",
    "confidence": "uint8 bytes (H*W), confidence = value / 255, in [0, 1]",
    "intrinsics": "pixel intrinsics [[fx,0,cx],[0,fy,cy],[0,0,1]] row-major, pixel centres at i+0.5",
    "extrinsics": "camera-to-world 4x4 row-major, OpenCV camera (x right, y down, z forward)",
    "masks": "numpy.packbits (big bit order) of the (H, W) bool mask, row-major",
    "points": "float16 bytes (H*W*3) world-frame xyz, row-major; null when not requested",
    "tracks": "each track over its span only: frames start_frame .. start_frame+length-1; xyz_world / xyz_camera0 "
              "float32 lists of length*3 (frame-major, NaN where not visible), visible bool list of length",
}

FRAMES_SCHEMA = pa.schema(
    [
        ("clip_key", pa.string()),
        ("frame_index", pa.int32()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("depth", pa.binary()),
        ("confidence", pa.binary()),
        ("intrinsics", pa.list_(pa.float64(), 9)),
        ("extrinsics", pa.list_(pa.float64(), 16)),
        ("flying_mask", pa.binary()),
        ("dynamic_mask", pa.binary()),
        ("points", pa.binary()),
    ]
)

TRACKS_SCHEMA = pa.schema(
    [
        ("clip_key", pa.string()),
        ("track_index", pa.int32()),
        ("query_x", pa.float32()),
        ("query_y", pa.float32()),
        ("query_frame", pa.int32()),
        ("start_frame", pa.int32()),  # first frame where the track is visible (tracks seeded later start later)
        ("num_frames", pa.int32()),  # frames of the clip (T)
        ("length", pa.int32()),  # schema >= 1.5: frames of the track's span (the lists hold them only); null before
        ("xyz_world", pa.list_(pa.float32())),
        ("xyz_camera0", pa.list_(pa.float32())),
        ("visible", pa.list_(pa.bool_())),
        ("confidence", pa.float32()),
    ]
)

CLIPS_SCHEMA = pa.schema(
    [
        ("clip_key", pa.string()),
        ("shard", pa.string()),
        ("status", pa.string()),  # "ok" | "failed"
        ("error", pa.string()),
        ("num_frames", pa.int32()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("fps", pa.float64()),
        ("source_video", pa.string()),
        ("start_frame", pa.int64()),
        ("depth_source", pa.string()),  # "model" | "provided"
        ("depth_units", pa.string()),  # "metric" | "up_to_scale"
        ("intrinsics_source", pa.string()),  # "predicted" | "supplied"
        # how the frames' dynamic_mask was made: "flow_residual" | "supplied>flow_residual" |
        # "supplied" | "none" (no flow and no supplied masks: dynamic_mask is null)
        ("dynamic_source", pa.string()),
        ("window_start", pa.list_(pa.int32())),
        ("window_stop", pa.list_(pa.int32())),
        ("window_sim3", pa.list_(pa.list_(pa.float64(), 16))),
        ("window_residual", pa.list_(pa.float64())),
        ("window_drift", pa.list_(pa.bool_())),
        ("model", pa.string()),
        ("checkpoint_hash", pa.string()),
        ("spec_hash", pa.string()),
        ("timings_json", pa.string()),
        # schema >= 1.2, null unless used: depth.source == "fit" residuals (egomono4d.fitting), refinement report
        ("fit_json", pa.string()),
        ("refine_json", pa.string()),
        # schema >= 1.4, null for clips without a dataset annotation (`shards make --dataset`, docs/datasets.md)
        *((name, _ARROW_TYPES[kind]) for name, kind in ANNOTATION_COLUMNS),
    ]
)

SCHEMAS = {"frames": FRAMES_SCHEMA, "tracks3d": TRACKS_SCHEMA, "clips": CLIPS_SCHEMA}


def file_metadata(table: str, *, spec_hash: str, depth_units: str, extra: dict | None = None) -> dict[bytes, bytes]:
    """Parquet key-value metadata for one of our files (schema version, units, conventions)."""
    meta = {
        "egomono4d.schema_version": SCHEMA_VERSION,
        "egomono4d.table": table,
        "egomono4d.spec_hash": spec_hash,
        "egomono4d.depth_units": depth_units,
        "egomono4d.conventions": json.dumps(CONVENTIONS, sort_keys=True),
    }
    meta.update(extra or {})
    return {k.encode(): str(v).encode() for k, v in meta.items()}


def _pack_mask(mask: np.ndarray) -> bytes:
    return np.packbits(np.asarray(mask, dtype=bool).reshape(-1)).tobytes()


def _frame_bytes(values: np.ndarray) -> pa.Array:
    """A `binary` column of one row per frame of `values` (T, ...): each row the frame's bytes, row-major, as
    `values[t].tobytes()` — but over the array's own buffer (no per-frame bytes objects, no copy of the clip)."""
    values = np.ascontiguousarray(values)
    rows = values.shape[0]
    data = values.reshape(-1).view(np.uint8)
    size = data.size // rows if rows else 0
    if data.size >= 2**31:  # int32 offsets: one clip's column beyond 2 GiB goes frame by frame
        return pa.array([values[t].tobytes() for t in range(rows)], pa.binary())
    offsets = np.arange(0, (rows + 1) * size, size, dtype=np.int32) if rows else np.zeros(1, np.int32)
    return pa.Array.from_buffers(pa.binary(), rows, [None, pa.py_buffer(offsets), pa.py_buffer(data)])


def _unpack_mask(data: bytes, height: int, width: int) -> np.ndarray:
    bits = np.unpackbits(np.frombuffer(data, np.uint8), count=height * width)
    return bits.astype(bool).reshape(height, width)


def frames_batch(result: ClipResult, *, include_points: bool = False) -> pa.RecordBatch:
    """The `frames` rows of one clip. Raises `ClipValidationError` (naming the clip) when a depth or
    point value lies beyond float16 range (storing it would silently give inf)."""
    from egomono4d.io.validate import check_float16_range

    missing = [name for name in ("confidence", "flying") if getattr(result, name) is None]
    if missing:
        raise ValueError(f"clip {result.key!r}: the frames table needs {' and '.join(missing)}, the clip has none")
    T, H, W = result.depths.shape
    depth32 = np.asarray(result.depths, dtype=np.float32)
    check_float16_range("depth", result.key, depth32)
    depth16 = depth32.astype("<f2")
    conf8 = np.clip(np.round(np.asarray(result.confidence, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
    points = None
    if include_points and result.world_points is not None:
        points32 = np.asarray(result.world_points, dtype=np.float32)
        check_float16_range("world point", result.key, points32)
        points = points32.astype("<f2")
    cols = {
        "clip_key": [result.key] * T,
        "frame_index": list(range(T)),
        "height": [H] * T,
        "width": [W] * T,
        "depth": _frame_bytes(depth16),
        "confidence": _frame_bytes(conf8),
        "intrinsics": [np.asarray(result.intrinsics[t], np.float64).reshape(9).tolist() for t in range(T)],
        "extrinsics": [np.asarray(result.extrinsics[t], np.float64).reshape(16).tolist() for t in range(T)],
        "flying_mask": [_pack_mask(result.flying[t]) for t in range(T)],
        "dynamic_mask": [None if result.dynamic is None else _pack_mask(result.dynamic[t]) for t in range(T)],
        "points": pa.nulls(T, pa.binary()) if points is None else _frame_bytes(points),
    }
    return pa.RecordBatch.from_pydict(cols, schema=FRAMES_SCHEMA)


def tracks_batch(result: ClipResult) -> pa.RecordBatch:
    """The `tracks3d` rows of one clip (empty when it has no tracks): each track over its span only."""
    tr = result.tracks
    if tr is None or tr.num_tracks == 0:
        return pa.RecordBatch.from_pylist([], schema=TRACKS_SCHEMA)
    N, spans = tr.num_tracks, tr.spans
    offsets = pa.array(spans.offsets.astype(np.int32))
    triples = pa.array(spans.offsets.astype(np.int32) * 3)

    def xyz(values: np.ndarray) -> pa.ListArray:
        return pa.ListArray.from_arrays(triples, pa.array(np.asarray(values, np.float32).reshape(-1)))

    cols = {
        "clip_key": pa.array([result.key] * N, pa.string()),
        "track_index": pa.array(np.arange(N, dtype=np.int32)),
        "query_x": pa.array(np.asarray(tr.query_points[:, 0], np.float32)),
        "query_y": pa.array(np.asarray(tr.query_points[:, 1], np.float32)),
        "query_frame": pa.array(np.asarray(tr.query_frame, np.int32)),
        "start_frame": pa.array(spans.start.astype(np.int32)),
        "num_frames": pa.array(np.full(N, tr.num_frames, np.int32)),
        "length": pa.array(spans.length.astype(np.int32)),
        "xyz_world": xyz(tr.span_xyz_world),
        "xyz_camera0": xyz(tr.span_xyz_camera0),
        "visible": pa.ListArray.from_arrays(offsets, pa.array(np.asarray(tr.span_visible, bool))),
        "confidence": pa.array(np.asarray(tr.confidence, np.float32).reshape(N)),
    }
    return pa.RecordBatch.from_arrays([cols[name] for name in TRACKS_SCHEMA.names], schema=TRACKS_SCHEMA)


def clip_row(key: str, shard: str, status: str, *, annotation: Annotation | None = None, **fields) -> dict:
    """One `clips` row as a dict with every column (missing ones null); `annotation` (the clip's
    `ClipMetadata.annotation`) fills the annotation columns."""
    row = dict.fromkeys(CLIPS_SCHEMA.names)
    row.update(clip_key=key, shard=shard, status=status)
    if annotation is not None:
        row.update(annotation_row(annotation))
    unknown = set(fields) - set(CLIPS_SCHEMA.names)
    if unknown:
        raise KeyError(f"clip_row: unknown clips columns {sorted(unknown)}")
    row.update(fields)
    return row


def clips_batch(rows: list[dict]) -> pa.RecordBatch:
    return pa.RecordBatch.from_pylist(rows, schema=CLIPS_SCHEMA)


def decode_frames(table: pa.Table) -> dict[str, np.ndarray]:
    """`frames` rows of ONE clip (any order) -> arrays sorted by frame index."""
    d = table.sort_by("frame_index").to_pydict()
    T = len(d["frame_index"])
    if T == 0:
        raise KeyError("decode_frames: no rows")
    H, W = d["height"][0], d["width"][0]
    out = {
        "frame_index": np.asarray(d["frame_index"], np.int64),
        "depths": np.stack([np.frombuffer(b, "<f2").reshape(H, W) for b in d["depth"]]).astype(np.float32),
        "confidence": np.stack([np.frombuffer(b, np.uint8).reshape(H, W) for b in d["confidence"]]).astype(np.float32)
        / 255.0,
        "intrinsics": np.asarray(d["intrinsics"], np.float64).reshape(T, 3, 3),
        "extrinsics": np.asarray(d["extrinsics"], np.float64).reshape(T, 4, 4),
        "flying": np.stack([_unpack_mask(b, H, W) for b in d["flying_mask"]]),
    }
    if all(b is not None for b in d["dynamic_mask"]):
        out["dynamic"] = np.stack([_unpack_mask(b, H, W) for b in d["dynamic_mask"]])
    if all(b is not None for b in d["points"]):
        out["world_points"] = np.stack([np.frombuffer(b, "<f2").reshape(H, W, 3) for b in d["points"]]).astype(
            np.float32
        )
    return out


def _flat(table: pa.Table, column: str, dtype) -> np.ndarray:
    """The values of a list column, all rows one after the other."""
    return np.asarray(table.column(column).combine_chunks().flatten().to_numpy(zero_copy_only=False), dtype)


def decode_tracks(table: pa.Table) -> Tracks3D | None:
    """`tracks3d` rows of ONE clip -> `Tracks3D` (None when there are no rows). Reads both layouts: spans
    (schema >= 1.5, a `length` column) and the dense lists of `num_frames` positions per track (<= 1.4)."""
    if table.num_rows == 0:
        return None
    table = table.sort_by("track_index")
    N = table.num_rows
    T = int(table.column("num_frames")[0].as_py())
    query_points = np.stack([table.column("query_x").to_numpy(), table.column("query_y").to_numpy()], -1)
    query_frame = np.asarray(table.column("query_frame").to_numpy(), np.int64)
    confidence = np.asarray(table.column("confidence").to_numpy(), np.float32)
    spans_stored = "length" in table.column_names and table.column("length").null_count == 0
    if not spans_stored:  # schema <= 1.4: every track holds T positions (NaN where unseen)
        world = _flat(table, "xyz_world", np.float32).reshape(N, T, 3).transpose(1, 0, 2)
        cam0 = _flat(table, "xyz_camera0", np.float32).reshape(N, T, 3).transpose(1, 0, 2)
        visible = _flat(table, "visible", bool).reshape(N, T).T
        return Tracks3D.from_dense(query_points, query_frame, world, cam0, visible, confidence)
    spans = TrackSpans(T, np.asarray(table.column("start_frame").to_numpy(), np.int64),
                       np.asarray(table.column("length").to_numpy(), np.int64))
    return Tracks3D(
        query_points=query_points.astype(np.float32), query_frame=query_frame, spans=spans,
        span_xyz_world=_flat(table, "xyz_world", np.float32).reshape(-1, 3),
        span_xyz_camera0=_flat(table, "xyz_camera0", np.float32).reshape(-1, 3),
        span_visible=_flat(table, "visible", bool), confidence=confidence,
    )
