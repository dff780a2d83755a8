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
