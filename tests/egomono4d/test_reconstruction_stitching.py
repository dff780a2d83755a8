"""Stitching of per-window outputs: exact recovery, drift flags, degenerate plans, errors."""

import numpy as np
import pytest
import torch

from egomono4d.geometry import (
    invert_transform,
    make_transform,
    normalize_intrinsics,
    plan_windows,
    transform_points,
    unproject,
)
from egomono4d.model.output import WindowOutput
from egomono4d.reconstruction import StitchConfig, stitch_windows, validate_windows
from egomono4d.reconstruction.stitching import _place
from tests.tolerances import F32_ATOL, F64_ATOL

H, W = 12, 16


def _trajectory(num_frames: int, seed: int = 0) -> torch.Tensor:
    """Smooth random camera-to-world trajectory (T, 4, 4), float64, frame 0 = identity."""
    g = torch.Generator().manual_seed(seed)
    poses = [torch.eye(4, dtype=torch.float64)]
    for _ in range(num_frames - 1):
        axis_angle = 0.05 * torch.randn(3, generator=g, dtype=torch.float64)
        angle = axis_angle.norm()
        k = axis_angle / angle
        kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
        rot = torch.eye(3, dtype=torch.float64) + torch.sin(angle) * kx + (1 - torch.cos(angle)) * kx @ kx
        step = make_transform(rot, 0.05 * torch.randn(3, generator=g, dtype=torch.float64))
        poses.append(poses[-1] @ step)
    return torch.stack(poses)


def _depths(num_frames: int, seed: int = 0) -> torch.Tensor:
    """Smooth positive depth maps (T, H, W) between ~1.5 and ~3 (no flying pixels at 0.03)."""
    g = torch.Generator().manual_seed(seed + 100)
    y, x = torch.meshgrid(torch.linspace(0, 1, H, dtype=torch.float64), torch.linspace(0, 1, W, dtype=torch.float64), indexing="ij")
    a = torch.rand(num_frames, 3, generator=g, dtype=torch.float64)
    return 2.0 + 0.1 * a[:, :1, None] * x + 0.1 * a[:, 1:2, None] * y + 0.05 * a[:, 2:3, None] * x * y


K_PIX = torch.tensor([[14.0, 0, 8.0], [0, 14.0, 6.0], [0, 0, 1]], dtype=torch.float64)


def _windows_from_truth(poses, depths, plan, scales, seed=0):
    """Cut ground truth into windows: each re-based to its first frame and scaled by scales[k]."""
    g = torch.Generator().manual_seed(seed + 7)
    outputs = []
    for (start, stop), scale in zip(plan, scales):
        local = invert_transform(poses[start]) @ poses[start:stop]
        local = local.clone()
        local[:, :3, 3] *= scale
        depth = depths[start:stop] * scale
        k = K_PIX.expand(stop - start, 3, 3)
        outputs.append(
            WindowOutput(
                depths=depth[None],
                surfaces=unproject(depth, k, normalized=False)[None],
                intrinsics=normalize_intrinsics(k, H, W)[None],
                extrinsics=local[None],
                weights=(0.2 + 0.8 * torch.rand(1, stop - start - 1, H, W, generator=g, dtype=torch.float64)),
            )
        )
    return outputs


