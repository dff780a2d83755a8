"""Residual-based reweighting (IRLS) of a fit: moving hands and objects stop pulling the depth.

A pixel on a moving body has a flow no camera motion explains: its residual stays large whatever
the depth. At every step (once the rigid part has settled) each term's residuals e (pixels) are
turned into Cauchy weights w = 1 / (1 + (e / (c σ))²) with σ = 1.4826 · median(e) over the term's
valid entries (a robust scale of the static majority) and c = `FitConfig.irls_c`. The weights are
detached (iteratively reweighted least squares) and multiply the term's robust loss and the pose
fits' weights. `dynamic_mask` turns a pair's final weights into the clip's dynamic mask: pixels
whose residual exceeds c σ (w < 1/2).
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["cauchy_weights", "robust_scale"]


def robust_scale(error: Tensor, valid: Tensor, floor: float = 0.05, max_values: int = 16384) -> Tensor:
    """1.4826 · median of `error` where `valid` > 0.5 (a scalar, pixels), at least `floor`; over an evenly
    strided subset of at most `max_values` of them (the median of 16k values is exact enough, and cheap)."""
    values = error.detach()[valid > 0.5]
    if values.numel() == 0:
        return error.new_tensor(1.0)
    if values.numel() > max_values:
        values = values[:: values.numel() // max_values]
    return (1.4826 * values.median()).clamp_min(floor)


def cauchy_weights(error: Tensor, scale: Tensor) -> Tensor:
    """Detached IRLS weights 1 / (1 + (error / scale)²) in (0, 1], the shape of `error` (pixels); scale = c · σ."""
    return 1.0 / (1.0 + (error.detach() / scale).square())
