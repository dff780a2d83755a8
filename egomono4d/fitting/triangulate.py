"""`triangulate_depth`: per-pixel depth of every frame from flow chained over many frames, given K and poses.

Why: at 10 fps adjacent frames of head-mounted footage carry almost no parallax — on the development
clip the adjacent-pair flow residual of the true depth (0.153 px on static pixels, DIS flow) is barely
below that of a depth flattened halfway to a constant (0.212 px), and a depth with log-noise of 0.1
(AbsRel ≈ 0.08) costs 0.03 px: gradient descent on that objective stops far from the truth. The fit's
camera (poses, focal) is accurate long before its depth is; with it fixed, the depth of a pixel is a
1-D problem that long baselines pin down.

How: every pixel of frame t is followed through the adjacent DIS flows to frames t ± 1 … t ± `max_gap`
(bilinear chaining, stopped at the first forward-backward-inconsistent or out-of-image step). With the
ray r = K⁻¹[x, y, 1] of frame t, R, c the rotation / translation of camera t in camera s and
a = K R r, b = K c, the projection of the point at inverse depth w is q = (a_xy + w b_xy) / (a_z + w b_z),
so every chained position q_s gives two equations *linear in w* — w (b_xy − q b_z) = q a_z − a_xy — with
an error in pixels (times z_s / z ≈ 1). Their least-squares solution per pixel is closed form:
w = Σ u·v / Σ u·u (u = b_xy − q b_z, v = q a_z − a_xy), and Σ u·u (px² per unit inverse depth², grows
with the baseline) is its information. One Cauchy reweighting pass (scale `robust_px`) lets chained
positions on moving bodies or across occlusions stop pulling it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["Triangulation", "smooth_inverse_depth", "triangulate_depth"]


@dataclass
class Triangulation:
    """inverse_depth (T, H, W) in the poses' units⁻¹ (0 where nothing was observed); information (T, H, W)
    Σ u·u (px² per unit inverse depth², 0 = unobserved); rms_px (T, H, W) weighted RMS equation error
    (pixels) of the solution; observations (T, H, W) chained positions used."""

    inverse_depth: Tensor
    information: Tensor
    rms_px: Tensor
    observations: Tensor


def _sample(maps: Tensor, index: Tensor, xy: Tensor, height: int, width: int) -> Tensor:
    """Bilinear values (B, N, C) of per-pair maps (P, H, W, C) of pairs `index` (B,) at pixel positions xy (B, N, 2)."""
    grid = torch.stack([xy[..., 0] / width * 2 - 1, xy[..., 1] / height * 2 - 1], -1)[:, :, None]
    out = F.grid_sample(maps[index].permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[..., 0].permute(0, 2, 1)


def _accumulate(
    forward: Tensor, backward: Tensor, fvalid: Tensor, bvalid: Tensor, K: Tensor, extrinsics: Tensor,
    max_gap: int, current: Tensor | None, robust_px: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """Σ u·v, Σ u·u, Σ |v|² weights and observation counts (T, N) over the chained positions (see the module docstring);
    with `current` (T, N) inverse depth: Cauchy weights of each position's error at it."""
    frames = forward.shape[0] + 1
    height, width = forward.shape[1:3]
    K = K.to(torch.float64)
    ys, xs = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    start = torch.stack([xs, ys], -1).reshape(1, -1, 2).to(torch.float32)
    rays = torch.cat([start[0].double(), torch.ones(start.shape[1], 1, dtype=torch.float64)], -1) @ torch.linalg.inv(K).T
    rot, centre = extrinsics[:, :3, :3].to(torch.float64), extrinsics[:, :3, 3].to(torch.float64)
    bounds = torch.tensor([float(width), float(height)])
    uv = torch.zeros(frames, start.shape[1], dtype=torch.float64)
    uu, count = torch.zeros_like(uv), torch.zeros_like(uv)
    vv = torch.zeros_like(uv)
    fval, bval = fvalid[..., None].to(torch.float32), bvalid[..., None].to(torch.float32)
    for direction in (1, -1):
        ids = torch.arange(frames)
        ids = ids[ids + direction * 1 >= 0]
        ids = ids[ids + direction < frames]
        pos = start.expand(len(ids), -1, -1).clone()
        alive = torch.ones(len(ids), start.shape[1], dtype=torch.bool)
        for k in range(1, max_gap + 1):
            keep = (ids + direction * k >= 0) & (ids + direction * k < frames)
            if not bool(keep.any()):
                break
            ids, pos, alive = ids[keep], pos[keep], alive[keep]
            at = ids + direction * (k - 1)  # the frame the positions are in
            if direction == 1:
                step, ok = _sample(forward, at, pos, height, width), _sample(fval, at, pos, height, width)
            else:
                step, ok = _sample(backward, at - 1, pos, height, width), _sample(bval, at - 1, pos, height, width)
            pos = pos + step
            alive = alive & (ok[..., 0] > 0.5) & ((pos >= 0) & (pos <= bounds)).all(-1)
            target = ids + direction * k
            r_st = rot[target].transpose(-1, -2) @ rot[ids]  # camera t -> camera s
            c_st = (rot[target].transpose(-1, -2) @ (centre[ids] - centre[target])[..., None])[..., 0]
            a = torch.einsum("ij,bjk,nk->bni", K, r_st, rays)  # (B, N, 3)
            b = (c_st @ K.T)[:, None]  # (B, 1, 3)
            q = pos.to(torch.float64)
            u = b[..., :2] - q * b[..., 2:3]
            v = q * a[..., 2:3] - a[..., :2]
            weight = alive.to(torch.float64)
            if current is not None:
                error = (u * current[ids][..., None] - v).norm(dim=-1)
                weight = weight / (1 + (error / robust_px) ** 2)
            uv.index_add_(0, ids, weight * (u * v).sum(-1))
            uu.index_add_(0, ids, weight * (u * u).sum(-1))
            vv.index_add_(0, ids, weight * (v * v).sum(-1))
            count.index_add_(0, ids, alive.to(torch.float64))
    return uv, uu, vv, count


