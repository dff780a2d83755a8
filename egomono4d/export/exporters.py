"""Clip-level exporters: one typed config per format, a registry and `get_exporter(cfg)`.

Each exporter writes one `ClipResult` under `directory` and returns the paths written.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from egomono4d.export.colmap import write_colmap_text
from egomono4d.export.colors import clip_colors
from egomono4d.export.depth_png import write_depth_png
from egomono4d.export.general_flow import GeneralFlowExportConfig, export_general_flow
from egomono4d.export.ply import write_ply
from egomono4d.export.tum import write_tum
from egomono4d.io.clip_result import ClipResult


class NearEmptyExportWarning(UserWarning):
    """An export wrote (almost) nothing of what its format is for: e.g. a COLMAP model with a handful of
    3D points from many tracks. `egomono4d export` prints it as a `warning:` line."""


NEAR_EMPTY_POINTS = 8  # fewer points than this (COLMAP, PLY) is near-empty
NEAR_EMPTY_FRACTION = 0.05  # COLMAP: or fewer than this share of the clip's tracks


@dataclass
class ColmapExportConfig:
    """COLMAP text model; 3D points from the static 3D tracks.

    static_tolerance: a track is static when every visible position lies within this fraction
    of the clip's median depth of its mean position (tracks of moving hands/objects are dropped).
    min_observations: views a point needs to be kept (≥ 2 for bundle adjustment).
    """

    name: Literal["colmap"] = "colmap"
    static_tolerance: float = 0.01
    min_observations: int = 2
    write_images: bool = True


@dataclass
class PlyExportConfig:
    """Per-frame and merged PLY point clouds.

    points: which pixels — all, static only or dynamic only (needs the dynamic mask).
    stride: keep every stride-th pixel in x and y; min_confidence: drop pixels below it.
    """

    name: Literal["ply"] = "ply"
    points: Literal["all", "static", "dynamic"] = "all"
    per_frame: bool = True
    merged: bool = True
    stride: int = 1
    merged_stride: int = 2
    min_confidence: float = 0.0


@dataclass
class TumExportConfig:
    """TUM trajectory `t x y z qx qy qz qw` (camera-to-world)."""

    name: Literal["tum"] = "tum"


@dataclass
class DepthPngExportConfig:
    """16-bit depth PNGs, `units_per_metre` per metre (1000 = millimetres), 0 = no depth.

    mask_flying: write 0 at flying pixels.
    """

    name: Literal["depth-png"] = "depth-png"
    units_per_metre: float = 1000.0
    mask_flying: bool = False


ExportConfig = (
    ColmapExportConfig | PlyExportConfig | TumExportConfig | DepthPngExportConfig | GeneralFlowExportConfig
)
Exporter = Callable[[ClipResult, Path], list[Path]]


def export_tum(cfg: TumExportConfig, clip: ClipResult, directory: Path) -> list[Path]:
    name = _safe(clip.key, Path(directory))
    return [write_tum(Path(directory) / f"{name}.tum.txt", clip.times(), clip.extrinsics)]


def export_depth_png(cfg: DepthPngExportConfig, clip: ClipResult, directory: Path) -> list[Path]:
    folder = Path(directory) / _safe(clip.key, Path(directory)) / "depth"
    written = []
    for index, depth in enumerate(clip.depths):
        if cfg.mask_flying and clip.flying is not None:
            depth = np.where(clip.flying[index], 0.0, depth)
        written.append(write_depth_png(folder / f"{index:05d}.png", depth, cfg.units_per_metre))
    meta = folder / "depth.json"
    meta.write_text(
        json.dumps({"units_per_metre": cfg.units_per_metre, "zero_means": "no depth", "metric": clip.metric,
                    "depth": "z-depth", "frames": clip.num_frames}, indent=2)
    )
    return [*written, meta]


def ply_selection(cfg: PlyExportConfig, clip: ClipResult) -> np.ndarray:
    """(T, H, W) bool: the pixels a PLY export keeps."""
    keep = clip.valid_mask()
    if cfg.points != "all":
        if clip.dynamic is None:
            raise ValueError(f"clip {clip.key!r}: --points {cfg.points} needs the dynamic mask, which the output lacks")
        keep &= clip.dynamic if cfg.points == "dynamic" else ~clip.dynamic
    if cfg.min_confidence > 0 and clip.confidence is not None:
        keep &= clip.confidence >= cfg.min_confidence
    return keep


def export_ply(cfg: PlyExportConfig, clip: ClipResult, directory: Path) -> list[Path]:
    if cfg.stride < 1 or cfg.merged_stride < 1:
        raise ValueError(f"ply export: stride and merged_stride must be ≥ 1, got {cfg.stride}, {cfg.merged_stride}")
    points, keep, colors = clip.world_point_cloud(), ply_selection(cfg, clip), clip_colors(clip)
    folder = Path(directory) / _safe(clip.key, Path(directory)) / "ply"
    written: list[Path] = []
    merged_parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for index in range(clip.num_frames):
        for stride, per_frame in ((cfg.stride, True), (cfg.merged_stride, False)):
            if (per_frame and not cfg.per_frame) or (not per_frame and not cfg.merged):
                continue
            sel = np.zeros_like(keep[index])
            sel[::stride, ::stride] = keep[index, ::stride, ::stride]
            part = (points[index][sel], colors[index][sel], np.full(int(sel.sum()), index, np.float32))
            if per_frame:
                written.append(write_ply(folder / f"frame_{index:05d}.ply", part[0], part[1]))
            else:
                merged_parts.append(part)
    kept = int(keep[:, :: cfg.stride, :: cfg.stride].sum())
    if kept < NEAR_EMPTY_POINTS:
        warnings.warn(NearEmptyExportWarning(
            f"clip {clip.key!r}: the PLY export keeps {kept} point(s) of {keep.size} pixels "
            f"(--points {cfg.points}, --min-confidence {cfg.min_confidence:g}, valid depth only)"
        ), stacklevel=2)
    if cfg.merged:
        pts, cols, frame = (np.concatenate([p[k] for p in merged_parts]) for k in range(3))
        written.append(write_ply(folder / f"merged_{cfg.points}.ply", pts, cols, {"frame": frame}))
    return written


def colmap_points(
    cfg: ColmapExportConfig, clip: ClipResult
) -> tuple[np.ndarray, np.ndarray, list[list[tuple[int, np.ndarray]]]]:
    """Static tracks → ((P, 3) world points, (P, 3) colours, per point [(frame, xy pixels)]), from the tracks'
    span positions only."""
    if clip.tracks is None:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), []
    spans, n_tracks = clip.tracks.spans, clip.tracks.num_tracks
    frame, track = spans.frames(), spans.tracks()
    world = clip.tracks.span_xyz_world.astype(np.float64)
    xy, z = clip.span_pixels()
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < clip.width) & (xy[:, 1] >= 0) & (xy[:, 1] < clip.height)
    seen = clip.tracks.span_visible & inside & (z > 0) & np.isfinite(world).all(-1)
    count = np.bincount(track[seen], minlength=n_tracks)
    total = np.stack([np.bincount(track[seen], weights=world[seen, c], minlength=n_tracks) for c in range(3)], -1)
    mean = total / np.maximum(count, 1)[:, None]
    spread = np.zeros(n_tracks)
    np.maximum.at(spread, track[seen], np.linalg.norm(world[seen] - mean[track[seen]], axis=-1))
    scale = float(np.median(clip.depths[clip.valid_mask()])) if clip.valid_mask().any() else 1.0
    keep = (count >= cfg.min_observations) & (spread <= cfg.static_tolerance * scale)
    colors = clip_colors(clip)
    offsets = spans.offsets
    points, cols, observations = [], [], []
    for n in np.flatnonzero(keep):
        rows = offsets[n] + np.flatnonzero(seen[offsets[n] : offsets[n + 1]])  # in frame order
        observations.append([(int(frame[r]), xy[r]) for r in rows])
        f0 = int(frame[rows[0]])
        col, row = (int(v) for v in np.clip(np.floor(xy[rows[0]]), 0, [clip.width - 1, clip.height - 1]))
        cols.append(colors[f0, row, col])
        points.append(mean[n])
    return np.asarray(points).reshape(-1, 3), np.asarray(cols, np.uint8).reshape(-1, 3), observations


def export_colmap(cfg: ColmapExportConfig, clip: ClipResult, directory: Path) -> list[Path]:
    import cv2

    folder = Path(directory) / _safe(clip.key, Path(directory)) / "colmap"
    names = [f"{index:05d}.png" for index in range(clip.num_frames)]
    points, colors, observations = colmap_points(cfg, clip)
    tracks = 0 if clip.tracks is None else clip.tracks.num_tracks
    if len(points) < max(NEAR_EMPTY_POINTS, NEAR_EMPTY_FRACTION * tracks):
        warnings.warn(NearEmptyExportWarning(
            f"clip {clip.key!r}: the COLMAP model has {len(points)} 3D point(s) from {tracks} track(s) "
            f"(a track becomes a point when it is static within static_tolerance={cfg.static_tolerance:g} of the "
            f"median depth and seen in >= {cfg.min_observations} frames); cameras and images are written"
        ), stacklevel=2)
    written = write_colmap_text(
        folder / "sparse" / "0", clip.intrinsics, clip.extrinsics, clip.width, clip.height, names,
        points, colors, observations,
    )  # fmt: skip
    if cfg.write_images and clip.frames is not None:
        (folder / "images").mkdir(parents=True, exist_ok=True)
        for name, frame in zip(names, clip.frames):
            path = folder / "images" / name
            cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            written.append(path)
    return written


_REGISTRY: dict[str, tuple[type, Callable]] = {
    "colmap": (ColmapExportConfig, export_colmap),
    "ply": (PlyExportConfig, export_ply),
    "tum": (TumExportConfig, export_tum),
    "depth-png": (DepthPngExportConfig, export_depth_png),
    "general-flow": (GeneralFlowExportConfig, export_general_flow),
}
FORMATS = tuple(_REGISTRY)


def make_export_config(name: str, **options) -> ExportConfig:
    """The config of format `name` with `options` (unknown format or option → ValueError)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown export format {name!r}; choose one of {', '.join(FORMATS)}")
    try:
        return _REGISTRY[name][0](**options)
    except TypeError as error:
        raise ValueError(f"export format {name!r}: {error}") from None


