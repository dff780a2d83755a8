"""Per-clip fitting (egomono4d.fitting): recovery of a synthetic clip, supplied intrinsics, failure paths.

Ground truth is the renderer's exact depth, poses and K (egomono4d.synthetic), independent of the fit;
ATE is measured by `egomono4d.metrics.camera_metrics` (Sim(3) on positions), AbsRel after one median scale.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from egomono4d.correspondence import FlowConfig, TrackConfig, get_flow_provider, get_track_provider
from egomono4d.fitting import FitConfig, FitError, FitPredictor, fit_clip
from egomono4d.metrics import camera_metrics
from egomono4d.reconstruction import ClipReconstruction

T, H, W = 16, 96, 128
# bounds of the recovery test (the default FitConfig, K not supplied), with a margin over what it measures here:
# MEASURED with the defaults of 22 December (150 closed-form steps, then 100 bundle steps; one torch thread): ATE
# 0.13 % of the extent, AbsRel 0.249 (a constant depth: 0.388), focal 111.2 px vs 91.4 px (21.7 %). The previous
# defaults (300 closed-form steps) measured ATE 0.17 %, AbsRel 0.221, focal 107.8 px (17.9 %) on this static clip:
# it is the one clip where the new defaults' depth and focal are worse (docs/fitting.md)
BOUND_ATE, BOUND_ABSREL, BOUND_FOCAL = 0.01, 0.29, 0.27


@pytest.fixture(scope="module")
def scene():
    from egomono4d.synthetic import SceneConfig, render_clip

    # a static scene with a brisk head motion (camera_motion 2): parallax the fit can use at 96x128
    config = SceneConfig(num_frames=T, height=H, width=W, fps=10.0, track_grid=6, num_moving_bodies=0, camera_motion=2.0)
    clip = render_clip(config, seed=1)
    flows = get_flow_provider(FlowConfig()).compute(clip.frames)
    tracks = get_track_provider(TrackConfig(grid_size=20)).track(clip.frames, flows=flows)
    return clip, flows, tracks


def _absrel(pred: np.ndarray, gt: np.ndarray) -> float:
    scale = np.median(gt / pred)
    return float(np.mean(np.abs(scale * pred - gt) / gt))


@pytest.fixture(scope="module")
def fitted(scene):
    clip, flows, tracks = scene
    # the default FitConfig, intrinsics NOT supplied: depth, poses and the focal are all fitted (one torch
    # thread, as the whole package: conftest.py)
    return fit_clip(clip.frames, flows, config=FitConfig(), tracks=tracks)


@pytest.mark.timeout(1800)  # well under a CPU minute idle; wall time at load 20-40 is many times that
def test_fit_recovers_poses_depth_and_focal_of_a_synthetic_clip(scene, fitted):
    clip, _, _ = scene
    rec = fitted.reconstruction
    assert isinstance(rec, ClipReconstruction) and rec.num_frames == T
    cam = camera_metrics(rec.extrinsics.double(), clip.extrinsics.astype(np.float64))
    ate_fraction = cam.ate_rmse_mm / 1000 / clip.scene_extent
    absrel = _absrel(rec.depths.numpy().astype(np.float64), clip.depth.astype(np.float64))
    constant = _absrel(np.ones_like(clip.depth, dtype=np.float64), clip.depth.astype(np.float64))
    focal_error = abs(fitted.focal_px - float(clip.intrinsics[0, 0])) / float(clip.intrinsics[0, 0])
    print(f"recovery: ATE {100 * ate_fraction:.2f} % of the extent, AbsRel {absrel:.3f} (constant {constant:.3f}), "
          f"focal {fitted.focal_px:.1f} vs {float(clip.intrinsics[0, 0]):.1f} px, {fitted.steps} steps")
    # bounds against the renderer's depth, poses and focal (its K is never given to the fit), with a margin
    # over what the default config measures here (MEASURED in the comment above BOUND_*)
    assert ate_fraction <= BOUND_ATE, ate_fraction
    assert absrel <= BOUND_ABSREL, (absrel, constant)
    # the focal from the renderer's truth, not from the search's candidate range (0.5-2 x sqrt(HW) = 55-222 px)
    assert focal_error <= BOUND_FOCAL, (fitted.focal_px, float(clip.intrinsics[0, 0]))
    assert fitted.focal_source == "regressed"
    # residuals are reported in pixels, finite, and the fit improved on its constant-depth start
    assert np.isfinite(fitted.residual_px) and fitted.residual_px < fitted.problems[0]["initial_residual_px"]
    assert len(fitted.residual_per_pair) == T - 1


def test_supplied_intrinsics_are_held_fixed(scene):
    clip, flows, _ = scene
    result = fit_clip(clip.frames[:6], flows.frames(0, 6), config=FitConfig(steps=5, bundle_steps=0), intrinsics_pixels=clip.intrinsics)
    K = result.reconstruction.intrinsics_pixels.numpy()
    np.testing.assert_allclose(K, np.broadcast_to(clip.intrinsics, K.shape), rtol=1e-6)
    assert result.focal_source == "supplied"


def test_focal_search_runs_softmin_then_regresses(scene):
    clip, flows, _ = scene
    cfg = FitConfig(steps=12, focal_search_steps=8, patience=100, bundle_steps=0)
    result = fit_clip(clip.frames[:6], (flows.forward[:5], flows.backward[:5]), config=cfg)
    assert result.focal_source == "regressed"
    low, high = cfg.focal_range
    assert low * np.sqrt(H * W) <= result.focal_px <= high * np.sqrt(H * W)


def test_textureless_clip_fails_with_a_reason_not_nan():
    frames = np.full((6, 48, 64, 3), 128, np.uint8)
    zeros = np.zeros((5, 48, 64, 2), np.float32)
    with pytest.raises(FitError, match="no texture"):
        fit_clip(frames, (zeros, zeros), config=FitConfig(steps=5), key="grey")


def test_too_few_consistent_flow_pixels_fails():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    zeros = np.zeros((3, 32, 32, 2), np.float32)
    invalid = np.zeros((3, 32, 32), bool)
    with pytest.raises(FitError, match="forward-backward consistent"):
        fit_clip(frames, (zeros, zeros, invalid, invalid), config=FitConfig(steps=5))


def test_chunked_clip_is_stitched_from_overlapping_fits(scene):
    clip, flows, _ = scene
    cfg = FitConfig(steps=3, max_frames=6, chunk_overlap=2, focal_search_steps=0, bundle_steps=2)
    result = fit_clip(clip.frames[:10], (flows.forward[:9], flows.backward[:9]), config=cfg)
    assert result.windows == [(0, 6), (4, 10)]
    assert result.reconstruction.num_frames == 10 and len(result.reconstruction.windows) == 2
    assert torch.isfinite(result.reconstruction.world_points).all()
    assert np.isfinite(result.residual_per_pair).all()


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match=r"FitConfig\.steps"):
        FitConfig(steps=0)
    with pytest.raises(ValueError, match="parametrization='network'"):
        FitConfig(init="checkpoint")


def test_predictor_has_the_window_signature(scene):
    clip, flows, _ = scene
    scale = torch.tensor([float(W), float(H)])
    videos = torch.as_tensor(clip.frames[:4]).permute(0, 3, 1, 2)[None].float() / 255
    fwd = torch.as_tensor(flows.forward[:3])[None] / scale
    bwd = torch.as_tensor(flows.backward[:3])[None] / scale
    predictor = FitPredictor(FitConfig(steps=3, focal_search_steps=0, bundle_steps=2))
    with torch.no_grad():  # as predict_windows calls it
        out = predictor.forward_window(videos, fwd, bwd)
    assert out.depths.shape == (1, 4, H, W) and torch.isfinite(out.extrinsics).all()
    torch.testing.assert_close(out.extrinsics[0, 0], torch.eye(4))
    assert len(predictor.fits) == 1 and predictor.fits[0].steps == 3 + 2 and predictor.fits[0].bundle_steps == 2


def test_track_reprojection_is_zero_for_the_true_geometry_and_grows_with_a_wrong_depth():
    from egomono4d.fitting.fit import _track_reprojection

    # hand-built: 3 frames, the camera moves 0.1 along +x per frame (camera-to-world), points on a plane z = 2
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    poses = torch.eye(4).repeat(3, 1, 1)
    poses[:, 0, 3] = torch.tensor([0.0, 0.1, 0.2])
    rng = np.random.default_rng(0)
    world = np.stack([rng.uniform(-0.5, 0.5, 20), rng.uniform(-0.4, 0.4, 20), np.full(20, 2.0)], -1)
    xy = np.stack([(world[:, :2] - [x, 0]) / 2.0 * 50 + [32, 24] for x in (0.0, 0.1, 0.2)])  # (3, 20, 2)
    track_xy = torch.as_tensor(xy, dtype=torch.float32)
    visible = torch.ones(3, 20)

    class Plane:
        def __init__(self, z):
            self.z = z

        def depth_at(self, frames, points):
            return torch.full(points.shape[:-1], self.z)

    term = _track_reprojection(FitConfig(track2d_weight=1.0), track_xy, visible)
    assert float(term(Plane(2.0), K, poses)) < 1e-6
    # at twice the depth a 0.1 / 0.2 m baseline moves a point by 1.25 / 2.5 px less than tracked (Huber, delta 1 px)
    expected = np.mean([1.25 - 0.5] * 4 + [2.5 - 0.5] * 2)
    assert float(term(Plane(4.0), K, poses)) == pytest.approx(expected, rel=1e-4)
    assert _track_reprojection(FitConfig(track2d_weight=0.0), track_xy, visible) is None
    with pytest.raises(ValueError, match=r"FitConfig\.track_max_gap"):
        FitConfig(track_max_gap=0)


@pytest.mark.parametrize("reweight", [False, True])
def test_track_reprojection_over_visible_pairs_equals_the_triple_by_triple_definition(reweight):
    """The term is evaluated over the (b, a, track) triples seen in both frames only: its value and its gradients
    (depth and poses) are those of the definition written triple by triple here (float64), with tracks that live
    over spans, a gap limit, a point behind a camera and the IRLS weights."""
    from egomono4d.fitting.fit import _huber, _track_reprojection

    frames, n = 5, 9
    rng = np.random.default_rng(4)
    K = torch.tensor([[60.0, 0, 30], [0, 55.0, 22], [0, 0, 1]], dtype=torch.float64)
    angles = rng.uniform(-0.1, 0.1, (frames, 3))
    poses = torch.eye(4, dtype=torch.float64).repeat(frames, 1, 1)
    for f, (ax, ay, az) in enumerate(angles):
        rx = torch.tensor([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
        ry = torch.tensor([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
        rz = torch.tensor([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
        poses[f, :3, :3] = (rz @ ry @ rx).to(torch.float64)
        poses[f, :3, 3] = torch.as_tensor(rng.uniform(-0.3, 0.3, 3))
    poses[3, :3, 3] = torch.tensor([0.0, 0.0, 4.0])  # frame 3 sits 4 m ahead: some points fall behind it
    poses.requires_grad_(True)
    track_xy = torch.as_tensor(rng.uniform([2, 2], [58, 42], (frames, n, 2)), dtype=torch.float32)
    start, length = rng.integers(0, 3, n), rng.integers(1, 5, n)
    visible = torch.as_tensor([[start[k] <= f < start[k] + length[k] for k in range(n)] for f in range(frames)])
    z = torch.as_tensor(rng.uniform(1.0, 5.0, (frames, n)), dtype=torch.float64).requires_grad_(True)

    class Depth:
        def depth_at(self, ids, xy):
            assert xy.shape[:2] == (frames, n)
            return z[ids]

    config = FitConfig(track2d_weight=1.0, track_max_gap=2, irls_c=2.0)
    got = _track_reprojection(config, track_xy, visible)(Depth(), K, poses, reweight)
    got_grads = torch.autograd.grad(got, [z, poses])

    errors, weights = [], []
    xy = track_xy.to(torch.float64)
    for b in range(frames):
        for a in range(frames):
            for k in range(n):
                if a == b or abs(a - b) > 2 or not (visible[a, k] and visible[b, k]):
                    continue
                camera_a = torch.stack([(xy[a, k, 0] - K[0, 2]) / K[0, 0] * z[a, k], (xy[a, k, 1] - K[1, 2]) / K[1, 1] * z[a, k], z[a, k]])
                world = poses[a, :3, :3] @ camera_a + poses[a, :3, 3]
                in_b = poses[b, :3, :3].T @ (world - poses[b, :3, 3])
                pixel = in_b[:2] / in_b[2].clamp_min(1e-6) * torch.stack([K[0, 0], K[1, 1]]) + K[:2, 2]
                errors.append((pixel - xy[b, k]).norm())
                weights.append(float(in_b[2] > 1e-6))
    error, weight = torch.stack(errors), torch.tensor(weights, dtype=torch.float64)
    assert 0 < weight.sum() < len(weights), "the clip should have points behind a camera and in front"
    if reweight:  # Cauchy weights at c · 1.4826 · (lower) median of the valid errors
        valid = np.sort(error.detach().numpy()[weight.numpy() > 0.5])
        scale = config.irls_c * max(1.4826 * valid[(len(valid) - 1) // 2], 0.05)
        weight = weight / (1 + (error.detach() / scale) ** 2)
    want = (_huber(error, config.huber_delta_px) * weight).sum() / weight.sum()
    want_grads = torch.autograd.grad(want, [z, poses])
    assert float(got.detach()) == pytest.approx(float(want.detach()), rel=1e-6)
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g.to(torch.float64), w, rtol=1e-5, atol=1e-9)
