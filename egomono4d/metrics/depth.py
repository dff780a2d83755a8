"""Video depth metrics: one least-squares scale and shift per sequence, then AbsRel, RMSE and δ.

Protocol (reference `egomono4d/eval/eval_depth.py` with MiDaS `compute_scale_and_shift`, followed):
  1. (s, b) = argmin Σ_valid (s · pred + b − gt)² over all valid pixels of all frames at once
     (closed-form 2×2 normal equations);
  2. d = s · pred + b; AbsRel = mean_valid |d − gt| / gt; RMSE = sqrt(mean_valid (d − gt)²);
     δ_θ = share of valid pixels with max(gt / d, d / gt) < θ, θ ∈ {1.025, 1.05, 1.1, 1.25, 1.25²};
  3. means are over pixels of the sequence (the reference pools pixels over its batch too).
Deviations: pixels with gt ≤ 0 or non-finite depth are never valid (the reference adds 1e-6 to
divisors instead); an aligned depth d ≤ 0 fails every δ (the reference's ratio would be negative
and count as a hit); a degenerate fit (constant prediction) gives s = 0, b = mean(gt) (the
reference returns s = b = 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egomono4d.metrics._inputs import as_float64, as_mask

DELTA_THRESHOLDS = (1.025, 1.05, 1.1, 1.25, 1.25**2)


@dataclass
class DepthMetrics:
    """AbsRel (%), RMSE (mm), δ (% per threshold) and the fitted scale and shift (metres)."""

    abs_rel_pct: float
    rmse_mm: float
    delta_pct: dict[float, float]
    scale: float
    shift: float
    num_pixels: int

    def as_dict(self) -> dict[str, float]:
        out = {"depth_abs_rel_pct": self.abs_rel_pct, "depth_rmse_mm": self.rmse_mm}
        out.update({f"depth_delta_{t:.4g}_pct": v for t, v in self.delta_pct.items()})
        return out


def fit_scale_shift(pred: Tensor, gt: Tensor, valid: Tensor) -> tuple[float, float]:
    """Least-squares (s, b) with s · pred + b ≈ gt over `valid` (all float64 / bool, same shape)."""
    p, g = pred[valid], gt[valid]
    a00, a01, a11 = (p * p).sum(), p.sum(), torch.tensor(float(p.numel()), dtype=torch.float64)
    b0, b1 = (p * g).sum(), g.sum()
    det = a00 * a11 - a01 * a01
    if not det > 1e-12 * max(float(a00 * a11), 1e-300):
        return 0.0, float(g.mean())
    return float((a11 * b0 - a01 * b1) / det), float((-a01 * b0 + a00 * b1) / det)


def video_depth_metrics(
    pred_depth: Tensor | np.ndarray,
    gt_depth: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    align: bool = True,
    thresholds: tuple[float, ...] = DELTA_THRESHOLDS,
) -> DepthMetrics:
    """Depth metrics of a predicted depth video (T, H, W) (any scale) against metric GT (T, H, W).

    valid: (T, H, W) bool pixels that count (e.g. not flying), intersected with gt > 0 and finite
    values. `align=False` evaluates the prediction as given (s = 1, b = 0). See the module docstring.
    """
    pred = as_float64("pred_depth", pred_depth)
    gt = as_float64("gt_depth", gt_depth)
    if pred.shape != gt.shape or pred.ndim < 2:
        raise ValueError(
            f"pred_depth {tuple(pred.shape)} and gt_depth {tuple(gt.shape)} must be equal (T, H, W)"
        )
    mask = as_mask("valid", valid, tuple(pred.shape)) & torch.isfinite(pred) & torch.isfinite(gt) & (gt > 0)
    n = int(mask.sum())
    if n == 0:
        raise ValueError("video_depth_metrics: no valid pixel (valid mask empty or gt depth <= 0 everywhere)")
    scale, shift = fit_scale_shift(pred, gt, mask) if align else (1.0, 0.0)
    d = scale * pred[mask] + shift
    g = gt[mask]
    err = (d - g).abs()
    ratio = torch.where(
        d > 0, torch.maximum(g / d.clamp_min(1e-300), d / g), torch.full_like(d, float("inf"))
    )
    return DepthMetrics(
        abs_rel_pct=100.0 * float((err / g).mean()),
        rmse_mm=1000.0 * float(err.square().mean().sqrt()),
        delta_pct={float(t): 100.0 * float((ratio < t).double().mean()) for t in thresholds},
        scale=scale,
        shift=shift,
        num_pixels=n,
    )
