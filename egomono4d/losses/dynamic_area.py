"""Mask (dynamic area) loss: the confidence masks should predict which correspondences are static.

Reference (`loss/loss_dynamic_area.py`): for pair (t, t+1), target = masks[t+1] · (masks[t] sampled at
xy + backward[t], bilinear, zeros padding, **align_corners=True** — on the (i + 0.5)/W pixel-centre grid,
so the warp is offset by half a pixel from the other losses' sampling; kept because it sets the numbers);
BCE(weights, target) summed and divided by B·(F−1)·H·W (every pixel counts, there is no weighting).

Kept / guarded:
- the target is clamped to [0, 1]: the bilinear warp of a binary mask can exceed 1 by float error
  (1.0000001), which `torch.nn.BCELoss` rejects;
- BCE runs in float32 with autocast off (`binary_cross_entropy` refuses autocast on CUDA); like torch's
  BCELoss, log terms are clamped at −100, so a weight of exactly 0 or 1 gives a finite loss;
- non-finite weights (a degenerate network output) count as 0.5 and get no gradient.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor

from ..geometry import pixel_grid
from .common import loss_dtype


def dynamic_area_target(
    masks: Float[Tensor, "batch frame height width"], flows_backward: Float[Tensor, "batch pair height width 2"]
) -> Float[Tensor, "batch pair height width"]:
    """The BCE target of pair (t, t+1): masks[t+1] · warp(masks[t], backward[t]), clamped to [0, 1]."""
    b, f, h, w = masks.shape
    if flows_backward.shape != (b, f - 1, h, w, 2):
        raise ValueError(
            f"dynamic_area_loss: flows_backward must be {(b, f - 1, h, w, 2)}, got {tuple(flows_backward.shape)}"
        )
    grid = pixel_grid(h, w, normalized=True, dtype=masks.dtype, device=masks.device) + flows_backward.to(masks.dtype)
    earlier = F.grid_sample(
        masks[:, :-1].reshape(b * (f - 1), 1, h, w), (grid * 2 - 1).reshape(b * (f - 1), h, w, 2),
        mode="bilinear", padding_mode="zeros", align_corners=True,
    ).reshape(b, f - 1, h, w)  # fmt: skip
    return (masks[:, 1:] * earlier).clamp(0.0, 1.0)


def dynamic_area_loss(
    weights: Float[Tensor, "batch pair height width"],
    masks: Float[Tensor, "batch frame height width"],
    flows_backward: Float[Tensor, "batch pair height width 2"],
) -> Float[Tensor, ""]:
    """Mean binary cross-entropy (nats per pixel) of the confidence masks against the warped static masks.

    weights:        predicted confidence of pair (t, t+1) on frame t+1's pixels, in [0, 1]
    masks:          min(static mask, non-flying) in [0, 1]
    flows_backward: normalized flow (pixels / (W, H)); backward[t]: t+1 → t
    """
    if masks.ndim != 4 or weights.shape != (masks.shape[0], masks.shape[1] - 1, *masks.shape[2:]):
        raise ValueError(
            f"dynamic_area_loss: weights must be (B, F-1, H, W) for masks (B, F, H, W) = {tuple(masks.shape)}, "
            f"got {tuple(weights.shape)}"
        )
    dtype = loss_dtype(weights, masks)
    with torch.autocast(weights.device.type, enabled=False):
        weights = weights.to(dtype)
        target = dynamic_area_target(masks.to(dtype), flows_backward)
        finite = torch.isfinite(weights)
        if not bool(finite.all()):
            weights = torch.where(finite, weights, torch.full((), 0.5, dtype=dtype, device=weights.device))
        bce = F.binary_cross_entropy(weights.clamp(0.0, 1.0), target, reduction="none")
        return bce.sum() / max(weights.numel(), 1)
