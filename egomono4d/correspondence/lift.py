"""3D flow labels: 2D tracks lifted onto per-frame world point clouds.

`lift_tracks_to_3d` samples each frame's world points (T, H, W, 3) at the track positions,
bilinearly and visibility-aware: a sample never blends across a depth edge. Rule: at a track
position the 4 bilinear neighbours' z-depths are compared; if (max − min) / min > `edge_threshold`
(or any neighbour is a flying pixel), the sample is a depth edge and
- edge_policy "nearest" (default): the nearest neighbour's point is taken (quality 0.5), unless
  that pixel is flying or has no valid depth, then the sample is invalid;
- edge_policy "invalid": the sample is invalid.
Invalid samples (and frames where the 2D track is not visible or leaves the image) are not
visible in 3D and hold NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from .sampling import bilinear_taps
from .tracks import Tracks2D


def _numpy(array, name: str) -> np.ndarray:
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(array).__name__}")
    return array


@dataclass
class Tracks3D:
    """3D trajectories of N tracks over T frames — the one 3D-track type (library, service, `tracks3d` table).

    query_points:  (N, 2) float32 pixels where each track was queried (seeded)
    query_frame:   (N,) int64 frame of each query
    xyz_world:     (T, N, 3) float32 world frame (metres if the point clouds are metric); NaN where not visible
    xyz_camera0:   (T, N, 3) float32 the same in the first camera's frame (OpenCV axes); NaN where not visible
    visible:       (T, N) bool, 2D-visible and lifted from valid depth
    confidence:    (N,) float32 in [0, 1], the mean of `quality` over the T frames
    start_frame:   (N,) int64 first frame where the track is visible (its query frame when never visible);
                   derived from `visible` when not given
    quality:       (T, N) float32 or None: 1 bilinear sample, 0.5 nearest neighbour at a depth edge, 0 invalid
    notes:         reasons to distrust the result
    """

    query_points: np.ndarray
    query_frame: np.ndarray
    xyz_world: np.ndarray
    xyz_camera0: np.ndarray
    visible: np.ndarray
    confidence: np.ndarray
    start_frame: np.ndarray | None = None
    quality: np.ndarray | None = None
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        t, n = np.shape(self.visible)
        for name, shape in (("xyz_world", (t, n, 3)), ("xyz_camera0", (t, n, 3)), ("query_points", (n, 2))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Tracks3D.{name}: shape {np.shape(getattr(self, name))}, expected {shape}")
        self.query_frame = np.broadcast_to(np.asarray(self.query_frame, np.int64), (n,)).copy()
        if self.start_frame is None:
            seen = np.asarray(self.visible, bool)
            self.start_frame = np.where(seen.any(0), seen.argmax(0), self.query_frame).astype(np.int64)
        self.start_frame = np.asarray(self.start_frame, np.int64).reshape(n)

    @property
    def num_frames(self) -> int:
        return int(np.shape(self.visible)[0])

    @property
    def num_tracks(self) -> int:
        return int(np.shape(self.visible)[1])

    def general_flow_layout(self) -> np.ndarray:
        """(N, T, 3) per-track trajectories in the first camera's frame (General Flow's layout)."""
        return np.ascontiguousarray(np.asarray(self.xyz_camera0).transpose(1, 0, 2))


def lift_tracks_to_3d(
    tracks: Tracks2D,
    world_points,
    extrinsics,
    depth=None,
    flying=None,
    *,
    edge_threshold: float = 0.05,
    edge_policy: Literal["nearest", "invalid"] = "nearest",
) -> Tracks3D:
    """Lift `tracks` onto `world_points` (T, H, W, 3) world frame with `extrinsics` (T, 4, 4) camera-to-world.

    depth:  (T, H, W) z-depth used for the edge test; default: the z of `world_points` in each camera.
    flying: (T, H, W) bool flying pixels (e.g. `egomono4d.geometry.flying_pixel_mask`), never sampled.
    edge_threshold: relative depth spread of the 4 bilinear neighbours that counts as a depth edge.
    See the module docstring for the edge rule. numpy or torch in, numpy out.
    """
    if edge_policy not in ("nearest", "invalid"):
        raise ValueError(f"edge_policy: expected 'nearest' or 'invalid', got {edge_policy!r}")
    if not edge_threshold > 0:
        raise ValueError(f"edge_threshold must be > 0, got {edge_threshold}")
    points = _numpy(world_points, "world_points").astype(np.float64)
    poses = _numpy(extrinsics, "extrinsics").astype(np.float64)
    t, n = tracks.num_frames, tracks.num_tracks
    if points.ndim != 4 or points.shape[0] != t or points.shape[-1] != 3:
        raise ValueError(f"world_points: expected shape ({t}, H, W, 3) for {t}-frame tracks, got {points.shape}")
    h, w = points.shape[1:3]
    if poses.shape != (t, 4, 4):
        raise ValueError(f"extrinsics: expected shape ({t}, 4, 4), got {poses.shape}")
    if depth is None:
        world_to_cam = np.linalg.inv(poses)
        depth = np.einsum("tj,thwj->thw", world_to_cam[:, 2, :3], points) + world_to_cam[:, 2, 3][:, None, None]
    depth = _numpy(depth, "depth").astype(np.float64)
    if depth.shape != (t, h, w):
        raise ValueError(f"depth: expected shape {(t, h, w)}, got {depth.shape}")
    if flying is not None:
        flying = _numpy(flying, "flying")
        if flying.shape != (t, h, w) or flying.dtype != bool:
            raise ValueError(f"flying: expected a bool array of shape {(t, h, w)}, got {flying.dtype} {flying.shape}")
    good = np.isfinite(depth) & (depth > 0) & np.isfinite(points).all(axis=-1)
    if flying is not None:
        good &= ~flying

    out = np.full((t, n, 3), np.nan, np.float32)
    quality = np.zeros((t, n), np.float32)
    for frame in range(t):
        taps = bilinear_taps(tracks.positions[frame], h, w)
        usable = taps.inside & tracks.visible[frame]
        corner_depth = taps.corners(np.where(good[frame], depth[frame], np.nan))
        corner_good = taps.corners(good[frame])
        with np.errstate(invalid="ignore", divide="ignore"):
            spread = (corner_depth.max(axis=1) - corner_depth.min(axis=1)) / corner_depth.min(axis=1)
        smooth = usable & corner_good.all(axis=1) & (spread <= edge_threshold)
        if smooth.any():
            out[frame, smooth] = taps.gather(points[frame])[smooth]
            quality[frame, smooth] = 1.0
        if edge_policy == "nearest":
            nearest_ok = usable & ~smooth & taps.nearest(good[frame])
            if nearest_ok.any():
                out[frame, nearest_ok] = taps.nearest(points[frame])[nearest_ok]
                quality[frame, nearest_ok] = 0.5
    visible = quality > 0
    confidence = quality.mean(axis=0) if t else np.zeros(n, np.float32)
    world_to_first = np.linalg.inv(poses[0]) if t else np.eye(4)
    first = (out.astype(np.float64) @ world_to_first[:3, :3].T + world_to_first[:3, 3]).astype(np.float32)
    return Tracks3D(
        query_points=np.asarray(tracks.query_points, np.float32), query_frame=tracks.query_frames, xyz_world=out,
        xyz_camera0=first, visible=visible, confidence=confidence.astype(np.float32), quality=quality,
        notes=tracks.notes,
    )
