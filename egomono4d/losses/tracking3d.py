"""Tracking 3D loss: a 2D track's 3D point in frame s, moved by the predicted poses, should be its point in t.

Reference (`loss/loss_tracking_3d.py`), tracks queried at frame 0 (one `Tracks` with start_frame 0):
- each frame's points are sampled at the track positions (bilinear, **border**, align_corners=False);
- for every ordered pair (s, t), s ≠ t: source X_s carried into camera t by inv(E_t) · E_s vs target X_t,
  both divided by the **source** frame's scale √λmax (`common.frame_scale`), squared distance;
- weight = m_s · m_t · vis_s · vis_t · [source position in [0, 1)²] · (1 − dropped), where m is `masks`
  sampled at the track position with **align_corners=True**, zeros padding (and 0 where the position lies
  outside [0, 1]²), and a track is dropped from all pairs when any frame's surface sample is touched by
  a masked point (`masks` < 0.9; the 1e12 drop test, `common.touched_by_mask`);
- loss = Σ w r² / Σ w, pooled over the batch.

Guards: pairs with a degenerate frame (`common`) get zero weight.

The sum runs over the (s, t, track) terms whose 0/1 factors (visible in both, source in frame, not dropped, s ≠ t,
both frames usable) are all 1, not over the dense s × t × N block: the same loss, and the same gradients with
respect to the surfaces and the poses' rigid part (E_t⁻¹ is applied to E_s X_s, so only the gradient on a pose's
bottom row, which carries no degree of freedom, differs from the reference's), and a track seen over a span costs
its span's pairs only (43 % of the block on the fitting bench's clips). On CUDA the gather is one host sync a call.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

from .common import (
    check_frames,
    guarded_frames,
    loss_dtype,
    masked_copy,
    safe_ratio,
    sample_points,
    touched_by_mask,
)


def _sample_masks(masks: Tensor, xy: Tensor) -> Tensor:
    """masks (B, F, H, W) at xy (B, F, N, 2): bilinear, zeros, **align_corners=True**; 0 outside [0, 1]²."""
    b, f, n, _ = xy.shape
    h, w = masks.shape[-2:]
    grid = xy * 2 - 1
    sampled = F.grid_sample(
        masks.reshape(b * f, 1, h, w), grid.reshape(b * f, n, 1, 2), mode="bilinear",
        padding_mode="zeros", align_corners=True,
    ).reshape(b, f, n)  # fmt: skip
    outside = (grid < -1).any(-1) | (grid > 1).any(-1)
    return torch.where(outside, torch.zeros_like(sampled), sampled)


def tracking_3d_loss(
    surfaces: Float[Tensor, "batch frame height width 3"],
    extrinsics: Float[Tensor, "batch frame 4 4"],
    masks: Float[Tensor, "batch frame height width"],
    track_xy: Float[Tensor, "batch frame track 2"],
    track_visibility: Bool[Tensor, "batch frame track"],
) -> Float[Tensor, ""]:
    """Scale-normalized squared 3D track residual (dimensionless) over all ordered frame pairs s ≠ t.

    surfaces / extrinsics: predicted camera-space points and camera-to-world poses
    masks:      min(static mask, non-flying) in [0, 1]
    track_xy:   normalized positions ((u + 0.5) / W, (v + 0.5) / H) of N tracks in every frame
    track_visibility: whether each track is visible in each frame
    """
    check_frames("tracking_3d_loss", surfaces, extrinsics, masks)
    b, f = surfaces.shape[:2]
    if track_xy.ndim != 4 or track_xy.shape[:2] != (b, f) or track_xy.shape[-1] != 2:
        raise ValueError(f"tracking_3d_loss: track_xy must be (B, F, N, 2) with (B, F) = {(b, f)}, "
                         f"got {tuple(track_xy.shape)}")  # fmt: skip
    if track_visibility.shape != track_xy.shape[:-1]:
        raise ValueError(
            f"tracking_3d_loss: track_visibility must be {tuple(track_xy.shape[:-1])}, got {tuple(track_visibility.shape)}"
        )
    dtype = loss_dtype(surfaces, extrinsics)
    with torch.autocast(surfaces.device.type, enabled=False):
        surfaces, extrinsics, masks = surfaces.to(dtype), extrinsics.to(dtype), masks.to(dtype)
        xy = track_xy.to(dtype)
        finite_xy = torch.isfinite(xy).all(-1)
        xy = torch.where(finite_xy[..., None], xy, torch.full((), -1.0, dtype=dtype, device=xy.device))
        points, poses, scale, ok = guarded_frames(surfaces, extrinsics)

        dropped = touched_by_mask(points, masked_copy(points, masks), xy)  # (B, N)
        sampled = sample_points(points, xy)  # (B, F, N, 3)
        visible = track_visibility.bool() & finite_xy
        in_frame = ((xy >= 0) & (xy < 1)).all(-1)  # source position in [0, 1)²
        sampled_masks = _sample_masks(masks, xy)
        # the (b, t, s, n) terms whose 0/1 factors are all 1 (a track lives over a span: on the fitting bench's
        # clips 43 % of the s x t x N block), target-major so that each (b, t) is one contiguous group
        distinct = ~torch.eye(f, dtype=torch.bool, device=xy.device)
        usable = (
            visible[:, :, None] & visible[:, None, :] & in_frame[:, None, :] & ~dropped[:, None, None, :]
            & (distinct & ok[:, :, None] & ok[:, None, :])[..., None]
        )  # (B, t, s, N)  # fmt: skip
        bi, ti, si, ni = usable.nonzero(as_tuple=True)
        if bi.numel() == 0:
            return (sampled * 0).sum()  # no usable pair: 0, still a function of the surfaces
        # source X_s carried into camera t as inv(E_t) (E_s X_s): the world points once, then one product per
        # (b, t) over x/y/z planes (3, M) — wide products, not M small ones
        n = xy.shape[2]
        world = sampled @ poses[..., :3, :3].transpose(-1, -2) + poses[:, :, None, :3, 3]  # (B, F, N, 3)
        world_planes = world.reshape(-1, 3).T  # (3, B·F·N)
        to_camera = torch.linalg.inv(poses).reshape(b * f, 4, 4)
        groups = torch.bincount(bi * f + ti, minlength=b * f).tolist()
        carried = world_planes.index_select(1, (bi * f + si) * n + ni).split(groups, dim=1)
        moved = torch.cat([to_camera[g, :3, :3] @ c + to_camera[g, :3, 3:] for g, c in enumerate(carried) if c.shape[1]], 1)
        target = sampled.reshape(-1, 3).T.index_select(1, (bi * f + ti) * n + ni)  # X_t, (3, M)
        residual = ((moved - target) / scale[bi, si]).square().sum(0)  # (M,) both divided by the source's scale
        weight = sampled_masks[bi, si, ni] * sampled_masks[bi, ti, ni]
        return safe_ratio((residual * weight).sum(), weight.sum())
