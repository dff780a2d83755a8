"""Video depth metrics: least-squares scale/shift vs numpy lstsq, AbsRel and δ by hand, invariance."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.metrics import video_depth_metrics
from tests.tolerances import F64_ATOL, F64_RTOL


def test_matches_numpy_least_squares_and_hand_computed_statistics() -> None:
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 4.0, size=(3, 5, 6))
    pred = 0.4 * gt + 0.1 + rng.normal(scale=0.05, size=gt.shape)
    valid = rng.uniform(size=gt.shape) > 0.3
    pred[~valid] = -7.0  # masked pixels must not matter
    p, g = pred[valid], gt[valid]
    (s, b), *_ = np.linalg.lstsq(np.c_[p, np.ones_like(p)], g, rcond=None)
    d = s * p + b
    ratio = np.maximum(g / d, d / g)
    m = video_depth_metrics(pred, gt, valid)
    assert m.scale == pytest.approx(s, rel=F64_RTOL) and m.shift == pytest.approx(b, rel=F64_RTOL)
    assert m.abs_rel_pct == pytest.approx(100 * np.mean(np.abs(d - g) / g), rel=F64_RTOL)
    assert m.rmse_mm == pytest.approx(1000 * np.sqrt(np.mean((d - g) ** 2)), rel=F64_RTOL)
    for thr in (1.025, 1.05, 1.1, 1.25, 1.25**2):
        assert m.delta_pct[thr] == pytest.approx(100 * np.mean(ratio < thr))
    assert 0 < m.delta_pct[1.025] < 100  # the thresholds discriminate
    assert m.num_pixels == int(valid.sum())


def test_affine_prediction_scores_perfectly() -> None:
    rng = np.random.default_rng(1)
    gt = rng.uniform(0.5, 4.0, size=(4, 6, 8))
    m = video_depth_metrics(3.0 * gt - 0.7, gt)
    assert m.abs_rel_pct < F64_ATOL and m.rmse_mm < 1e-6
    assert all(v == 100.0 for v in m.delta_pct.values())
    assert m.scale == pytest.approx(1 / 3) and m.shift == pytest.approx(0.7 / 3)


def test_no_alignment_negative_depth_and_degenerate_fit() -> None:
    gt = np.full((2, 2, 2), 2.0)
    gt[0, 0, 0] = 1.0
    pred = gt.copy()
    pred[1, 1, 1] = -2.0  # an aligned depth <= 0 fails every δ
    m = video_depth_metrics(pred, gt, align=False)
    assert m.scale == 1.0 and m.shift == 0.0
    assert m.delta_pct[1.25] == pytest.approx(100 * 7 / 8)
    assert m.abs_rel_pct == pytest.approx(100 * (4.0 / 2.0) / 8)
    const = video_depth_metrics(np.ones_like(gt), gt)  # constant prediction: s = 0, b = mean(gt)
    assert const.scale == 0.0 and const.shift == pytest.approx(gt.mean())


def test_rejects_bad_input() -> None:
    gt = np.ones((2, 3, 3))
    with pytest.raises(ValueError, match="must be equal"):
        video_depth_metrics(gt[:1], gt)
    with pytest.raises(ValueError, match="no valid pixel"):
        video_depth_metrics(gt, np.zeros_like(gt))
    with pytest.raises(ValueError, match="valid must have shape"):
        video_depth_metrics(gt, gt, np.ones((2, 3), dtype=bool))
