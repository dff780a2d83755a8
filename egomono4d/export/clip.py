"""`ReconstructedClip`: one clip of an output as plain numpy arrays, what exporters and the viewer read.

Built from the stored form `open_output(url).clip(key)` returns (`egomono4d.io.ClipResult`, also what
`ClipReconstruction.to_numpy` makes) by `egomono4d.export.from_result` — one conversion, no alias table —
which checks every shape once so that the writers never meet a malformed array.

Conventions (docs/conventions.md): depth is z-depth (metres, or up to scale when the output
says so), intrinsics are **pixel** intrinsics with pixel centres at `i + 0.5`, poses are
**camera-to-world** 4×4, tracks are a world-frame `Tracks3D` held over each track's span
(`tracks_3d` (T, N, 3) / `tracks_visible` (T, N) are dense views, made once on first use).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from egomono4d.correspondence.lift import Tracks3D


@dataclass
class ReconstructedClip:
    """One reconstructed clip of T frames at H×W.

    depths:         (T, H, W) float32 z-depth (metres or up to scale, see `metric`)
    intrinsics:     (T, 3, 3) float64 pixel intrinsics (centre of pixel i at i + 0.5)
    extrinsics:     (T, 4, 4) float64 camera-to-world
    confidence:     (T, H, W) float32 in [0, 1] or None
    flying:         (T, H, W) bool flying-pixel mask (True = unreliable depth edge) or None
    dynamic:        (T, H, W) bool dynamic-object mask or None
    frames:         (T, H, W, 3) uint8 RGB or None (colours for point clouds)
    points:         (T, H, W, 3) world points or None (computed from depth when absent)
    tracks:         `Tracks3D` (world frame, each track over its span; `Tracks3D.from_dense` builds one from
                    (T, N, 3) trajectories) or None; `tracks_3d` (T, N, 3) float64 (NaN outside a span) and
                    `tracks_visible` (T, N) are its dense views, made once on first use
    tracks_2d:      (T, N, 2) pixel positions (continuous coords) or None (projected when absent)
    timestamps:     (T,) seconds or None (frame index / fps when absent)
    """

    key: str
    depths: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    confidence: np.ndarray | None = None
    flying: np.ndarray | None = None
    dynamic: np.ndarray | None = None
    frames: np.ndarray | None = None
    points: np.ndarray | None = None
    tracks: Tracks3D | None = None
    tracks_2d: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    fps: float = 30.0
    metric: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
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
            ("frames", (t, h, w, 3), np.uint8),
            ("points", (t, h, w, 3), np.float32),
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
        if not np.all(np.isfinite(self.extrinsics)):
            raise ValueError(f"clip {self.key!r}: extrinsics contain non-finite values")

    @cached_property
    def tracks_3d(self) -> np.ndarray | None:
        """(T, N, 3) float64 world-frame trajectories, NaN outside a track's span (dense view, made once)."""
        return None if self.tracks is None else self.tracks.xyz_world.astype(np.float64)

    @cached_property
    def tracks_visible(self) -> np.ndarray | None:
        """(T, N) bool (dense view, made once)."""
        return None if self.tracks is None else self.tracks.visible

    @property
    def num_frames(self) -> int:
        return int(self.depths.shape[0])

    @property
    def height(self) -> int:
        return int(self.depths.shape[1])

    @property
    def width(self) -> int:
        return int(self.depths.shape[2])

    def times(self) -> np.ndarray:
        """(T,) seconds: the stored timestamps, else frame index / fps."""
        if self.timestamps is not None:
            return self.timestamps
        return np.arange(self.num_frames, dtype=np.float64) / float(self.fps)

    def world_points(self) -> np.ndarray:
        """(T, H, W, 3) float32 world points: the stored ones, else unprojected depth moved by the pose."""
        if self.points is not None:
            return self.points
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
        camera (the stored 2D tracks' positions when given)."""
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
        """(T, N, 2) pixel positions of the 3D tracks in each frame (stored 2D tracks if any)."""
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

    Uses `egomono4d.geometry.unproject` (pixel centres at i + 0.5) so exports match training.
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
