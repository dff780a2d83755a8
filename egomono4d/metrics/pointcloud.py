"""Point-cloud sequence metrics: one Sim(3) over the whole sequence, then per-frame Chamfer and F-score.

Protocol (reference `egomono4d/eval/eval_pointcloud.py`, followed):
  1. one Sim(3) `gt ≈ s R pred + t` by weighted Umeyama over *all* valid points of *all* frames
     (pred and gt correspond pixel by pixel; weights = the valid mask, the reference's "flys");
  2. per frame, the valid points of the aligned prediction P and of the ground truth G:
       chamfer (plain)   = mean_p min_g |p − g| + mean_g min_p |g − p|        (metres → reported mm)
       chamfer (squared) = mean_p min_g |p − g|² + mean_g min_p |g − p|²      (m²; Kaolin's default,
                           which the reference prints ×1000 as "mm": `chamfer_squared_reference`)
       F-score@r = 2 P R / (P + R), precision P = share of p with a g within r, recall R = share of
                   g with a p within r (standard definition, in %);
  3. the sequence value is the mean over frames (frames without valid points are skipped).
Deviation: Kaolin's `f_score` counts true positives on one side only (tp = |G| − #unmatched g,
precision = tp/(tp + #unmatched g), recall = tp/(tp + #unmatched p) with the reference's argument
order); it equals ours when both sides have the same share of matches. `fscore_variant="kaolin"`
reproduces it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from egomono4d.geometry import transform_points, weighted_umeyama
from egomono4d.metrics._inputs import as_float64, as_mask
from egomono4d.metrics.neighbors import Backend, nearest_neighbor_distances

DEFAULT_RADII_M = (0.01, 0.025, 0.05)


@dataclass
class PointCloudMetrics:
    """Sequence means (units in the names) plus per-frame values (NaN for frames without points).

    fscore_pct maps a radius in metres to the F-score in %; alignment is the (4, 4) Sim(3) applied
    to the prediction."""

    chamfer_mm: float
    chamfer_squared_m2: float
    fscore_pct: dict[float, float]
    per_frame_chamfer_mm: np.ndarray
    per_frame_chamfer_squared_m2: np.ndarray
    per_frame_fscore_pct: dict[float, np.ndarray]
    alignment: np.ndarray
    scale: float
    alignment_valid: bool
    num_points: int = field(default=0)

    @property
    def chamfer_squared_reference(self) -> float:
        """1000 × chamfer_squared_m2: the number the reference prints as "PCD_ChamferDistance(mm)"."""
        return 1000.0 * self.chamfer_squared_m2

    def as_dict(self) -> dict[str, float]:
        out = {"pcd_chamfer_mm": self.chamfer_mm, "pcd_chamfer_squared_m2": self.chamfer_squared_m2}
        out.update({f"pcd_fscore_{r * 100:g}cm_pct": v for r, v in self.fscore_pct.items()})
        return out


def _fscore(d_pred_to_gt: Tensor, d_gt_to_pred: Tensor, radius: float, variant: str) -> float:
    if variant == "standard":
        precision = float((d_pred_to_gt <= radius).double().mean())
        recall = float((d_gt_to_pred <= radius).double().mean())
    else:  # Kaolin's f_score(gt_points=pred, pred_points=gt) as the reference calls it
        fp = float((d_gt_to_pred > radius).sum())
        fn = float((d_pred_to_gt > radius).sum())
        tp = d_gt_to_pred.numel() - fp
        precision = tp / (tp + fp)
        recall = tp / (tp + fn) if tp + fn > 0 else 0.0
    if precision + recall == 0.0:
        return 0.0
    return 100.0 * 2.0 * precision * recall / (precision + recall)


def pointcloud_metrics(
    pred_points: Tensor | np.ndarray,
    gt_points: Tensor | np.ndarray,
    valid: Tensor | np.ndarray | None = None,
    *,
    radii_m: tuple[float, ...] = DEFAULT_RADII_M,
    align: bool = True,
    backend: Backend = "auto",
    fscore_variant: Literal["standard", "kaolin"] = "standard",
) -> PointCloudMetrics:
    """Chamfer and F-score of a predicted point-cloud sequence against the ground truth.

    pred_points, gt_points: (T, ..., 3) world points, metres, corresponding element by element
    (e.g. (T, H, W, 3) point maps); valid: (T, ...) bool, the points that count (GT depth valid and
    not flying), all if None. `align`: fit one Sim(3) over the whole sequence (the protocol); False
    evaluates as given. Statistics and units: see the module docstring.
    """
    pred = as_float64("pred_points", pred_points, trailing=(3,))
    gt = as_float64("gt_points", gt_points, trailing=(3,))
    if pred.shape != gt.shape or pred.ndim < 3:
        raise ValueError(
            f"pred_points {tuple(pred.shape)} and gt_points {tuple(gt.shape)} must both be (T, ..., 3) and equal"
        )
    if fscore_variant not in ("standard", "kaolin"):
        raise ValueError(f"fscore_variant={fscore_variant!r}: expected 'standard' or 'kaolin'")
    t_count = pred.shape[0]
    pred = pred.reshape(t_count, -1, 3)
    gt = gt.reshape(t_count, -1, 3)
    mask = as_mask("valid", valid, tuple(pred_points.shape[:-1])).reshape(t_count, -1)
    mask = mask & torch.isfinite(pred).all(-1) & torch.isfinite(gt).all(-1)
    if int(mask.sum()) < 3:
        raise ValueError(f"pointcloud_metrics: only {int(mask.sum())} valid points (need >= 3)")

    if align:
        fit = weighted_umeyama(pred[mask], gt[mask])
        matrix, scale, ok = fit.matrix, float(fit.scale), bool(fit.valid)
    else:
        matrix, scale, ok = torch.eye(4, dtype=torch.float64), 1.0, True
    nan = float("nan")
    chamfer = np.full(t_count, nan)
    chamfer_sq = np.full(t_count, nan)
    fscores = {float(r): np.full(t_count, nan) for r in radii_m}
    for t in range(t_count):
        m = mask[t]
        if not m.any():
            continue
        p = transform_points(matrix, pred[t][m])
        g = gt[t][m]
        d_pg = nearest_neighbor_distances(p, g, backend=backend)
        d_gp = nearest_neighbor_distances(g, p, backend=backend)
        chamfer[t] = float(d_pg.mean() + d_gp.mean())
        chamfer_sq[t] = float(d_pg.square().mean() + d_gp.square().mean())
        for r in fscores:
            fscores[r][t] = _fscore(d_pg, d_gp, r, fscore_variant)
    return PointCloudMetrics(
        chamfer_mm=1000.0 * float(np.nanmean(chamfer)),
        chamfer_squared_m2=float(np.nanmean(chamfer_sq)),
        fscore_pct={r: float(np.nanmean(v)) for r, v in fscores.items()},
        per_frame_chamfer_mm=1000.0 * chamfer,
        per_frame_chamfer_squared_m2=chamfer_sq,
        per_frame_fscore_pct=fscores,
        alignment=matrix.numpy(),
        scale=scale,
        alignment_valid=ok,
        num_points=int(mask.sum()),
    )
