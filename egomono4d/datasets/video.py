"""Frame-accurate reads of a segment of a long video with PyAV (FFmpeg).

An EPIC-KITCHENS video runs to an hour at 50-60 fps and an action may start at frame 150,000:
`read_video_segment` seeks to the keyframe at or before the first wanted frame (container seek,
backward) and decodes forward, naming each decoded frame by its presentation time
(`round((pts - stream start) * time_base * fps)`), never by counting from the seek point or by
OpenCV's approximate `CAP_PROP_POS_FRAMES`. Only the segment (plus at most one GOP before it)
is decoded.

PyAV ships its own FFmpeg; it is the `video` extra (`pip install 'egomono4d[video]'`).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

__all__ = ["VideoProbe", "VideoReadError", "probe_video", "read_video_segment", "require_av"]


class VideoReadError(ValueError):
    """A video could not be opened or decoded; the message names the file."""


def require_av():
    """The `av` module, or an ImportError naming the extra that installs it."""
    try:
        import av
    except ImportError:
        raise ImportError(
            "reading dataset videos needs PyAV: pip install 'egomono4d[video]' (or `pip install av`)"
        ) from None
    return av


@dataclass(frozen=True)
class VideoProbe:
    """num_frames: frames in the video (from the stream header, else duration x fps);
    fps: the stream's average frame rate; width, height: pixels."""

    num_frames: int
    fps: float
    width: int
    height: int


def probe_video(path: str | Path) -> VideoProbe:
    """Frame count, fps and size of a video from its headers (VideoReadError naming the file)."""
    av = require_av()
    path = Path(path)
    if not path.is_file():
        raise VideoReadError(f"{path}: no such video file")
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoReadError(f"{path}: no video stream")
            stream = container.streams.video[0]
            rate = stream.average_rate or stream.guessed_rate
            if not rate:
                raise VideoReadError(f"{path}: the video stream has no frame rate")
            fps = float(rate)
            count = int(stream.frames or 0)
            if count <= 0:
                if stream.duration is not None and stream.time_base is not None:
                    count = round(float(stream.duration * stream.time_base) * fps)
                elif container.duration is not None:
                    count = round(container.duration / 1e6 * fps)
            if count <= 0:
                raise VideoReadError(f"{path}: cannot tell the number of frames from the headers")
            return VideoProbe(count, fps, int(stream.codec_context.width), int(stream.codec_context.height))
    except VideoReadError:
        raise
    except Exception as error:  # av.error.* and container parse errors
        raise VideoReadError(f"{path}: cannot open this video ({type(error).__name__}: {error})") from None


def read_video_segment(path: str | Path, positions: list[int]) -> dict[int, np.ndarray]:
    """Frames at `positions` (0-based frame indices of the video, any order) as {index: (H, W, 3) uint8 RGB}.

    Seeks to the keyframe at or before min(positions) and decodes up to max(positions); a frame's
    index comes from its timestamp. Positions past the video's real end are absent from the result.
    """
    av = require_av()
    path = Path(path)
    wanted = sorted(set(int(p) for p in positions))
    out: dict[int, np.ndarray] = {}
    if not wanted:
        return out
    if wanted[0] < 0:
        raise ValueError(f"{path}: frame positions must be >= 0, got {wanted[0]}")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            rate = Fraction(stream.average_rate or stream.guessed_rate)
            base = stream.time_base
            start = stream.start_time or 0

            def index_of(pts: int) -> int:
                return round((pts - start) * base * rate)

            first, last = wanted[0], wanted[-1]
            if first > 0:
                # half a frame early, so rounding never puts the target just past the seek point
                target = start + int((Fraction(first) - Fraction(1, 2)) / rate / base)
                container.seek(max(start, target), stream=stream, backward=True, any_frame=False)
            want = set(wanted)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                index = index_of(frame.pts)
                if index > last:
                    break
                if index in want:
                    out[index] = frame.to_ndarray(format="rgb24")
                    if len(out) == len(want):
                        break
            if first > 0 and out and min(out) > first and first not in out:
                # the seek landed after the first wanted frame (a container without a usable index): start over
                return _read_from_start(av, path, want, last)
    except VideoReadError:
        raise
    except Exception as error:
        raise VideoReadError(f"{path}: cannot decode ({type(error).__name__}: {error})") from None
    return out


def _read_from_start(av, path: Path, want: set[int], last: int) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        rate = Fraction(stream.average_rate or stream.guessed_rate)
        start = stream.start_time or 0
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            index = round((frame.pts - start) * stream.time_base * rate)
            if index > last:
                break
            if index in want:
                out[index] = frame.to_ndarray(format="rgb24")
    return out
