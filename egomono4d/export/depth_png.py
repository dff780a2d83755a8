"""16-bit depth PNGs in millimetres (0 = no depth), the format of most RGB-D datasets.

A value v stores depth v / `units_per_metre` metres (default 1000: millimetres); depths
beyond 65.535 m (at the default) or not finite / not positive are written as 0.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

MAX_UINT16 = 65535


def depth_to_uint16(depth: np.ndarray, units_per_metre: float = 1000.0) -> np.ndarray:
    """(H, W) depth in metres → (H, W) uint16, rounded to the nearest unit; invalid or too far → 0."""
    depth = np.asarray(depth, dtype=np.float64)
    scaled = np.round(depth * units_per_metre)
    invalid = ~np.isfinite(scaled) | (scaled <= 0) | (scaled > MAX_UINT16)
    return np.where(invalid, 0, scaled).astype(np.uint16)


def write_depth_png(path: str | Path, depth: np.ndarray, units_per_metre: float = 1000.0) -> Path:
    """Write one (H, W) depth map (metres) as a 16-bit PNG."""
    if np.asarray(depth).ndim != 2:
        raise ValueError(f"write_depth_png: depth must be (H, W), got shape {np.asarray(depth).shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), depth_to_uint16(depth, units_per_metre)):
        raise OSError(f"could not write {path}")
    return path


def read_depth_png(path: str | Path, units_per_metre: float = 1000.0) -> np.ndarray:
    """Read a 16-bit depth PNG → (H, W) float32 metres (0 where no depth)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: not a readable PNG")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel 16-bit PNG, got {image.dtype} with shape {image.shape}")
    return (image.astype(np.float32) / np.float32(units_per_metre)).astype(np.float32)
