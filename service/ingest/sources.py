"""Finding the sequences of an input tree and reading their frames.

A *sequence* is one ordered run of frames: a folder of images (sorted by the numbers in
their names, e.g. Epic-Kitchens `rgb_frames/P01/P01_01/frame_0000000001.jpg`; those numbers are
the frames' source numbers, used in clip keys and `start_frame`) or one video file
(mp4/mkv/webm/avi/mov, probed with OpenCV, decoded frame-accurately with PyAV where installed;
frame numbers are positions). Any folder tree works: every folder
holding images is a sequence, named by its path relative to the input root.

Optional per-sequence extras:
- depth: a folder mirroring the image tree, one file per frame with the same stem, as
  `.npy` (float metres) or 16-bit `.png` (`depth_units_per_metre`, default 1000 = mm);
- intrinsics: `intrinsics.json` in the sequence folder (or next to the video as
  `<video stem>.intrinsics.json`), or one file for all sequences; a JSON 3×3 pixel matrix
  or `{"fx", "fy", "cx", "cy"}` (pixel centres at i + 0.5) for the **native** frames.
"""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
VIDEO_SUFFIXES = (".mp4", ".mkv", ".webm", ".avi", ".mov")
_NUMBER = re.compile(r"(\d+)")


class UnreadableInput(ValueError):
    """A file could not be read; the message names the file."""


@dataclass
class Sequence:
    """One ordered run of frames.

    name: its path relative to the input root (`P01/P01_01`, `videos/clip3`), stable across runs.
    frames: image paths in temporal order (image sequences) — empty for a video.
    video: the video path (video sequences) — None for images.
    num_frames: frames in the source; fps: of the source.
    depth: per-frame depth paths aligned with `frames` (None entries where missing), or None.
    intrinsics: (3, 3) pixel K of the native frames, or None.
    numbers: the source frame number of each of `frames`, read from the file names
        (`frame_0000015420.jpg` → 15420, see `frame_numbers`), or None: a video, or names that do
        not number the frames — then a frame's number is its position.
    """

    name: str
    num_frames: int
    fps: float
    frames: list[Path] = field(default_factory=list)
    video: Path | None = None
    depth: list[Path | None] | None = None
    intrinsics: np.ndarray | None = None
    numbers: list[int] | None = None

    def frame_number(self, position: int) -> int:
        """Source frame number of the frame at `position` (0-based place in the sequence)."""
        return self.numbers[position] if self.numbers is not None else position


def frame_numbers(images: list[Path]) -> list[int] | None:
    """The frame numbers in the file names, in the given (temporal) order, or None when they do not number
    the frames. A name's number is the last run of digits in its stem (`frame_0000015420.jpg` → 15420,
    `P01_01_000042.png` → 42); they must be strictly increasing along the sequence (every file numbered,
    no repeats), otherwise positions are the frame numbers."""
    numbers = []
    for image in images:
        digits = _NUMBER.findall(image.stem)
        if not digits:
            return None
        numbers.append(int(digits[-1]))
    if any(b <= a for a, b in itertools.pairwise(numbers)):
        return None
    return numbers


def natural_key(path: Path) -> tuple:
    """Sort key that orders `frame_2.jpg` before `frame_10.jpg`."""
    return tuple(int(p) if p.isdigit() else p for p in _NUMBER.split(path.name))


