"""End to end on a synthetic clip: poses from GT depth + GT flow by weighted Procrustes, scored by the
metrics. Exact ground truth must give (near) perfect scores; a perturbed trajectory must not."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.geometry import (
    chain_relative_poses,
    flying_pixel_mask,
    sample_bilinear,
    transform_points,
    unproject,
    weighted_procrustes,
)
from egomono4d.metrics import camera_metrics, flow3d_metrics, pointcloud_metrics, video_depth_metrics
from egomono4d.synthetic import SceneConfig, SyntheticClip, render_clip
from tests.tolerances import F64_ATOL


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return render_clip(SceneConfig(num_frames=8, height=72, width=96, track_grid=12), seed=5)


def _poses_from_flow(clip: SyntheticClip) -> torch.Tensor:
    depth = torch.from_numpy(clip.depth).double()
    K = torch.from_numpy(clip.intrinsics).double()
    points = unproject(depth, K, normalized=False)  # (T, H, W, 3) camera frames
    flying = flying_pixel_mask(depth, 0.03)
    h, w = clip.height, clip.width
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    grid = torch.stack([xs, ys], -1).double().reshape(-1, 2)
    rel = []
    for t in range(clip.num_frames - 1):
        # pixels of frame t+1, their points, and the matching points of frame t at xy + backward flow
        xy_t = grid + torch.from_numpy(clip.flow_backward[t]).double().reshape(-1, 2)
        matched, inside = sample_bilinear(points[t], xy_t)
        near_edge, _ = sample_bilinear(flying[t].double()[..., None], xy_t)
        weights = (
            torch.from_numpy(clip.flow_backward_valid[t] & ~clip.dynamic_mask[t + 1]).reshape(-1)
            & inside
            & ~flying[t + 1].reshape(-1)
            & (near_edge[:, 0] == 0)
        ).double()
        fit = weighted_procrustes(points[t + 1].reshape(-1, 3), matched, weights)  # T_{t,t+1}
        assert bool(fit.valid)
        rel.append(fit.matrix)
    return chain_relative_poses(torch.stack(rel))


def test_gt_depth_and_flow_recover_the_trajectory_and_point_clouds(clip: SyntheticClip) -> None:
    poses = _poses_from_flow(clip)
    cam = camera_metrics(poses, clip.extrinsics)
    assert cam.ate_rmse_mm / 1000.0 < 1e-3 * clip.scene_extent
    assert cam.rpe_rot_mean_deg < 0.05
    depth = torch.from_numpy(clip.depth).double()
    K = torch.from_numpy(clip.intrinsics).double()
    local = unproject(depth, K, normalized=False)
    pred_world = transform_points(poses, local)
    gt_world = transform_points(torch.from_numpy(clip.extrinsics).double(), local)
    valid = ~flying_pixel_mask(depth, 0.03)
    pcd = pointcloud_metrics(pred_world, gt_world, valid)
    assert pcd.fscore_pct[0.01] > 99.0
    assert pcd.chamfer_mm < 5.0
    # the GT depth itself is a perfect video depth; GT tracks are perfect 3D flow
    assert video_depth_metrics(2.0 * depth + 1.0, depth).abs_rel_pct < F64_ATOL
    flow = flow3d_metrics(clip.tracks_3d, clip.tracks_3d, clip.tracks_visible)
    assert flow.ade_mm < 1e-6 and flow.num_tracks > 20


def test_a_perturbed_trajectory_scores_worse(clip: SyntheticClip) -> None:
    rng = np.random.default_rng(0)
    noisy = clip.extrinsics.astype(np.float64).copy()
    noisy[:, :3, 3] += rng.normal(scale=0.02, size=(clip.num_frames, 3))
    cam = camera_metrics(noisy, clip.extrinsics)
    assert cam.ate_rmse_mm > 5.0 and cam.rpe_trans_mean_mm > 3.0
