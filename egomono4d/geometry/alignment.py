"""Weighted rigid (Kabsch/Procrustes) and scaled rigid (Umeyama) point-set fits.

Both solve `dst ≈ [s] R src + t` in the weighted least-squares sense, batched over leading dims:
  1. w ← max(w, 0); points with a non-finite coordinate (in src or dst) or weight get w = 0
     (and are replaced by 0 so no NaN reaches the sums);
  2. normalized weights ŵ = w / Σw; centroids p̄ = Σ ŵ src, q̄ = Σ ŵ dst;
  3. cross-covariance C = Σ ŵ (dst − q̄)(src − p̄)ᵀ; SVD C = U S Vᵀ;
  4. R = U diag(1, 1, sign(det U · det Vᵀ)) Vᵀ (determinant fix; sign 0 → +1);
  5. (Umeyama) s = trace(diag(S) D) / Σ ŵ |src − p̄|²;   t = q̄ − s R p̄.

Relation to the reference (`egomono4d/model/procrustes.py`, `align_rigid` / `align_scaled_rigid`):
same centroid, covariance (up to the positive factor Σw, which changes neither U, V nor s), SVD and
sign fix. Differences: the reference divides by (Σw + 1e-8) for the centroids (ours: exact Σw; the
relative difference is 1e-8/Σw, far below 1e-4 for any real weight sum), and it has no degenerate-
case handling (it returns whatever the SVD gives, possibly NaN). The reference's `s` uses
Σ w (q − q̄)·R(p − p̄), which equals trace(diag(S) D) exactly.

Degenerate input — defined results, never NaN, `valid=False`:
  * fewer than 3 points with positive weight, or Σw = 0 (underdetermined): identity
    (rotation I, translation 0, scale 1);
  * all weighted points coincide (C = 0): rotation I, scale 1, translation q̄ − p̄;
  * collinear points (rank C ≤ 1, i.e. S₁ ≤ tol · S₀): the rotation about the line is ambiguous;
    a proper rotation aligning the lines is returned (scale and translation as usual), and no
    gradient flows through that rotation (it would be undefined);
  * Umeyama with a (numerically) zero fitted scale — s R src spreads less than 100 · eps of dst's magnitude
    sqrt(Σŵ|q|²), i.e. dst is one point up to rounding; relative to dst's coordinates, so that a fit between
    different units (s = 1e-4) stays valid: treated like coincident points.
`tol` is 1000 · machine epsilon of the dtype. Planar (rank-2) configurations are well posed.

Inputs in float16/bfloat16 are fitted in float32 (torch.linalg has no low-precision SVD) and the
results are float32. The SVD path is differentiable (gradcheck-able in float64 for well-conditioned input); degenerate
batch elements run through the SVD on a safe stand-in matrix so their gradients are finite (zero).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .camera import _broadcast_shapes, _linalg_dtype
from .finite import all_finite
from .transforms import make_transform

__all__ = ["RigidFit", "Sim3Fit", "weighted_procrustes", "weighted_umeyama"]


class RigidFit(NamedTuple):
    """dst ≈ R src + t. matrix (..., 4, 4), rotation (..., 3, 3), translation (..., 3), valid (...) bool."""

    matrix: Tensor
    rotation: Tensor
    translation: Tensor
    valid: Tensor


class Sim3Fit(NamedTuple):
    """dst ≈ s R src + t. matrix (..., 4, 4) = [[sR, t], [0, 1]], scale (...), rotation, translation, valid."""

    matrix: Tensor
    scale: Tensor
    rotation: Tensor
    translation: Tensor
    valid: Tensor


class _Core(NamedTuple):
    rotation: Tensor
    singular: Tensor  # (..., 3) singular values of C
    sign: Tensor  # (...) determinant fix
    src_centroid: Tensor
    dst_centroid: Tensor
    src_variance: Tensor  # Σ ŵ |src − p̄|²
    dst_variance: Tensor  # Σ ŵ |dst − q̄|²
    underdetermined: Tensor
    coincident: Tensor
    collinear: Tensor


def _prepare(src: Tensor, dst: Tensor, weights: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    if src.ndim < 2 or src.shape[-1] != 3:
        raise ValueError(f"src must have shape (..., N, 3), got {tuple(src.shape)}")
    if dst.ndim < 2 or dst.shape[-1] != 3:
        raise ValueError(f"dst must have shape (..., N, 3), got {tuple(dst.shape)}")
    if src.shape[-2] != dst.shape[-2]:
        raise ValueError(f"src and dst must have the same number of points, got {src.shape[-2]} and {dst.shape[-2]}")
    dtype = torch.promote_types(src.dtype, dst.dtype)
    if weights is not None:
        dtype = torch.promote_types(dtype, weights.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    dtype = _linalg_dtype(dtype)  # half/bfloat16 inputs are fitted in float32
    src, dst = src.to(dtype), dst.to(dtype)
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=dtype, device=src.device)
    else:
        if weights.shape[-1:] != src.shape[-2:-1] and weights.shape[-1] != 1:
            raise ValueError(
                f"weights must have shape (..., N) with N={src.shape[-2]}, got {tuple(weights.shape)}"
            )
        weights = weights.to(dtype)
    batch = _broadcast_shapes(src.shape[:-2], dst.shape[:-2], weights.shape[:-1])
    n = src.shape[-2]
    src = src.expand(*batch, n, 3)
    dst = dst.expand(*batch, n, 3)
    weights = weights.expand(*batch, n)
    if not all_finite(src, dst, weights):  # one reduction per input; the mask only when something is not finite
        finite = torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1) & torch.isfinite(weights)
        zero = torch.zeros((), dtype=dtype, device=src.device)
        src = torch.where(finite[..., None], src, zero)
        dst = torch.where(finite[..., None], dst, zero)
        weights = torch.where(finite, weights, zero)
    return src, dst, weights.clamp_min(0)


def _fit_core(src: Tensor, dst: Tensor, weights: Tensor) -> _Core:
    dtype = src.dtype
    eps = torch.finfo(dtype).eps
    count = torch.count_nonzero(weights, dim=-1)  # weights are ≥ 0 here
    total = weights.sum(-1)
    underdetermined = (count < 3) | ~(total > 0)
    w = weights / torch.where(underdetermined, torch.ones_like(total), total)[..., None]
    # Weighted sums over the points as (1 × N) @ (N × 3) and (3 × N) @ (N × 3) matmuls (one pass each).
    # Matmuls accumulate in the input precision, so the points are first centred on a rough centroid c
    # (detached: everything below is exactly invariant to c) and the exact centroid is c + Σ ŵ (p − c).
    with torch.no_grad():
        src_rough = (w[..., None, :] @ src).detach()  # (..., 1, 3)
        dst_rough = (w[..., None, :] @ dst).detach()
    src_c = src - src_rough
    dst_c = dst - dst_rough
    src_mean = (w[..., None, :] @ src_c)[..., 0, :]  # ≈ 0: centroid offset from c
    dst_mean = (w[..., None, :] @ dst_c)[..., 0, :]
    src_centroid = src_rough[..., 0, :] + src_mean
    dst_centroid = dst_rough[..., 0, :] + dst_mean
    weighted_dst = dst_c * w[..., None]
    covariance = weighted_dst.transpose(-1, -2) @ src_c - dst_mean[..., :, None] * src_mean[..., None, :]
    src_variance = torch.diagonal((src_c * w[..., None]).transpose(-1, -2) @ src_c, dim1=-2, dim2=-1).sum(-1)
    src_variance = (src_variance - (src_mean * src_mean).sum(-1)).clamp_min(0)
    dst_variance = torch.diagonal(weighted_dst.transpose(-1, -2) @ dst_c, dim1=-2, dim2=-1).sum(-1)
    dst_variance = dst_variance - (dst_mean * dst_mean).sum(-1)

    with torch.no_grad():
        singular_nograd = torch.linalg.svdvals(covariance)
        spread = torch.sqrt(src_variance * dst_variance.clamp_min(0))
        coincident = ~underdetermined & ~(singular_nograd[..., 0] > 1e3 * eps * spread)
        collinear = ~underdetermined & ~coincident & ~(singular_nograd[..., 1] > 1e3 * eps * singular_nograd[..., 0])

    eye = torch.eye(3, dtype=dtype, device=src.device)
    stand_in = torch.diag(torch.tensor([3.0, 2.0, 1.0], dtype=dtype, device=src.device))
    safe = torch.where(collinear[..., None, None], covariance.detach(), covariance)
    safe = torch.where((underdetermined | coincident)[..., None, None], stand_in, safe)
    u, singular, vt = torch.linalg.svd(safe)
    sign = torch.sign(torch.linalg.det(u) * torch.linalg.det(vt)).detach()
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    fix = torch.cat([torch.ones_like(singular[..., :2]), sign[..., None]], dim=-1)
    rotation = (u * fix[..., None, :]) @ vt
    rotation = torch.where((underdetermined | coincident)[..., None, None], eye, rotation)
    singular = torch.where((underdetermined | coincident)[..., None], torch.zeros_like(singular), singular)
    return _Core(
        rotation, singular, sign, src_centroid, dst_centroid, src_variance, dst_variance.detach().clamp_min(0),
        underdetermined, coincident, collinear,
    )


def weighted_procrustes(src: Tensor, dst: Tensor, weights: Tensor | None = None) -> RigidFit:
    """Weighted rigid fit dst ≈ R src + t (Kabsch with determinant fix).

    src, dst: (..., N, 3); weights: (..., N) ≥ 0 or None (uniform); leading dims broadcast.
    Degenerate cases and the relation to the reference are in the module docstring.
    """
    src, dst, weights = _prepare(src, dst, weights)
    core = _fit_core(src, dst, weights)
    translation = core.dst_centroid - torch.einsum("...ij,...j->...i", core.rotation, core.src_centroid)
    translation = torch.where(core.underdetermined[..., None], torch.zeros_like(translation), translation)
    valid = ~(core.underdetermined | core.coincident | core.collinear)
    return RigidFit(make_transform(core.rotation, translation), core.rotation, translation, valid)


def weighted_umeyama(src: Tensor, dst: Tensor, weights: Tensor | None = None) -> Sim3Fit:
    """Weighted similarity fit dst ≈ s R src + t (Umeyama 1991 with determinant fix).

    src, dst: (..., N, 3); weights: (..., N) ≥ 0 or None (uniform). Returns scale > 0 always
    (1 where degenerate). Degenerate cases are in the module docstring.
    """
    src, dst, weights = _prepare(src, dst, weights)
    core = _fit_core(src, dst, weights)
    eps = torch.finfo(src.dtype).eps
    fix = torch.cat([torch.ones_like(core.singular[..., :2]), core.sign[..., None]], dim=-1)
    numerator = (core.singular * fix).sum(-1)
    degenerate = core.underdetermined | core.coincident
    safe_variance = torch.where(degenerate | ~(core.src_variance > 0), torch.ones_like(numerator), core.src_variance)
    scale = numerator / safe_variance
    # Numerically zero relative to dst's own coordinates, never in absolute units: the fitted s R src spreads less
    # than 100 ulps of dst's magnitude (dst is one point up to rounding). s = 1e-4 is a real fit when src is in
    # other units than dst: an absolute s <= 1e3·eps (1.2e-4 in float32) flagged a network's depth 8,000x the
    # prior's as degenerate, and the shape loss read 0 while the network trained.
    with torch.no_grad():
        dst_magnitude = torch.sqrt(core.dst_variance + (core.dst_centroid * core.dst_centroid).sum(-1))
        zero_scale = ~degenerate & ~(scale * torch.sqrt(core.src_variance) > 100 * eps * dst_magnitude)
    degenerate = degenerate | zero_scale
    scale = torch.where(degenerate, torch.ones_like(scale), scale)
    rotation = torch.where(zero_scale[..., None, None], torch.eye(3, dtype=src.dtype, device=src.device), core.rotation)
    translation = core.dst_centroid - scale[..., None] * torch.einsum("...ij,...j->...i", rotation, core.src_centroid)
    translation = torch.where(core.underdetermined[..., None], torch.zeros_like(translation), translation)
    valid = ~(degenerate | core.collinear)
    return Sim3Fit(make_transform(rotation, translation, scale), scale, rotation, translation, valid)
