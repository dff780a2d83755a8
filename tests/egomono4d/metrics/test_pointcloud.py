"""Point-cloud metrics against brute-force Chamfer / F-score, and Sim(3) invariance."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.metrics import pointcloud_metrics
from tests.egomono4d.metrics.helpers import brute_nn, random_sim3
from tests.tolerances import F64_ATOL, F64_RTOL, F64_SHORT


def _clouds(rng: np.random.Generator, t: int = 3, n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    gt = rng.uniform(-0.2, 0.2, size=(t, n, 3))
    pred = gt + rng.normal(scale=0.02, size=gt.shape)
    return pred, gt


def _reference(
    pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, radius: float
) -> tuple[float, float, float, float]:
    cd, cd2, fs, fk = [], [], [], []
    for t in range(len(pred)):
        p, g = pred[t][valid[t]], gt[t][valid[t]]
        d_pg, d_gp = brute_nn(p, g), brute_nn(g, p)
        cd.append(d_pg.mean() + d_gp.mean())
        cd2.append((d_pg**2).mean() + (d_gp**2).mean())
        precision, recall = (d_pg <= radius).mean(), (d_gp <= radius).mean()
        fs.append(0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall))
        # Kaolin f_score(gt_points=p, pred_points=g) written out from its definition
        fn, fp = (d_pg > radius).sum(), (d_gp > radius).sum()
        tp = len(g) - fp
        kp, kr = tp / (tp + fp), tp / (tp + fn)
        fk.append(2 * kp * kr / (kp + kr + 1e-8))
    return np.mean(cd), np.mean(cd2), 100 * np.mean(fs), 100 * np.mean(fk)


def test_matches_brute_force_without_alignment() -> None:
    rng = np.random.default_rng(0)
    pred, gt = _clouds(rng)
    valid = rng.uniform(size=pred.shape[:2]) > 0.2
    pred[~valid] = 1e3  # masked points must not matter
    cd, cd2, fs, fk = _reference(pred, gt, valid, 0.025)
    got = pointcloud_metrics(pred, gt, valid, align=False, radii_m=(0.025,), backend="torch")
    assert got.chamfer_mm == pytest.approx(1000 * cd, rel=F64_SHORT)
    assert got.chamfer_squared_m2 == pytest.approx(cd2, rel=F64_SHORT)
    assert got.chamfer_squared_reference == pytest.approx(1000 * cd2, rel=F64_SHORT)
    assert got.fscore_pct[0.025] == pytest.approx(fs, rel=F64_SHORT)
    assert 5.0 < got.fscore_pct[0.025] < 95.0  # the threshold actually splits the points
    kaolin = pointcloud_metrics(pred, gt, valid, align=False, radii_m=(0.025,), fscore_variant="kaolin")
    assert kaolin.fscore_pct[0.025] == pytest.approx(fk, rel=1e-6)
    assert got.per_frame_chamfer_mm.shape == (3,) and got.num_points == int(valid.sum())


def test_one_sim3_over_the_sequence_is_undone() -> None:
    rng = np.random.default_rng(1)
    _, gt = _clouds(rng, t=4, n=80)
    s, rot, trans = random_sim3(rng)
    pred = (gt - trans) @ rot / s  # so that gt = s R pred + t
    got = pointcloud_metrics(pred, gt, backend="torch")
    assert got.chamfer_mm < 1e-6 and got.chamfer_squared_m2 < F64_SHORT
    assert all(v == pytest.approx(100.0) for v in got.fscore_pct.values())
    assert got.scale == pytest.approx(s, rel=F64_RTOL) and got.alignment_valid
    np.testing.assert_allclose(got.alignment[:3, 3], trans, atol=F64_ATOL)
    # the metric uses ONE Sim(3) for the sequence: per-frame different transforms are penalised
    moved = pred.copy()
    moved[2] = moved[2] * 1.3
    assert pointcloud_metrics(moved, gt).chamfer_mm > 1.0


def test_point_maps_and_kdtree_backend_agree() -> None:
    pytest.importorskip("scipy")
    rng = np.random.default_rng(2)
    gt = rng.uniform(-1, 1, size=(2, 6, 7, 3))
    pred = gt + rng.normal(scale=0.01, size=gt.shape)
    a = pointcloud_metrics(pred, gt, backend="torch")
    b = pointcloud_metrics(pred, gt, backend="kdtree")
    assert a.chamfer_mm == pytest.approx(b.chamfer_mm, rel=F64_SHORT)
    assert a.fscore_pct == pytest.approx(b.fscore_pct)
    assert set(a.as_dict()) == {
        "pcd_chamfer_mm",
        "pcd_chamfer_squared_m2",
        "pcd_fscore_1cm_pct",
        "pcd_fscore_2.5cm_pct",
        "pcd_fscore_5cm_pct",
    }


def test_empty_frames_are_skipped_and_bad_input_rejected() -> None:
    rng = np.random.default_rng(3)
    pred, gt = _clouds(rng)
    valid = np.ones(pred.shape[:2], dtype=bool)
    valid[1] = False
    got = pointcloud_metrics(pred, gt, valid, align=False)
    assert np.isnan(got.per_frame_chamfer_mm[1])
    assert got.chamfer_mm == pytest.approx(np.nanmean(got.per_frame_chamfer_mm))
    with pytest.raises(ValueError, match="must both be"):
        pointcloud_metrics(pred, gt[:2])
    with pytest.raises(ValueError, match="valid points"):
        pointcloud_metrics(pred, gt, np.zeros(pred.shape[:2], dtype=bool))
    with pytest.raises(ValueError, match="valid must have shape"):
        pointcloud_metrics(pred, gt, np.ones((3, 5), dtype=bool))
    with pytest.raises(ValueError, match="fscore_variant"):
        pointcloud_metrics(pred, gt, fscore_variant="open3d")  # type: ignore[arg-type]
