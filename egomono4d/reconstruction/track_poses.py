"""Per-frame poses from static tracks anchored at the windows' first frames (after the pose graph).

A window's first frame has no predicted pose error (its pose is the identity), so after the pose graph
the points of its frame-0 surface at the track positions are the best world estimate of those static
track points: anchor X_n = median over the windows k whose first frame sees track n of S_k · p_k,n (the rigid part of
S_k applied to the stitched camera-space point, which is in the clip's scale).
Each frame's camera-to-world pose is then re-solved by a weighted rigid fit (Procrustes) of its own
camera-space points at the track positions (the stitched depth, never at a flying pixel) onto the
anchors, with two trimmed refits (error > 3 × median dropped: moving points). Frames with fewer than
`min_points` usable tracks, or a degenerate fit, keep their pose; frame 0 keeps the identity. The world
points of re-posed frames are recomputed from their depth.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import torch

from egomono4d.geometry import sample_bilinear, transform_points, unproject, weighted_procrustes

from .types import ClipReconstruction

__all__ = ["track_anchored_poses"]


def _sample(surface: torch.Tensor, flying: torch.Tensor, xy: np.ndarray, visible: np.ndarray):
    maps = torch.cat([surface.to(torch.float64), flying.to(torch.float64)[..., None]], dim=-1)
    sampled, inside = sample_bilinear(maps, torch.from_numpy(np.asarray(xy, np.float64)))
    ok = inside & (sampled[..., 3] == 0) & torch.isfinite(sampled[..., :3]).all(-1) & (sampled[..., 2] > 0)
    ok &= torch.from_numpy(np.asarray(visible, bool))
    return sampled[..., :3], ok


def track_anchored_poses(
    recon: ClipReconstruction,
    windows: Sequence[tuple[int, int]],
    positions: np.ndarray,
    visible: np.ndarray,
    *,
    min_points: int = 16,
) -> tuple[ClipReconstruction, int]:
    """(recon with re-solved frame poses, number of frames re-posed); see the module docstring."""
    t = recon.num_frames
    depth = recon.depths.to(torch.float64)
    k = recon.intrinsics_normalized.to(torch.float64)
    cam = unproject(depth, k, normalized=True)  # (T, H, W, 3) camera space, stitched (scaled) depth
    poses = recon.extrinsics.to(torch.float64).clone()
    anchors = []
    for (start, _), placed in zip(windows, recon.windows):
        # window k's first camera in the world is the rigid part of its Sim(3) (the stitched pose of an
        # overlap frame comes from the earlier window's predicted pose instead)
        first = torch.eye(4, dtype=torch.float64)
        first[:3, :3] = torch.tensor(placed.rotation, dtype=torch.float64)
        first[:3, 3] = torch.tensor(placed.translation, dtype=torch.float64)
        points, ok = _sample(cam[start], recon.flying[start], positions[start], visible[start])
        world = transform_points(first, points)
        anchors.append(torch.where(ok[:, None], world, torch.full_like(world, float("nan"))))
    with warnings.catch_warnings():  # tracks no window start sees: all-NaN columns, NaN anchors (unused)
        warnings.simplefilter("ignore", RuntimeWarning)
        anchor = torch.from_numpy(np.nanmedian(torch.stack(anchors).numpy(), axis=0))
    has_anchor = torch.isfinite(anchor).all(-1)
    moved = 0
    for f in range(1, t):
        points, ok = _sample(cam[f], recon.flying[f], positions[f], visible[f])
        ok &= has_anchor
        if int(ok.sum()) < min_points:
            continue
        dst = torch.where(ok[:, None], anchor, torch.zeros_like(anchor))
        src = torch.where(ok[:, None], points, torch.zeros_like(points))
        weight = ok.to(torch.float64)
        fit = weighted_procrustes(src, dst, weight)
        for _ in range(2):
            err = torch.linalg.norm(transform_points(fit.matrix, src) - dst, dim=-1)
            bound = 3.0 * err[weight > 0].median().clamp_min(1e-12)
            weight = torch.where(err <= bound, weight, torch.zeros_like(weight))
            if int((weight > 0).sum()) < min_points:
                break
            fit = weighted_procrustes(src, dst, weight)
        if bool(fit.valid) and int((weight > 0).sum()) >= min_points:
            poses[f] = fit.matrix
            moved += 1
    if moved == 0:
        return recon, 0
    dtype = recon.depths.dtype
    world = transform_points(poses, cam).to(dtype)
    return (
        ClipReconstruction(
            depths=recon.depths,
            intrinsics_normalized=recon.intrinsics_normalized,
            intrinsics_pixels=recon.intrinsics_pixels,
            extrinsics=poses.to(dtype),
            confidence=recon.confidence,
            flying=recon.flying,
            world_points=world,
            windows=recon.windows,
            scene_extent=recon.scene_extent,
            refinement=recon.refinement,
        ),
        moved,
    )
