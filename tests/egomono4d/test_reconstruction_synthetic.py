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

spatial = pytest.importorskip("scipy.spatial")


@pytest.fixture(scope="module")
def clip():
    from egomono4d.synthetic import SceneConfig, render_clip

    return render_clip(SceneConfig(num_frames=13, height=96, width=128), seed=3)


def _static_backward_weights(clip) -> np.ndarray:
    return clip.flow_backward_valid & ~clip.dynamic_mask[1:]


def _fscore(pred: np.ndarray, gt: np.ndarray, threshold: float) -> float:
    d_pred = spatial.cKDTree(gt).query(pred)[0]
    d_gt = spatial.cKDTree(pred).query(gt)[0]
    precision, recall = (d_pred < threshold).mean(), (d_gt < threshold).mean()
    return float(2 * precision * recall / max(precision + recall, 1e-12))


def _check_against_truth(clip, extrinsics: torch.Tensor) -> tuple[float, float]:
    gt = torch.from_numpy(clip.extrinsics).double()
    est_world = gt[:1] @ extrinsics.double()  # place frame 0 at its ground-truth pose
    ate = torch.sqrt(((est_world[:, :3, 3] - gt[:, :3, 3]) ** 2).sum(-1).mean()).item()
    depth = torch.from_numpy(clip.depth).double()
    cam = unproject(depth, torch.from_numpy(clip.intrinsics).double(), normalized=False)
    scores = []
    for t in range(clip.depth.shape[0]):
        static = ~clip.dynamic_mask[t].reshape(-1)
        pts = cam[t].reshape(-1, 3)[torch.from_numpy(static)]
        scores.append(_fscore(transform_points(est_world[t], pts).numpy(), transform_points(gt[t], pts).numpy(), 0.01))
    return ate, float(np.mean(scores))


def test_procrustes_from_gt_depth_and_flow_recovers_the_trajectory(clip):
    extras = ProvidedDepthPredictor.clip_extras(clip.depth, clip.intrinsics, _static_backward_weights(clip))
    batch = make_windows(clip.frames, clip.flow_forward, clip.flow_backward, window=clip.depth.shape[0], extras=extras)
    out = predict_windows(ProvidedDepthPredictor(), batch)
    ate, fscore = _check_against_truth(clip, out.extrinsics[0])
    assert clip.scene_extent > 1.0
    assert ate < 1e-3 * clip.scene_extent, (ate, clip.scene_extent)
    assert fscore > 0.99, fscore
    # the camera really moved: a wrong (identity) trajectory fails the same check
    wrong_ate, _ = _check_against_truth(clip, torch.eye(4, dtype=torch.float64).expand(clip.depth.shape[0], 4, 4))
    assert wrong_ate > 10 * ate


def test_stitched_windows_recover_the_trajectory(clip):
    extras = ProvidedDepthPredictor.clip_extras(clip.depth, clip.intrinsics, _static_backward_weights(clip))
    rec = reconstruct_clip(
        clip.frames, ProvidedDepthPredictor(), flows=(clip.flow_forward, clip.flow_backward), extras=extras
    )
    assert [(w.start, w.stop) for w in rec.windows] == [(0, 4), (3, 7), (6, 10), (9, 13)]
    ate, fscore = _check_against_truth(clip, rec.extrinsics)
    assert ate < 1e-3 * clip.scene_extent and fscore > 0.99, (ate, fscore)
    for w in rec.windows:  # metric depth in every window: the stitching scales are 1
        assert abs(w.scale - 1) < 1e-3 and not w.drift
    assert np.allclose(rec.depths.numpy(), clip.depth, atol=1e-3 * clip.scene_extent)
    gt_rel = invert_transform(torch.from_numpy(clip.extrinsics[:1]).double()) @ torch.from_numpy(clip.extrinsics).double()
    assert (rec.extrinsics.double() - gt_rel)[:, :3, :3].abs().max() < 1e-3
