"""The records that cross the reconstruct stages' boundaries: `PreparedClip` (decode/correspond -> replica; the
one type every kind shares, `service.runtime.records`), `CompactWindows` (replica -> finish), `ClipStageError` (a clip-level, deterministic failure) and the
`checkpoint_hash` a window output carries."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from jaxtyping import Bool, Float

from egomono4d.correspondence import FlowResult, Tracks2D
from egomono4d.io import file_sha256


class ClipStageError(RuntimeError):
    """A clip-level, deterministic failure (bad input for this clip): the clip fails, the shard goes on."""


@dataclass
class CompactWindows:
    """A clip's window outputs as numpy (shipped from a replica to the finish stage).

    depths (n, F, H, W) float32; intrinsics (n, F, 3, 3) normalized; extrinsics (n, F, 4, 4) c2w;
    weights (n, F-1, H, W) float16. Surfaces are recomputed as unproject(depths, K).
    intrinsics_source: the windows' `WindowOutput.intrinsics_source` ("predicted" | "supplied").
    dynamic (n, F, H, W) bool | None: a predictor's own dynamic masks (the per-clip fit's reweighting,
    `egomono4d.fitting.FittedWindow.dynamic`); the finish stage stores them when the clip supplies none."""

    depths: Float[np.ndarray, "window frame height width"]
    intrinsics: Float[np.ndarray, "window frame 3 3"]
    extrinsics: Float[np.ndarray, "window frame 4 4"]
    weights: Float[np.ndarray, "window pair height width"]
    model: str
    checkpoint_hash: str
    infer_s: float = 0.0
    intrinsics_source: Literal["predicted", "supplied"] = "predicted"
    flows: FlowResult | None = None  # set when correspondence ran on the replica (flow.device: cuda)
    tracks2d: Tracks2D | None = None
    row_extra: dict = field(default_factory=dict)  # extra `clips` columns from the predictor (e.g. fit_json)
    dynamic: Bool[np.ndarray, "window frame height width"] | None = None

    def __post_init__(self) -> None:
        """The shapes above, checked where the replica's answer enters the record (ValueError naming the field)."""
        shape = tuple(np.shape(self.depths))
        if len(shape) != 4:
            raise ValueError(f"window depths must be (windows, frames, H, W), got {shape}")
        n, f, h, w = shape
        for name, want in (("intrinsics", (n, f, 3, 3)), ("extrinsics", (n, f, 4, 4)), ("weights", (n, f - 1, h, w)),
                           ("dynamic", (n, f, h, w))):  # fmt: skip
            if name == "dynamic" and self.dynamic is None:
                continue
            if tuple(np.shape(getattr(self, name))) != want:
                raise ValueError(f"window {name} must have shape {want} for depths {shape}, got "
                                 f"{tuple(np.shape(getattr(self, name)))}")  # fmt: skip


def checkpoint_hash(path: str) -> str:
    """The `checkpoint_hash` column: the first 16 hex of the weights' SHA-256 (`egomono4d.io.file_sha256`)."""
    return file_sha256(path)[:16]
