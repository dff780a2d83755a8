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
        relative = torch.linalg.inv(poses)[:, None, :, :, :] @ poses[:, :, None]  # [b, s, t] = inv(E_t) E_s
        moved = torch.einsum("bstij,bspj->bstpi", relative[..., :3, :3], sampled) + relative[:, :, :, None, :3, 3]
        source_scale = scale[:, :, None, None, None]
        residual = ((moved / source_scale - sampled[:, None] / source_scale) ** 2).sum(-1)  # (B, s, t, N)

        visible = track_visibility.bool() & finite_xy
        in_frame = ((xy >= 0) & (xy < 1)).all(-1)  # source position in [0, 1)²
        sampled_masks = _sample_masks(masks, xy)
        weight = (
            sampled_masks[:, :, None] * sampled_masks[:, None, :]
            * (visible[:, :, None] & visible[:, None, :] & in_frame[:, :, None]).to(dtype)
            * (~dropped)[:, None, None, :].to(dtype)
            * (1 - torch.eye(f, dtype=dtype, device=xy.device))[None, :, :, None]
            * (ok[:, :, None] & ok[:, None, :])[..., None].to(dtype)
        )  # fmt: skip
        return safe_ratio((residual * weight).sum(), weight.sum())
