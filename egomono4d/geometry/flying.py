"""Flying pixels: depth discontinuities, where the depth gradient is large (relative or absolute).

Matches the reference (`egomono4d/misc/fly.py`, `detect_flying_pixels`): the gradient is
`numpy.gradient` of the depth map along rows and columns with unit (pixel) spacing — central
differences (d[i+1] − d[i−1]) / 2 inside, one-sided differences at the borders — and a pixel is
flying where sqrt(∂y² + ∂x²) > threshold. The threshold is absolute, in depth units per pixel
(reference: 0.03 in the demo, 0.05 in training), applied to the depth as given (the reference
applies it to each window's raw prediction, before any stitching scale).

Deliberate deviation (the default of the pipeline, `relative=True`): the gradient is divided by the
pixel's own depth, |∇d| / d > threshold, so the mask does not change when a window's depth is
multiplied by any factor (an up-to-scale network window and the same window in metres give the same
mask); at depth 1 both rules agree. Pixels with depth ≤ 0 are flying in the relative rule.

Deliberate addition: pixels with a non-finite depth, or whose gradient is not finite (a
non-finite neighbour used by the difference), are flying too. An axis of length 1 has zero gradient.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["depth_gradient_magnitude", "flying_pixel_mask"]


def _gradient(depth: Tensor, dim: int) -> Tensor:
    size = depth.shape[dim]
    if size < 2:
        return torch.zeros_like(depth)
    if depth.requires_grad and torch.is_grad_enabled():  # differentiable: built by concatenation
        first = depth.narrow(dim, 1, 1) - depth.narrow(dim, 0, 1)
        last = depth.narrow(dim, size - 1, 1) - depth.narrow(dim, size - 2, 1)
        if size == 2:
            return torch.cat([first, last], dim=dim)
        inner = (depth.narrow(dim, 2, size - 2) - depth.narrow(dim, 0, size - 2)) / 2
        return torch.cat([first, inner, last], dim=dim)
    # the same differences written into one output (no concatenation copies)
    out = torch.empty_like(depth)
    torch.sub(depth.narrow(dim, 1, 1), depth.narrow(dim, 0, 1), out=out.narrow(dim, 0, 1))
    torch.sub(depth.narrow(dim, size - 1, 1), depth.narrow(dim, size - 2, 1), out=out.narrow(dim, size - 1, 1))
    if size > 2:
        inner = out.narrow(dim, 1, size - 2)
        torch.sub(depth.narrow(dim, 2, size - 2), depth.narrow(dim, 0, size - 2), out=inner)
        inner.div_(2)
    return out


def depth_gradient_magnitude(depth: Tensor) -> Tensor:
    """|∇depth| (..., H, W) with numpy.gradient's differences (unit pixel spacing); differentiable (0 grad at 0).

    NaN where a difference reads a NaN depth (as numpy's sqrt(∂y² + ∂x²)): such a pixel's gradient is
    unknown, not 1 — callers compare it with `~(g <= threshold)` so an unknown gradient counts as an edge.
    """
    if depth.ndim < 2:
        raise ValueError(f"depth must have shape (..., H, W), got {tuple(depth.shape)}")
    grad_y = _gradient(depth, depth.ndim - 2)
    grad_x = _gradient(depth, depth.ndim - 1)
    squared = grad_y * grad_y + grad_x * grad_x
    # sqrt has an infinite derivative at 0: keep gradients finite (0 there); NaN passes through as NaN
    # (where(positive, ...) alone would have put sqrt(1) = 1 in its place)
    keep = (squared > 0) | torch.isnan(squared)
    root = torch.sqrt(torch.where(keep, squared, torch.ones_like(squared)))
    return torch.where(keep, root, torch.zeros_like(squared))


def flying_pixel_mask(depth: Tensor, threshold: float, *, relative: bool = False) -> Tensor:
    """Bool (..., H, W): True where |∇depth| > threshold (absolute, depth units per pixel; the
    reference) or, with `relative`, |∇depth| / depth > threshold (scale-free; per pixel), or where
    the depth or its gradient is not finite (or, relative, depth ≤ 0)."""
    if not threshold >= 0:
        raise ValueError(f"threshold must be a non-negative number, got {threshold}")
    if depth.ndim < 2:
        raise ValueError(f"depth must have shape (..., H, W), got {tuple(depth.shape)}")
    with torch.no_grad():  # a mask: the magnitude's values only (those of `depth_gradient_magnitude`)
        grad_y, grad_x = _gradient(depth, depth.ndim - 2), _gradient(depth, depth.ndim - 1)
        gradient = torch.sqrt(grad_y * grad_y + grad_x * grad_x)
        if relative:  # depth <= 0 (or NaN) is flying whatever the ratio
            return ~(gradient / depth <= threshold) | ~(depth > 0) | ~torch.isfinite(depth)
        return ~(gradient <= threshold) | ~torch.isfinite(depth)
