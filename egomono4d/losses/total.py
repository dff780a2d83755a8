"""The training step's losses: the network's forward on a batch, then the five weighted losses.

`losses_on_batch(model, batch)` is the reference's `ModelWrapperPretrain.training_step` after its
no-grad preprocessing (flows, tracks): `model(batch, flows)` (reads `videos` and `flows_backward`), then
4·shape + 5·flow_3d + 5·tracking_3d + 1·cc + 0.005·dynamic_area (the weights of the reference's
`config/pretrain.yaml`; the paper's text swaps the last two).

The batch dict (`BATCH_FIELDS`), the field names of `../shared/parity/loss_parity.npz`; B rows, rows 2k and
2k+1 are two sub-clips of one clip (the camera-consistency pair), F frames at H×W:
  videos              (B, F, 3, H, W)  float RGB in [0, 1]
  flows_forward       (B, F-1, H, W, 2) normalized flow (pixels / (W, H)), frame t → t+1
  flows_backward      (B, F-1, H, W, 2) normalized flow, frame t+1 → t
  flows_forward_mask  (B, F-1, H, W)   photometric flow confidence in [0, 1] (on frame t's pixels)
  flows_backward_mask (B, F-1, H, W)   the same for the backward flow (on frame t+1's pixels)
  prior_points        (B, F, H, W, 3)  the prior's camera-space points (e.g. UniDepth, metres)
  non_flying          (B, F, H, W)     1 − flying pixel of the prior depth
  static_masks        (B, F, H, W)     1 on static scene, 0 on hands / moving objects
  track_xy            (B, F, N, 2)     normalized positions of N tracks (queried at frame 0)
  track_visibility    (B, F, N)        bool
Derived as the reference dataset does: `masks` = min(static_masks, non_flying) (flow, tracking and mask
losses); `non_flying` alone weights the shape loss.

Precision: the network runs under whatever autocast the caller set; every loss runs in float32 with
autocast off. The model's mode (train/eval) and which parameters are frozen are the caller's business.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from .camera_consistency import camera_consistency_loss
from .dynamic_area import dynamic_area_loss
from .flow3d import flow_3d_loss
from .shape import shape_loss
from .tracking3d import tracking_3d_loss

BATCH_FIELDS = (
    "videos",
    "flows_forward",
    "flows_backward",
    "flows_forward_mask",
    "flows_backward_mask",
    "prior_points",
    "non_flying",
    "static_masks",
    "track_xy",
    "track_visibility",
)
"""Keys `losses_on_batch` reads (extra keys are ignored)."""

LOSS_NAMES = ("loss_shape", "loss_flow_3d", "loss_tracking_3d", "loss_cc", "loss_dynamic_area")


@dataclass(frozen=True)
class LossConfig:
    """Weights of the training losses (reference `config/pretrain.yaml`)."""

    name: Literal["egomono4d"] = "egomono4d"
    shape: float = 4.0
    flow_3d: float = 5.0
    tracking_3d: float = 5.0
    cc: float = 1.0
    dynamic_area: float = 0.005

    def weight(self, loss_name: str) -> float:
        """The weight of `loss_<name>` (e.g. `weight("loss_cc")`)."""
        return float(getattr(self, loss_name.removeprefix("loss_")))


def check_batch(batch: dict[str, Tensor]) -> tuple[int, int, int, int, int]:
    """Validate the batch dict's keys and shapes; returns (B, F, H, W, N). Raises ValueError naming the field."""
    missing = [k for k in BATCH_FIELDS if k not in batch]
    if missing:
        raise ValueError(f"training batch lacks field(s) {missing}; expected {list(BATCH_FIELDS)}")
    for key in BATCH_FIELDS:
        if not isinstance(batch[key], Tensor):
            raise ValueError(f"training batch field {key!r} must be a torch.Tensor, got {type(batch[key]).__name__}")
    videos = batch["videos"]
    if videos.ndim != 5 or videos.shape[2] != 3:
        raise ValueError(f"training batch field 'videos' must be (B, F, 3, H, W), got {tuple(videos.shape)}")
    b, f, _, h, w = videos.shape
    if f < 2:
        raise ValueError(f"training batch field 'videos' needs at least 2 frames, got F={f}")
    if b % 2 != 0:
        raise ValueError(f"training batch must hold camera-consistency pairs (rows 2k, 2k+1), got B={b} rows")
    track_xy = batch["track_xy"]
    n = track_xy.shape[2] if track_xy.ndim == 4 else -1
    expected = {
        "flows_forward": (b, f - 1, h, w, 2),
        "flows_backward": (b, f - 1, h, w, 2),
        "flows_forward_mask": (b, f - 1, h, w),
        "flows_backward_mask": (b, f - 1, h, w),
        "prior_points": (b, f, h, w, 3),
        "non_flying": (b, f, h, w),
        "static_masks": (b, f, h, w),
        "track_xy": (b, f, n, 2),
        "track_visibility": (b, f, n),
    }
    for key, shape in expected.items():
        if tuple(batch[key].shape) != shape:
            raise ValueError(f"training batch field {key!r} must have shape {shape}, got {tuple(batch[key].shape)}")
    for key in ("flows_forward_mask", "flows_backward_mask", "prior_points", "non_flying", "static_masks", "track_xy"):
        if not bool(torch.isfinite(batch[key]).all()):
            raise ValueError(f"training batch field {key!r} contains NaN or infinite values")
    return b, f, h, w, n


def total_loss(losses: dict[str, Tensor], config: LossConfig | None = None) -> Tensor:
    """Σ weight · loss over `LOSS_NAMES` (the reference's `total_loss`)."""
    config = config or LossConfig()
    return sum((config.weight(name) * losses[name] for name in LOSS_NAMES), torch.zeros((), device=losses[LOSS_NAMES[0]].device))


def losses_on_batch(model: nn.Module, batch: dict[str, Tensor], config: LossConfig | None = None) -> dict[str, Tensor]:
    """Run `model.forward_window(videos, flows_forward, flows_backward)` and the losses on `batch`.

    Returns scalar, differentiable float32 tensors `loss_shape`, `loss_flow_3d`, `loss_tracking_3d`,
    `loss_cc`, `loss_dynamic_area` (unweighted) and `loss_total` (weighted sum, `config`). Tensors are
    moved to the model's device.
    """
    check_batch(batch)
    device = next(model.parameters()).device
    get = lambda key: batch[key].to(device, non_blocking=True)
    out = model.forward_window(get("videos").float(), get("flows_forward").float(), get("flows_backward").float())
    with torch.autocast(device.type, enabled=False):
        surfaces = out.surfaces.float()
        extrinsics = out.extrinsics.float()
        non_flying = get("non_flying").float()
        masks = torch.minimum(get("static_masks").float(), non_flying)
        flows_backward = get("flows_backward").float()
        losses = {
            "loss_shape": shape_loss(surfaces, get("prior_points").float(), non_flying),
            "loss_flow_3d": flow_3d_loss(
                surfaces, extrinsics, masks, get("flows_forward").float(), flows_backward,
                get("flows_forward_mask").float(), get("flows_backward_mask").float(),
            ),
            "loss_tracking_3d": tracking_3d_loss(
                surfaces, extrinsics, masks, get("track_xy").float(), get("track_visibility").bool()
            ),
            "loss_cc": camera_consistency_loss(out.intrinsics.float()),
            "loss_dynamic_area": dynamic_area_loss(out.weights.float(), masks, flows_backward),
        }
        losses["loss_total"] = total_loss(losses, config)
    return losses
