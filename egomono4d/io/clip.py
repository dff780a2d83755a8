"""`Clip`: one validated input clip (frames, metadata, optional depth and ground truth).

Conventions (docs/conventions.md): frames (T, H, W, 3) uint8 RGB; depth (T, H, W) float32
z-depth in metres; intrinsics are **pixel** intrinsics (3, 3); poses are camera-to-world
(T, 4, 4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from jaxtyping import Float

from egomono4d.io.annotation import Annotation
from egomono4d.io.failures import ClipFailure, ClipValidationError

__all__ = ["Clip", "ClipFailure", "ClipLimits", "ClipMetadata", "ClipValidationError", "GroundTruth"]

FLOAT16_MAX = 65504.0


@dataclass(frozen=True)
class ClipLimits:
    """Sanity limits on one clip sample (the job spec's `limits` section sets them).

    Sizes are checked from the members' headers BEFORE anything is decoded or allocated:
    max_decoded_bytes bounds T*H*W*3 of the native frames (images or video: duration x size),
    max_npz_bytes the decompressed size of `gt.npz`, max_members_per_shard the tar's member
    count. fps must lie in [min_fps, max_fps]; pixel focal lengths in
    [min_focal_ratio, max_focal_ratio] x max(H, W) of the stored frames. max_clip_memory_bytes bounds
    what the clip's stages hold at once, `clip_memory_bytes(T, H, W)` at the resolution the frames are
    decoded to (the model's), also checked before decoding.
    """

    min_frames: int = 2
    max_frames: int = 4096
    min_side: int = 16
    max_side: int = 4096
    max_member_bytes: int = 512 * 1024 * 1024
    max_decoded_bytes: int = 2 * 1024**3
    max_npz_bytes: int = 1024**3
    max_members_per_shard: int = 1_000_000
    min_fps: float = 0.01
    max_fps: float = 10000.0
    min_focal_ratio: float = 0.05
    max_focal_ratio: float = 100.0
    max_clip_memory_bytes: int = 16 * 1024**3


# What a clip's stages hold per pixel of each frame at the model's resolution, measured: peak RSS of the
# decode + correspond + finish + encode stages on one RGB-D loop clip at 96×128 (issue 19): 0.74 GB at 100
# frames, 1.6 GB at 400 → (1.6 − 0.74) GB / 300 frames / 12,288 pixels ≈ 233 bytes, rounded up. By
# parts: frames 3, flows and their masks 26, the windows' outputs ~27, the refinement's float64 copy of
# them ~53, the stitched depth / confidence / points / masks 22, 2D and 3D tracks (the rest, growing with
# the clip's length while tracks store every frame). Measured before the refinement stopped copying the
# windows to float64 (8a3ac9d) and tracks were held over their spans (6e8187c): an upper bound today, not
# re-measured.
CLIP_BYTES_PER_PIXEL_FRAME = 240


def clip_memory_bytes(num_frames: int, height: int, width: int) -> int:
    """Bytes the stages of a clip of num_frames frames of height × width (model resolution) hold at their
    peak: `CLIP_BYTES_PER_PIXEL_FRAME` per pixel per frame."""
    return int(num_frames) * int(height) * int(width) * CLIP_BYTES_PER_PIXEL_FRAME


@dataclass
class ClipMetadata:
    """Contents of `{key}.json`.

    fps: frames per second of the clip (after any subsampling), > 0.
    source_video: where the frames came from (path or id), free text.
    start_frame: index of the clip's first frame in the source video.
    intrinsics: optional (3, 3) **pixel** intrinsics of the stored frames.
    annotation: the dataset's annotation of the clip (`egomono4d.io.annotation.Annotation`: video id,
        participant, segment frames/times, narration, verb/noun, critical frames), JSON key "annotation".
    extra: every other key of the JSON, kept verbatim.
    """

    fps: float = 30.0
    source_video: str = ""
    start_frame: int = 0
    intrinsics: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    annotation: Annotation | None = None

    def to_json_dict(self) -> dict:
        out = dict(self.extra)
        if self.annotation is not None:
            out["annotation"] = self.annotation.to_json_dict()
        out.update(fps=float(self.fps), source_video=self.source_video, start_frame=int(self.start_frame))
        if self.intrinsics is not None:
            out["intrinsics"] = np.asarray(self.intrinsics, dtype=np.float64).reshape(3, 3).tolist()
        return out

    @staticmethod
    def from_json_dict(data: object, *, member: str = "json", limits: ClipLimits | None = None) -> ClipMetadata:
        if not isinstance(data, dict):
            raise ClipValidationError(f"{member}: expected a JSON object, got {type(data).__name__}")
        data = dict(data)
        try:
            fps = float(data.pop("fps", 30.0))
            start = int(data.pop("start_frame", 0))
        except (TypeError, ValueError) as exc:
            raise ClipValidationError(f"{member}: fps/start_frame must be numbers ({exc})") from exc
        lim = limits or ClipLimits()
        if not np.isfinite(fps) or fps <= 0:
            raise ClipValidationError(f"{member}: fps must be a finite positive number, got {fps}", member=member)
        if not lim.min_fps <= fps <= lim.max_fps:
            raise ClipValidationError(
                f"{member}: fps={fps} outside the sane range [min_fps={lim.min_fps}, max_fps={lim.max_fps}]",
                member=member,
            )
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
                    f"{member}: intrinsics must be a finite 3x3 pixel matrix with fx, fy > 0, got {K.tolist()}",
                    member=member,
                )
        annotation = data.pop("annotation", None)
        if annotation is not None:
            try:
                annotation = Annotation.from_json_dict(annotation, member=f"{member}: annotation")
            except ValueError as exc:
                raise ClipValidationError(str(exc), member=member) from None
        return ClipMetadata(fps=fps, source_video=source, start_frame=start, intrinsics=K, extra=data,
                            annotation=annotation)  # fmt: skip


@dataclass
class GroundTruth:
    """THE ground truth of a clip (any subset): the contents of `{key}.gt.npz`, what evaluation compares the
    outputs with and what training's validation metrics use (at the labels' resolution).

    extrinsics: (T, 4, 4) camera-to-world, metres. depth: (T, H, W) float32 z-depth, metres (0 / NaN = none).
    intrinsics: (3, 3) or (T, 3, 3) **pixel** K of the H×W frames — always pixels; `intrinsics_normalized`
    is the normalized view. Only these three fields (the `gt.npz` members are `vars(self)`).
    """

    extrinsics: Float[np.ndarray, "frame 4 4"] | None = None
    depth: Float[np.ndarray, "frame height width"] | None = None
    intrinsics: Float[np.ndarray, "*frame 3 3"] | None = None

    def intrinsics_normalized(self, height: int, width: int) -> np.ndarray | None:
        """The normalized view of `intrinsics` (fx/W, fy/H, cx/W, cy/H) for H×W frames, float64; None
        without intrinsics (`egomono4d.geometry.normalize_intrinsics`)."""
        if self.intrinsics is None:
            return None
        from egomono4d.geometry import normalize_intrinsics

        return normalize_intrinsics(np.asarray(self.intrinsics, np.float64), height, width)

    def validate(self, key: str, t: int, h: int, w: int) -> GroundTruth:
        """`self` when every field present fits T frames of H×W; ValueError naming the clip and field else."""
        for name, shapes in (("depth", [(t, h, w)]), ("extrinsics", [(t, 4, 4)]), ("intrinsics", [(t, 3, 3), (3, 3)])):
            value = getattr(self, name)
            if value is not None and tuple(np.shape(value)) not in shapes:
                raise ValueError(f"{key}: ground-truth {name} has shape {tuple(np.shape(value))}, the frames need "
                                 f"{shapes[0]}")  # fmt: skip
        return self

    def frames(self, indices) -> GroundTruth:
        """The ground truth of the frames `indices` (a sub-clip); a (3, 3) K serves every frame."""
        idx = np.asarray(indices, dtype=np.int64)
        pick = lambda a, per_frame=True: None if a is None else (np.asarray(a)[idx] if per_frame else a)
        K = self.intrinsics
        return GroundTruth(pick(self.extrinsics), pick(self.depth), pick(K, K is not None and np.ndim(K) == 3))


@dataclass
class Clip:
    """One validated clip.

    key: the sample's unique `__key__`.
    frames: (T, H, W, 3) uint8 RGB.
    metadata: `ClipMetadata` (pixel intrinsics optional).
    depth: optional (T, H, W) float32 z-depth in metres (RGB-D input).
    ground_truth: optional `GroundTruth` for evaluation.
    dynamic: optional (T, H, W) bool externally supplied hand-object masks (True = dynamic).
    intrinsics: (3, 3) pixel intrinsics of `frames` (None when the JSON has none). Equal to
        `metadata.intrinsics` unless the clip was decoded with `resize=` (then frames, depth, dynamic
        and intrinsics are at the model resolution and `metadata.intrinsics` stays the JSON's).
    native_hw: (H, W) of the stored frames before any resize.
    Depth values: 0 or NaN = no depth at that pixel; valid depths are finite and > 0.
    """

    key: str
    frames: np.ndarray
    metadata: ClipMetadata
    depth: np.ndarray | None = None
    ground_truth: GroundTruth | None = None
    dynamic: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    native_hw: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.intrinsics is None and self.metadata.intrinsics is not None and self.native_hw is None:
            self.intrinsics = np.asarray(self.metadata.intrinsics, dtype=np.float64)
        if self.native_hw is None and np.ndim(self.frames) == 4:
            self.native_hw = (int(self.frames.shape[1]), int(self.frames.shape[2]))

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def height(self) -> int:
        return int(self.frames.shape[1])

    @property
    def width(self) -> int:
        return int(self.frames.shape[2])

