"""ATE / RPE on hand-derived trajectories, against a textbook Umeyama, Sim(3) invariance, rejections."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.metrics import camera_metrics, check_camera_to_world, rotation_angle_deg
from tests.egomono4d.metrics.helpers import numpy_umeyama, random_rotation, random_sim3
from tests.tolerances import F64_ATOL, F64_RTOL


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _poses(rotations: list[np.ndarray], positions: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(positions), 1, 1))
    for i, (r, p) in enumerate(zip(rotations, positions)):
        out[i, :3, :3], out[i, :3, 3] = r, p
    return out


def test_hand_derived_errors_without_alignment() -> None:
    positions = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    gt = _poses([np.eye(3)] * 4, positions)
    moved = positions.copy()
    moved[2, 1] += 0.3  # frame 2 off by 30 cm
    pred = _poses([np.eye(3)] * 3 + [_rot_z(10.0)], moved)  # frame 3 turned by 10°
    m = camera_metrics(pred, gt, align=False)
    # ATE per frame [0, 0, .3, 0] m
    assert m.ate_mean_mm == pytest.approx(75.0)
    assert m.ate_rmse_mm == pytest.approx(1000 * np.sqrt(0.09 / 4))
    # RPE pairs: (0,1) exact; (1,2) and (2,3) translations off by 0.3 m; (2,3) also rotated by 10°
    # E_23 = inv(rel_gt) rel_pred: rel_pred = [Rz(10), (1, -0.3, 0)], rel_gt = [I, (1, 0, 0)]
    # -> translation (0, -0.3, 0)
    assert m.rpe_trans_mean_mm == pytest.approx(200.0)
    assert m.rpe_trans_rmse_mm == pytest.approx(1000 * np.sqrt(0.18 / 3))
    assert m.rpe_rot_mean_deg == pytest.approx(10.0 / 3)
    assert m.rpe_rot_rmse_deg == pytest.approx(np.sqrt(100.0 / 3))
    np.testing.assert_allclose(m.per_frame_ate_mm, [0, 0, 300, 0], atol=F64_ATOL)


def test_matches_textbook_umeyama_on_a_noisy_trajectory() -> None:
    rng = np.random.default_rng(0)
    t = 12
    gt_pos = np.cumsum(rng.normal(scale=0.1, size=(t, 3)), 0)
    gt = _poses([random_rotation(rng) for _ in range(t)], gt_pos)
    pred_pos = 0.5 * gt_pos + rng.normal(scale=0.01, size=(t, 3))
    pred = _poses([gt[i, :3, :3] for i in range(t)], pred_pos)
    s, rot, trans = numpy_umeyama(pred_pos, gt_pos)
    aligned = s * pred_pos @ rot.T + trans
    err = np.linalg.norm(aligned - gt_pos, axis=1)
    m = camera_metrics(pred, gt)
    assert m.ate_rmse_mm == pytest.approx(1000 * np.sqrt((err**2).mean()), rel=F64_RTOL)
    assert m.ate_mean_mm == pytest.approx(1000 * err.mean(), rel=F64_RTOL)
    assert m.scale == pytest.approx(s, rel=F64_RTOL)
    # RPE by the evo definition, written out with the textbook alignment
    ap = _poses([rot @ pred[i, :3, :3] for i in range(t)], aligned)
    trans_err = []
    for i in range(t - 1):
        e = np.linalg.inv(np.linalg.inv(gt[i]) @ gt[i + 1]) @ (np.linalg.inv(ap[i]) @ ap[i + 1])
        trans_err.append(np.linalg.norm(e[:3, 3]))
    assert m.rpe_trans_mean_mm == pytest.approx(1000 * np.mean(trans_err), rel=F64_RTOL)
    assert m.rpe_rot_mean_deg < 1e-6  # rotations equal gt, the alignment rotation cancels


def test_prediction_equal_up_to_sim3_scores_perfectly() -> None:
    rng = np.random.default_rng(1)
    t = 8
    gt = _poses([random_rotation(rng) for _ in range(t)], rng.normal(size=(t, 3)))
    s, rot, trans = random_sim3(rng)
    pred = gt.copy()
    pred[:, :3, :3] = rot @ gt[:, :3, :3]
    pred[:, :3, 3] = s * gt[:, :3, 3] @ rot.T + trans
    m = camera_metrics(pred, gt)
    for value in m.as_dict().values():
        assert value < 1e-6
    assert m.scale == pytest.approx(1 / s, rel=F64_RTOL)


def test_rotation_angle_small_and_large() -> None:
    import torch

    for deg in (1e-4, 0.5, 90.0, 179.9):
        assert float(rotation_angle_deg(torch.from_numpy(_rot_z(deg)))) == pytest.approx(deg, rel=1e-6)


def test_rejects_other_conventions_loudly() -> None:
    rng = np.random.default_rng(2)
    good = _poses([random_rotation(rng) for _ in range(4)], rng.normal(size=(4, 3)))
    bad_row = good.copy()
    bad_row[1, 3] = [0.0, 0.0, 1.0, 0.0]
    with pytest.raises(ValueError, match="pred_c2w: frame 1 has bottom row"):
        camera_metrics(bad_row, good)
    scaled = good.copy()
    scaled[2, :3, :3] *= 1.5  # a Sim(3) block
    with pytest.raises(ValueError, match="gt_c2w: frame 2 rotation block is not a rotation"):
        camera_metrics(good, scaled)
    reflected = good.copy()
    reflected[0, :3, 0] *= -1
    with pytest.raises(ValueError, match="det"):
        check_camera_to_world("poses", reflected)
    nan = good.copy()
    nan[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        camera_metrics(nan, good)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        camera_metrics(good[:, :3], good)
    with pytest.raises(ValueError, match="differ in length"):
        camera_metrics(good[:3], good)
    with pytest.raises(ValueError, match=">= 3 poses"):
        camera_metrics(good[:2], good[:2])
