import pytest
import torch

from egomono4d.geometry import (
    axis_angle_to_rotation,
    chain_relative_poses,
    decompose_sim3,
    invert_transform,
    make_transform,
    orthonormalize_rotation,
    relative_pose,
    transform_points,
)
from tests.tolerances import F64_SHORT

from .helpers import random_rotation, random_se3


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_invert_se3_and_sim3(dtype):
    g = torch.Generator().manual_seed(1)
    T = random_se3(5, 2, generator=g).to(dtype)
    eye = torch.eye(4, dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(invert_transform(T) @ T, eye.expand_as(T), atol=tol)
    S = make_transform(T[..., :3, :3], T[..., :3, 3], torch.rand(5, 2, generator=g).to(dtype) * 3 + 0.2)
    assert torch.allclose(invert_transform(S) @ S, eye.expand_as(S), atol=tol)
    assert torch.allclose(S @ invert_transform(S), eye.expand_as(S), atol=tol)


def test_relative_pose_maps_camera_b_into_a():
    g = torch.Generator().manual_seed(2)
    T_wa, T_wb = random_se3(generator=g), random_se3(generator=g)
    x_b = torch.randn(7, 3, generator=g, dtype=torch.float64)
    x_world = transform_points(T_wb, x_b)
    x_a = transform_points(invert_transform(T_wa), x_world)
    assert torch.allclose(transform_points(relative_pose(T_wa, T_wb), x_b), x_a)


def test_chain_relative_poses_recovers_trajectory():
    g = torch.Generator().manual_seed(3)
    poses = random_se3(3, 6, generator=g)
    poses = invert_transform(poses[:, :1]) @ poses  # frame 0 = identity
    rel = relative_pose(poses[:, :-1], poses[:, 1:])
    chained = chain_relative_poses(rel)
    assert chained.shape == (3, 6, 4, 4)
    assert torch.allclose(chained, poses, atol=F64_SHORT)
    single = chain_relative_poses(torch.zeros(2, 0, 4, 4))
    assert single.shape == (2, 1, 4, 4) and torch.equal(single[0, 0], torch.eye(4))
    with pytest.raises(ValueError, match="rel must have shape"):
        chain_relative_poses(torch.zeros(4, 4))


def test_transform_points_broadcasts_over_images():
    g = torch.Generator().manual_seed(4)
    T = random_se3(2, 3, generator=g)
    pts = torch.randn(2, 3, 4, 5, 3, generator=g, dtype=torch.float64)
    out = transform_points(T, pts)
    manual = torch.einsum("bfij,bfhwj->bfhwi", T[..., :3, :3], pts) + T[:, :, None, None, :3, 3]
    assert torch.allclose(out, manual)
    flat = transform_points(T, pts.reshape(2, 3, 20, 3))
    assert torch.allclose(flat.reshape(out.shape), out)
    with pytest.raises(ValueError, match="points must have shape"):
        transform_points(T, torch.zeros(2, 3, 4, 2))


def test_decompose_sim3_and_orthonormalize():
    g = torch.Generator().manual_seed(5)
    R = random_rotation(4, generator=g)
    t = torch.randn(4, 3, generator=g, dtype=torch.float64)
    s = torch.rand(4, generator=g, dtype=torch.float64) + 0.1
    scale, rotation, translation = decompose_sim3(make_transform(R, t, s))
    assert torch.allclose(scale, s) and torch.allclose(rotation, R) and torch.allclose(translation, t)
    noisy = R + 1e-3 * torch.randn(4, 3, 3, generator=g, dtype=torch.float64)
    fixed = orthonormalize_rotation(noisy)
    assert torch.allclose(fixed.transpose(-1, -2) @ fixed, torch.eye(3, dtype=torch.float64).expand(4, 3, 3))
    assert torch.allclose(torch.linalg.det(fixed), torch.ones(4, dtype=torch.float64))
    assert (fixed - R).abs().max() < 5e-3
    # a reflection is mapped to a proper rotation
    reflection = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert torch.linalg.det(orthonormalize_rotation(reflection)) > 0


def test_make_transform_shape_errors():
    with pytest.raises(ValueError, match="rotation must have shape"):
        make_transform(torch.eye(4), torch.zeros(3))
    with pytest.raises(ValueError, match="translation must have shape"):
        make_transform(torch.eye(3), torch.zeros(2))
    with pytest.raises(ValueError, match="T must have shape"):
        invert_transform(torch.eye(3))


def test_axis_angle_to_rotation_hand_values_and_small_angles():
    """Rodrigues against hand-written rotations (90° about z, 180° about x), and near 0 against I + [w]×."""
    quarter = axis_angle_to_rotation(torch.tensor([0.0, 0.0, torch.pi / 2], dtype=torch.float64))
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(quarter, expected, atol=F64_SHORT)
    half = axis_angle_to_rotation(torch.tensor([torch.pi, 0.0, 0.0], dtype=torch.float64))
    assert torch.allclose(half, torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)), atol=F64_SHORT)
    w = torch.tensor([1e-6, -2e-6, 3e-6], dtype=torch.float64)
    cross = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=torch.float64)
    assert torch.allclose(axis_angle_to_rotation(w), torch.eye(3, dtype=torch.float64) + cross, atol=1e-11)
    # a batch is orthonormal with det +1, and the angle is the vector's norm
    g = torch.Generator().manual_seed(3)
    batch = torch.randn(6, 2, 3, generator=g, dtype=torch.float64)
    R = axis_angle_to_rotation(batch)
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=torch.float64).expand_as(R), atol=F64_SHORT)
    assert torch.allclose(torch.linalg.det(R), torch.ones(6, 2, dtype=torch.float64), atol=F64_SHORT)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    theta = batch.norm(dim=-1) % (2 * torch.pi)
    assert torch.allclose(torch.acos(cos), torch.minimum(theta, 2 * torch.pi - theta), atol=1e-6)
    # the rotation leaves its axis fixed
    axis = batch / batch.norm(dim=-1, keepdim=True)
    assert torch.allclose((R @ axis[..., None])[..., 0], axis, atol=F64_SHORT)


def test_axis_angle_to_rotation_has_finite_gradients_at_zero():
    w = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    axis_angle_to_rotation(w).sum().backward()
    assert torch.isfinite(w.grad).all()
    with pytest.raises(ValueError, match="axis_angle"):
        axis_angle_to_rotation(torch.zeros(2, 4))
