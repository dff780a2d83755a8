"""The reference preprocessing: resize to 300×400 (INTER_AREA), centre-crop to 288×384.

Intrinsics follow the image through `egomono4d.geometry.resize_intrinsics` /
`crop_intrinsics` (pixel intrinsics, pixel centres at i + 0.5, docs/conventions.md).
Depth is resized with nearest-neighbour sampling (no mixing of depths across edges).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

REFERENCE_RESIZE_HW = (300, 400)
REFERENCE_CROP_HW = (288, 384)


@dataclass(frozen=True)
class Preprocessing:
    """`reference`: resize to `resize_hw` then centre-crop to `crop_hw`; `native`: keep frames as they are."""

    name: Literal["reference", "native"] = "reference"
    resize_hw: tuple[int, int] = REFERENCE_RESIZE_HW
    crop_hw: tuple[int, int] = REFERENCE_CROP_HW

    def __post_init__(self) -> None:
        if self.name not in ("reference", "native"):
            raise ValueError(f"preprocessing {self.name!r}: expected 'reference' or 'native'")
        if self.crop_hw[0] > self.resize_hw[0] or self.crop_hw[1] > self.resize_hw[1]:
            raise ValueError(f"preprocessing: crop {self.crop_hw} is larger than the resize {self.resize_hw}")

    def crop_offsets(self) -> tuple[int, int]:
        """(top, left) of the centre crop inside the resized image."""
        return (self.resize_hw[0] - self.crop_hw[0]) // 2, (self.resize_hw[1] - self.crop_hw[1]) // 2

    def output_hw(self, native_hw: tuple[int, int]) -> tuple[int, int]:
        return tuple(native_hw) if self.name == "native" else self.crop_hw

    def image(self, frame: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 → (crop_h, crop_w, 3) uint8 (or unchanged for `native`)."""
        if self.name == "native":
            return frame
        h, w = self.resize_hw
        resized = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
        top, left = self.crop_offsets()
        return np.ascontiguousarray(resized[top : top + self.crop_hw[0], left : left + self.crop_hw[1]])

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) float32 metres → (crop_h, crop_w) (nearest-neighbour resize, then the crop)."""
        if self.name == "native":
            return depth.astype(np.float32, copy=False)
        h, w = self.resize_hw
        resized = cv2.resize(depth.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
        top, left = self.crop_offsets()
        return np.ascontiguousarray(resized[top : top + self.crop_hw[0], left : left + self.crop_hw[1]])

    def intrinsics(self, K_pixels: np.ndarray, native_hw: tuple[int, int]) -> np.ndarray:
        """(3, 3) pixel K of the native frames → pixel K of the preprocessed frames."""
        if self.name == "native":
            return np.asarray(K_pixels, dtype=np.float64)
        import torch

        from egomono4d.geometry import crop_intrinsics, resize_intrinsics

        K = torch.as_tensor(np.asarray(K_pixels, dtype=np.float64))
        K = resize_intrinsics(K, tuple(native_hw), self.resize_hw)
        top, left = self.crop_offsets()
        return crop_intrinsics(K, top, left).numpy()