def load_intrinsics(path: str | Path) -> np.ndarray:
    """A JSON 3×3 matrix or {fx, fy, cx, cy} → (3, 3) pixel K (ValueError names the file)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"intrinsics file {path}: cannot read JSON ({error})") from None
    if isinstance(data, dict) and "intrinsics" in data:
        data = data["intrinsics"]
    if isinstance(data, dict):
        try:
            K = np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]], dtype=np.float64)
        except KeyError as error:
            raise ValueError(f"intrinsics file {path}: missing {error} (need fx, fy, cx, cy)") from None
    else:
        K = np.asarray(data, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsics file {path}: need a 3x3 pixel matrix with fx, fy > 0, got {K.tolist()}")
    return K


def discover(
    inputs: list[str | Path],
    *,
    fps: float = 30.0,
    depth_root: str | Path | None = None,
    intrinsics: np.ndarray | None = None,
) -> tuple[list[Sequence], list[str]]:
    """Every sequence under `inputs` (folders or files), sorted by name, and problems found.

    Problems (unreadable videos, missing paths) are returned as messages naming the path;
    they never stop the others.
    """
    sequences: list[Sequence] = []
    problems: list[str] = []
    for raw in inputs:
        root = Path(raw)
        if not root.exists():
            problems.append(f"{root}: no such file or folder")
            continue
        if root.is_file():
            candidates = [(root, root.parent)]
        else:
            candidates = [(p, root) for p in sorted(root.rglob("*")) if p.suffix.lower() in VIDEO_SUFFIXES]
            folders = sorted({p.parent for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES})
            for folder in folders:
                images = sorted(
                    (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()), key=natural_key
                )
                rel = folder.relative_to(root)
                name = str(rel) if str(rel) != "." else root.name
                seq = Sequence(name=name, num_frames=len(images), fps=fps, frames=images, numbers=frame_numbers(images))
                seq.intrinsics = _sequence_intrinsics(folder / "intrinsics.json", intrinsics, problems)
                if depth_root is not None:
                    seq.depth = _depth_files(Path(depth_root) / rel, images)
                sequences.append(seq)
        for video, base in candidates:
            if video.suffix.lower() not in VIDEO_SUFFIXES:
                problems.append(f"{video}: not a video ({', '.join(VIDEO_SUFFIXES)}) or image folder")
                continue
            try:
                count, video_fps = probe_video(video)
            except UnreadableInput as error:
                problems.append(str(error))
                continue
            rel = video.relative_to(base).with_suffix("")
            seq = Sequence(name=str(rel), num_frames=count, fps=video_fps, video=video)
            seq.intrinsics = _sequence_intrinsics(video.with_suffix(".intrinsics.json"), intrinsics, problems)
            sequences.append(seq)
    sequences.sort(key=lambda s: s.name)
    names = [s.name for s in sequences]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"two inputs give sequences of the same name: {', '.join(duplicates)} (pass distinct roots)")
    return sequences, problems


def probe_video(path: Path) -> tuple[int, float]:
    """(frame count, fps) of a video; UnreadableInput when OpenCV cannot decode it."""
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise UnreadableInput(f"{path}: OpenCV cannot open this video")
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(capture.get(cv2.CAP_PROP_FPS)) or 30.0
        ok, _ = capture.read()
        if not ok:
            raise UnreadableInput(f"{path}: no decodable frame")
        if count <= 0:  # some containers do not store a count: decode to count
            count = 1
            while capture.grab():
                count += 1
        return count, fps
    finally:
        capture.release()


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; UnreadableInput naming the file when it cannot be decoded."""
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None and data.size else None
    if image is None:
        raise UnreadableInput(f"{path}: not a decodable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path: Path, units_per_metre: float = 1000.0) -> np.ndarray:
    """(H, W) float32 metres from `.npy` (metres) or a 16-bit `.png` (`units_per_metre`)."""
    if path.suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise UnreadableInput(f"{path}: not a readable .npy ({error})") from None
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise UnreadableInput(f"{path}: not a single-channel depth image")
        depth = raw.astype(np.float32) / np.float32(units_per_metre)
    if depth.ndim != 2:
        raise UnreadableInput(f"{path}: depth must be (H, W), got shape {depth.shape}")
    return depth.astype(np.float32)


def read_video_frames(path: Path, indices: list[int]) -> dict[int, np.ndarray]:
    """Frames `indices` (sorted source indices) of a video as {index: (H, W, 3) uint8 RGB}.

    With PyAV (the `video` extra): frame-accurate, from the keyframe before the first index, frames named
    by timestamp (`egomono4d.datasets.video.read_video_segment`). Without it, OpenCV: seeks once to the
    first index when the seek is exact, else decodes from the start. Frames past the real end are absent.
    """
    try:
        from egomono4d.datasets.video import VideoReadError, read_video_segment

        return read_video_segment(path, indices)
    except ImportError:
        pass
    except VideoReadError as error:
        raise UnreadableInput(str(error)) from None
    out: dict[int, np.ndarray] = {}
    if not indices:
        return out
    wanted = set(indices)
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise UnreadableInput(f"{path}: OpenCV cannot open this video")
        position = 0
        if indices[0] > 0:
            capture.set(cv2.CAP_PROP_POS_FRAMES, indices[0])
            position = int(capture.get(cv2.CAP_PROP_POS_FRAMES))
            if position != indices[0]:  # inexact seek: start over and decode forward
                capture.release()
                capture = cv2.VideoCapture(str(path))
                position = 0
        last = indices[-1]
        while position <= last:
            if position in wanted:
                ok, frame = capture.read()
                if not ok:
                    break
                out[position] = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            elif not capture.grab():
                break
            position += 1
    finally:
        capture.release()
    return out


def _sequence_intrinsics(path: Path, default: np.ndarray | None, problems: list[str]) -> np.ndarray | None:
    if path.is_file():
        try:
            return load_intrinsics(path)
        except ValueError as error:
            problems.append(str(error))
    return default


def _depth_files(folder: Path, images: list[Path]) -> list[Path | None]:
    found = []
    for image in images:
        match = next((folder / f"{image.stem}{s}" for s in (".npy", ".png") if (folder / f"{image.stem}{s}").is_file()), None)
        found.append(match)
    return found
