"""The records that cross the reconstruct stages' boundaries: `PreparedClip` (decode/correspond -> replica),
`CompactWindows` (replica -> finish), `ClipStageError` (a clip-level, deterministic failure) and the
`checkpoint_hash` a window output carries."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from egomono4d.io import file_sha256
from egomono4d.io.clip import ClipMetadata


class ClipStageError(RuntimeError):
    """A clip-level, deterministic failure (bad input for this clip): the clip fails, the shard goes on."""


@dataclass
class PreparedClip:
    """One clip at model resolution, ready for inference.

    frames (T, H, W, 3) uint8; depth (T, H, W) float32 metres | None; K_pixels (3, 3) pixels at
    H×W | None (from the clip's JSON); intrinsics_source: "supplied" when K_pixels goes to the
    predictor (spec `intrinsics.source`), else "predicted"; dynamic_supplied (T, H, W) bool | None
    (the clip's `{key}.dynamic.npy` hand-object masks at H×W); flows: `FlowResult` (pixels) | None; tracks2d: `Tracks2D` | None;
    windows: [(start, stop)] of `plan_windows`.
    """

    shard_id: str
    key: str
    frames: np.ndarray
    metadata: ClipMetadata
    windows: list[tuple[int, int]]
    depth: np.ndarray | None = None
    K_pixels: np.ndarray | None = None
    intrinsics_source: str = "predicted"
    dynamic_supplied: np.ndarray | None = None
    flows: object | None = None
    tracks2d: object | None = None
    timings: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])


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
    intrinsics_source: str = "predicted"
    flows: object | None = None  # set when correspondence ran on the replica (flow.device: cuda)
    tracks2d: object | None = None
    row_extra: dict = field(default_factory=dict)  # extra `clips` columns from the predictor (e.g. fit_json)


def checkpoint_hash(path: str) -> str:
    """The `checkpoint_hash` column: the first 16 hex of the weights' SHA-256 (`egomono4d.io.file_sha256`)."""
    return file_sha256(path)[:16]
