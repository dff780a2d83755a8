"""Camera trajectory metrics: ATE and RPE (Δ = 1 frame) after a Sim(3) Umeyama fit on positions.

Protocol (reference `egomono4d/eval/eval_extrinsic.py`, which calls evo's `ape` / `rpe` with
align=True, correct_scale=True, delta=1 frame; followed):
  1. inputs are camera-to-world poses; positions are their translation columns;
  2. one Sim(3) `gt ≈ s R pred + t` by Umeyama on the positions (unweighted), applied to the
     predicted poses: R_i' = R R_i, t_i' = s R t_i + t;
  3. ATE: |t_i' − t_i^gt| per frame → mean and RMSE (the reference reports the mean), in mm;
  4. RPE: E_i = (Q_i⁻¹ Q_{i+1})⁻¹ (P_i'⁻¹ P_{i+1}') per consecutive pair (Q ground truth, P'
     aligned prediction): translation |trans(E_i)| in mm, rotation angle(E_i) in degrees → mean
     and RMSE.
A sequence's values are per sequence; the reference averages the per-sequence means.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egomono4d.geometry import invert_transform, weighted_umeyama
from egomono4d.metrics._inputs import as_float64

RIGID_TOLERANCE = 1e-3


@dataclass
class CameraMetrics:
    """ATE / RPE statistics (mm, degrees) of one trajectory; alignment: (4, 4) Sim(3) applied to pred."""

    ate_rmse_mm: float
    ate_mean_mm: float
    rpe_trans_rmse_mm: float
    rpe_trans_mean_mm: float
    rpe_rot_rmse_deg: float
    rpe_rot_mean_deg: float
    per_frame_ate_mm: np.ndarray
    alignment: np.ndarray
    scale: float
    alignment_valid: bool

    def as_dict(self) -> dict[str, float]:
        return {
            "cam_ate_rmse_mm": self.ate_rmse_mm,
            "cam_ate_mean_mm": self.ate_mean_mm,
            "cam_rpe_trans_rmse_mm": self.rpe_trans_rmse_mm,
            "cam_rpe_trans_mean_mm": self.rpe_trans_mean_mm,
            "cam_rpe_rot_rmse_deg": self.rpe_rot_rmse_deg,
            "cam_rpe_rot_mean_deg": self.rpe_rot_mean_deg,
        }


def check_camera_to_world(name: str, poses: Tensor | np.ndarray) -> Tensor:
    """`poses` (T, 4, 4) as float64 after checking it is a sequence of rigid camera-to-world matrices.

    Rejects (ValueError naming `name`): wrong shape, non-finite values, a bottom row other than
    [0, 0, 0, 1] (e.g. 3×4 padded wrongly or projection matrices), rotation blocks that are not
    orthonormal with det +1 (scaled Sim(3) blocks, reflections, transposed storage of something
    else). camera-to-world vs world-to-camera is not detectable from rigid matrices alone.
    """
    t = as_float64(name, poses, trailing=(4, 4), ndim=3)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: poses contain non-finite values")
    bottom = t[:, 3, :] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    if bottom.abs().max() > RIGID_TOLERANCE:
        frame = int(bottom.abs().amax(1).argmax())
        raise ValueError(
            f"{name}: frame {frame} has bottom row {t[frame, 3].tolist()}, expected [0, 0, 0, 1] "
            "(camera-to-world 4×4 SE(3) matrices)"
        )
    rot = t[:, :3, :3]
    gram = rot @ rot.transpose(1, 2) - torch.eye(3, dtype=torch.float64)
    err = gram.abs().amax((1, 2))
    det = torch.linalg.det(rot)
    bad = (err > RIGID_TOLERANCE) | (det <= 0)
    if bad.any():
        frame = int(bad.nonzero()[0, 0])
        raise ValueError(
            f"{name}: frame {frame} rotation block is not a rotation (|R Rᵀ − I| = {float(err[frame]):.3g}, "
            f"det = {float(det[frame]):.4g}); expected rigid camera-to-world poses (no scale, no reflection)"
        )
    return t


def rotation_angle_deg(rotation: Tensor) -> Tensor:
    """Angle (...,) in degrees of rotation matrices (..., 3, 3), accurate near 0 and 180°."""
    skew = rotation - rotation.transpose(-1, -2)
    sin = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1).norm(dim=-1) / 2.0
    cos = (rotation.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return torch.rad2deg(torch.atan2(sin, cos))


def _stats(x: Tensor) -> tuple[float, float]:
    return float(x.square().mean().sqrt()), float(x.mean())


def camera_metrics(
    pred_c2w: Tensor | np.ndarray, gt_c2w: Tensor | np.ndarray, *, align: bool = True
) -> CameraMetrics:
    """ATE and RPE of predicted camera-to-world poses (T, 4, 4) against ground truth (T, 4, 4), T >= 3.

    Positions in metres in, errors in mm / degrees out. `align=False` skips the Sim(3) fit
    (for trajectories already in the ground-truth frame). See the module docstring.
    """
    pred = check_camera_to_world("pred_c2w", pred_c2w)
    gt = check_camera_to_world("gt_c2w", gt_c2w)
    if pred.shape != gt.shape:
        raise ValueError(f"pred_c2w {tuple(pred.shape)} and gt_c2w {tuple(gt.shape)} differ in length")
    if pred.shape[0] < 3:
        raise ValueError(
            f"camera_metrics needs >= 3 poses for a Sim(3) fit on positions, got {pred.shape[0]}"
        )
    if align:
        fit = weighted_umeyama(pred[:, :3, 3], gt[:, :3, 3])
        scale, rotation, translation = fit.scale, fit.rotation, fit.translation
        matrix, ok = fit.matrix, bool(fit.valid)
    else:
        scale = torch.ones((), dtype=torch.float64)
        rotation, translation = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
        matrix, ok = torch.eye(4, dtype=torch.float64), True
    aligned = pred.clone()
    aligned[:, :3, :3] = rotation @ pred[:, :3, :3]
    aligned[:, :3, 3] = scale * pred[:, :3, 3] @ rotation.T + translation
    ate = (aligned[:, :3, 3] - gt[:, :3, 3]).norm(dim=-1)
    rel_pred = invert_transform(aligned[:-1]) @ aligned[1:]
    rel_gt = invert_transform(gt[:-1]) @ gt[1:]
    error = invert_transform(rel_gt) @ rel_pred
    rpe_t = error[:, :3, 3].norm(dim=-1)
    rpe_r = rotation_angle_deg(error[:, :3, :3])
    ate_rmse, ate_mean = _stats(ate)
    t_rmse, t_mean = _stats(rpe_t)
    r_rmse, r_mean = _stats(rpe_r)
    return CameraMetrics(
        ate_rmse_mm=1000.0 * ate_rmse,
        ate_mean_mm=1000.0 * ate_mean,
        rpe_trans_rmse_mm=1000.0 * t_rmse,
        rpe_trans_mean_mm=1000.0 * t_mean,
        rpe_rot_rmse_deg=r_rmse,
        rpe_rot_mean_deg=r_mean,
        per_frame_ate_mm=1000.0 * ate.numpy(),
        alignment=matrix.numpy(),
        scale=float(scale),
        alignment_valid=ok,
    )
