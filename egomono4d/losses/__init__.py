"""egomono4d.losses: EgoMono4D's self-supervised training losses, exactly the reference's computation.

- `shape_loss`: per-frame Sim(3) fit of the predicted points to the prior's (weights: non-flying);
- `flow_3d_loss`: points moved by the predicted relative poses vs their flow partners (fwd + bwd);
- `tracking_3d_loss`: the same over 2D tracks, all ordered frame pairs;
- `dynamic_area_loss`: BCE of the confidence masks against the warped static masks;
- `camera_consistency_loss`: L1 between the intrinsics of two sub-clips of one clip;
- `losses_on_batch(model, batch)`: the whole training step (forward + the five losses + the weighted
  total, weights 4 / 5 / 5 / 1 / 0.005 in `LossConfig`). The batch contract is in `total.py`.

No Ray; everything runs in float32 with autocast off. The reference's quirks that set the numbers and
the guards added for degenerate frames are documented in each module (`common.py` for the shared ones).
"""

from .camera_consistency import camera_consistency_loss
from .common import frame_scale
from .dynamic_area import dynamic_area_loss, dynamic_area_target
from .flow3d import flow_3d_loss
from .shape import shape_loss
from .total import (
    BATCH_FIELDS,
    LOSS_NAMES,
    LossConfig,
    batch_from_fields,
    batch_tensors,
    check_batch,
    losses_on_batch,
    total_loss,
)
from .tracking3d import tracking_3d_loss

__all__ = [
    "BATCH_FIELDS",
    "LOSS_NAMES",
    "LossConfig",
    "batch_from_fields",
    "batch_tensors",
    "camera_consistency_loss",
    "check_batch",
    "dynamic_area_loss",
    "dynamic_area_target",
    "flow_3d_loss",
    "frame_scale",
    "losses_on_batch",
    "shape_loss",
    "total_loss",
    "tracking_3d_loss",
]
