"""EgoMono4D's pose head: camera-to-world poses of a window from weighted Procrustes fits.

As the reference (`extrinsics/procrustes_flow.py` + `projection.align_surfaces`) does it:
for each pair (t, t+1),
- select pixels at ``torch.linspace(0, H·W - 1, num_points, dtype=int64)`` (row-major flat
  indices; `num_points = 1000`, not randomized; ``None`` = every pixel);
- take frame t+1's camera-space points at those pixels, and frame t's points sampled
  bilinearly at ``xy + backward[t]`` (normalized pixel centres plus the normalized backward
  flow; `grid_sample(align_corners=False, padding_mode="border")` — border, unlike the
  confidence decoder's zero padding);
- fit ``points_t ≈ R points_t+1 + t`` weighted by the confidence of the pair
  (`egomono4d.geometry.weighted_procrustes`): that is ``T_{t,t+1}``, the relative pose
  mapping camera t+1 into camera t;
- chain from the identity: ``T_w0 = I``, ``T_w(t+1) = T_wt @ T_{t,t+1}``
  (`egomono4d.geometry.chain_relative_poses`).
The geometry fit differs from the reference's `align_rigid` only in degenerate cases (it
returns a defined pose where the reference returns NaN) and by the reference's 1e-8 in the
weight normalization (relative effect 1e-8 / Σw).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry import chain_relative_poses, pixel_grid, weighted_procrustes


def alignment_indices(
    height: int, width: int, num_points: int | None, device: torch.device | None = None
) -> Tensor:
    """Flat row-major pixel indices used for the fit: (num_points,) int64, evenly spaced (linspace).

    ``None`` selects every pixel. Raises for num_points < 3 (a rigid fit needs 3 points).
    """
    if num_points is None:
        return torch.arange(height * width, dtype=torch.int64, device=device)
    if num_points < 3:
        raise ValueError(f"pose head: num_points must be >= 3 or None, got {num_points}")
    return torch.linspace(0, height * width - 1, num_points, dtype=torch.int64, device=device)


def procrustes_relative_poses(
    surfaces: Tensor, backward_flows: Tensor, weights: Tensor, num_points: int | None = 1000
) -> Tensor:
    """Relative poses T_{t,t+1} (B, F-1, 4, 4) mapping camera t+1's points into camera t.

    surfaces:       (B, F, H, W, 3) camera-space points of each frame
    backward_flows: (B, F-1, H, W, 2) normalized (pixels / (W, H)); backward[t]: t+1 -> t
    weights:        (B, F-1, H, W) confidence of pair (t, t+1) on frame t+1's pixels (ones = unweighted)
    """
    if surfaces.ndim != 5 or surfaces.shape[-1] != 3 or surfaces.shape[1] < 2:
        raise ValueError(
            f"pose head: surfaces must be (B, F, H, W, 3) with F >= 2, got {tuple(surfaces.shape)}"
        )
    b, f, h, w, _ = surfaces.shape
    if backward_flows.shape != (b, f - 1, h, w, 2):
        raise ValueError(
            f"pose head: backward_flows must be (B, F-1, H, W, 2) = {(b, f - 1, h, w, 2)}, "
            f"got {tuple(backward_flows.shape)}"
        )
    if weights.shape != (b, f - 1, h, w):
        raise ValueError(
            f"pose head: weights must be (B, F-1, H, W) = {(b, f - 1, h, w)}, got {tuple(weights.shape)}"
        )
    # precision-critical and cheap: at least float32, whatever autocast or the inputs say
    dtype = torch.promote_types(torch.promote_types(surfaces.dtype, backward_flows.dtype), torch.float32)
    with torch.autocast(surfaces.device.type, enabled=False):
        return _fit(surfaces.to(dtype), backward_flows.to(dtype), weights.to(dtype), num_points)


def _fit(surfaces: Tensor, backward_flows: Tensor, weights: Tensor, num_points: int | None) -> Tensor:
    b, f, h, w, _ = surfaces.shape
    indices = alignment_indices(h, w, num_points, surfaces.device)
    n = indices.numel()

    later = surfaces[:, 1:].reshape(b, f - 1, h * w, 3)[:, :, indices]  # (B, F-1, N, 3)
    xy = pixel_grid(h, w, normalized=True, dtype=backward_flows.dtype, device=backward_flows.device)
    xy_earlier = (xy + backward_flows).reshape(b, f - 1, h * w, 2)[:, :, indices]
    earlier = F.grid_sample(
        surfaces[:, :-1].reshape(b * (f - 1), h, w, 3).permute(0, 3, 1, 2),
        (xy_earlier * 2 - 1).reshape(b * (f - 1), n, 1, 2),
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )  # (B·(F-1), 3, N, 1)
    earlier = earlier[..., 0].transpose(1, 2).reshape(b, f - 1, n, 3)
    point_weights = weights.reshape(b, f - 1, h * w)[:, :, indices]
    return weighted_procrustes(later, earlier, point_weights).matrix


def procrustes_poses(
    surfaces: Tensor, backward_flows: Tensor, weights: Tensor, num_points: int | None = 1000
) -> Tensor:
    """Camera-to-world poses (B, F, 4, 4) of the window, frame 0 = identity (inputs: `procrustes_relative_poses`)."""
    relative = procrustes_relative_poses(surfaces, backward_flows, weights, num_points)
    with torch.autocast(surfaces.device.type, enabled=False):  # chaining in float32 too
        return chain_relative_poses(relative)