@pytest.mark.parametrize(("num_frames", "window", "overlap"), [(11, 4, 1), (12, 4, 2), (9, 5, 1)])
def test_stitching_recovers_trajectory_with_random_window_scales(num_frames, window, overlap):
    poses, depths = _trajectory(num_frames), _depths(num_frames)
    plan = plan_windows(num_frames, window, overlap)
    g = torch.Generator().manual_seed(3)
    scales = (0.3 + 3 * torch.rand(len(plan), generator=g, dtype=torch.float64)).tolist()
    rec = stitch_windows(_windows_from_truth(poses, depths, plan, scales), plan)
    s0 = scales[0]  # the world frame has window 0's scale
    expected_poses = poses.clone()
    expected_poses[:, :3, 3] *= s0
    assert rec.depths.shape == (num_frames, H, W) and rec.extrinsics.shape == (num_frames, 4, 4)
    assert (rec.extrinsics - expected_poses).abs().max() < 1e-5
    assert (rec.depths - depths * s0).abs().max() < 1e-5
    world = transform_points(expected_poses, unproject(depths * s0, K_PIX, normalized=False))
    assert (rec.world_points - world).abs().max() < 1e-5
    assert torch.allclose(rec.intrinsics_pixels, K_PIX.expand(num_frames, 3, 3))
    assert [(w.start, w.stop) for w in rec.windows] == plan
    for k, w in enumerate(rec.windows):
        assert abs(w.scale - s0 / scales[k]) < 1e-6
        assert w.residual < 1e-8 and not w.drift and w.fit_valid
    # poses are rigid and the Sim(3) record reproduces the window placement
    rot = rec.extrinsics[:, :3, :3]
    assert torch.allclose(rot.transpose(-1, -2) @ rot, torch.eye(3, dtype=torch.float64).expand_as(rot), atol=F64_ATOL)
    assert np.allclose(rec.windows[0].matrix(), np.eye(4))


def test_stitching_batched_output_equals_list_of_windows():
    poses, depths = _trajectory(10, seed=1), _depths(10, seed=1)
    plan = plan_windows(10)
    outs = _windows_from_truth(poses, depths, plan, [1.0, 2.0, 0.5])
    one = stitch_windows(outs, plan)
    batched = stitch_windows(WindowOutput.concatenate(outs), plan)
    for name in ("depths", "extrinsics", "world_points", "confidence", "flying"):
        assert torch.equal(getattr(one, name), getattr(batched, name))


def _corrupt_window(out: WindowOutput, frame: int, factor: float) -> WindowOutput:
    """Scale one frame's depth (and surfaces) of a window: an inconsistent, drifting scale."""
    depths, surfaces = out.depths.clone(), out.surfaces.clone()
    depths[:, frame] *= factor
    surfaces[:, frame] *= factor
    return WindowOutput(depths, surfaces, out.intrinsics, out.extrinsics, out.weights)


def test_window_with_corrupted_scale_is_flagged():
    num_frames = 14
    poses, depths = _trajectory(num_frames, seed=2), _depths(num_frames, seed=2)
    plan = plan_windows(num_frames, 4, 2)  # two overlap frames: a scale jump inside the overlap shows
    outs = _windows_from_truth(poses, depths, plan, [1.0] * len(plan))
    bad = 3
    outs[bad] = _corrupt_window(outs[bad], 1, 1.3)
    rec = stitch_windows(outs, plan)
    flags = rec.drift_flags
    assert flags[bad] and sum(flags) == 1, flags
    assert rec.windows[bad].relative_residual > 1e-2
    clean = stitch_windows(_windows_from_truth(poses, depths, plan, [1.0] * len(plan)), plan)
    assert not any(clean.drift_flags)


def test_mad_rule_flags_moderate_outlier_but_not_noise():
    """A residual well above the clip's typical residual is flagged even below the absolute bound."""
    num_frames = 20
    poses, depths = _trajectory(num_frames, seed=4), _depths(num_frames, seed=4)
    plan = plan_windows(num_frames, 4, 2)
    outs = _windows_from_truth(poses, depths, plan, [1.0] * len(plan))
    outs[4] = _corrupt_window(outs[4], 1, 1.02)
    loose = StitchConfig(drift_max_relative=1.0, drift_min_relative=1e-4)
    rec = stitch_windows(outs, plan, config=loose)
    assert rec.drift_flags[4] and sum(rec.drift_flags) == 1
    assert rec.windows[4].relative_residual < 1e-2


