"""Pieces the EgoMono4D training losses share: the source-frame scale, the 1e12 drop test, frame validity.

Reference behaviour kept here (`egomono4d/misc/fly.py`, `loss/loss_flow_3d.py`, `loss/loss_tracking_3d.py`
of the public reference):
- **Scale** of a frame = √λmax, the square root of the largest eigenvalue of the covariance of *all* its
  H·W camera-space points (divided by H·W, not detached: gradients flow through `eigh`).
- **Drop test** ("1e12 masking"): the points whose `masks` < 0.9 are replaced by 1e12, the copy and the
  original are sampled at the same positions (bilinear, border padding, align_corners=False), and a sample
  whose two versions differ by more than 1e-4 (Euclidean) is "touched by a masked point". The flow and
  tracking losses drop such a pixel / track in **all** pairs of its row as soon as it is touched in any
  pair / frame. Any nonzero bilinear weight on a masked point makes the difference ≥ 1e12 × that weight,
  so in practice a sample is dropped iff one of its (up to four) support points is masked.

Guards the reference does not have (they change nothing on well-posed input):
- a frame is *degenerate* when one of its points or its pose is not finite, or when its scale is not
  positive (all points coincide, e.g. zero depth). Its pairs get zero weight; the values entering the
  arithmetic are replaced by finite stand-ins *before* any division or `sqrt`, so the loss stays finite
  and no NaN reaches the gradients (a `where` after the fact would still give 0·inf = NaN in backward).
- a loss whose weights sum to zero is 0 (the reference's `sum / (valid or 1)`).

Everything here runs in float32 (or float64 if given) with autocast disabled: 1e12 overflows float16.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor

INF = 1e12
"""Value written into masked points before the drop test (reference `INF`)."""

DROP_THRESHOLD = 1e-4
"""A sample moved by more than this (Euclidean, in point units) by the 1e12 masking is dropped."""

MASK_THRESHOLD = 0.9
"""Points whose `masks` value is below this are masked (reference `conf_threshold`)."""

_MIN_VARIANCE = 1e-20
"""λmax at or below this (squared point units) marks a frame degenerate: its scale would be ~0."""


def loss_dtype(*tensors: Tensor) -> torch.dtype:
    """float32, or float64 when any input is float64 (for gradchecks); never a half type."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32


def frame_validity(
    surfaces: Float[Tensor, "batch frame height width 3"],
    extrinsics: Float[Tensor, "batch frame 4 4"] | None = None,
) -> Bool[Tensor, "batch frame"]:
    """True for frames whose points (and pose, if given) are all finite. No gradient."""
    with torch.no_grad():
        valid = torch.isfinite(surfaces).flatten(2).all(-1)
        if extrinsics is not None:
            valid = valid & torch.isfinite(extrinsics).flatten(2).all(-1)
    return valid


def safe_surfaces(
    surfaces: Float[Tensor, "batch frame height width 3"], valid: Bool[Tensor, "batch frame"]
) -> Float[Tensor, "batch frame height width 3"]:
    """Surfaces with degenerate frames replaced by zeros (no gradient reaches those frames)."""
    if bool(valid.all()):
        return surfaces
    return torch.where(valid[..., None, None, None], surfaces, torch.zeros((), dtype=surfaces.dtype, device=surfaces.device))


def safe_extrinsics(extrinsics: Float[Tensor, "batch frame 4 4"], valid: Bool[Tensor, "batch frame"]) -> Tensor:
    """Camera-to-world poses with degenerate frames replaced by the identity."""
    if bool(valid.all()):
        return extrinsics
    eye = torch.eye(4, dtype=extrinsics.dtype, device=extrinsics.device)
    return torch.where(valid[..., None, None], extrinsics, eye)


def frame_scale(
    surfaces: Float[Tensor, "batch frame height width 3"],
) -> tuple[Float[Tensor, "batch frame"], Bool[Tensor, "batch frame"]]:
    """(√λmax of each frame's point covariance, positive) and whether it is usable.

    surfaces: camera-space points (any units; the scale is in the same units), finite (see
    `safe_surfaces`). The covariance is over all H·W points, divided by H·W (reference
    `calculate_scale_torch`); the scale is differentiable (not detached). Frames with λmax ≤ 1e-20
    get scale 1 and `usable=False`, so dividing by the scale never produces inf.
    """
    b, f, h, w, _ = surfaces.shape
    flat = surfaces.reshape(b * f, h * w, 3)
    centred = flat - flat.mean(dim=1, keepdim=True)
    covariance = torch.bmm(centred.transpose(1, 2), centred) / (h * w)
    eigenvalues, _ = torch.linalg.eigh(covariance)  # ascending; only eigenvalues get gradients
    largest = eigenvalues[:, -1].reshape(b, f)
    usable = largest.detach() > _MIN_VARIANCE
    safe = torch.where(usable, largest, torch.ones_like(largest))
    return safe.sqrt(), usable


