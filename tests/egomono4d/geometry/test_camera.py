import numpy as np
import pytest
import torch
import torch.nn.functional as F

from egomono4d.geometry import (
    crop_intrinsics,
    denormalize_intrinsics,
    normalize_intrinsics,
    pixel_grid,
    project,
    resize_intrinsics,
    unproject,
)
from tests.tolerances import F64_SHORT

from .helpers import pinhole


def test_pixel_grid_centres():
    grid = pixel_grid(2, 3, normalized=False)
    assert grid.shape == (2, 3, 2)
    assert torch.equal(grid[0, 0], torch.tensor([0.5, 0.5]))
    assert torch.equal(grid[1, 2], torch.tensor([2.5, 1.5]))  # xy order: column 2, row 1
    norm = pixel_grid(2, 4, normalized=True, dtype=torch.float64)
    assert norm.dtype == torch.float64
    assert torch.allclose(norm[1, 3], torch.tensor([3.5 / 4, 1.5 / 2], dtype=torch.float64))
    with pytest.raises(ValueError, match="positive size"):
        pixel_grid(0, 3, normalized=False)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("normalized", [False, True])
def test_project_unproject_round_trip(dtype, normalized):
    g = torch.Generator().manual_seed(0)
    height, width = 6, 8
    K = pinhole(height, width, dtype)
    if normalized:
        K = normalize_intrinsics(K, height, width)
    K = K.expand(2, 3, 3, 3).clone()
    depth = (torch.rand(2, 3, height, width, generator=g, dtype=torch.float64) * 4 + 0.5).to(dtype)
    points = unproject(depth, K, normalized=normalized)
    assert points.shape == (2, 3, height, width, 3) and points.dtype == dtype
    assert torch.allclose(points[..., 2], depth)
    xy, z = project(points, K, normalized=normalized)
    grid = pixel_grid(height, width, normalized=normalized, dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(xy, grid.expand_as(xy), atol=tol)
    assert torch.allclose(z, depth)


def test_unproject_matches_pinhole_formula_and_broadcasts_single_K():
    K = pinhole(4, 5)
    depth = torch.full((3, 4, 5), 2.0, dtype=torch.float64)
    points = unproject(depth, K, normalized=False)  # one K for all frames
    u, v = 3.5, 2.5  # pixel (3, 2)
    expected = torch.tensor([(u - K[0, 2]) / K[0, 0] * 2, (v - K[1, 2]) / K[1, 1] * 2, 2.0], dtype=torch.float64)
    assert torch.allclose(points[1, 2, 3], expected)


def test_project_zero_depth_is_finite_and_bad_shapes_raise():
    K = pinhole(4, 4)
    xy, z = project(torch.zeros(2, 3, dtype=torch.float64), K, normalized=False)
    assert torch.isfinite(xy).all() and (z == 0).all()
    with pytest.raises(ValueError, match="K must have shape"):
        project(torch.zeros(2, 3), torch.eye(4), normalized=False)
    with pytest.raises(ValueError, match="points must have shape"):
        project(torch.zeros(2, 2), torch.eye(3), normalized=False)
    with pytest.raises(ValueError, match="depth must have shape"):
        unproject(torch.zeros(4), torch.eye(3), normalized=False)
    with pytest.raises(ValueError, match="more batch dimensions"):
        project(torch.zeros(2, 3), torch.eye(3).expand(2, 2, 3, 3), normalized=False)


def test_normalized_pixel_intrinsics_round_trip():
    K = pinhole(288, 384).expand(4, 3, 3)
    Kn = normalize_intrinsics(K, 288, 384)
    assert torch.allclose(Kn[0, 0, 0], torch.tensor(0.9 * 384 / 384, dtype=torch.float64))
    assert torch.allclose(Kn[0, 1, 2], torch.tensor(0.48, dtype=torch.float64))
    assert torch.allclose(denormalize_intrinsics(Kn, 288, 384), K)
    # normalized projection of a point equals the pixel projection divided by (W, H)
    p = torch.tensor([0.3, -0.2, 2.0], dtype=torch.float64)
    xy_px, _ = project(p, K[0], normalized=False)
    xy_n, _ = project(p, Kn[0], normalized=True)
    assert torch.allclose(xy_n, xy_px / torch.tensor([384.0, 288.0], dtype=torch.float64))


def _render_depth_of_plane(K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """z-depth of the plane z = 2 + 0.3 x (tilted) seen through K, at the pixel centres."""
    grid = pixel_grid(height, width, normalized=False, dtype=torch.float64)
    ray_x = (grid[..., 0] - K[0, 2]) / K[0, 0]
    return 2.0 / (1.0 - 0.3 * ray_x)


def test_resize_intrinsics_against_actual_resize():
    height, width, new_h, new_w = 24, 32, 12, 16
    K = pinhole(height, width)
    depth = _render_depth_of_plane(K, height, width)
    resized = F.interpolate(depth[None, None], size=(new_h, new_w), mode="area")[0, 0]
    K_new = resize_intrinsics(K, (height, width), (new_h, new_w))
    expected = _render_depth_of_plane(K_new, new_h, new_w)
    # area averaging of a smooth field: exact up to the curvature of 1/(1 - 0.3 x) within a 2×2 block
    assert torch.allclose(resized, expected, atol=1e-4)
    wrong = _render_depth_of_plane(K, new_h, new_w)  # forgetting to rescale K is clearly visible
    assert (resized - wrong).abs().max() > 1e-2
    with pytest.raises(ValueError, match="positive sizes"):
        resize_intrinsics(K, (0, 4), (2, 2))


def test_crop_intrinsics_against_actual_crop():
    height, width, top, left = 20, 30, 3, 7
    K = pinhole(height, width)
    depth = _render_depth_of_plane(K, height, width)
    cropped = depth[top : top + 10, left : left + 12]
    K_crop = crop_intrinsics(K, top, left)
    assert torch.allclose(cropped, _render_depth_of_plane(K_crop, 10, 12), atol=F64_SHORT)
    assert K_crop[0, 2] == K[0, 2] - left and K_crop[1, 2] == K[1, 2] - top


def test_unproject_gradients_flow():
    depth = (torch.rand(1, 3, 4, dtype=torch.float64) + 1).requires_grad_(True)
    K = pinhole(3, 4).requires_grad_(True)
    unproject(depth, K, normalized=False).sum().backward()
    assert torch.isfinite(depth.grad).all() and torch.isfinite(K.grad).all()
    assert np.abs(K.grad.numpy()).sum() > 0


def test_half_precision_unproject():
    K = pinhole(4, 5)
    points = unproject(torch.full((4, 5), 2.0, dtype=torch.float16), K.half(), normalized=False)
    assert points.dtype == torch.float16
    assert torch.allclose(points.double(), unproject(torch.full((4, 5), 2.0, dtype=torch.float64), K, normalized=False), atol=1e-2)
