"""Rigid (SE(3)) and similarity (Sim(3)) transforms as 4×4 matrices.

Poses are camera-to-world `T_wc` (x_world = R x_cam + t). Sim(3) is `[[s R, t], [0, 1]]` with
s > 0, det R = +1 (x' = s R x + t). Every function batches over leading dims and accepts
float32/float64; all are differentiable.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .camera import _broadcast_shapes, _check_matrix, _expand_right, _linalg_dtype

__all__ = [
    "axis_angle_to_rotation",
    "chain_relative_poses",
    "decompose_sim3",
    "invert_transform",
    "make_transform",
    "orthonormalize_rotation",
    "relative_pose",
    "transform_points",
]


def make_transform(
    rotation: Tensor, translation: Tensor, scale: Tensor | float | None = None
) -> Tensor:
    """4×4 `[[s R, t], [0, 1]]` from rotation (..., 3, 3), translation (..., 3), optional scale (...)."""
    _check_matrix("rotation", rotation, 3)
    if translation.shape[-1] != 3:
        raise ValueError(f"translation must have shape (..., 3), got {tuple(translation.shape)}")
    linear = rotation
    if scale is not None:
        scale = torch.as_tensor(scale, dtype=rotation.dtype, device=rotation.device)
        linear = rotation * scale[..., None, None]
    batch = _broadcast_shapes(linear.shape[:-2], translation.shape[:-1])
    top = torch.cat([linear.expand(*batch, 3, 3), translation.expand(*batch, 3)[..., None]], dim=-1)
    bottom = torch.zeros(*batch, 1, 4, dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def invert_transform(T: Tensor) -> Tensor:
    """Inverse of an SE(3) or Sim(3) matrix (..., 4, 4): `[[R^T/s, −R^T t/s], [0, 1]]`.

    Uses A⁻¹ = Aᵀ / s² with s² = trace(AᵀA)/3, exact for SE(3)/Sim(3) (not for general affine).
    """
    _check_matrix("T", T, 4)
    linear = T[..., :3, :3]
    translation = T[..., :3, 3]
    scale_sq = (linear * linear).sum(dim=(-2, -1)) / 3.0
    linear_inv = linear.transpose(-1, -2) / scale_sq[..., None, None]
    translation_inv = -torch.einsum("...ij,...j->...i", linear_inv, translation)
    return make_transform(linear_inv, translation_inv)


def relative_pose(T_wa: Tensor, T_wb: Tensor) -> Tensor:
    """`T_ab = inv(T_wa) @ T_wb`: maps points of camera b into camera a (camera-to-world inputs)."""
    return invert_transform(T_wa) @ T_wb


def chain_relative_poses(rel: Tensor) -> Tensor:
    """Camera-to-world poses (..., F, 4, 4) from relative poses rel (..., F-1, 4, 4), rel[t] = T_{t,t+1}.

    T_w0 = I and T_w(t+1) = T_wt @ rel[t]; F-1 may be 0 (returns one identity pose).
    """
    if rel.ndim < 3 or rel.shape[-2:] != (4, 4):
        raise ValueError(f"rel must have shape (..., F-1, 4, 4), got {tuple(rel.shape)}")
    eye = torch.eye(4, dtype=rel.dtype, device=rel.device).expand(*rel.shape[:-3], 4, 4)
    poses = [eye]
    for step in range(rel.shape[-3]):
        poses.append(poses[-1] @ rel[..., step, :, :])
    return torch.stack(poses, dim=-3)


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply T (..., 4, 4) (SE(3), Sim(3) or affine) to points (..., N, 3) → (..., N, 3).

    T's batch dims are a left-aligned prefix of points' leading dims (so T (B, F, 4, 4) applies to
    points (B, F, N, 3) and to points (B, F, H, W, 3)).
    """
    _check_matrix("T", T, 4)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    dtype = torch.promote_types(T.dtype, points.dtype)
    T = _expand_right(T.to(dtype), points.ndim - 1)
    return torch.einsum("...ij,...j->...i", T[..., :3, :3], points.to(dtype)) + T[..., :3, 3]


def axis_angle_to_rotation(axis_angle: Tensor) -> Tensor:
    """Rotation (..., 3, 3) of axis-angle vectors (..., 3) (direction = axis, norm = angle in radians; Rodrigues:
    I + sin θ/θ [w]× + (1 − cos θ)/θ² [w]×²). Differentiable at 0 too (Taylor terms below θ = 1e-4 rad)."""
    if axis_angle.shape[-1] != 3:
        raise ValueError(f"axis_angle must have shape (..., 3), got {tuple(axis_angle.shape)}")
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*axis_angle.shape[:-1], 3, 3)
    theta_sq = (axis_angle * axis_angle).sum(-1)[..., None, None]
    small = theta_sq < 1e-8
    theta = torch.where(small, torch.ones_like(theta_sq), theta_sq).sqrt()  # no NaN gradient through sqrt(0)
    first = torch.where(small, 1 - theta_sq / 6, torch.sin(theta) / theta)
    second = torch.where(small, 0.5 - theta_sq / 24, (1 - torch.cos(theta)) / theta.square())
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + first * cross + second * (cross @ cross)


def orthonormalize_rotation(matrix: Tensor) -> Tensor:
    """Nearest proper rotation (Frobenius) to matrix (..., 3, 3): U diag(1, 1, det(U Vᵀ)) Vᵀ."""
    _check_matrix("matrix", matrix, 3)
    dtype = matrix.dtype
    matrix = matrix.to(_linalg_dtype(dtype))
    u, _, vt = torch.linalg.svd(matrix)
    sign = torch.sign(torch.linalg.det(u) * torch.linalg.det(vt)).detach()
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    fix = torch.ones((*matrix.shape[:-2], 3), dtype=matrix.dtype, device=matrix.device)
    fix = torch.cat([fix[..., :2], sign[..., None]], dim=-1)
    return ((u * fix[..., None, :]) @ vt).to(dtype)


def decompose_sim3(T: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(scale (...), rotation (..., 3, 3), translation (..., 3)) of a Sim(3) matrix (..., 4, 4).

    scale = sqrt(trace(AᵀA)/3) of the linear block A; rotation = A / scale re-orthonormalized by
    SVD (so accumulated round-off after composing scaled transforms is removed).
    """
    _check_matrix("T", T, 4)
    linear = T[..., :3, :3]
    scale = torch.sqrt((linear * linear).sum(dim=(-2, -1)) / 3.0)
    rotation = orthonormalize_rotation(linear / scale[..., None, None])
    return scale, rotation, T[..., :3, 3]
