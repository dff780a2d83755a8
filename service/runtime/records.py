"""The records every job kind's stages hand on: `PreparedClip` (decode / correspond -> replica), `Prepared` /
`PrepareFailed` (the prepare task -> the scheduler: what it batches, or why the clip fails) and `ClipAck` /
`ClipRetry` (a committer -> the scheduler: the clip's row is held, or its finish result was lost). Typed, so
no stage speaks in status dicts. Kind-specific records stay with their kind
(`service.reconstruct.records.ClipWindows`, `service.pseudolabel.records.PriorOutput`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from egomono4d.io.clip import Clip

if TYPE_CHECKING:  # annotations only: the committers import these records and need no torch
    from egomono4d.correspondence import FlowResult, Tracks2D


@dataclass
class PreparedClip:
    """THE prepared clip of every job kind: one decoded clip at the model (reconstruct) or label (pseudo-label)
    resolution H×W, ready for the replica — the `egomono4d.io.Clip` it was decoded into, plus what the stages
    add.

    clip: the decoded `Clip` (frames (T, H, W, 3) uint8 RGB, metadata, depth (T, H, W) float32 metres, pixel
    K `clip.intrinsics` at H×W, supplied dynamic masks, `native_hw`), as the kind's decode stage hands it on:
    it drops what the job does not use before the clip travels (the ground truth; the depth unless the job
    reads it: reconstruct `depth.source: provided`, pseudo-label `prior.source: provided`).
    windows: [(start, stop)] of `plan_windows` (reconstruct; [] for pseudo-label); intrinsics_source:
    "supplied" when the clip's K goes to the predictor (spec `intrinsics.source`), else "predicted"; flows:
    `FlowResult` (pixels) | None; tracks2d: `Tracks2D` | None; timings: seconds per stage so far.
    """

    shard_id: str
    clip: Clip
    windows: list[tuple[int, int]] = field(default_factory=list)
    intrinsics_source: Literal["predicted", "supplied"] = "predicted"
    flows: FlowResult | None = None
    tracks2d: Tracks2D | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """The clip's shapes, checked where it enters the record (ValueError naming the clip and field)."""
        if not isinstance(self.clip, Clip):
            raise ValueError(f"a prepared clip carries an egomono4d.io.Clip, got {type(self.clip).__name__}")
        frames = self.clip.frames
        if not isinstance(frames, np.ndarray) or frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            got = (getattr(frames, "shape", None), getattr(frames, "dtype", type(frames).__name__))
            raise ValueError(f"{self.key}: prepared frames must be (T, H, W, 3) uint8, got {got}")
        thw = frames.shape[:3]
        for name, shape in (("depth", thw), ("dynamic", thw), ("intrinsics", (3, 3))):
            value = getattr(self.clip, name)
            if value is not None and tuple(np.shape(value)) != tuple(shape):
                raise ValueError(f"{self.key}: prepared {name} must have shape {tuple(shape)}, got {np.shape(value)}")

    @property
    def key(self) -> str:
        return self.clip.key

    @property
    def num_frames(self) -> int:
        return self.clip.num_frames


@dataclass(frozen=True, slots=True)
class Prepared:
    """The prepare task's answer to the scheduler for a clip it prepared (the `PreparedClip` itself stays in
    the object store): windows = the units the scheduler batches (`JobKind.units`), frames = T."""

    key: str
    windows: int
    frames: int


@dataclass(frozen=True, slots=True)
class PrepareFailed:
    """The prepare task's answer for a clip the library refused (bad input, `ClipFailure`): it fails alone
    with `reason`, no retry."""

    key: str
    reason: str


@dataclass(frozen=True, slots=True)
class ClipAck:
    """A committer holds the clip's row: ok (its result; `frames` stored) or failed (a failure row, or a
    result whose values the table cannot store: `refused` says why)."""

    ok: bool
    frames: int = 0
    refused: str | None = None


@dataclass(frozen=True, slots=True)
class ClipRetry:
    """A committer could not resolve the clip's finish result (a lost replica or worker): the clip alone is
    retried; `error` is the one-line reason."""

    error: str
