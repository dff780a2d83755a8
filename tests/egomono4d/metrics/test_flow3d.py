"""3D flow metrics: hand-derived ADE/FDE/P_δ, all-frames visibility, frame-0 alignment, sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.metrics import flow3d_metrics, sample_tracks
from tests.egomono4d.metrics.helpers import random_sim3
from tests.tolerances import F64_RTOL


def _tracks(rng: np.random.Generator, t: int = 5, n: int = 30) -> np.ndarray:
    start = rng.uniform(-1, 1, size=(n, 3))
    velocity = rng.normal(scale=0.05, size=(n, 3))
    return start[None] + np.arange(t)[:, None, None] * velocity[None]


def test_hand_derived_values_without_alignment() -> None:
    rng = np.random.default_rng(0)
    gt = _tracks(rng, t=4, n=3)
    pred = gt.copy()
    pred[1, 0, 0] += 0.08  # 8 cm on track 0 at frame 1
    pred[3, 1, 2] += 0.02  # 2 cm on track 1 at the last frame
    pred[2, 2, 1] += 5.0  # track 2 is invisible at frame 2: excluded entirely
    visible = np.ones((4, 3), dtype=bool)
    visible[2, 2] = False
    m = flow3d_metrics(pred, gt, visible, align=False, thresholds_cm=(1.0, 5.0, 10.0))
    assert m.num_tracks == 2
    assert m.ade_mm == pytest.approx((80.0 + 20.0) / 8)
    assert m.fde_mm == pytest.approx(20.0 / 2)
    assert m.within_pct[1.0] == pytest.approx(100 * 6 / 8)
    assert m.within_pct[5.0] == pytest.approx(100 * 7 / 8)
    assert m.within_pct[10.0] == pytest.approx(100.0)
    assert set(m.as_dict()) == {
        "flow3d_ade_mm",
        "flow3d_fde_mm",
        "flow3d_p1cm_pct",
        "flow3d_p5cm_pct",
        "flow3d_p10cm_pct",
    }


def test_sim3_fit_on_frame_zero_only() -> None:
    rng = np.random.default_rng(1)
    gt = _tracks(rng)
    s, rot, trans = random_sim3(rng)
    pred = (gt - trans) @ rot / s  # gt = s R pred + t
    perfect = flow3d_metrics(pred, gt)
    assert perfect.ade_mm < 1e-6 and perfect.within_pct[5.0] == 100.0
    assert perfect.scale == pytest.approx(s, rel=F64_RTOL)
    # an error after frame 0 does not move the frame-0 alignment: it is measured in full (scaled by s)
    later = pred.copy()
    later[4, 0] += np.array([0.1, 0, 0]) / s  # 10 cm in the GT frame's units after alignment
    m = flow3d_metrics(later, gt)
    assert m.fde_mm == pytest.approx(100.0 / 30, rel=1e-6)
    assert m.ade_mm == pytest.approx(100.0 / (30 * 5), rel=1e-6)


def test_alignment_from_frame_zero_point_maps() -> None:
    rng = np.random.default_rng(2)
    gt_map = rng.uniform(-1, 1, size=(6, 7, 3))
    s, rot, trans = random_sim3(rng)
    pred_map = (gt_map - trans) @ rot / s
    gt = _tracks(rng)
    pred = (gt - trans) @ rot / s
    weights = np.ones((6, 7))
    weights[0, 0] = 0.0
    pred_map[0, 0] += 100.0  # weight 0: ignored by the fit
    m = flow3d_metrics(pred, gt, align_pred=pred_map, align_gt=gt_map, align_weights=weights)
    assert m.ade_mm < 1e-6 and m.alignment_valid
    with pytest.raises(ValueError, match="both align_pred and align_gt"):
        flow3d_metrics(pred, gt, align_pred=pred_map)
    with pytest.raises(ValueError, match="align_weights"):
        flow3d_metrics(pred, gt, align_pred=pred_map, align_gt=gt_map, align_weights=np.ones(5))


def test_sample_tracks_bilinear_at_pixel_centres_and_between() -> None:
    maps = torch.arange(2 * 3 * 4 * 3, dtype=torch.float64).reshape(2, 3, 4, 3)
    xy = torch.tensor([[[0.5, 0.5], [1.5, 2.5]], [[1.0, 0.5], [9.0, 1.0]]], dtype=torch.float64)
    values, inside = sample_tracks(maps, xy)
    np.testing.assert_allclose(values[0, 0], maps[0, 0, 0])
    np.testing.assert_allclose(values[0, 1], maps[0, 2, 1])
    np.testing.assert_allclose(values[1, 0], (maps[1, 0, 0] + maps[1, 0, 1]) / 2)
    assert inside.tolist() == [[True, True], [True, False]]
    with pytest.raises(ValueError, match="frames"):
        sample_tracks(maps, xy[:1])


def test_rejects_bad_input() -> None:
    rng = np.random.default_rng(3)
    gt = _tracks(rng)
    with pytest.raises(ValueError, match="differ"):
        flow3d_metrics(gt[:, :5], gt)
    with pytest.raises(ValueError, match="no track is visible"):
        flow3d_metrics(gt, gt, np.zeros(gt.shape[:2], dtype=bool))
    with pytest.raises(ValueError, match="visible must have shape"):
        flow3d_metrics(gt, gt, np.ones((2, 2), dtype=bool))
