"""The records that cross the reconstruct stages' boundaries: `PreparedClip` (decode/correspond -> replica; the
one type every kind shares, `service.runtime.records`), `ClipWindows` (replica -> finish: the clip's
`WindowOutput` itself, in its compact form), `ClipStageError` (a clip-level, deterministic failure) and the
`checkpoint_hash` a window output carries."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Bool

from egomono4d.correspondence import FlowResult, Tracks2D
from egomono4d.io import file_sha256
from egomono4d.model.output import WindowOutput


class ClipStageError(RuntimeError):
    """A clip-level, deterministic failure (bad input for this clip): the clip fails, the shard goes on."""


@dataclass
class ClipWindows:
    """A replica's answer for one clip: its n windows' `WindowOutput` and where it came from.

    output: the windows' `WindowOutput` (n windows) in its compact form (`WindowOutput.compact`: surfaces
    derived from depths and normalized K, weights float16 — 6 bytes per pixel per frame shipped instead of
    20); the finish stage hands it to `refine_clip` as it is (`.to(dtype=torch.float32)` for the weights).
    model / checkpoint_hash: the predictor's name and weights (`clips` columns); infer_s: the clip's share of
    the replica call; flows / tracks2d: set when correspondence ran on the replica (flow.device: cuda);
    row_extra: extra `clips` columns from the predictor (e.g. fit_json); dynamic (n, F, H, W) bool | None: a
    predictor's own dynamic masks (the per-clip fit's reweighting, `egomono4d.fitting.FittedWindow.dynamic`),
    stored by the finish stage when the clip supplies none."""

    output: WindowOutput
    model: str
    checkpoint_hash: str
    infer_s: float = 0.0
    flows: FlowResult | None = None
    tracks2d: Tracks2D | None = None
    row_extra: dict = field(default_factory=dict)
    dynamic: Bool[np.ndarray, "window frame height width"] | None = None

    def __post_init__(self) -> None:
        """The output's shapes, checked where the replica's answer enters the record (ValueError naming the
        field)."""
        if not isinstance(self.output, WindowOutput):
            raise ValueError(f"ClipWindows.output must be a WindowOutput, got {type(self.output).__name__}")
        shape = tuple(self.output.depths.shape)
        if len(shape) != 4:
            raise ValueError(f"window depths must be (windows, frames, H, W), got {shape}")
        n, f, h, w = shape
        checks = [(name, tuple(getattr(self.output, name).shape), want) for name, want in
                  (("intrinsics", (n, f, 3, 3)), ("extrinsics", (n, f, 4, 4)), ("weights", (n, f - 1, h, w)))]  # fmt: skip
        if self.dynamic is not None:
            checks.append(("dynamic", tuple(np.shape(self.dynamic)), (n, f, h, w)))
        for name, got, want in checks:
            if got != want:
                raise ValueError(f"window {name} must have shape {want} for depths {shape}, got {got}")

    @property
    def num_windows(self) -> int:
        return int(self.output.depths.shape[0])


def checkpoint_hash(path: str) -> str:
    """The `checkpoint_hash` column: the first 16 hex of the weights' SHA-256 (`egomono4d.io.file_sha256`)."""
    return file_sha256(path)[:16]
