"""Frame preprocessing to the model resolution (library layer; the service and ingestion use it).

`Preprocessing("reference")` is the reference's: resize to 300×400 (INTER_AREA), centre-crop to
288×384. `Preprocessing.to_resolution(native_hw, out_hw, mode)` plans the service's `resize`
modes: `crop` = scale to cover `out_hw` keeping the aspect, then centre-crop; `stretch` = resize to
exactly `out_hw`; `none` = keep (the sizes must already match).

Intrinsics follow the image through `egomono4d.geometry.resize_intrinsics` / `crop_intrinsics`
(pixel intrinsics, pixel centres at i + 0.5, docs/conventions.md). Depth and masks are resized
with nearest-neighbour sampling (no mixing of depths across edges, masks stay binary).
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

    @staticmethod
    def to_resolution(
        native_hw: tuple[int, int], out_hw: tuple[int, int], mode: Literal["crop", "stretch", "none"] = "crop"
    ) -> Preprocessing:
        """The preprocessing that brings (H, W) frames to `out_hw` with resize `mode` (see module doc).

        Raises ValueError when `mode == "none"` and the sizes differ, or for an unknown mode."""
        (h, w), (height, width) = (int(native_hw[0]), int(native_hw[1])), (int(out_hw[0]), int(out_hw[1]))
        if mode == "none":
            if (h, w) != (height, width):
                raise ValueError(f"resize='none' but the frames are {w}x{h} (WxH), not {width}x{height}")
            return Preprocessing(name="native")
        if mode == "stretch":
            return Preprocessing(name="reference", resize_hw=(height, width), crop_hw=(height, width))
        if mode != "crop":
            raise ValueError(f"resize mode {mode!r}: expected 'crop', 'stretch' or 'none'")
        if (h, w) == (height, width):
            return Preprocessing(name="native")
        scale = max(height / h, width / w)
        cover = (max(height, round(h * scale)), max(width, round(w * scale)))
        return Preprocessing(name="reference", resize_hw=cover, crop_hw=(height, width))

    def crop_offsets(self) -> tuple[int, int]:
        """(top, left) of the centre crop inside the resized image."""
        return (self.resize_hw[0] - self.crop_hw[0]) // 2, (self.resize_hw[1] - self.crop_hw[1]) // 2

    def output_hw(self, native_hw: tuple[int, int]) -> tuple[int, int]:
        return tuple(native_hw) if self.name == "native" else self.crop_hw

    def _resize_crop(self, array: np.ndarray, interpolation: int) -> np.ndarray:
        h, w = self.resize_hw
        resized = cv2.resize(array, (w, h), interpolation=interpolation)
        top, left = self.crop_offsets()
        return np.ascontiguousarray(resized[top : top + self.crop_hw[0], left : left + self.crop_hw[1]])

    def image(self, frame: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 → (crop_h, crop_w, 3) uint8 (or unchanged for `native`)."""
        if self.name == "native":
            return frame
        return self._resize_crop(frame, cv2.INTER_AREA)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) float32 metres → (crop_h, crop_w) (nearest-neighbour resize, then the crop)."""
        if self.name == "native":
            return depth.astype(np.float32, copy=False)
        return self._resize_crop(depth.astype(np.float32), cv2.INTER_NEAREST)

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """(H, W) bool → (crop_h, crop_w) bool (nearest-neighbour resize, then the crop)."""
        if self.name == "native":
            return np.asarray(mask, dtype=bool)
        return self._resize_crop(np.asarray(mask, dtype=np.uint8), cv2.INTER_NEAREST).astype(bool)

    def intrinsics(self, K_pixels: np.ndarray, native_hw: tuple[int, int]) -> np.ndarray:
        """(3, 3) or (T, 3, 3) pixel K of the native frames → pixel K of the preprocessed frames."""
        if self.name == "native":
            return np.asarray(K_pixels, dtype=np.float64)
        import torch

        from egomono4d.geometry import crop_intrinsics, resize_intrinsics

        K = torch.as_tensor(np.asarray(K_pixels, dtype=np.float64))
        K = resize_intrinsics(K, tuple(native_hw), self.resize_hw)
        top, left = self.crop_offsets()
        return crop_intrinsics(K, top, left).numpy()