def triangulate_depth(
    forward: Tensor,
    backward: Tensor,
    forward_valid: Tensor,
    backward_valid: Tensor,
    intrinsics_pixels: Tensor,
    extrinsics: Tensor,
    *,
    max_gap: int = 8,
    robust_px: float = 1.0,
) -> Triangulation:
    """Closed-form inverse depth of every pixel from the adjacent flows chained over ≤ `max_gap` frames.

    forward / backward (T-1, H, W, 2) pixel flows (t → t+1 at frame t's pixels; t+1 → t at frame t+1's);
    forward_valid / backward_valid (T-1, H, W) weights (> 0.5 = consistent); intrinsics_pixels (3, 3) pixels;
    extrinsics (T, 4, 4) camera-to-world (any scale: the inverse depth is in its units). One Cauchy pass."""
    frames, height, width = forward.shape[0] + 1, forward.shape[1], forward.shape[2]
    args = (forward.to(torch.float32), backward.to(torch.float32), forward_valid, backward_valid,
            intrinsics_pixels, extrinsics, max_gap)  # fmt: skip
    uv, uu, _, _ = _accumulate(*args, None, robust_px)
    first = torch.where(uu > 0, uv / uu.clamp_min(1e-12), torch.zeros_like(uv))
    uv, uu, vv, count = _accumulate(*args, first, robust_px)
    inverse = torch.where(uu > 0, uv / uu.clamp_min(1e-12), torch.zeros_like(uv))
    rms = ((vv - 2 * inverse * uv + inverse.square() * uu).clamp_min(0) / count.clamp_min(1)).sqrt()
    shape = (frames, height, width)
    return Triangulation(
        inverse_depth=inverse.reshape(shape).to(torch.float32),
        information=uu.reshape(shape).to(torch.float32),
        rms_px=rms.reshape(shape).to(torch.float32),
        observations=count.reshape(shape).to(torch.float32),
    )


def smooth_inverse_depth(inverse: Tensor, information: Tensor, sigma_px: float) -> tuple[Tensor, Tensor]:
    """Normalized convolution: (Gaussian(σ) * (information · inverse)) / (Gaussian(σ) * information), and the
    smoothed information; inverse / information (T, H, W). Pixels with no information take their neighbours'."""
    radius = max(1, round(3 * sigma_px))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    kernel = torch.exp(-0.5 * (x / sigma_px) ** 2)
    kernel = kernel / kernel.sum()

    def blur(maps: Tensor) -> Tensor:
        out = F.conv2d(F.pad(maps[:, None], (radius, radius, 0, 0), mode="replicate"), kernel.view(1, 1, 1, -1))
        return F.conv2d(F.pad(out, (0, 0, radius, radius), mode="replicate"), kernel.view(1, 1, -1, 1))[:, 0]

    mass = blur(information)
    return blur(information * inverse) / mass.clamp_min(1e-12), mass

