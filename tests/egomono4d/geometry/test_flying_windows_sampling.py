import itertools

import numpy as np
import pytest
import torch

from egomono4d.geometry import (
    depth_gradient_magnitude,
    flying_pixel_mask,
    pixel_grid,
    plan_windows,
    sample_bilinear,
)


def test_gradient_matches_numpy_gradient():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(2, 5, 7, generator=g, dtype=torch.float64)
    ours = depth_gradient_magnitude(depth)
    for i in range(2):
        dy, dx = np.gradient(depth[i].numpy())
        assert np.allclose(ours[i].numpy(), np.sqrt(dy**2 + dx**2))
    two = torch.tensor([[1.0, 2.0], [3.0, 5.0]], dtype=torch.float64)
    dy, dx = np.gradient(two.numpy())
    assert np.allclose(depth_gradient_magnitude(two).numpy(), np.sqrt(dy**2 + dx**2))


def test_gradient_is_nan_where_numpy_gradient_reads_a_nan_depth():
    """Next to a NaN depth numpy's sqrt(dy² + dx²) is NaN: the magnitude must be NaN there (it once read 1.0,
    which `g / d <= threshold` then took for a smooth pixel at large depths), and match numpy elsewhere."""
    rng = np.random.default_rng(11)
    depth = rng.uniform(500.0, 3000.0, (2, 9, 11))  # millimetres: 1 / depth is far below any edge threshold
    depth[0, 4, 5] = depth[1, 0, 0] = depth[1, 8, 3] = np.nan
    for grad_enabled in (False, True):  # the differentiable (concatenated) and the in-place differences
        d = torch.from_numpy(depth).requires_grad_(grad_enabled)
        ours = depth_gradient_magnitude(d).detach().numpy()
        for i in range(2):
            with np.errstate(invalid="ignore"):
                dy, dx = np.gradient(depth[i])
                expected = np.sqrt(dy**2 + dx**2)
            assert np.isnan(expected).sum() > 1
            np.testing.assert_allclose(ours[i], expected, rtol=1e-12, equal_nan=True)
    assert np.isnan(ours[0, 3, 5]) and np.isnan(ours[0, 4, 4]) and not np.isnan(ours[0, 2, 5])


def test_flying_pixels_at_a_depth_step():
    depth = torch.ones(1, 6, 8)
    depth[:, :, 4:] = 2.0  # step between columns 3 and 4
    mask = flying_pixel_mask(depth, threshold=0.03)
    assert mask.dtype == torch.bool and mask.shape == depth.shape
    assert mask[0, :, 3:5].all() and not mask[0, :, :3].any() and not mask[0, :, 5:].any()
    # threshold is absolute: a smooth ramp of 0.02 per pixel is not flying at 0.03, is at 0.01
    ramp = torch.arange(8, dtype=torch.float32).expand(6, 8) * 0.02
    assert not flying_pixel_mask(ramp, 0.03).any() and flying_pixel_mask(ramp, 0.01).all()


def test_flying_masks_follow_numpy_gradient_on_holes_zeros_and_negative_depth():
    """The mask (computed without autograd) against numpy.gradient, the reference's own gradient: absolute rule
    |grad d| > t, relative rule |grad d| / d > t with d <= 0 flying, non-finite depth flying."""
    rng = np.random.default_rng(5)
    for shape in [(3, 17, 23), (2, 2, 9), (1, 6, 2)]:
        depth = rng.uniform(0.5, 3.0, shape)
        holes = rng.random(shape) < 0.05
        depth[holes] = rng.choice([np.nan, 0.0, -1.0, np.inf], holes.sum())
        for i in range(shape[0]):
            with np.errstate(invalid="ignore", divide="ignore"):
                dy, dx = np.gradient(depth[i])
                magnitude = np.sqrt(dy**2 + dx**2)
                ratio = np.where(depth[i] > 0, magnitude / depth[i], np.inf)
            for threshold in (0.0, 0.05, 0.5):
                expected_abs = ~(magnitude <= threshold) | ~np.isfinite(depth[i])
                expected_rel = ~(ratio <= threshold) | ~np.isfinite(depth[i])
                for dtype in (torch.float32, torch.float64):
                    d = torch.from_numpy(depth[i]).to(dtype)
                    if dtype == torch.float32:  # float32 rounding may move a pixel at the threshold: compare off it
                        away = np.abs(magnitude - threshold) > 1e-4 * (1 + magnitude)
                        away &= np.abs(ratio - threshold) > 1e-4 * (1 + np.nan_to_num(ratio, posinf=1.0))
                    else:
                        away = np.ones_like(magnitude, bool)
                    got_abs = flying_pixel_mask(d, threshold).numpy()
                    got_rel = flying_pixel_mask(d, threshold, relative=True).numpy()
                    assert np.array_equal(got_abs[away], expected_abs[away]), (shape, threshold, dtype)
                    assert np.array_equal(got_rel[away], expected_rel[away]), (shape, threshold, dtype)


