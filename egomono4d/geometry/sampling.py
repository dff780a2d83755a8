"""Bilinear sampling of per-pixel maps at continuous pixel coordinates."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["sample_bilinear"]


def sample_bilinear(image: Tensor, xy: Tensor) -> tuple[Tensor, Tensor]:
    """Sample image (..., H, W, C) at xy (..., N, 2) continuous **pixel** coordinates (centres at i + 0.5).

    Bilinear between pixel centres, border-clamped within half a pixel of the edge
    (`grid_sample(align_corners=False, padding_mode="border")`). Returns (values (..., N, C),
    inside (..., N) bool): inside is True where xy lies in the image span [0, W] × [0, H] and is
    finite; outside or non-finite samples return 0 values. Leading dims of image and xy must match.
    """
    if image.ndim < 3:
        raise ValueError(f"image must have shape (..., H, W, C), got {tuple(image.shape)}")
    if xy.ndim < 2 or xy.shape[-1] != 2:
        raise ValueError(f"xy must have shape (..., N, 2), got {tuple(xy.shape)}")
    lead = image.shape[:-3]
    if xy.shape[:-2] != lead:
        raise ValueError(f"leading dims differ: image {tuple(image.shape)} vs xy {tuple(xy.shape)}")
    height, width, channels = image.shape[-3:]
    dtype = torch.promote_types(image.dtype, xy.dtype)
    finite = torch.isfinite(xy).all(-1)
    xy = torch.where(finite[..., None], xy.to(dtype), torch.zeros((), dtype=dtype, device=xy.device))
    inside = finite & (xy[..., 0] >= 0) & (xy[..., 0] <= width) & (xy[..., 1] >= 0) & (xy[..., 1] <= height)
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=dtype, device=xy.device)
    grid = (xy * scale - 1).reshape(-1, xy.shape[-2], 1, 2)
    maps = image.to(dtype).reshape(-1, height, width, channels).permute(0, 3, 1, 2)
    sampled = F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False)
    values = sampled[..., 0].permute(0, 2, 1).reshape(*lead, xy.shape[-2], channels)
    values = torch.where(inside[..., None], values, torch.zeros((), dtype=dtype, device=values.device))
    return values, inside
