"""Pinhole camera: pixel grids, unprojection/projection, intrinsics conversions.

Conventions (docs/conventions.md): OpenCV camera frame (x right, y down, z forward), z-depth,
pixel (i, j) has its centre at (i + 0.5, j + 0.5) in continuous pixel coordinates and at
((i + 0.5) / W, (j + 0.5) / H) in normalized coordinates. Pixel intrinsics act on pixel
coordinates, normalized intrinsics (fx/W, fy/H, cx/W, cy/H) on normalized coordinates.

Batching rule for intrinsics: the batch dimensions of `K (..., 3, 3)` are aligned to the LEFT
of the other argument's batch dimensions; missing trailing dimensions are broadcast. So
`unproject(depth (B, F, H, W), K (B, F, 3, 3))` and `project(points (B, F, H, W, 3), K (B, F, 3, 3))`
both work without inserting singleton dimensions by hand (a K of shape (3, 3) serves all).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

IntrinsicsArray = Tensor | np.ndarray  # (..., 3, 3), numpy or torch: the intrinsics conversions take either

__all__ = [
    "crop_intrinsics",
    "denormalize_intrinsics",
    "normalize_intrinsics",
    "pixel_grid",
    "project",
    "resize_intrinsics",
    "unproject",
]


def _broadcast_shapes(*shapes: tuple[int, ...]) -> tuple[int, ...]:
    """Broadcast shape of `shapes` (numpy rules; avoids torch.broadcast_shapes' slow first import)."""
    return tuple(int(n) for n in np.broadcast_shapes(*(tuple(s) for s in shapes)))


def _linalg_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for half/bfloat16 (torch.linalg has no low-precision kernels), else `dtype`."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _expand_right(matrix: Tensor, batch_ndim: int) -> Tensor:
    """Insert singleton dims before the last two so `matrix` has `batch_ndim` batch dims (left-aligned)."""
    extra = batch_ndim - (matrix.ndim - 2)
    if extra < 0:
        raise ValueError(
            f"matrix has more batch dimensions ({matrix.ndim - 2}, shape {tuple(matrix.shape)}) than the "
            f"data it applies to ({batch_ndim})"
        )
    for _ in range(extra):
        matrix = matrix.unsqueeze(-3)
    return matrix


def _check_matrix(name: str, matrix: Tensor, size: int) -> None:
    if matrix.ndim < 2 or matrix.shape[-2:] != (size, size):
        raise ValueError(f"{name} must have shape (..., {size}, {size}), got {tuple(matrix.shape)}")


def pixel_grid(
    height: int,
    width: int,
    *,
    normalized: bool,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Pixel centres as (H, W, 2) xy: (i + 0.5, j + 0.5), divided by (W, H) if `normalized`."""
    if height < 1 or width < 1:
        raise ValueError(f"pixel_grid needs a positive size, got height={height}, width={width}")
    dtype = dtype or torch.get_default_dtype()
    x = torch.arange(width, dtype=dtype, device=device) + 0.5
    y = torch.arange(height, dtype=dtype, device=device) + 0.5
    if normalized:
        x = x / width
        y = y / height
    grid_y, grid_x = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([grid_x, grid_y], dim=-1)


def unproject(depth: Tensor, K: Tensor, *, normalized: bool) -> Tensor:
    """Camera-space points (..., H, W, 3) from z-depth (..., H, W) at the pixel centres.

    `K` (..., 3, 3) is normalized (acts on normalized coordinates) if `normalized`, else in pixels;
    its batch dims are a left-aligned prefix of depth's leading dims. Point = z · K⁻¹ [u, v, 1].
    """
    _check_matrix("K", K, 3)
    if depth.ndim < 2:
        raise ValueError(f"depth must have shape (..., H, W), got {tuple(depth.shape)}")
    height, width = depth.shape[-2:]
    dtype = torch.promote_types(depth.dtype, K.dtype)
    grid = pixel_grid(height, width, normalized=normalized, dtype=dtype, device=depth.device)
    homogeneous = torch.cat([grid, torch.ones_like(grid[..., :1])], dim=-1)  # (H, W, 3)
    K_inv = _expand_right(torch.linalg.inv(K.to(_linalg_dtype(dtype))).to(dtype), depth.ndim - 2)  # (..., 3, 3)
    rays = torch.einsum("...ij,hwj->...hwi", K_inv, homogeneous)
    return rays * depth.to(dtype)[..., None]


def project(points: Tensor, K: Tensor, *, normalized: bool, eps: float = 1e-8) -> tuple[Tensor, Tensor]:
    """Project camera-space points (..., 3): returns (xy (..., 2), z (...)).

    xy is in normalized coordinates if `normalized` (with normalized K), else pixels. `K`'s batch
    dims are a left-aligned prefix of points' leading dims. Points with |z| < eps are divided by
    eps instead (finite but meaningless xy): use `z > 0` to mask points behind the camera.
    """
    _check_matrix("K", K, 3)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    dtype = torch.promote_types(points.dtype, K.dtype)
    K = _expand_right(K.to(dtype), points.ndim - 1)
    image = torch.einsum("...ij,...j->...i", K, points.to(dtype))
    z = points[..., 2].to(dtype)
    safe_z = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    return image[..., :2] / safe_z[..., None], z


def _scale_rows(K: Tensor, sx: float | Tensor, sy: float | Tensor) -> Tensor:
    scale = torch.ones((*K.shape[:-2], 3, 1), dtype=K.dtype, device=K.device)
    scale[..., 0, 0] = sx
    scale[..., 1, 0] = sy
    return K * scale


def _float_copy(K: IntrinsicsArray) -> IntrinsicsArray:
    if isinstance(K, np.ndarray):
        return K.astype(np.result_type(K.dtype, np.float32), copy=True)
    return K.clone() if K.is_floating_point() else K.to(torch.get_default_dtype())


def normalize_intrinsics(K_pixels: IntrinsicsArray, height: int, width: int) -> IntrinsicsArray:
    """Pixel K (..., 3, 3) → normalized K (first row / W, second row / H) for an H×W image.

    THE pixel→normalized conversion (numpy array or torch tensor in, the same kind and float dtype out;
    integer input becomes float32 / torch's default dtype). Divides (not × 1/W), so the result is the
    correctly rounded quotient in the input's precision."""
    _check_matrix("K_pixels", K_pixels, 3)
    K = _float_copy(K_pixels)
    K[..., 0, :] /= width
    K[..., 1, :] /= height
    return K


def denormalize_intrinsics(K_normalized: IntrinsicsArray, height: int, width: int) -> IntrinsicsArray:
    """Normalized K (..., 3, 3) → pixel K for an H×W image (first row · W, second row · H); numpy or torch
    in, the same kind out (`normalize_intrinsics`' inverse)."""
    _check_matrix("K_normalized", K_normalized, 3)
    K = _float_copy(K_normalized)
    K[..., 0, :] *= width
    K[..., 1, :] *= height
    return K


def resize_intrinsics(K_pixels: Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> Tensor:
    """Pixel K after resizing the image from (H, W) to (H', W'): fx, cx · W'/W; fy, cy · H'/H.

    Continuous coordinates (no half-pixel shift), matching torch `interpolate(align_corners=False)`
    and cv2.resize.
    """
    _check_matrix("K_pixels", K_pixels, 3)
    (h0, w0), (h1, w1) = from_hw, to_hw
    if min(h0, w0, h1, w1) <= 0:
        raise ValueError(f"resize_intrinsics needs positive sizes, got from_hw={from_hw}, to_hw={to_hw}")
    return _scale_rows(K_pixels, w1 / w0, h1 / h0)


def crop_intrinsics(K_pixels: Tensor, top: int | float, left: int | float) -> Tensor:
    """Pixel K after cropping the image at (top, left): cx − left, cy − top."""
    _check_matrix("K_pixels", K_pixels, 3)
    shift = torch.zeros_like(K_pixels)
    shift[..., 0, 2] = left
    shift[..., 1, 2] = top
    # For a general K with last row [0, 0, 1]: K' = [[1, 0, -left], [0, 1, -top], [0, 0, 1]] @ K.
    return K_pixels - shift * K_pixels[..., 2:3, 2:3]
