"""Camera consistency loss: two sub-clips of one clip should get the same intrinsics.

Reference (`loss/loss_cc.py`): rows 2k and 2k+1 of the batch are two sub-clips of the same clip; the loss
is the L1 difference of their **normalized** 3×3 intrinsics (all nine entries, so fx/W, fy/H, cx/W, cy/H
count; the constant entries give 0), summed and divided by (B/2)·F.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from .common import loss_dtype


def camera_consistency_loss(intrinsics: Float[Tensor, "batch frame 3 3"]) -> Float[Tensor, ""]:
    """Σ |K_2k − K_2k+1| / ((B/2)·F), dimensionless (normalized intrinsics). B must be even."""
    if intrinsics.ndim != 4 or intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"camera_consistency_loss: intrinsics must be (B, F, 3, 3), got {tuple(intrinsics.shape)}")
    b, f = intrinsics.shape[:2]
    if b % 2 != 0 or b == 0:
        raise ValueError(
            f"camera_consistency_loss: the batch must hold pairs of sub-clips (rows 2k, 2k+1), got B={b} rows"
        )
    with torch.autocast(intrinsics.device.type, enabled=False):
        intrinsics = intrinsics.to(loss_dtype(intrinsics))
        return (intrinsics[::2] - intrinsics[1::2]).abs().sum() / ((b // 2) * f)
