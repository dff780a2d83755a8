"""`ClipResult`: THE stored form of a reconstructed clip — one type from the finish stage to the exporters.

`ClipReconstruction.to_numpy(key)` makes it (the finish stage adds tracks, dynamic masks and the `clips`
row), the writer takes it, `open_output(url).clip(key)` reads it back, and the exporters, the viewer and
the evaluation read it; `egomono4d.export.load_clip` attaches the RGB frames from the input shards.
Nothing is recomputed between those steps and there is no second reconstructed-clip type.

Conventions (docs/conventions.md): depth is z-depth (metres, or up to one scale per clip when the
output says so), intrinsics are **pixel** intrinsics of the output resolution with pixel centres at
`i + 0.5`, poses are **camera-to-world** 4×4, world points and 3D tracks are in the clip's world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from jaxtyping import Bool, Float, UInt8

from egomono4d.correspondence.tracks3d import Tracks3D


@dataclass(kw_only=True)
class ClipResult:
    """One reconstructed clip of T frames at H×W (the output resolution).

    key:          the clip's key
    depths:       (T, H, W) float32 z-depth (metres or up to scale, see `metric`)
    confidence:   (T, H, W) float32 in [0, 1] (None only for a clip built by hand for an exporter)
    intrinsics:   (T, 3, 3) float64 pixel intrinsics (a single (3, 3) is repeated over the frames)
    extrinsics:   (T, 4, 4) float64 camera-to-world
    flying:       (T, H, W) bool flying-pixel mask (True = unreliable depth edge) or None
    dynamic:      (T, H, W) bool dynamic-object mask or None
    world_points: (T, H, W, 3) float32 stored world points or None (`world_point_cloud()` unprojects then)
    tracks:       `Tracks3D` (world frame, each track over its span) or None; `tracks_3d` (T, N, 3) and
                  `tracks_visible` (T, N) are its dense views, made once on first use
    info:         the clip's `clips` row (fps, depth_units, annotation columns, ...); {} when built by hand
    frames:       (T, H, W, 3) uint8 RGB or None — not stored: attached from the input shards for colours
    tracks_2d:    (T, N, 2) pixel positions or None (projected from the 3D tracks when absent)
    timestamps:   (T,) seconds or None (frame index / fps when absent)
    extra:        what an exporter may use beside the stored columns: "hand_mask" (T, H, W) bool,
                  "annotation" (`egomono4d.io.Annotation`)
    """

    key: str
    depths: Float[np.ndarray, "frame height width"]
    intrinsics: Float[np.ndarray, "frame 3 3"]
    extrinsics: Float[np.ndarray, "frame 4 4"]
    confidence: Float[np.ndarray, "frame height width"] | None = None
    flying: Bool[np.ndarray, "frame height width"] | None = None
    dynamic: Bool[np.ndarray, "frame height width"] | None = None
    world_points: Float[np.ndarray, "frame height width 3"] | None = None
    tracks: Tracks3D | None = None
    info: dict[str, Any] = field(default_factory=dict)
    frames: UInt8[np.ndarray, "frame height width 3"] | None = None
    tracks_2d: Float[np.ndarray, "frame track 2"] | None = None
    timestamps: Float[np.ndarray, " frame"] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Check every shape once (naming the clip and the field), so that no writer meets a malformed array;
        bring each array to its stated dtype (no copy where it already has it)."""
        self.depths = np.asarray(self.depths, dtype=np.float32)
        if self.depths.ndim != 3:
            raise ValueError(f"clip {self.key!r}: depths must be (T, H, W), got shape {self.depths.shape}")
        t, h, w = self.depths.shape
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        if self.intrinsics.shape == (3, 3):
            self.intrinsics = np.broadcast_to(self.intrinsics, (t, 3, 3)).copy()
        self.extrinsics = np.asarray(self.extrinsics, dtype=np.float64)
        _expect(self.key, "intrinsics", self.intrinsics, (t, 3, 3))
        _expect(self.key, "extrinsics", self.extrinsics, (t, 4, 4))
        for name, shape, dtype in (
            ("confidence", (t, h, w), np.float32),
            ("flying", (t, h, w), np.bool_),
            ("dynamic", (t, h, w), np.bool_),
            ("world_points", (t, h, w, 3), np.float32),
            ("frames", (t, h, w, 3), np.uint8),
            ("timestamps", (t,), np.float64),
        ):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value).astype(dtype, copy=False)
                _expect(self.key, name, value, shape)
                setattr(self, name, value)
        if self.tracks is not None:
            if not isinstance(self.tracks, Tracks3D):
                raise ValueError(f"clip {self.key!r}: tracks must be a Tracks3D, got {type(self.tracks).__name__}")
            if self.tracks.num_frames != t:
                raise ValueError(f"clip {self.key!r}: tracks cover {self.tracks.num_frames} frames, the clip has {t}")
            if self.tracks_2d is not None:
                self.tracks_2d = np.asarray(self.tracks_2d, dtype=np.float64)
                _expect(self.key, "tracks_2d", self.tracks_2d, (t, self.tracks.num_tracks, 2))
        elif self.tracks_2d is not None:
            raise ValueError(f"clip {self.key!r}: tracks_2d given without 3D tracks")
        if not np.all(np.isfinite(self.extrinsics)):
            raise ValueError(f"clip {self.key!r}: extrinsics contain non-finite values")

    @property
    def num_frames(self) -> int:
        return int(self.depths.shape[0])

    @property
    def height(self) -> int:
        return int(self.depths.shape[1])

    @property
    def width(self) -> int:
        return int(self.depths.shape[2])

    @property
    def fps(self) -> float:
        """Frames per second of the clip (its `clips` row; 30 when unknown)."""
        return float(self.info.get("fps") or 30.0)

    @property
    def metric(self) -> bool:
        """True when depth is in metres (the `clips` row's depth_units; metric when unknown)."""
        return (self.info.get("depth_units") or "metric") == "metric"

    @cached_property
    def tracks_3d(self) -> np.ndarray | None:
        """(T, N, 3) float64 world-frame trajectories, NaN outside a track's span (dense view, made once)."""
        return None if self.tracks is None else self.tracks.xyz_world.astype(np.float64)

    @cached_property
    def tracks_visible(self) -> np.ndarray | None:
        """(T, N) bool (dense view, made once)."""
        return None if self.tracks is None else self.tracks.visible

    def times(self) -> np.ndarray:
        """(T,) seconds: the stored timestamps, else frame index / fps."""
        if self.timestamps is not None:
            return self.timestamps
        return np.arange(self.num_frames, dtype=np.float64) / self.fps

    def world_point_cloud(self) -> np.ndarray:
        """(T, H, W, 3) float32 world points: the stored ones, else the depth unprojected and moved by the pose."""
        if self.world_points is not None:
            return self.world_points
        return unproject_to_world(self.depths, self.intrinsics, self.extrinsics)

    def valid_mask(self) -> np.ndarray:
        """(T, H, W) bool: finite positive depth and not flying."""
        valid = np.isfinite(self.depths) & (self.depths > 0)
        if self.flying is not None:
            valid &= ~self.flying
        return valid

    def tracks_at(self, frames) -> tuple[np.ndarray, np.ndarray]:
        """((S, N, 3) float64 world positions, NaN outside a span; (S, N) bool visible) of the tracks at `frames`
        (S,), gathered from the spans (O(S · N), never the clip's T · N)."""
        rows = self.tracks.spans.rows_at(frames)
        inside = rows >= 0
        world = np.full((*rows.shape, 3), np.nan)
        world[inside] = self.tracks.span_xyz_world[rows[inside]]
        visible = np.zeros(rows.shape, bool)
        visible[inside] = self.tracks.span_visible[rows[inside]]
        return world, visible

    def span_pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """((P, 2) float64 pixel positions, (P,) z-depth) of every span position of the tracks in its frame's
        camera (the 2D tracks' positions when given)."""
        spans = self.tracks.spans
        frame = spans.frames()
        world_to_cam = np.linalg.inv(self.extrinsics)[frame]  # (P, 4, 4)
        cam = np.einsum("pij,pj->pi", world_to_cam[:, :3, :3], self.tracks.span_xyz_world.astype(np.float64))
        cam += world_to_cam[:, :3, 3]
        if self.tracks_2d is not None:
            return self.tracks_2d[frame, spans.tracks()], cam[:, 2]
        z = np.where(np.abs(cam[:, 2]) < 1e-12, 1e-12, cam[:, 2])
        uvw = np.einsum("pij,pj->pi", self.intrinsics[frame], cam / z[:, None])
        return uvw[:, :2], cam[:, 2]

    def projected_tracks_2d(self) -> np.ndarray | None:
        """(T, N, 2) pixel positions of the 3D tracks in each frame (the 2D tracks if given)."""
        if self.tracks_3d is None:
            return None
        if self.tracks_2d is not None:
            return self.tracks_2d
        world_to_cam = np.linalg.inv(self.extrinsics)  # (T, 4, 4)
        cam = np.einsum("tij,tnj->tni", world_to_cam[:, :3, :3], self.tracks_3d) + world_to_cam[:, None, :3, 3]
        z = np.where(np.abs(cam[..., 2]) < 1e-12, 1e-12, cam[..., 2])
        uvw = np.einsum("tij,tnj->tni", self.intrinsics, cam / z[..., None])
        return uvw[..., :2]


def unproject_to_world(depths: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """(T, H, W) z-depth, (T, 3, 3) pixel K, (T, 4, 4) camera-to-world → (T, H, W, 3) float32 world points.

    Uses `egomono4d.geometry.unproject` (pixel centres at i + 0.5) so exports match training. torch is imported
    here, by a caller that recomputes points, not by every reader and writer of stored clips.
    """
    import torch

    from egomono4d.geometry import transform_points, unproject

    depth_t = torch.from_numpy(np.ascontiguousarray(depths, dtype=np.float64))
    cam = unproject(depth_t, torch.from_numpy(np.ascontiguousarray(intrinsics)), normalized=False)
    t, h, w, _ = cam.shape
    world = transform_points(torch.from_numpy(np.ascontiguousarray(extrinsics)), cam.reshape(t, h * w, 3))
    return world.reshape(t, h, w, 3).numpy().astype(np.float32)


def _expect(key: str, name: str, value: np.ndarray, shape: tuple[int, ...]) -> None:
    if tuple(value.shape) != tuple(shape):
        raise ValueError(f"clip {key!r}: {name} must have shape {tuple(shape)}, got {tuple(value.shape)}")