def test_flying_masks_are_ored_on_overlap_and_alignment_ignores_them():
    num_frames = 7
    poses, depths = _trajectory(num_frames, seed=5), _depths(num_frames, seed=5)
    plan = plan_windows(num_frames)  # (0, 4), (3, 7): frame 3 shared
    outs = _windows_from_truth(poses, depths, plan, [1.0, 1.5])
    # window 1's first frame (clip frame 3) has a corrupted top row: rows 0 and 1 become flying
    # (numpy.gradient is one-sided at the border, central inside), and the bad row must not bias the fit
    spiked = outs[1].depths.clone()
    spiked[0, 0, 0, :] *= 3.0
    surfaces = outs[1].surfaces.clone()
    surfaces[0, 0, 0, :] *= 3.0
    outs[1] = WindowOutput(spiked, surfaces, outs[1].intrinsics, outs[1].extrinsics, outs[1].weights)
    rec = stitch_windows(outs, plan)
    assert rec.flying[3, :2].all() and not rec.flying[3, 2:].any()  # OR-ed in from window 1
    assert not rec.flying[:3].any() and not rec.flying[4:].any()
    assert rec.windows[1].residual < 1e-8  # the corrupted row had zero weight in the fit
    assert abs(rec.windows[1].scale - 1 / 1.5) < F64_ATOL


def test_confidence_layout():
    poses, depths = _trajectory(7), _depths(7)
    plan = plan_windows(7)
    outs = _windows_from_truth(poses, depths, plan, [1.0, 1.0])
    rec = stitch_windows(outs, plan)
    assert torch.equal(rec.confidence[0], torch.ones(H, W, dtype=torch.float64))
    assert torch.equal(rec.confidence[1:4], outs[0].weights[0])  # frames 1..3: pairs of window 0
    assert torch.equal(rec.confidence[4:7], outs[1].weights[0])  # frames 4..6: pairs of window 1


def test_single_window_and_single_frame():
    poses, depths = _trajectory(3), _depths(3)
    outs = _windows_from_truth(poses, depths, [(0, 3)], [2.0])
    rec = stitch_windows(outs, [(0, 3)])
    assert rec.num_frames == 3 and len(rec.windows) == 1 and not rec.windows[0].drift
    one = _windows_from_truth(poses[:1], depths[:1], [(0, 1)], [1.0])
    rec1 = stitch_windows(one, [(0, 1)])
    assert torch.allclose(rec1.extrinsics[0], torch.eye(4, dtype=torch.float64))
    assert rec1.confidence.shape == (1, H, W) and (rec1.confidence == 1).all()


def test_float32_outputs_keep_dtype():
    poses, depths = _trajectory(7), _depths(7)
    plan = plan_windows(7)
    outs = [o.to(dtype=torch.float32) for o in _windows_from_truth(poses, depths, plan, [1.0, 3.0])]
    rec = stitch_windows(outs, plan)
    assert rec.depths.dtype == torch.float32 and rec.extrinsics.dtype == torch.float32
    assert (rec.extrinsics.double() - poses).abs().max() < 1e-4


def test_to_numpy_is_readable_by_exporters():
    poses, depths = _trajectory(7), _depths(7)
    plan = plan_windows(7)
    recon = stitch_windows(_windows_from_truth(poses, depths, plan, [1.0, 2.0]), plan)
    stored = recon.to_numpy("c")
    assert stored.depths.dtype == np.float32 and stored.extrinsics.dtype == np.float64
    assert stored.flying.dtype == bool and len(recon.windows) == 2
    assert set(recon.windows[1].to_dict()) >= {"scale", "rotation", "translation", "residual", "drift"}
    np.testing.assert_array_equal(stored.depths, recon.depths.numpy().astype(np.float32))  # nothing recomputed
    assert stored.depths.shape == (7, H, W) and np.allclose(stored.intrinsics[0], K_PIX.numpy())
    assert stored.world_point_cloud() is stored.world_points  # the stored points, not unprojected again


