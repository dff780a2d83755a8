"""Validation on held-out clips: the self-supervised losses and, where a clip carries ground truth, the
paper's metrics (`egomono4d.metrics`) of the network's window predictions.

Per held-out clip i (at most `max_clips`): the un-augmented sample i of epoch 0 under `seed` (two
sub-clips of `frames` frames, the training data's own pipeline: flows, masks, tracks), one eval-mode
forward without gradients, the losses on it; then for each sub-clip whose frames have ground truth
(`egomono4d.io.GroundTruth` at the labels' resolution, e.g. the `{key}.gt.npz` of synthetic shards), the paper's protocols on that window:

- depth (`video_depth_metrics`): one least-squares scale and shift over the window's frames, pixels with
  GT depth > 0 → `abs_rel_pct`, `delta_1.25_pct` (% of pixels with max(d/gt, gt/d) < 1.25), `rmse_mm`;
- camera (`camera_metrics`, needs GT poses): Sim(3) Umeyama on the camera positions → `ate_mm` (mean
  ATE, what the paper reports), `rpe_trans_mm`, `rpe_rot_deg` (Δ = 1 frame, means);
- point cloud (`pointcloud_metrics`, needs GT depth, poses and intrinsics): world points of the
  prediction (its camera-to-world poses ∘ unproject(depth, predicted normalized K)) against the GT's,
  one Sim(3) over the window, per-frame Chamfer and F-score → `fscore_2.5cm_pct`, `chamfer_mm`.

Every metric is averaged over the windows that have it (the reference averages per-sequence values);
`metric_windows` counts them. The metrics use the network's own scale (windows are scale-free) — the
alignment is part of each protocol. Frames are the labels' resolution, the same pixels as the losses.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn

from ..geometry import transform_points, unproject
from ..io.clip import GroundTruth
from ..metrics import camera_metrics, pointcloud_metrics, video_depth_metrics
from ..reconstruction.windows import WindowBatch
from .data import TrainingData, collate

METRIC_NAMES = (
    "abs_rel_pct", "delta_1.25_pct", "rmse_mm", "ate_mm", "rpe_trans_mm", "rpe_rot_deg", "fscore_2.5cm_pct",
    "chamfer_mm",
)  # fmt: skip
# which way is better, for `best_by`: +1 higher is better, -1 lower is better
DIRECTION = {"loss_total": -1, "abs_rel_pct": -1, "delta_1.25_pct": 1, "rmse_mm": -1, "ate_mm": -1,
             "rpe_trans_mm": -1, "rpe_rot_deg": -1, "fscore_2.5cm_pct": 1, "chamfer_mm": -1}  # fmt: skip
BestBy = Literal["loss_total", "abs_rel_pct", "delta_1.25_pct", "rmse_mm", "ate_mm", "rpe_trans_mm", "rpe_rot_deg",
                 "fscore_2.5cm_pct", "chamfer_mm"]  # fmt: skip


def is_better(name: str, value: float, best: float | None) -> bool:
    """Whether a validation value of `name` beats the best so far (None: nothing yet)."""
    if not np.isfinite(value):
        return False
    return best is None or DIRECTION[name] * (value - best) > 0


def window_metrics(
    depths: Tensor, extrinsics: Tensor, intrinsics: Tensor, gt: GroundTruth
) -> dict[str, float]:
    """The paper's metrics of one predicted window against its ground truth (whatever `gt` holds).

    depths: (F, H, W) predicted z-depth (any scale); extrinsics: (F, 4, 4) predicted camera-to-world;
    intrinsics: (F, 3, 3) predicted **normalized** K; gt: the same F frames (`GroundTruth.frames`, pixel K:
    compared through its normalized view).
    Returns a subset of `METRIC_NAMES` (units in the names); {} without ground truth.
    """
    out: dict[str, float] = {}
    depths = depths.detach().double().cpu()
    extrinsics = extrinsics.detach().double().cpu()
    intrinsics = intrinsics.detach().double().cpu()
    valid = None
    if gt.depth is not None:
        gt_depth = torch.as_tensor(np.asarray(gt.depth, np.float64))
        valid = torch.isfinite(gt_depth) & (gt_depth > 0)
        if bool(valid.any()):
            d = video_depth_metrics(depths, gt_depth, valid)
            out.update({"abs_rel_pct": d.abs_rel_pct, "delta_1.25_pct": d.delta_pct[1.25], "rmse_mm": d.rmse_mm})
    if gt.extrinsics is not None and depths.shape[0] >= 3:
        c = camera_metrics(extrinsics, np.asarray(gt.extrinsics, np.float64))
        if c.alignment_valid:
            out.update({"ate_mm": c.ate_mean_mm, "rpe_trans_mm": c.rpe_trans_mean_mm, "rpe_rot_deg": c.rpe_rot_mean_deg})
    if gt.depth is not None and gt.extrinsics is not None and gt.intrinsics is not None and bool(valid.any()):
        gt_E = torch.as_tensor(np.asarray(gt.extrinsics, np.float64))
        gt_K = torch.as_tensor(gt.intrinsics_normalized(*depths.shape[-2:]))
        gt_points = transform_points(gt_E, unproject(gt_depth.nan_to_num(0.0), gt_K, normalized=True))
        points = transform_points(extrinsics, unproject(depths, intrinsics, normalized=True))
        p = pointcloud_metrics(points, gt_points, valid)
        if p.alignment_valid:
            out.update({"fscore_2.5cm_pct": p.fscore_pct[0.025], "chamfer_mm": p.chamfer_mm})
    return out


class _Capture:
    """What `losses_fn` calls as the model: forwards to `model` and keeps the window output."""

    def __init__(self, model: nn.Module):
        self._model = model
        self.output = None

    def forward_window(self, *args, **kwargs):
        self.output = self._model.forward_window(*args, **kwargs)
        return self.output

    def __getattr__(self, name):
        return getattr(self._model, name)


def validate(
    model: nn.Module,
    data: TrainingData,
    losses_fn: Callable[[object, WindowBatch], dict[str, Tensor]],
    *,
    seed: int,
    max_clips: int,
    device: torch.device | str = "cpu",
) -> dict[str, float]:
    """Mean losses (`loss_*`) and paper metrics (`METRIC_NAMES` present, plus `metric_windows`) over the
    first `max_clips` held-out clips (module docstring). Eval mode, no gradients; the model's mode is
    restored. `data` should be un-augmented (a flipped or reversed sub-clip gets no metrics)."""
    totals: dict[str, float] = {}
    metrics: dict[str, list[float]] = {}
    count = 0
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for i in range(min(max_clips, data.num_clips)):
                pair, plan, _ = data.sample(seed, 0, i)
                capture = _Capture(model)
                out = losses_fn(capture, collate([pair]).to(device))
                for k, v in out.items():
                    totals[k] = totals.get(k, 0.0) + float(v)
                count += 1
                gt = data.ground_truth(plan.clip_index)
                if gt is None or plan.flip or plan.reverse or capture.output is None:
                    continue
                o = capture.output
                for r, indices in enumerate(plan.frame_indices):
                    for k, v in window_metrics(o.depths[r], o.extrinsics[r], o.intrinsics[r], gt.frames(indices)).items():
                        metrics.setdefault(k, []).append(v)
    finally:
        model.train(was_training)
    result = {k: v / max(1, count) for k, v in totals.items()}
    result.update({k: float(np.mean(v)) for k, v in metrics.items()})
    if metrics:
        result["metric_windows"] = float(max(len(v) for v in metrics.values()))
    return result
