"""The records that cross the pseudo-label stages' boundaries: `PreparedLabelClip` (decode/flow -> replica) and
`PriorOutput` (replica -> finish)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class PreparedLabelClip:
    """One clip at the label resolution H×W, ready for the prior.

    frames (T, H, W, 3) uint8; depth (T, H, W) float32 metres | None (the clip's own, `provided` prior);
    K_pixels (3, 3) pixel intrinsics at H×W | None; dynamic (T, H, W) bool | None (supplied
    `{key}.dynamic.npy`, True = dynamic); flows: `FlowResult` (pixels) | None; native_hw: stored size."""

    shard_id: str
    key: str
    frames: np.ndarray
    native_hw: tuple[int, int]
    depth: np.ndarray | None = None
    K_pixels: np.ndarray | None = None
    dynamic: np.ndarray | None = None
    flows: Any = None
    metadata: Any = None
    timings: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])


@dataclass
class PriorOutput:
    """The replica's answer for one clip: depth (T, H, W) float32 z-depth, intrinsics (T, 3, 3) normalized;
    flows when the flow ran on the replica (`flow.device: cuda`)."""

    depth: np.ndarray
    intrinsics: np.ndarray
    prior: str
    flows: Any = None
    prior_s: float = 0.0
