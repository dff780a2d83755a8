"""3D flow (long-term 3D track) metrics: ADE, FDE (mm) and P_δ (% within δ cm) after a Sim(3) on frame 0.

Protocol (reference `egomono4d/eval/eval_track.py`, followed):
  1. one Sim(3) `gt ≈ s R pred + t` by weighted Umeyama on frame 0 only — on the full frame-0
     point clouds when given (`align_pred`, `align_gt`, `align_weights`: the reference uses the
     whole frame-0 point map weighted by the non-flying mask), else on the tracks' frame-0
     positions — applied to the predicted tracks of every frame;
  2. only tracks visible (and valid) in *all* frames count;
  3. e_{t,n} = |pred'_{t,n} − gt_{t,n}|; ADE = mean over (t, n), FDE = mean over n at the last
     frame (both mm); P_δ = share of (t, n) with e < δ, in %.
`sample_tracks` samples (T, H, W, 3) point maps at 2D tracks (bilinear, as the reference's
`grid_sample(align_corners=False, padding_mode="border")`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egomono4d.geometry import sample_bilinear, transform_points, weighted_umeyama
from egomono4d.metrics._inputs import as_float64, as_mask

DEFAULT_THRESHOLDS_CM = (5.0, 10.0)


@dataclass
class Flow3DMetrics:
    """ADE / FDE in mm, P_δ in % (keyed by δ in cm), the number of tracks used, the Sim(3) applied."""

    ade_mm: float
    fde_mm: float
    within_pct: dict[float, float]
    num_tracks: int
    alignment: np.ndarray
    scale: float
    alignment_valid: bool

    def as_dict(self) -> dict[str, float]:
        out = {"flow3d_ade_mm": self.ade_mm, "flow3d_fde_mm": self.fde_mm}
        out.update({f"flow3d_p{d:g}cm_pct": v for d, v in self.within_pct.items()})
        return out


def sample_tracks(point_maps: Tensor | np.ndarray, tracks_2d: Tensor | np.ndarray) -> tuple[Tensor, Tensor]:
    """Point maps (T, H, W, C) sampled at tracks (T, N, 2) pixel xy → ((T, N, C) float64, inside (T, N))."""
    maps = as_float64("point_maps", point_maps, ndim=4)
    xy = as_float64("tracks_2d", tracks_2d, trailing=(2,), ndim=3)
    if xy.shape[0] != maps.shape[0]:
        raise ValueError(f"tracks_2d has {xy.shape[0]} frames, point_maps {maps.shape[0]}")
    return sample_bilinear(maps, xy)


def flow3d_metrics(
    pred_tracks: Tensor | np.ndarray,
    gt_tracks: Tensor | np.ndarray,
    visible: Tensor | np.ndarray | None = None,
    *,
    align: bool = True,
    align_pred: Tensor | np.ndarray | None = None,
    align_gt: Tensor | np.ndarray | None = None,
    align_weights: Tensor | np.ndarray | None = None,
    thresholds_cm: tuple[float, ...] = DEFAULT_THRESHOLDS_CM,
) -> Flow3DMetrics:
    """Metrics of predicted 3D tracks (T, N, 3) against GT tracks (T, N, 3), world frames, metres.

    visible: (T, N) bool; a track counts only if visible in every frame. align_pred / align_gt:
    optional frame-0 point sets (M, 3) (or (H, W, 3)) for the Sim(3) fit, align_weights (M,) or
    (H, W). See the module docstring.
    """
    pred = as_float64("pred_tracks", pred_tracks, trailing=(3,), ndim=3)
    gt = as_float64("gt_tracks", gt_tracks, trailing=(3,), ndim=3)
    if pred.shape != gt.shape:
        raise ValueError(f"pred_tracks {tuple(pred.shape)} and gt_tracks {tuple(gt.shape)} differ")
    vis = as_mask("visible", visible, tuple(pred.shape[:2]))
    keep = vis.all(0) & torch.isfinite(pred).all(-1).all(0) & torch.isfinite(gt).all(-1).all(0)
    if not keep.any():
        raise ValueError("flow3d_metrics: no track is visible (and finite) in all frames")
    if align:
        if (align_pred is None) != (align_gt is None):
            raise ValueError("flow3d_metrics: give both align_pred and align_gt, or neither")
        if align_pred is not None:
            src = as_float64("align_pred", align_pred, trailing=(3,)).reshape(-1, 3)
            dst = as_float64("align_gt", align_gt, trailing=(3,)).reshape(-1, 3)
            if src.shape != dst.shape:
                raise ValueError(f"align_pred {tuple(src.shape)} and align_gt {tuple(dst.shape)} differ")
            weights = (
                None if align_weights is None else as_float64("align_weights", align_weights).reshape(-1)
            )
            if weights is not None and weights.shape[0] != src.shape[0]:
                raise ValueError(
                    f"align_weights has {weights.shape[0]} entries, align_pred {src.shape[0]} points"
                )
        else:
            src, dst, weights = pred[0][keep], gt[0][keep], None
        fit = weighted_umeyama(src, dst, weights)
        matrix, scale, ok = fit.matrix, float(fit.scale), bool(fit.valid)
    else:
        matrix, scale, ok = torch.eye(4, dtype=torch.float64), 1.0, True
    aligned = transform_points(matrix, pred[:, keep])
    err = (aligned - gt[:, keep]).norm(dim=-1)  # (T, n) metres
    return Flow3DMetrics(
        ade_mm=1000.0 * float(err.mean()),
        fde_mm=1000.0 * float(err[-1].mean()),
        within_pct={float(d): 100.0 * float((err < d / 100.0).double().mean()) for d in thresholds_cm},
        num_tracks=int(keep.sum()),
        alignment=matrix.numpy(),
        scale=scale,
        alignment_valid=ok,
    )
