"""3D flow labels: 2D tracks lifted onto per-frame world point clouds.

`lift_tracks_to_3d` samples each frame's world points (T, H, W, 3) at the track positions,
bilinearly and visibility-aware: a sample never blends across a depth edge. Rule: at a track
position the 4 bilinear neighbours' z-depths are compared; if (max − min) / min > `edge_threshold`
(or any neighbour is a flying pixel), the sample is a depth edge and
- edge_policy "nearest" (default): the nearest neighbour's point is taken (quality 0.5), unless
  that pixel is flying or has no valid depth, then the sample is invalid;
- edge_policy "invalid": the sample is invalid.
Invalid samples (and frames where the 2D track is not visible or leaves the image) are not
visible in 3D and hold NaN. Tracks are held over their span only (`Tracks3D.spans`): the lifting samples
only the 2D spans' positions, and each 3D span runs from the track's first to its last lifted frame.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from .sampling import bilinear_taps
from .tracks import Tracks2D
from .tracks3d import Tracks3D


def _numpy(array, name: str) -> np.ndarray:
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(array).__name__}")
    return array


_LIFT_CHUNK = 1 << 18  # span positions lifted per pass (bounded temporaries, ~100 B per position)


def _lift_rows(rows, frames, tracks, points, depth, world_to_cam, flying, edge_threshold, edge_policy, out, quality):
    """Lift the span positions `rows` (their frames `frames`, in frame order) into `out` / `quality` (the rule of
    the module docstring); every value is computed per position, as one frame at a time would."""
    h, w = points.shape[1:3]
    taps = bilinear_taps(tracks.span_xy[rows], h, w)
    usable = taps.inside & tracks.span_visible[rows]

    corner_points = taps.corners(points, frames).astype(np.float64)  # each position's own frame
    if world_to_cam is not None:  # no depth given: the z of the world points in each camera, frame by frame
        corner_d = np.empty(corner_points.shape[:2])
        cut = np.flatnonzero(np.diff(frames)) + 1
        for part in np.split(np.arange(rows.size), cut):
            frame = int(frames[part[0]])
            corner_d[part] = np.einsum("j,mkj->mk", world_to_cam[frame, 2, :3], corner_points[part]) + \
                world_to_cam[frame, 2, 3]
    else:
        corner_d = taps.corners(depth, frames).astype(np.float64)
    corner_good = np.isfinite(corner_d) & (corner_d > 0) & np.isfinite(corner_points).all(axis=-1)
    if flying is not None:
        corner_good &= ~taps.corners(flying, frames)
    corner_depth = np.where(corner_good, corner_d, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = (corner_depth.max(axis=1) - corner_depth.min(axis=1)) / corner_depth.min(axis=1)
    smooth = usable & corner_good.all(axis=1) & (spread <= edge_threshold)
    if smooth.any():  # bilinear from the corners already read
        out[rows[smooth]] = taps.interpolate(corner_points[smooth], smooth)
        quality[rows[smooth]] = 1.0
    if edge_policy == "nearest":
        nearest = taps.nearest_corner()
        picked = np.arange(rows.size)
        nearest_ok = usable & ~smooth & corner_good[picked, nearest]
        if nearest_ok.any():
            out[rows[nearest_ok]] = corner_points[picked, nearest][nearest_ok]
            quality[rows[nearest_ok]] = 0.5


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
    See the module docstring for the edge rule. Only the tracks' span positions are sampled (O(P) work);
    the 3D spans are the 2D spans cut to the first..last lifted frame. numpy or torch in, numpy out.
    """
    if edge_policy not in ("nearest", "invalid"):
        raise ValueError(f"edge_policy: expected 'nearest' or 'invalid', got {edge_policy!r}")
    if not edge_threshold > 0:
        raise ValueError(f"edge_threshold must be > 0, got {edge_threshold}")
    # Only the four bilinear neighbours of each span position are read (O(P) work, no full-frame copies):
    # float32 inputs are gathered as they are and promoted to float64 by the interpolation weights.
    points = _numpy(world_points, "world_points")
    poses = _numpy(extrinsics, "extrinsics").astype(np.float64)
    t, n = tracks.num_frames, tracks.num_tracks
    if points.ndim != 4 or points.shape[0] != t or points.shape[-1] != 3:
        raise ValueError(f"world_points: expected shape ({t}, H, W, 3) for {t}-frame tracks, got {points.shape}")
    h, w = points.shape[1:3]
    if poses.shape != (t, 4, 4):
        raise ValueError(f"extrinsics: expected shape ({t}, 4, 4), got {poses.shape}")
    world_to_cam = None
    if depth is None:  # the z of the world points in each camera, at the neighbours only
        world_to_cam = np.linalg.inv(poses)
    else:
        depth = _numpy(depth, "depth")
        if depth.shape != (t, h, w):
            raise ValueError(f"depth: expected shape {(t, h, w)}, got {depth.shape}")
    if flying is not None:
        flying = _numpy(flying, "flying")
        if flying.shape != (t, h, w) or flying.dtype != bool:
            raise ValueError(f"flying: expected a bool array of shape {(t, h, w)}, got {flying.dtype} {flying.shape}")

    spans = tracks.spans
    p = spans.num_positions
    out = np.full((p, 3), np.nan, np.float32)
    quality = np.zeros(p, np.float32)
    frame_of = spans.frames()
    order = np.argsort(frame_of, kind="stable")
    bounds = np.searchsorted(frame_of[order], np.arange(t + 1))
    # positions of several frames at once (each read from its own frame), at most _LIFT_CHUNK per pass
    first = 0
    while first < t:
        stop = max(first + 1, int(np.searchsorted(bounds, bounds[first] + _LIFT_CHUNK, side="right")) - 1)
        stop = min(stop, t)
        rows = order[bounds[first]:bounds[stop]]
        if rows.size:
            _lift_rows(rows, frame_of[rows], tracks, points, depth, world_to_cam, flying, edge_threshold,
                       edge_policy, out, quality)
        first = stop
    lifted, rows = spans.trimmed(quality > 0, tracks.query_frames)
    out, quality = out[rows], quality[rows]
    total = np.bincount(lifted.tracks(), weights=quality, minlength=n)  # sums of 0 / 0.5 / 1: exact
    confidence = total.astype(np.float32) / np.float32(t) if t else np.zeros(n, np.float32)
    world_to_first = np.linalg.inv(poses[0]) if t else np.eye(4)
    first = (out.astype(np.float64) @ world_to_first[:3, :3].T + world_to_first[:3, 3]).astype(np.float32)
    return Tracks3D(
        query_points=np.asarray(tracks.query_points, np.float32), query_frame=tracks.query_frames, spans=lifted,
        span_xyz_world=out, span_xyz_camera0=first, span_visible=quality > 0, confidence=confidence,
        span_quality=quality, notes=tracks.notes,
    )
