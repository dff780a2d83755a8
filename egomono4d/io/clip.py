"""`Clip`: one validated input clip (frames, metadata, optional depth and ground truth).

Conventions (docs/conventions.md): frames (T, H, W, 3) uint8 RGB; depth (T, H, W) float32
z-depth in metres; intrinsics are **pixel** intrinsics (3, 3); poses are camera-to-world
(T, 4, 4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class ClipValidationError(ValueError):
    """A clip sample is malformed; the message names the member/field and the problem."""


@dataclass(frozen=True)
class ClipLimits:
    """Sanity limits on one clip sample (the job spec's `limits` section sets them)."""

    min_frames: int = 2
    max_frames: int = 4096
    min_side: int = 16
    max_side: int = 4096
    max_member_bytes: int = 512 * 1024 * 1024


@dataclass
class ClipMetadata:
    """Contents of `{key}.json`.

    fps: frames per second of the clip (after any subsampling), > 0.
    source_video: where the frames came from (path or id), free text.
    start_frame: index of the clip's first frame in the source video.
    intrinsics: optional (3, 3) **pixel** intrinsics of the stored frames.
    extra: every other key of the JSON, kept verbatim.
    """

    fps: float = 30.0
    source_video: str = ""
    start_frame: int = 0
    intrinsics: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def to_json_dict(self) -> dict:
        out = dict(self.extra)
        out.update(fps=float(self.fps), source_video=self.source_video, start_frame=int(self.start_frame))
        if self.intrinsics is not None:
            out["intrinsics"] = np.asarray(self.intrinsics, dtype=np.float64).reshape(3, 3).tolist()
        return out

    @staticmethod
    def from_json_dict(data: object, *, member: str = "json") -> ClipMetadata:
        if not isinstance(data, dict):
            raise ClipValidationError(f"{member}: expected a JSON object, got {type(data).__name__}")
        data = dict(data)
        try:
            fps = float(data.pop("fps", 30.0))
            start = int(data.pop("start_frame", 0))
        except (TypeError, ValueError) as exc:
            raise ClipValidationError(f"{member}: fps/start_frame must be numbers ({exc})") from exc
        if not np.isfinite(fps) or fps <= 0:
            raise ClipValidationError(f"{member}: fps must be a positive number, got {fps}")
        if start < 0:
            raise ClipValidationError(f"{member}: start_frame must be >= 0, got {start}")
        source = str(data.pop("source_video", ""))
        K = data.pop("intrinsics", None)
        if K is not None:
            try:
                K = np.asarray(K, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ClipValidationError(f"{member}: intrinsics must be a 3x3 list of numbers ({exc})") from exc
            if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
                raise ClipValidationError(
                    f"{member}: intrinsics must be a finite 3x3 pixel matrix with fx, fy > 0, got {K.tolist()}"
                )
        return ClipMetadata(fps=fps, source_video=source, start_frame=start, intrinsics=K, extra=data)


@dataclass
class GroundTruth:
    """Contents of `{key}.gt.npz` (any subset): extrinsics (T, 4, 4) camera-to-world,
    depth (T, H, W) float32 metres, intrinsics (3, 3) or (T, 3, 3) pixels."""

    extrinsics: np.ndarray | None = None
    depth: np.ndarray | None = None
    intrinsics: np.ndarray | None = None


@dataclass
class Clip:
    """One validated clip.

    key: the sample's unique `__key__`.
    frames: (T, H, W, 3) uint8 RGB.
    metadata: `ClipMetadata` (pixel intrinsics optional).
    depth: optional (T, H, W) float32 z-depth in metres (RGB-D input).
    ground_truth: optional `GroundTruth` for evaluation.
    dynamic: optional (T, H, W) bool externally supplied hand-object masks (True = dynamic).
    """

    key: str
    frames: np.ndarray
    metadata: ClipMetadata
    depth: np.ndarray | None = None
    ground_truth: GroundTruth | None = None
    dynamic: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def height(self) -> int:
        return int(self.frames.shape[1])

    @property
    def width(self) -> int:
        return int(self.frames.shape[2])


@dataclass
class ClipFailure:
    """A sample that could not become a `Clip`: its key and the reason."""

    key: str
    reason: str
