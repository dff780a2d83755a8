"""The records that cross the reconstruct stages' boundaries: `PreparedClip` (decode/correspond -> replica; the
one type every kind shares, `service.runtime.records`), `CompactWindows` (replica -> finish), `ClipStageError` (a clip-level, deterministic failure) and the
`checkpoint_hash` a window output carries."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from egomono4d.correspondence import FlowResult, Tracks2D
from egomono4d.io import file_sha256


class ClipStageError(RuntimeError):
    """A clip-level, deterministic failure (bad input for this clip): the clip fails, the shard goes on."""


@dataclass
class CompactWindows:
    """A clip's window outputs as numpy (shipped from a replica to the finish stage).

    depths (n, F, H, W) float32; intrinsics (n, F, 3, 3) normalized; extrinsics (n, F, 4, 4) c2w;
    weights (n, F-1, H, W) float16. Surfaces are recomputed as unproject(depths, K).
    intrinsics_source: the windows' `WindowOutput.intrinsics_source` ("predicted" | "supplied")."""

    depths: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    weights: np.ndarray
    model: str
    checkpoint_hash: str
    infer_s: float = 0.0
    intrinsics_source: Literal["predicted", "supplied"] = "predicted"
    flows: FlowResult | None = None  # set when correspondence ran on the replica (flow.device: cuda)
    tracks2d: Tracks2D | None = None
    row_extra: dict = field(default_factory=dict)  # extra `clips` columns from the predictor (e.g. fit_json)


def checkpoint_hash(path: str) -> str:
    """The `checkpoint_hash` column: the first 16 hex of the weights' SHA-256 (`egomono4d.io.file_sha256`)."""
    return file_sha256(path)[:16]
