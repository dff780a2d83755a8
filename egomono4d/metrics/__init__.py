"""egomono4d.metrics: the paper's evaluation protocol (each function's docstring states alignment,
statistic and units; module docstrings say where and how the reference eval code is followed).

- `pointcloud_metrics`: one Sim(3) per sequence, per-frame Chamfer (plain and squared) and F-score.
- `flow3d_metrics` (+ `sample_tracks`): ADE / FDE (mm), P_δ (%) after a Sim(3) on frame 0.
- `camera_metrics`: ATE and RPE (Δ = 1) after a Sim(3) Umeyama fit on camera positions.
- `video_depth_metrics`: one least-squares scale and shift per sequence, AbsRel, RMSE, δ.
- `nearest_neighbor_distances`: the exact NN search they use (cKDTree fast path, torch fallback).
"""

from egomono4d.metrics.camera import CameraMetrics, camera_metrics, check_camera_to_world, rotation_angle_deg
from egomono4d.metrics.depth import DepthMetrics, fit_scale_shift, video_depth_metrics
from egomono4d.metrics.flow3d import Flow3DMetrics, flow3d_metrics, sample_tracks
from egomono4d.metrics.neighbors import nearest_neighbor_distances
from egomono4d.metrics.pointcloud import PointCloudMetrics, pointcloud_metrics

__all__ = [
    "CameraMetrics",
    "DepthMetrics",
    "Flow3DMetrics",
    "PointCloudMetrics",
    "camera_metrics",
    "check_camera_to_world",
    "fit_scale_shift",
    "flow3d_metrics",
    "nearest_neighbor_distances",
    "pointcloud_metrics",
    "rotation_angle_deg",
    "sample_tracks",
    "video_depth_metrics",
]