def get_exporter(cfg: ExportConfig) -> Exporter:
    """The exporter for `cfg`: a callable `(clip, directory) -> written paths`."""
    function = _REGISTRY[cfg.name][1]
    return lambda clip, directory: function(cfg, clip, Path(directory))


INDEX_FILE = "export_index.json"
_MAX_NAME = 200  # bytes; file systems allow 255 per path component


def folder_name(key: str) -> str:
    """A clip key as a file-system-safe name, distinct for distinct keys (escaped, never folded).

    ASCII letters, digits, `-`, `_` and `.` stay; every other byte of the UTF-8 key (`/`, `%`,
    spaces, `~` ...) becomes `%XX` (URL percent-encoding), so `a/b` → `a%2Fb` and `a_b` → `a_b`;
    a leading `.` becomes `%2E`, so `.` / `..` never name this folder or its parent. Percent-escaping is injective; a name longer than 200 bytes is
    cut and suffixed with `~` + 16 hex digits of the key's SHA-256 (`~` never appears in an
    escaped name; the empty key is `~empty`). Each folder's key is recorded in `export_index.json`.
    """
    import hashlib
    from urllib.parse import quote

    name = quote(key, safe="").replace("~", "%7E")
    if name.startswith("."):
        name = "%2E" + name[1:]  # `.` and `..` must not name this folder or its parent
    if not name:
        return "~empty"  # `~` never appears in an escaped key
    if len(name) > _MAX_NAME:
        cut = name[: _MAX_NAME - 17]
        if "%" in cut[-2:]:  # do not end inside an escape
            cut = cut[: cut.rindex("%")]
        name = cut + "~" + hashlib.sha256(key.encode()).hexdigest()[:16]
    return name


def record_folder(directory: Path, key: str) -> str:
    """`folder_name(key)`, recorded as `{name: key}` in `<directory>/export_index.json`."""
    name = folder_name(key)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    index_path = directory / INDEX_FILE
    index = json.loads(index_path.read_text()) if index_path.is_file() else {}
    if index.get(name, key) != key:
        raise ValueError(f"export folder {name!r} already holds clip {index[name]!r}, not {key!r}")
    if index.get(name) != key:
        index[name] = key
        tmp = index_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(index, indent=1, sort_keys=True, ensure_ascii=False))
        tmp.replace(index_path)
    return name


def _safe(key: str, directory: Path | None = None) -> str:
    return folder_name(key) if directory is None else record_folder(directory, key)
