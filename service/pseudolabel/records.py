"""The records that cross the pseudo-label stages' boundaries: `PreparedClip` (decode/flow -> replica; the one
type every kind shares, `service.runtime.records`) and `PriorOutput` (replica -> finish)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egomono4d.correspondence import FlowResult


@dataclass
class PriorOutput:
    """The replica's answer for one clip: depth (T, H, W) float32 z-depth, intrinsics (T, 3, 3) normalized;
    flows when the flow ran on the replica (`flow.device: cuda`)."""

    depth: np.ndarray
    intrinsics: np.ndarray
    prior: str
    flows: FlowResult | None = None
    prior_s: float = 0.0
