"""Loading one output clip (the stored `egomono4d.io.ClipResult`), optionally with its RGB frames from the input shards.

The outputs hold geometry, not colours; `frames_from` (input shard URLs) adds the frames,
brought to the output resolution (scale to cover, centre crop — the service's `crop` resize;
unchanged when the sizes already match).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from egomono4d.io.clip_result import ClipResult


def with_frames(result: ClipResult, frames: np.ndarray | None) -> ClipResult:
    """The same stored clip with its (T, H, W, 3) uint8 RGB frames attached (shape-checked; None leaves it)."""
    return result if frames is None else dataclasses.replace(result, frames=frames)


def fit_frames(frames: np.ndarray, height: int, width: int) -> np.ndarray:
    """(T, h, w, 3) uint8 → (T, height, width, 3): scale to cover, centre crop (the service's `crop` resize,
    `egomono4d.io.preprocess.Preprocessing.to_resolution`)."""
    from egomono4d.io.preprocess import Preprocessing

    if frames.shape[1:3] == (height, width):
        return frames
    pre = Preprocessing.to_resolution(frames.shape[1:3], (height, width), "crop")
    return np.ascontiguousarray(np.stack([pre.image(f) for f in frames]))


def find_input_frames(shard_urls: Iterable[str], key: str) -> np.ndarray | None:
    """The (T, H, W, 3) uint8 frames of clip `key` from the first input shard that holds it, else None."""
    from egomono4d.io import read_shard

    for url in shard_urls:
        for item in read_shard(url):
            if item.key == key and hasattr(item, "frames"):
                return item.frames
    return None


def load_clip(output_url: str, key: str | None = None, frames_from: list[str] | None = None) -> ClipResult:
    """Clip `key` (the first committed clip when None) of an output root, with frames if `frames_from` has them."""
    from egomono4d.io import open_output

    reader = open_output(output_url)
    keys = reader.keys()
    if not keys:
        raise KeyError(f"{output_url}: the output has no committed clips")
    if key is None:
        key = keys[0]
    if key not in keys:
        shown = ", ".join(keys[:10]) + (" ..." if len(keys) > 10 else "")
        raise KeyError(f"{output_url}: no committed clip {key!r}; clips are: {shown}")
    result = reader.clip(key)
    frames = find_input_frames(frames_from, key) if frames_from else None
    if frames is not None:
        frames = fit_frames(frames, result.depths.shape[1], result.depths.shape[2])
    return with_frames(result, frames)
