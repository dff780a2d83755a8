"""The training step's losses: the network's forward on a batch, then the five weighted losses.

`losses_on_batch(model, batch)` is the reference's `ModelWrapperPretrain.training_step` after its
no-grad preprocessing (flows, tracks): `model(batch, flows)` (reads `videos` and `flows_backward`), then
4·shape + 5·flow_3d + 5·tracking_3d + 1·cc + 0.005·dynamic_area (the weights of the reference's
`config/pretrain.yaml`; the paper's text swaps the last two).

The batch is the model's input type, `egomono4d.reconstruction.WindowBatch` (videos in [0, 1], normalized
flows) with its `targets` (`WindowTargets`: photometric flow masks, prior points, non-flying and static
masks, normalized tracks and their visibility); B rows, rows 2k and 2k+1 are two sub-clips of one clip (the
camera-consistency pair), F frames at H×W. `BATCH_FIELDS` are the names of its tensors (the field names of
`../shared/parity/loss_parity.npz`); `batch_from_fields` builds a batch from arrays under those names.
Derived as the reference dataset does: `masks` = min(static_masks, non_flying) (flow, tracking and mask
losses); `non_flying` alone weights the shape loss.

Precision: the network runs under whatever autocast the caller set; every loss runs in float32 with
autocast off. The model's mode (train/eval) and which parameters are frozen are the caller's business.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from ..reconstruction.windows import WindowBatch, WindowTargets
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
"""The names of a training batch's tensors: the `WindowBatch` inputs, then its `WindowTargets` fields."""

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


def batch_from_fields(fields: Mapping[str, Any]) -> WindowBatch:
    """A training `WindowBatch` from tensors (or numpy arrays) named as `BATCH_FIELDS` (extra names are
    ignored); raises ValueError naming a missing field. Shapes are checked by `check_batch`."""
    missing = [k for k in BATCH_FIELDS if k not in fields]
    if missing:
        raise ValueError(f"training batch lacks field(s) {missing}; expected {list(BATCH_FIELDS)}")
    as_t = {k: torch.from_numpy(np.asarray(fields[k])) if isinstance(fields[k], np.ndarray) else fields[k]
            for k in BATCH_FIELDS}
    videos = as_t["videos"]
    rows = videos.shape[0] if isinstance(videos, Tensor) and videos.ndim == 5 else 0
    frames = videos.shape[1] if rows else 0
    return WindowBatch(
        windows=[(0, frames)] * rows,
        videos=videos,
        flows_forward=as_t["flows_forward"],
        flows_backward=as_t["flows_backward"],
        targets=WindowTargets(**{k: as_t[k] for k in BATCH_FIELDS[3:]}),
    )


def batch_tensors(batch: WindowBatch) -> dict[str, Tensor]:
    """The batch's tensors by their `BATCH_FIELDS` names (inputs, then targets)."""
    if batch.targets is None:
        raise ValueError("training batch has no targets (WindowBatch.targets is None: an inference batch?)")
    inputs = {"videos": batch.videos, "flows_forward": batch.flows_forward, "flows_backward": batch.flows_backward}
    return {**inputs, **{k: getattr(batch.targets, k) for k in BATCH_FIELDS[3:]}}


def check_batch(batch: WindowBatch) -> tuple[int, int, int, int, int]:
    """Validate a training batch's fields and shapes; returns (B, F, H, W, N). Raises ValueError naming the field."""
    if not isinstance(batch, WindowBatch):
        raise ValueError(f"a training batch is a WindowBatch with targets, got {type(batch).__name__}")
    fields = batch_tensors(batch)
    for key in BATCH_FIELDS:
        if not isinstance(fields[key], Tensor):
            raise ValueError(f"training batch field {key!r} must be a torch.Tensor, got {type(fields[key]).__name__}")
    videos = fields["videos"]
    if videos.ndim != 5 or videos.shape[2] != 3:
        raise ValueError(f"training batch field 'videos' must be (B, F, 3, H, W), got {tuple(videos.shape)}")
    b, f, _, h, w = videos.shape
    if f < 2:
        raise ValueError(f"training batch field 'videos' needs at least 2 frames, got F={f}")
    if b % 2 != 0:
        raise ValueError(f"training batch must hold camera-consistency pairs (rows 2k, 2k+1), got B={b} rows")
    track_xy = fields["track_xy"]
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
        if tuple(fields[key].shape) != shape:
            raise ValueError(f"training batch field {key!r} must have shape {shape}, got {tuple(fields[key].shape)}")
    for key in ("flows_forward_mask", "flows_backward_mask", "prior_points", "non_flying", "static_masks", "track_xy"):
        if not bool(torch.isfinite(fields[key]).all()):
            raise ValueError(f"training batch field {key!r} contains NaN or infinite values")
    return b, f, h, w, n


def total_loss(losses: dict[str, Tensor], config: LossConfig | None = None) -> Tensor:
    """Σ weight · loss over `LOSS_NAMES` (the reference's `total_loss`)."""
    config = config or LossConfig()
    return sum((config.weight(name) * losses[name] for name in LOSS_NAMES), torch.zeros((), device=losses[LOSS_NAMES[0]].device))


def losses_on_batch(model: nn.Module, batch: WindowBatch, config: LossConfig | None = None) -> dict[str, Tensor]:
    """Run `model.forward_window(videos, flows_forward, flows_backward)` and the losses on `batch` (a training
    `WindowBatch`: inputs + `targets`).

    Returns scalar, differentiable float32 tensors `loss_shape`, `loss_flow_3d`, `loss_tracking_3d`,
    `loss_cc`, `loss_dynamic_area` (unweighted) and `loss_total` (weighted sum, `config`). Tensors are
    moved to the model's device.
    """
    check_batch(batch)
    fields = batch_tensors(batch)
    device = next(model.parameters()).device
    get = lambda key: fields[key].to(device, non_blocking=True)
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
