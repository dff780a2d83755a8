"""Shape loss: each frame's predicted points, similarity-aligned to the prior's points, should match them.

Reference (`loss/loss_shape.py` + `model/procrustes.align_scaled_rigid`): per frame, a weighted scaled rigid
fit X̃ ≈ s R X + t of the predicted camera-space points X to the frozen prior points X̃, with weights
`non_flying` only (not the static masks); the fit is **not detached** (gradients flow through the SVD);
then Σ w ‖s R X + t − X̃‖² / Σ w, pooled over the whole batch (all frames and rows together).

The fit is `egomono4d.geometry.weighted_umeyama`, the same estimator (centroids with Σw instead of
Σw + 1e-8, scale as trace(diag(S)·D) / Σ ŵ‖X − X̄‖², equal to the reference's Σ w (X̃ − X̃̄)·R(X − X̄) /
Σ w ‖X − X̄‖²). Guards: a degenerate frame (non-finite points, or a fit `weighted_umeyama` flags invalid:
fewer than 3 weighted points, coincident or collinear points) gets zero weight; weights are clamped to
[0, ∞).
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from ..geometry import weighted_umeyama
from .common import frame_validity, loss_dtype, safe_ratio, safe_surfaces


def shape_loss(
    surfaces: Float[Tensor, "batch frame height width 3"],
    prior_points: Float[Tensor, "batch frame height width 3"],
    non_flying: Float[Tensor, "batch frame height width"],
) -> Float[Tensor, ""]:
    """Weighted squared distance (prior's units², e.g. m²) after a per-frame Sim(3) fit to the prior.

    surfaces:     predicted camera-space points (any scale)
    prior_points: the prior's camera-space points (e.g. UniDepth's, metres)
    non_flying:   per-pixel weight, 1 − flying pixel of the prior depth (in [0, 1])
    """
    if surfaces.shape != prior_points.shape or surfaces.ndim != 5 or surfaces.shape[-1] != 3:
        raise ValueError(
            f"shape_loss: surfaces {tuple(surfaces.shape)} and prior_points {tuple(prior_points.shape)} "
            "must both be (B, F, H, W, 3)"
        )
    if non_flying.shape != surfaces.shape[:-1]:
        raise ValueError(f"shape_loss: non_flying must be {tuple(surfaces.shape[:-1])}, got {tuple(non_flying.shape)}")
    dtype = loss_dtype(surfaces, prior_points)
    with torch.autocast(surfaces.device.type, enabled=False):
        surfaces, prior_points = surfaces.to(dtype), prior_points.to(dtype)
        weights = non_flying.to(dtype).clamp_min(0)
        valid = frame_validity(surfaces) & frame_validity(prior_points) & torch.isfinite(weights).flatten(2).all(-1)
        surfaces = safe_surfaces(surfaces, valid)
        prior_points = safe_surfaces(prior_points, valid)
        weights = torch.where(valid[..., None, None], weights, torch.zeros((), dtype=dtype, device=weights.device))

        b, f, h, w, _ = surfaces.shape
        src = surfaces.reshape(b * f, h * w, 3)
        dst = prior_points.reshape(b * f, h * w, 3)
        flat_weights = weights.reshape(b * f, h * w)
        fit = weighted_umeyama(src, dst, flat_weights)
        frame_weight = fit.valid.to(dtype)[:, None] * flat_weights  # degenerate fits: zero weight
        aligned = torch.einsum("nij,npj->npi", fit.matrix[:, :3, :3], src) + fit.matrix[:, None, :3, 3]
        residual = ((aligned - dst) ** 2).sum(-1)
        return safe_ratio((residual * frame_weight).sum(), frame_weight.sum())