def masked_copy(
    surfaces: Float[Tensor, "batch frame height width 3"], masks: Float[Tensor, "batch frame height width"]
) -> Float[Tensor, "batch frame height width 3"]:
    """Detached copy of `surfaces` with the points whose mask < 0.9 set to 1e12 (the drop test's input)."""
    with torch.no_grad():
        return torch.where((masks < MASK_THRESHOLD)[..., None], torch.full((), INF, dtype=surfaces.dtype,
                                                                            device=surfaces.device), surfaces)


def sample_points(
    points: Float[Tensor, "batch frame height width 3"], xy: Float[Tensor, "batch frame n 2"]
) -> Float[Tensor, "batch frame n 3"]:
    """Bilinear samples of per-frame point maps at normalized positions xy (pixel centres at (i+0.5)/W).

    `grid_sample(padding_mode="border", align_corners=False)` on grid = 2·xy − 1, as the reference's flow
    and tracking losses sample the surfaces.
    """
    b, f, h, w, _ = points.shape
    n = xy.shape[2]
    sampled = F.grid_sample(
        points.reshape(b * f, h, w, 3).permute(0, 3, 1, 2),
        (xy * 2 - 1).reshape(b * f, 1, n, 2).to(points.dtype),
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )  # (B·F, 3, 1, n)
    return sampled[:, :, 0].transpose(1, 2).reshape(b, f, n, 3)


def touched_by_mask(
    surfaces: Float[Tensor, "batch frame height width 3"],
    masked: Float[Tensor, "batch frame height width 3"],
    xy: Float[Tensor, "batch frame n 2"],
) -> Bool[Tensor, "batch n"]:
    """The drop test: True where the 1e12 copy's sample differs from the original's by > 1e-4 in ANY frame.

    surfaces / masked: original points and `masked_copy` of them; xy: (B, F', n, 2) normalized sample
    positions, one set per frame (pair). Returns (B, n), the same for all frames of a row. No gradient.
    """
    with torch.no_grad():
        error = torch.linalg.vector_norm(sample_points(masked, xy) - sample_points(surfaces.detach(), xy), dim=-1)
        return (error > DROP_THRESHOLD).any(dim=1)


def safe_ratio(numerator: Tensor, denominator: Tensor) -> Tensor:
    """numerator / denominator, or numerator / 1 when the denominator is 0 (reference `x / (d or 1)`)."""
    return numerator / torch.where(denominator > 0, denominator, torch.ones_like(denominator))


def check_frames(loss: str, surfaces: Tensor, extrinsics: Tensor, masks: Tensor, min_frames: int = 1) -> None:
    """ValueError naming `loss` unless surfaces (B, F, H, W, 3) with F >= min_frames, extrinsics (B, F, 4, 4)
    and masks (B, F, H, W) agree."""
    if surfaces.ndim != 5 or surfaces.shape[-1] != 3 or surfaces.shape[1] < min_frames:
        at_least = f" with F >= {min_frames}" if min_frames > 1 else ""
        raise ValueError(f"{loss}: surfaces must be (B, F, H, W, 3){at_least}, got {tuple(surfaces.shape)}")
    b, f, h, w, _ = surfaces.shape
    if extrinsics.shape != (b, f, 4, 4):
        raise ValueError(f"{loss}: extrinsics must be {(b, f, 4, 4)}, got {tuple(extrinsics.shape)}")
    if masks.shape != (b, f, h, w):
        raise ValueError(f"{loss}: masks must be {(b, f, h, w)}, got {tuple(masks.shape)}")


def guarded_frames(
    surfaces: Float[Tensor, "batch frame height width 3"], extrinsics: Float[Tensor, "batch frame 4 4"]
) -> tuple[Tensor, Tensor, Float[Tensor, "batch frame"], Bool[Tensor, "batch frame"]]:
    """The prologue of the flow and tracking losses: (points, poses, scale, ok).

    points / poses: the inputs with degenerate frames replaced by finite stand-ins (`safe_surfaces`,
    `safe_extrinsics`); scale: each frame's √λmax (`frame_scale`); ok: the frame is finite and its scale
    usable (pairs with a frame that is not ok get zero weight)."""
    valid = frame_validity(surfaces, extrinsics)
    points = safe_surfaces(surfaces, valid)
    poses = safe_extrinsics(extrinsics, valid)
    scale, usable = frame_scale(points)
    return points, poses, scale, valid & usable
