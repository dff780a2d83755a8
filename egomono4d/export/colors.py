"""The colours an export gives a reconstructed clip's points (PLY, General Flow)."""

from __future__ import annotations

import cv2
import numpy as np

from egomono4d.io.clip_result import ClipResult


def clip_colors(clip: ClipResult) -> np.ndarray:
    """(T, H, W, 3) uint8 colours: the frames, else a depth colour map (TURBO, 2nd-98th percentile of valid depth)."""
    if clip.frames is not None:
        return clip.frames
    valid = clip.valid_mask()
    lo, hi = (np.percentile(clip.depths[valid], (2, 98)) if valid.any() else (0.0, 1.0))
    scaled = np.clip((clip.depths - lo) / max(hi - lo, 1e-9), 0, 1)
    gray = (scaled * 255).astype(np.uint8).reshape(-1, clip.width)
    return cv2.applyColorMap(gray, cv2.COLORMAP_TURBO)[..., ::-1].reshape((*clip.depths.shape, 3))
