"""Value checks of a clip's numbers (not only their shapes): intrinsics, depth.

Intrinsics (pixel K of frames H x W): finite; fx, fy in [min_focal_ratio, max_focal_ratio] x max(H, W);
principal point inside the frame (0 <= cx <= W, 0 <= cy <= H); K[1, 0] = 0 and last row [0, 0, 1].
Depth (metres, z-depth): 0 or NaN = no depth at that pixel; every other value must be finite, > 0
and at most 65,504 (float16 max: outputs store depth as float16, so larger values are refused
instead of silently becoming inf). With `required=True` (depth.source: provided) every frame
needs at least one valid pixel.
Each check raises `ClipValidationError` naming the member and the field.
"""

from __future__ import annotations

import numpy as np

from egomono4d.io.clip import FLOAT16_MAX, ClipLimits
from egomono4d.io.failures import ClipValidationError


def validate_intrinsics(K: np.ndarray, hw: tuple[int, int], member: str, limits: ClipLimits) -> np.ndarray:
    """Check a (3, 3) or (T, 3, 3) pixel K against frames of size hw = (H, W); returns it as float64."""
    K = np.asarray(K, dtype=np.float64)
    H, W = int(hw[0]), int(hw[1])
    if K.shape[-2:] != (3, 3):
        raise ClipValidationError(f"{member}: intrinsics shape {K.shape}, expected (3, 3)", member=member)
    if not np.isfinite(K).all():
        raise ClipValidationError(f"{member}: intrinsics contain non-finite values", member=member)
    side = max(H, W)
    lo, hi = limits.min_focal_ratio * side, limits.max_focal_ratio * side
    for name, v in (("fx", K[..., 0, 0]), ("fy", K[..., 1, 1])):
        bad = (v < lo) | (v > hi)
        if bad.any():
            raise ClipValidationError(
                f"{member}: intrinsics {name}={float(v[bad].flat[0]):.6g} outside the sane range "
                f"[{lo:.6g}, {hi:.6g}] px for {W}x{H} frames (min/max_focal_ratio x max side)",
                member=member,
            )
    for name, v, size in (("cx", K[..., 0, 2], W), ("cy", K[..., 1, 2], H)):
        bad = (v < 0) | (v > size)
        if bad.any():
            raise ClipValidationError(
                f"{member}: intrinsics {name}={float(v[bad].flat[0]):.6g} is outside the frame [0, {size}] "
                f"({W}x{H} frames)",
                member=member,
            )
    last = K[..., 2, :]
    if not (np.abs(last - np.array([0.0, 0.0, 1.0])) < 1e-9).all() or not (np.abs(K[..., 1, 0]) < 1e-9).all():
        raise ClipValidationError(
            f"{member}: intrinsics must have last row [0, 0, 1] and K[1][0] = 0 (a pixel matrix "
            f"[[fx, s, cx], [0, fy, cy], [0, 0, 1]]), got last row {np.round(last.reshape(-1, 3)[0], 6).tolist()}",
            member=member,
        )
    return K


def validate_depth(depth: np.ndarray, member: str, *, required: bool = False) -> np.ndarray:
    """(T, H, W) float depth in metres -> float32 (NaN kept: no depth). See module doc for the rules."""
    if not np.issubdtype(depth.dtype, np.floating):
        raise ClipValidationError(f"{member}: dtype {depth.dtype} is not floating point (metres)", member=member)
    depth = depth.astype(np.float32, copy=False)
    nan = np.isnan(depth)
    if np.isinf(depth).any():
        raise ClipValidationError(f"{member}: depth contains infinite values (use 0 or NaN for no depth)",
                                  member=member)
    neg = depth < 0
    if neg.any():
        t = int(np.argwhere(neg)[0][0])
        raise ClipValidationError(
            f"{member}: negative depth {float(depth[neg].min()):.6g} (frame {t}); depth is z-depth in metres "
            "> 0, 0 or NaN = no depth",
            member=member,
        )
    big = depth > FLOAT16_MAX
    if big.any():
        raise ClipValidationError(
            f"{member}: depth {float(depth[big].max()):.6g} m exceeds {FLOAT16_MAX:g} (float16 max, the "
            "output depth type)",
            member=member,
        )
    if required:
        valid = (~nan) & (depth > 0)
        per_frame = valid.reshape(valid.shape[0], -1).any(axis=1)
        if not per_frame.any():
            raise ClipValidationError(f"{member}: no valid depth (all values are 0 or NaN)", member=member)
        if not per_frame.all():
            missing = np.flatnonzero(~per_frame)
            raise ClipValidationError(
                f"{member}: frames {missing[:10].tolist()} have no valid depth (all 0 or NaN)", member=member
            )
    return depth


def check_float16_range(name: str, key: str, values: np.ndarray) -> None:
    """Raise `ClipValidationError` when a finite-or-inf value would not survive float16 storage."""
    finite_big = np.abs(values) > FLOAT16_MAX  # ±inf too; NaN compares False (one temporary, not three)
    if finite_big.any():
        worst = float(np.nanmax(np.abs(values[finite_big])))
        raise ClipValidationError(
            f"{key}: {name} value {worst:.6g} is beyond float16 range ({FLOAT16_MAX:g}); refusing to store "
            "it as inf",
            member=key,
        )
