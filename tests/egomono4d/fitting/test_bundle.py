"""The fit's bundle-adjustment stage (`FitConfig.bundle_steps`): poses as free parameters after the closed-form stage.

Checked against the renderer's poses (egomono4d.synthetic; its K never reaches the fit) with
`egomono4d.metrics.camera_metrics`, and `FreePoses` against hand-composed transforms.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from egomono4d.fitting import FitConfig, fit_clip
from egomono4d.fitting.poses import FreePoses
from egomono4d.metrics import camera_metrics

from .test_fit import H, W, scene  # noqa: F401  (the recovery test's static clip: 16 frames at 96x128)

# MEASURED (one torch thread, 150 closed-form steps as in the defaults, then 40 bundle steps, the middle frame as the
# gauge): ATE 0.295 -> 0.188 % of the extent (ratio 0.63), flow residual 0.234 -> 0.193 px. Rounding-level changes of
# the objective (Huber delta 1 ± 1e-6, 1 + 3e-6) gave ratios 0.52-0.71. With 60 closed-form steps (the test until
# 22 December) that stage is not converged and its outcome is chaotic: the same perturbations moved its ATE from
# 0.52 to 2.0 % and the ratio from 0.62 to 0.87, so a 60-step test measured rounding, not the bundle stage
BOUND_RATIO = 0.85


def test_free_poses_start_where_they_are_put_and_compose_their_correction_on_the_right():
    """Frame 0 is the anchor by default; the fit anchors the middle frame (its poses are then re-expressed
    relative to frame 0)."""
    start = torch.eye(4).repeat(3, 1, 1)
    start[1, :3, 3] = torch.tensor([0.1, 0.0, 0.0])
    start[2, :3, 3] = torch.tensor([0.2, 0.0, 0.0])
    poses = FreePoses(start)
    torch.testing.assert_close(poses(), start, rtol=0, atol=0)
    with torch.no_grad():  # frame 2 turns 90° about its own z and steps 0.5 along its own x
        poses.correction[1] = torch.tensor([0.0, 0.0, math.pi / 2, 0.5, 0.0, 0.0])
    expected = start.clone()
    expected[2, :3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    expected[2, :3, 3] = torch.tensor([0.7, 0.0, 0.0])
    torch.testing.assert_close(poses(), expected, atol=1e-6, rtol=0)
    poses().sum().backward()  # frame 0 is the gauge: it has no parameter; the others get gradients
    assert poses.correction.grad is not None and torch.isfinite(poses.correction.grad).all()
    with pytest.raises(ValueError, match="start poses"):
        FreePoses(torch.eye(4)[None])
    # another anchor: that frame stays, the corrections shift past it (frame 0 now has the first one)
    middle = FreePoses(start, anchor=1)
    with torch.no_grad():
        middle.correction[0] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.3, 0.0])
    moved = start.clone()
    moved[0, 1, 3] = 0.3
    torch.testing.assert_close(middle(), moved, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="anchor frame 3"):
        FreePoses(start, anchor=3)


@pytest.mark.timeout(1800)
def test_bundle_stage_frees_the_poses_and_improves_the_camera(scene):  # noqa: F811
    clip, flows, tracks = scene
    base = dict(steps=150, track_weight=0.0, track2d_weight=3.0, bundle_steps=0, irls=False)
    closed = fit_clip(clip.frames, flows, config=FitConfig(**base), tracks=tracks)
    bundled = fit_clip(clip.frames, flows, config=FitConfig(**{**base, "bundle_steps": 40}), tracks=tracks)
    assert closed.problems[0]["bundle_steps"] == 0 and bundled.problems[0]["bundle_steps"] == 40
    assert bundled.steps == closed.steps + 40

    def ate(result) -> float:
        cam = camera_metrics(result.reconstruction.extrinsics.double(), clip.extrinsics.astype(np.float64))
        return cam.ate_rmse_mm / 1000 / clip.scene_extent

    print(f"bundle stage: ATE {100 * ate(closed):.3f} -> {100 * ate(bundled):.3f} % of the extent, residual "
          f"{closed.residual_px:.3f} -> {bundled.residual_px:.3f} px, focal {closed.focal_px:.1f} -> "
          f"{bundled.focal_px:.1f} vs {float(clip.intrinsics[0, 0]):.1f} px")  # fmt: skip
    torch.testing.assert_close(bundled.reconstruction.extrinsics[0], torch.eye(4), atol=1e-6, rtol=0)
    assert ate(bundled) < BOUND_RATIO * ate(closed), (ate(bundled), ate(closed))
    assert bundled.residual_px < closed.residual_px


def test_bundle_config_is_checked():
    with pytest.raises(ValueError, match=r"FitConfig\.bundle_steps"):
        FitConfig(bundle_steps=-1)
    with pytest.raises(ValueError, match=r"FitConfig\.bundle_learning_rate"):
        FitConfig(bundle_learning_rate=0.0)
    with pytest.raises(ValueError, match=r"FitConfig\.bundle_track_weight"):
        FitConfig(bundle_track_weight=-1.0)


def test_bundle_track_weight_acts_in_the_bundle_stage_only(scene):  # noqa: F811
    """`bundle_track_weight` is the 3D track loss's weight while the poses are free: without a bundle stage it changes
    nothing (bit for bit), equal to `track_weight` it is the default (None), and otherwise the bundle stage fits a
    different objective (the first stage, without 3D tracks, is the same: its depth is where both start)."""
    clip, flows, tracks = scene
    base = dict(steps=3, focal_search_steps=0, track_weight=0.0, track2d_weight=1.0, bundle_steps=0)

    def depths(**over):
        return fit_clip(clip.frames, flows, config=FitConfig(**{**base, **over}), tracks=tracks).reconstruction.depths

    assert torch.equal(depths(), depths(bundle_track_weight=100.0))  # no bundle stage: not read
    plain = depths(bundle_steps=3)
    assert torch.equal(plain, depths(bundle_steps=3, bundle_track_weight=0.0))  # = track_weight: the same loss
    tied = depths(bundle_steps=3, bundle_track_weight=100.0)
    assert not torch.allclose(plain, tied, rtol=1e-4, atol=0)



def test_bundle_depth_levels_let_only_the_coarsest_grid_move(scene):  # noqa: F811
    """With `bundle_depth_levels=1` and a coarsest grid of 2x2 nodes (stride 256 > the 128-px width), the bundle
    stage can change each frame's log-depth only by a bilinear function a + b x + c y + d x y (the grid's bilinear
    upsampling): the change fits that form to float32 rounding, while with every grid free it does not. Each frame's
    scale is held: the change's node mean, the form's value at the centre of the node span, stays 0."""
    clip, flows, _ = scene
    frames, fl = clip.frames[:6], (flows.forward[:5], flows.backward[:5])
    base = dict(steps=4, focal_search_steps=0, depth_strides=(256, 4), track_weight=0.0, track2d_weight=0.0,
                bundle_steps=0, irls=False)
    closed = fit_clip(frames, fl, config=FitConfig(**base)).reconstruction.depths.double()

    def misfit(levels):
        bundled = fit_clip(frames, fl, config=FitConfig(**{**base, "bundle_steps": 4, "bundle_depth_levels": levels}))
        change = (bundled.reconstruction.depths.double().log() - closed.log()).reshape(6, -1)
        ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
        x, y = xs.reshape(-1) / W, ys.reshape(-1) / H
        basis = torch.stack([torch.ones_like(x), x, y, x * y], -1)
        solution = torch.linalg.lstsq(basis.expand(6, -1, -1), change[..., None]).solution
        # the mean of the 2x2 nodes is the bilinear form at the centre of the node span (pixel index (W-1)/2)
        xc, yc = (W - 1) / (2 * W), (H - 1) / (2 * H)
        centre = solution[:, 0, 0] + solution[:, 1, 0] * xc + solution[:, 2, 0] * yc + solution[:, 3, 0] * xc * yc
        return float((basis @ solution - change[..., None]).abs().max()), float(change.abs().max()), centre

    held, moved, centre = misfit(1)
    free, _, _ = misfit(None)
    assert moved > 1e-3  # the bundle stage did move the depth
    assert held < 1e-4, held
    assert free > 10 * held, (free, held)
    # and every frame's scale is held where the first stage left it: the node mean (the change at the centre) is 0
    assert float(centre.abs().max()) < 1e-4, centre