def test_bad_plans_and_outputs_raise():
    with pytest.raises(ValueError, match="empty"):
        validate_windows([])
    with pytest.raises(ValueError, match="start at frame 0"):
        validate_windows([(1, 4)])
    with pytest.raises(ValueError, match="does not overlap"):
        validate_windows([(0, 3), (3, 6)])
    with pytest.raises(ValueError, match="must start and end after"):
        validate_windows([(0, 4), (0, 5)])
    with pytest.raises(ValueError, match="clip has 8 frames"):
        validate_windows([(0, 4), (3, 7)], num_frames=8)
    poses, depths = _trajectory(7), _depths(7)
    outs = _windows_from_truth(poses, depths, plan_windows(7), [1.0, 1.0])
    with pytest.raises(ValueError, match="2 window outputs for 3 windows"):
        stitch_windows(outs, [(0, 4), (3, 7), (4, 8)])
    with pytest.raises(ValueError, match="window 1: depths has shape"):
        stitch_windows(outs, [(0, 4), (2, 7)])
    with pytest.raises(TypeError, match="WindowOutput"):
        stitch_windows([outs[0], "nope"], plan_windows(7))
    with pytest.raises(ValueError, match="fly_threshold"):
        StitchConfig(fly_threshold=-1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_stitching_runs_on_cuda():
    poses, depths = _trajectory(7), _depths(7)
    plan = plan_windows(7)
    outs = [o.to(device="cuda", dtype=torch.float32) for o in _windows_from_truth(poses, depths, plan, [1.0, 2.0])]
    rec = stitch_windows(outs, plan)
    assert rec.extrinsics.device.type == "cuda"
    assert (rec.extrinsics.double().cpu() - poses).abs().max() < 1e-4


def test_zero_confidence_overlap_falls_back_to_uniform_weights_and_flags():
    poses, depths = _trajectory(10, seed=6), _depths(10, seed=6)
    plan = plan_windows(10)  # (0, 4), (3, 7), (6, 10)
    outs = _windows_from_truth(poses, depths, plan, [1.0, 2.0, 1.0])
    zero = outs[0].weights.clone()
    zero[0, 2] = 0.0  # pair (2, 3): the confidence of clip frame 3, window 1's overlap
    outs[0] = WindowOutput(outs[0].depths, outs[0].surfaces, outs[0].intrinsics, outs[0].extrinsics, zero)
    rec = stitch_windows(outs, plan)
    assert rec.drift_flags == [False, True, False]
    assert not rec.windows[1].fit_valid and rec.windows[2].fit_valid
    assert abs(rec.windows[1].scale - 0.5) < F64_ATOL  # still aligned correctly, with uniform weights
    assert (rec.extrinsics - poses).abs().max() < 1e-6


def test_all_non_finite_overlap_leaves_identity_and_flags():
    poses, depths = _trajectory(7, seed=7), _depths(7, seed=7)
    plan = plan_windows(7)
    outs = _windows_from_truth(poses, depths, plan, [1.0, 1.0])
    surfaces = outs[1].surfaces.clone()
    surfaces[0, 0] = float("nan")  # window 1's overlap frame is unusable
    outs[1] = WindowOutput(outs[1].depths, surfaces, outs[1].intrinsics, outs[1].extrinsics, outs[1].weights)
    rec = stitch_windows(outs, plan)
    assert rec.drift_flags == [False, True] and rec.windows[1].scale == 1.0
    assert torch.isfinite(rec.extrinsics).all() and torch.isfinite(rec.world_points[4:]).all()


def test_given_flying_masks_and_final_poses_place_the_world_points():
    """stitch_windows(flying=window_flying(...)) is stitch_windows(); with sims + poses the poses are stored as
    given, the world points are each frame's scaled depth unprojected and mapped by its given pose, and the
    overlap residuals still measure the placement by the sims (as without poses)."""
    from egomono4d.reconstruction.stitching import window_flying

    num_frames = 11
    poses, depths = _trajectory(num_frames, seed=4), _depths(num_frames, seed=4)
    plan = plan_windows(num_frames, 4, 1)
    scales = [1.0, 1.5, 0.7, 1.2]
    outs = _windows_from_truth(poses, depths, plan, scales)
    cfg = StitchConfig()
    plain = stitch_windows(outs, plan, config=cfg)
    given = stitch_windows(outs, plan, config=cfg, flying=window_flying(outs, cfg))
    for name in ("depths", "extrinsics", "world_points", "flying", "confidence"):
        assert torch.equal(getattr(plain, name), getattr(given, name)), name
    sims = torch.stack([torch.as_tensor(w.matrix()) for w in plain.windows])
    placed = stitch_windows(outs, plan, config=cfg, sims=sims)
    g = torch.Generator().manual_seed(5)
    moved = poses.clone()
    moved[:, :3, 3] += 0.01 * torch.randn(num_frames, 3, generator=g, dtype=torch.float64)  # any final poses
    final = stitch_windows(outs, plan, config=cfg, sims=sims, poses=moved)
    assert torch.equal(final.extrinsics, moved)
    assert torch.equal(final.depths, placed.depths)
    world = transform_points(moved, unproject(placed.depths, K_PIX, normalized=False))
    assert (final.world_points - world).abs().max() < 1e-9
    assert [w.residual for w in final.windows] == pytest.approx([w.residual for w in placed.windows], abs=1e-12)


def test_given_poses_and_flying_masks_are_checked():
    plan = plan_windows(7, 4, 1)
    outs = _windows_from_truth(_trajectory(7), _depths(7), plan, [1.0, 1.0])
    with pytest.raises(ValueError, match=r"poses .* with sims"):
        stitch_windows(outs, plan, poses=torch.eye(4, dtype=torch.float64).expand(7, 4, 4))
    sims = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    with pytest.raises(ValueError, match="poses must be 7"):
        stitch_windows(outs, plan, sims=sims, poses=torch.eye(4, dtype=torch.float64).expand(6, 4, 4))
    with pytest.raises(ValueError, match="flying masks for 2 windows"):
        stitch_windows(outs, plan, flying=[torch.zeros(4, H, W, dtype=torch.bool)])
    with pytest.raises(ValueError, match=r"flying\[1\]"):
        stitch_windows(outs, plan, flying=[torch.zeros(4, H, W, dtype=torch.bool), torch.zeros(3, H, W)])


@pytest.mark.parametrize("n", [1, 2, 7, 1000])
def test_scene_extent_is_the_quantile_box_diagonal(n):
    from egomono4d.reconstruction import scene_extent

    g = torch.Generator().manual_seed(n)
    points = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    expected = torch.linalg.norm(torch.quantile(points, 0.99, dim=0) - torch.quantile(points, 0.01, dim=0))
    assert scene_extent(points) == pytest.approx(float(expected), rel=1e-12, abs=1e-12)
    mask = torch.arange(n) % 2 == 0
    kept = points[mask]
    expected = torch.linalg.norm(torch.quantile(kept, 0.99, dim=0) - torch.quantile(kept, 0.01, dim=0))
    assert scene_extent(points, mask) == pytest.approx(float(expected), rel=1e-12, abs=1e-12)


def test_the_planar_frame_transform_is_transform_points():
    g = torch.Generator().manual_seed(3)
    frames, single = torch.randn(3, 4, 4, generator=g), torch.randn(4, 4, generator=g, dtype=torch.float64)
    points = torch.randn(3, 5, 7, 3, generator=g)
    assert torch.allclose(_place(frames, points), transform_points(frames, points), atol=F32_ATOL)
    flat = points.reshape(-1, 3)
    assert _place(single, flat).dtype == torch.float64 and _place(single, flat).shape == flat.shape
    assert torch.allclose(_place(single, flat), transform_points(single, flat), atol=1e-12)