def test_flying_non_finite_and_thin_images():
    depth = torch.ones(5, 5)
    depth[2, 2] = float("nan")
    mask = flying_pixel_mask(depth, 0.05)
    assert mask[2, 2] and mask[1, 2] and mask[2, 1] and not mask[0, 0]
    row = torch.tensor([[1.0, 1.0, 3.0]])
    assert flying_pixel_mask(row, 0.5).tolist() == [[False, True, True]]
    with pytest.raises(ValueError, match="threshold"):
        flying_pixel_mask(depth, -1.0)
    with pytest.raises(ValueError, match="depth must have shape"):
        flying_pixel_mask(torch.ones(4), 0.1)


@pytest.mark.parametrize(
    ("num_frames", "window", "overlap", "expected"),
    [
        (1, 4, 1, [(0, 1)]),
        (3, 4, 1, [(0, 3)]),
        (4, 4, 1, [(0, 4)]),
        (5, 4, 1, [(0, 4), (1, 5)]),
        (7, 4, 1, [(0, 4), (3, 7)]),
        (8, 4, 1, [(0, 4), (3, 7), (4, 8)]),
        (10, 4, 1, [(0, 4), (3, 7), (6, 10)]),
        (10, 4, 2, [(0, 4), (2, 6), (4, 8), (6, 10)]),
        (6, 3, 0, [(0, 3), (3, 6)]),
    ],
)
def test_plan_windows(num_frames, window, overlap, expected):
    plan = plan_windows(num_frames, window, overlap)
    assert plan == expected
    covered = sorted({t for start, stop in plan for t in range(start, stop)})
    assert covered == list(range(num_frames))


def test_plan_windows_invariants_on_many_lengths():
    for num_frames in range(5, 60):
        plan = plan_windows(num_frames)
        assert plan[-1][1] == num_frames and all(stop - start == 4 for start, stop in plan)
        for (_s0, e0), (s1, _) in itertools.pairwise(plan):
            assert e0 - s1 >= 1  # every window overlaps its predecessor by at least N_o


def test_plan_windows_rejects_bad_arguments():
    with pytest.raises(ValueError, match="num_frames"):
        plan_windows(0)
    with pytest.raises(ValueError, match="overlap"):
        plan_windows(10, 4, 4)
    with pytest.raises(ValueError, match="window"):
        plan_windows(10, 0, 0)
    with pytest.raises(TypeError, match="num_frames"):
        plan_windows(3.5)


def test_sample_bilinear_at_centres_midpoints_and_outside():
    image = torch.arange(12, dtype=torch.float64).reshape(1, 3, 4, 1)  # value = 4 row + col
    centres = pixel_grid(3, 4, normalized=False, dtype=torch.float64).reshape(1, 12, 2)
    values, inside = sample_bilinear(image, centres)
    assert inside.all() and torch.allclose(values[0, :, 0], torch.arange(12, dtype=torch.float64))
    xy = torch.tensor([[[1.0, 1.5], [1.5, 1.0], [-0.5, 1.0], [2.0, float("nan")], [4.0, 3.0]]], dtype=torch.float64)
    values, inside = sample_bilinear(image, xy)
    assert torch.allclose(values[0, 0, 0], torch.tensor(4.5, dtype=torch.float64))  # between cols 0 and 1
    assert torch.allclose(values[0, 1, 0], torch.tensor(3.0, dtype=torch.float64))  # between rows 0 and 1 at col 1
    assert inside.tolist() == [[True, True, False, False, True]]
    assert values[0, 2, 0] == 0 and values[0, 3, 0] == 0
    with pytest.raises(ValueError, match="leading dims differ"):
        sample_bilinear(image, xy.expand(2, 5, 2))


def _reference_window_starts(num_frames: int, window: int, overlap: int) -> list[int]:
    """The reference's plan (inference_video.py), re-derived: multiples of the stride, then the snap."""
    stride = window - overlap
    starts = [i * stride for i in range((num_frames - window) // stride + 1)]
    if starts[-1] + window < num_frames:
        starts.append(num_frames - window)
    return starts


def test_plan_windows_matches_reference_plan():
    for window, overlap in ((4, 1), (4, 2), (5, 1), (3, 0)):
        for num_frames in range(window, 50):
            plan = plan_windows(num_frames, window, overlap)
            assert [s for s, _ in plan] == _reference_window_starts(num_frames, window, overlap)


def test_sample_bilinear_shape_errors():
    with pytest.raises(ValueError, match="image must have shape"):
        sample_bilinear(torch.zeros(3, 4), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="xy must have shape"):
        sample_bilinear(torch.zeros(3, 4, 1), torch.zeros(5, 3))


def test_gradient_magnitude_is_differentiable_on_flat_depth():
    flat = torch.ones(4, 5, dtype=torch.float64, requires_grad=True)
    depth_gradient_magnitude(flat).sum().backward()
    assert torch.isfinite(flat.grad).all() and (flat.grad == 0).all()
    ramp = torch.rand(4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) + 1
    assert torch.autograd.gradcheck(depth_gradient_magnitude, (ramp.requires_grad_(True),))
