"""Fixture videos whose frames carry their own index, painted as a binary code of 16x16 blocks
(white = 1, most significant bit first), robust to H.264 compression; written with PyAV (libx264, else mpeg4)."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

BLOCK = 16
BITS = 14  # frames 0 .. 16383
COLUMNS = 7  # 2 rows of 7 blocks: 112 x 32 pixels


def paint_number(number: int, background: np.ndarray | None = None) -> np.ndarray:
    """(32, 112, 3) uint8 frame showing `number` (or `background` with the code in its top-left corner)."""
    frame = np.zeros((2 * BLOCK, COLUMNS * BLOCK, 3), np.uint8) if background is None else background.copy()
    for bit in range(BITS):
        row, col = divmod(bit, COLUMNS)
        on = (number >> (BITS - 1 - bit)) & 1
        frame[row * BLOCK : (row + 1) * BLOCK, col * BLOCK : (col + 1) * BLOCK] = 255 if on else 0
    return frame


def read_number(frame: np.ndarray) -> int:
    """The number painted by `paint_number` (block means thresholded at mid-grey)."""
    number = 0
    for bit in range(BITS):
        row, col = divmod(bit, COLUMNS)
        block = frame[row * BLOCK + 3 : (row + 1) * BLOCK - 3, col * BLOCK + 3 : (col + 1) * BLOCK - 3]
        number = (number << 1) | int(block.mean() > 127)
    return number


def write_numbered_video(path: Path, num_frames: int, fps: int, *, gop: int = 25, first: int = 0) -> Path:
    """An H.264 MP4 of `num_frames` frames at `fps`, frame i painted with `first + i`; a keyframe every `gop`."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        try:  # H.264 with B-frames (what cameras write); MPEG-4 part 2 where an FFmpeg build lacks libx264
            stream = container.add_stream("libx264", rate=Fraction(fps))
            stream.options = {"g": str(gop), "keyint_min": str(gop), "sc_threshold": "0", "crf": "28", "bf": "2"}
        except (ValueError, av.error.FFmpegError):
            stream = container.add_stream("mpeg4", rate=Fraction(fps))
            stream.options = {"g": str(gop), "bf": "2", "qscale": "4"}
        stream.width, stream.height = COLUMNS * BLOCK, 2 * BLOCK
        stream.pix_fmt = "yuv420p"
        for i in range(num_frames):
            frame = av.VideoFrame.from_ndarray(paint_number(first + i), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path
