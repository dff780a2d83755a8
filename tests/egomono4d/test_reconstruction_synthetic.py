"""Issue 2 "Done when": poses from GT depth + GT flow by weighted Procrustes on a rendered clip.

ATE (RMSE of camera positions, no alignment needed: frame 0 is anchored to the ground truth) below
1e-3 of the scene extent, and point-cloud F-score at 1 cm above 99 %, both for the whole clip as one
window and for the clip cut into stitched windows (N_w = 4, N_o = 1).
"""

import numpy as np
import pytest
import torch

from egomono4d.geometry import invert_transform, transform_points, unproject
from egomono4d.reconstruction import ProvidedDepthPredictor, make_windows, predict_windows, reconstruct_clip


@pytest.fixture(scope="module")
def clip():
    from egomono4d.synthetic import SceneConfig, render_clip

    return render_clip(SceneConfig(num_frames=13, height=96, width=128), seed=3)


def _static_backward_weights(clip) -> np.ndarray:
    return clip.flow_backward_valid & ~clip.dynamic_mask[1:]


def _check_against_truth(clip, extrinsics: torch.Tensor, fscore: bool = True) -> tuple[float, float]:
    """(ATE RMSE in metres, F-score at 1 cm in %) of poses anchored at the GT frame 0.

    ATE: egomono4d.metrics.camera_metrics after its Sim(3) fit, and — stricter — without any
    alignment (the max of the two is returned). F-score: egomono4d.metrics.pointcloud_metrics of the
    static pixels' world points (GT depth through the estimated vs the GT poses), no alignment.
    """
    from egomono4d.metrics import camera_metrics, pointcloud_metrics

    gt = torch.from_numpy(clip.extrinsics).double()
    est_world = gt[:1] @ extrinsics.double()  # place frame 0 at its ground-truth pose
    anchored = torch.sqrt(((est_world[:, :3, 3] - gt[:, :3, 3]) ** 2).sum(-1).mean()).item()
    aligned = camera_metrics(est_world, gt).ate_rmse_mm / 1000.0
    if not fscore:
        return max(anchored, aligned), float("nan")
    cam = unproject(torch.from_numpy(clip.depth).double(), torch.from_numpy(clip.intrinsics).double(), normalized=False)
    pred_points = transform_points(est_world, cam)
    gt_points = transform_points(gt, cam)
    pc = pointcloud_metrics(pred_points, gt_points, ~clip.dynamic_mask, align=False, radii_m=(0.01,))
    return max(anchored, aligned), pc.fscore_pct[0.01]


def test_procrustes_from_gt_depth_and_flow_recovers_the_trajectory(clip):
    extras = ProvidedDepthPredictor.clip_extras(clip.depth, clip.intrinsics, _static_backward_weights(clip))
    batch = make_windows(clip.frames, clip.flow_forward, clip.flow_backward, window=clip.depth.shape[0], extras=extras)
    out = predict_windows(ProvidedDepthPredictor(), batch)
    ate, fscore = _check_against_truth(clip, out.extrinsics[0])
    assert clip.scene_extent > 1.0
    assert ate < 1e-3 * clip.scene_extent, (ate, clip.scene_extent)
    assert fscore > 99.0, fscore
    # the camera really moved: a wrong (identity) trajectory fails the same check
    identity = torch.eye(4, dtype=torch.float64).expand(clip.depth.shape[0], 4, 4)
    wrong_ate, _ = _check_against_truth(clip, identity, fscore=False)
    assert wrong_ate > 10 * ate


def test_stitched_windows_recover_the_trajectory(clip):
    extras = ProvidedDepthPredictor.clip_extras(clip.depth, clip.intrinsics, _static_backward_weights(clip))
    rec = reconstruct_clip(
        clip.frames, ProvidedDepthPredictor(), flows=(clip.flow_forward, clip.flow_backward), extras=extras
    )
    assert [(w.start, w.stop) for w in rec.windows] == [(0, 4), (3, 7), (6, 10), (9, 13)]
    ate, _ = _check_against_truth(clip, rec.extrinsics, fscore=False)  # F-score: first test
    assert ate < 1e-3 * clip.scene_extent, (ate, clip.scene_extent)
    for w in rec.windows:  # metric depth in every window: the stitching scales are 1
        assert abs(w.scale - 1) < 1e-3 and not w.drift
    assert np.allclose(rec.depths.numpy(), clip.depth, atol=1e-3 * clip.scene_extent)
    gt_rel = invert_transform(torch.from_numpy(clip.extrinsics[:1]).double()) @ torch.from_numpy(clip.extrinsics).double()
    assert (rec.extrinsics.double() - gt_rel)[:, :3, :3].abs().max() < 1e-3


def test_provided_depth_rejects_the_pixels_beside_a_hole_in_any_depth_unit():
    """A pixel whose depth gradient reads a NaN neighbour has an unknown gradient: an edge, rejected from frame
    t's samples, whether the depth is in metres or millimetres (the relative rule must not depend on the unit;
    an unknown gradient once read 1.0, and 1 / 1500 mm passed the 0.05 threshold as a smooth pixel)."""
    h, w = 8, 10
    k = torch.tensor([[20.0, 0.0, w / 2], [0.0, 20.0, h / 2], [0.0, 0.0, 1.0]]).expand(1, 2, 3, 3)
    zero_flow = torch.zeros(1, 1, h, w, 2)
    videos = torch.zeros(1, 2, 3, h, w)
    # hand-derived: the hole and its 4 neighbours (central differences) are rejected; pixels 2 or more away
    # (Chebyshev) keep their weight. Between the two, a bilinear sample at a pixel centre may take a
    # rounding-sized share of an edge neighbour: not asserted.
    rejected = [(3, 4), (2, 4), (4, 4), (3, 3), (3, 5)]
    far = np.maximum(*np.abs(np.mgrid[0:h, 0:w] - np.array([3, 4])[:, None, None])) >= 2
    kept = []
    for scale in (1.5, 1500.0):  # metres, millimetres
        depths = torch.full((1, 2, h, w), scale)
        depths[0, 0, 3, 4] = float("nan")
        out = ProvidedDepthPredictor().forward_window(
            videos, zero_flow, zero_flow, depths=depths, intrinsics_pixels=k
        )
        weights = out.weights[0, 0].numpy()
        assert all(weights[y, x] == 0 for y, x in rejected), (scale, weights)
        assert (weights[far] == 1).all(), (scale, weights)
        kept.append(weights > 0)
    assert np.array_equal(kept[0], kept[1])
