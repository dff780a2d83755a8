"""`SourceVideo`: one source video of a dataset as it lies on disk, and reading frames of it.

Three layouts: a video file (`kind="video"`, read with PyAV, frame-accurate, see `video.py`),
a folder of numbered frames (`kind="frames"`: EPIC `rgb_frames/P01_01/frame_0000000001.jpg`,
HOI4D `align_rgb/00000.jpg`) or a tar of those frames (`kind="tar"`, EPIC's one tar per video).
Frames are addressed by **position** (0-based index in the video); the file of position p is
`pattern % (p + first_number)`.
"""

from __future__ import annotations

import tarfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from egomono4d.datasets.video import VideoReadError, probe_video, read_video_segment

__all__ = ["SourceVideo", "read_source_frames"]


@dataclass(frozen=True)
class SourceVideo:
    """One source video.

    video_id: the dataset's id (`P01_01`, an Ego4D video_uid, an HOI4D sequence path).
    kind / path: a video file, a frame folder or a tar of frames.
    num_frames, fps: of the source (fps measured from the file; for frames, the dataset's).
    nominal_fps: the frame rate the dataset documents for it (None: no nominal), to spot videos
        whose real fps differs.
    pattern / first_number: frame file names (`frame_%010d.jpg`, first 1) for frames and tars.
    depth: HOI4D-style depth folder (`pattern_depth % number`, 16-bit PNG in `depth_units_per_metre`).
    intrinsics: (3, 3) pixel K of the native frames, or None.
    error: why the video cannot be read ("" when it can): the plan drops its segments, named.
    """

    video_id: str
    kind: Literal["video", "frames", "tar"]
    path: str
    num_frames: int
    fps: float
    nominal_fps: float | None = None
    pattern: str = "frame_%010d.jpg"
    first_number: int = 1
    depth: str = ""
    depth_pattern: str = "%05d.png"
    depth_units_per_metre: float = 1000.0
    intrinsics: tuple[tuple[float, ...], ...] | None = None
    error: str = ""

    @staticmethod
    def from_video_file(video_id: str, path: Path, nominal_fps: float | None = None) -> SourceVideo:
        """Probe `path` (a missing or unreadable file gives a SourceVideo with `error` set)."""
        try:
            probe = probe_video(path)
        except (VideoReadError, ImportError) as error:
            return SourceVideo(video_id, "video", str(path), 0, nominal_fps or 0.0, nominal_fps, error=str(error))
        return SourceVideo(video_id, "video", str(path), probe.num_frames, probe.fps, nominal_fps)

    @staticmethod
    def missing(video_id: str, looked_at: list[Path], nominal_fps: float | None = None) -> SourceVideo:
        where = ", ".join(str(p) for p in looked_at)
        return SourceVideo(video_id, "video", "", 0, nominal_fps or 0.0, nominal_fps,
                           error=f"video {video_id}: not found (looked for {where})")  # fmt: skip

    def frame_name(self, position: int) -> str:
        return self.pattern % (position + self.first_number)

    def intrinsics_array(self) -> np.ndarray | None:
        return None if self.intrinsics is None else np.asarray(self.intrinsics, dtype=np.float64)


def read_source_frames(source: SourceVideo, positions: list[int]) -> tuple[dict[int, np.ndarray], list[str]]:
    """({position: (H, W, 3) uint8 RGB}, problems): frames that cannot be read are absent and named."""
    problems: list[str] = []
    if source.error:
        return {}, [source.error]
    if source.kind == "video":
        try:
            frames = read_video_segment(source.path, positions)
        except VideoReadError as error:
            return {}, [str(error)]
        missing = [p for p in positions if p not in frames]
        if missing:
            problems.append(f"{source.path}: frames {missing[0]}..{missing[-1]} ({len(missing)}) not decodable "
                            f"(video has {source.num_frames} by its header)")  # fmt: skip
        return frames, problems
    out: dict[int, np.ndarray] = {}
    if source.kind == "frames":
        for p in positions:
            path = Path(source.path) / source.frame_name(p)
            image = _decode(path.read_bytes() if path.is_file() else b"")
            if image is None:
                problems.append(f"{path}: missing or not a decodable image")
            else:
                out[p] = image
        return out, problems
    try:
        with tarfile.open(source.path) as tar:
            names = {Path(m.name).name: m for m in tar.getmembers() if m.isfile()}
            for p in positions:
                member = names.get(source.frame_name(p))
                data = tar.extractfile(member).read() if member is not None else b""
                image = _decode(data)
                if image is None:
                    problems.append(f"{source.path}:{source.frame_name(p)}: missing or not a decodable image")
                else:
                    out[p] = image
    except (OSError, tarfile.TarError) as error:
        return {}, [f"{source.path}: cannot read the frame tar ({error})"]
    return out, problems


def read_source_depth(source: SourceVideo, position: int) -> np.ndarray | None:
    """(H, W) float32 metres of the frame at `position` from the depth folder, or None when missing/unreadable."""
    path = Path(source.depth) / (source.depth_pattern % (position + source.first_number))
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if raw is None or raw.ndim != 2:
        return None
    return (raw.astype(np.float32) / np.float32(source.depth_units_per_metre)).astype(np.float32)


def _decode(data: bytes) -> np.ndarray | None:
    if not data:
        return None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
