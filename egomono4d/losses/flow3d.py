"""Flow 3D loss: a frame's points moved by the predicted relative pose should land on its flow partner's.

Reference (`loss/loss_flow_3d.py`), forward and backward terms pooled:
- forward, pair (t, t+1): source = frame t's points X_t at every pixel p, carried into camera t+1 by
  inv(E_{t+1}) · E_t (camera-to-world poses E); target = frame t+1's points sampled at p + forward[t]
  (bilinear, **border** padding, align_corners=False, grid (i + 0.5)/W); residual ‖·‖ divided by the
  **source** frame's scale √λmax (t here; see `common.frame_scale`), squared;
- backward, pair (t, t+1): source = frame t+1's points carried by inv(E_t) · E_{t+1}; target = frame t's
  points sampled at p + backward[t]; divided by frame t+1's scale;
- weights: the flow's photometric mask of that direction × (1 − dropped), where a source pixel is dropped
  from **all** pairs of its row when its target sample is touched by a masked point (`masks` < 0.9) in any
  pair (the 1e12 drop test, `common.touched_by_mask`). The source pixel's own mask is not used.
- loss = (Σ w_fwd r_fwd² + Σ w_bwd r_bwd²) / (Σ w_fwd + Σ w_bwd), pooled over the batch.

The reference computes the residual from the 1e12 copy's sample; on every pixel that keeps a nonzero
weight that sample equals the original's bit for bit (its masked neighbours have bilinear weight 0), so the
original's sample is used here: same value and gradient, and no 1e24 squares on dropped pixels. The
reference's homogeneous division by (w + 1e-8) is a no-op for rigid poses in float32 (1 + 1e-8 == 1).
Guards: pairs with a degenerate frame (`common`) get zero weight.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from ..geometry import pixel_grid
from .common import (
    check_frames,
    guarded_frames,
    loss_dtype,
    masked_copy,
    safe_ratio,
    sample_points,
    touched_by_mask,
)


def _check(surfaces: Tensor, extrinsics: Tensor, masks: Tensor, flows: dict[str, Tensor]) -> None:
    check_frames("flow_3d_loss", surfaces, extrinsics, masks, min_frames=2)
    b, f, h, w, _ = surfaces.shape
    for name, value in flows.items():
        want = (b, f - 1, h, w, 2) if not name.endswith("mask") else (b, f - 1, h, w)
        if tuple(value.shape) != want:
            raise ValueError(f"flow_3d_loss: {name} must be {want}, got {tuple(value.shape)}")


def _direction(
    points: Tensor,
    masked: Tensor,
    poses: Tensor,
    scale: Tensor,
    pair_ok: Tensor,
    flow: Tensor,
    flow_mask: Tensor,
    forward: bool,
) -> tuple[Tensor, Tensor]:
    """(Σ w r², Σ w) of one direction."""
    b, f, h, w, _ = points.shape
    grid = pixel_grid(h, w, normalized=True, dtype=points.dtype, device=points.device).reshape(1, 1, h * w, 2)
    xy = grid + flow.reshape(b, f - 1, h * w, 2).to(points.dtype)
    if forward:  # source t, target t+1
        source, target, target_masked = points[:, :-1], points[:, 1:], masked[:, 1:]
        relative = torch.linalg.inv(poses[:, 1:]) @ poses[:, :-1]
        source_scale = scale[:, :-1]
    else:  # source t+1, target t
        source, target, target_masked = points[:, 1:], points[:, :-1], masked[:, :-1]
        relative = torch.linalg.inv(poses[:, :-1]) @ poses[:, 1:]
        source_scale = scale[:, 1:]
    sampled = sample_points(target, xy)  # (B, F-1, HW, 3)
    dropped = touched_by_mask(target, target_masked, xy)  # (B, HW)
    moved = torch.einsum("bfij,bfpj->bfpi", relative[..., :3, :3], source.reshape(b, f - 1, h * w, 3))
    moved = moved + relative[:, :, None, :3, 3]
    distance = torch.linalg.vector_norm(sampled - moved, dim=-1) / source_scale[..., None]
    weight = (~dropped)[:, None, :].to(points.dtype) * flow_mask.reshape(b, f - 1, h * w).to(points.dtype)
    weight = weight * pair_ok[..., None].to(points.dtype)
    return (distance**2 * weight).sum(), weight.sum()


def flow_3d_loss(
    surfaces: Float[Tensor, "batch frame height width 3"],
    extrinsics: Float[Tensor, "batch frame 4 4"],
    masks: Float[Tensor, "batch frame height width"],
    flows_forward: Float[Tensor, "batch pair height width 2"],
    flows_backward: Float[Tensor, "batch pair height width 2"],
    flows_forward_mask: Float[Tensor, "batch pair height width"],
    flows_backward_mask: Float[Tensor, "batch pair height width"],
) -> Float[Tensor, ""]:
    """Scale-normalized squared 3D flow residual (dimensionless), forward and backward pooled.

    surfaces:   predicted camera-space points; extrinsics: predicted camera-to-world poses
    masks:      min(static mask, non-flying) in [0, 1]; < 0.9 is masked (see the drop test)
    flows_*:    normalized flow (pixels / (W, H)); forward[t]: t → t+1, backward[t]: t+1 → t
    flows_*_mask: photometric flow confidence in [0, 1] on the flow's source pixels
    """
    flows = {
        "flows_forward": flows_forward,
        "flows_backward": flows_backward,
        "flows_forward_mask": flows_forward_mask,
        "flows_backward_mask": flows_backward_mask,
    }
    _check(surfaces, extrinsics, masks, flows)
    dtype = loss_dtype(surfaces, extrinsics)
    with torch.autocast(surfaces.device.type, enabled=False):
        surfaces, extrinsics = surfaces.to(dtype), extrinsics.to(dtype)
        points, poses, scale, ok = guarded_frames(surfaces, extrinsics)
        pair_ok = ok[:, :-1] & ok[:, 1:]
        masked = masked_copy(points, masks.to(dtype))
        fwd_sum, fwd_weight = _direction(
            points, masked, poses, scale, pair_ok, flows_forward, flows_forward_mask, forward=True
        )
        bwd_sum, bwd_weight = _direction(
            points, masked, poses, scale, pair_ok, flows_backward, flows_backward_mask, forward=False
        )
        return safe_ratio(fwd_sum + bwd_sum, fwd_weight + bwd_weight)
