"""Sub-pixel sampling of images and flow fields at continuous pixel coordinates.

Coordinates follow `docs/conventions.md`: pixel (i, j) covers [i, i+1) × [j, j+1) and its
centre is (i + 0.5, j + 0.5); xy order. OpenCV's `remap` puts centres at integers, so every
call here converts with `- 0.5`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from egomono4d.geometry import pixel_grid


@dataclass(frozen=True)
class BilinearTaps:
    """The four neighbours (and weights) of N continuous pixel positions.

    x0, x1: (N,) int column indices; y0, y1: (N,) int row indices (clamped into the image);
    wx, wy: (N,) float weights of the x1 / y1 neighbours; inside: (N,) bool, the position lies in
    the image span [0, W) × [0, H) and is finite.
    """

    x0: np.ndarray
    x1: np.ndarray
    y0: np.ndarray
    y1: np.ndarray
    wx: np.ndarray
    wy: np.ndarray
    inside: np.ndarray

    def gather(self, image: np.ndarray) -> np.ndarray:
        """Bilinear interpolation of `image` (H, W) or (H, W, C) -> (N,) or (N, C)."""
        return _blend(*self._neighbours(image), self.wx, self.wy)

    def corners(self, image: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
        """The four neighbours' values in order 00, 10, 01, 11 (x, y): of an (H, W[, C]) image, or with
        `frames` (N,) int of a (T, H, W[, C]) stack, each position read from its own frame -> (N, 4[, C])."""
        return np.stack(self._neighbours(image, frames), axis=1)

    def _neighbours(self, image: np.ndarray, frames: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """The four neighbours' values (00, 10, 01, 11), each (N[, C]), of an (H, W[, C]) image or, with `frames`,
        of a (T, H, W[, C]) stack (`corners`)."""
        lead = 2 if frames is None else 3
        if (isinstance(image, np.ndarray) and image.flags.c_contiguous and image.ndim >= lead
                and (frames is None or np.size(frames) == 0 or np.min(frames) >= 0)):
            # rows of the flattened image by np.take: the same values, ~3x faster than 2D fancy indexing
            h, w = image.shape[lead - 2], image.shape[lead - 1]
            flat = image.reshape(-1, *image.shape[lead:])
            base = 0 if frames is None else np.asarray(frames, np.int64) * (h * w)
            r0, r1 = base + self.y0 * w, base + self.y1 * w
            return tuple(flat.take(r + x, 0) for r, x in ((r0, self.x0), (r0, self.x1), (r1, self.x0), (r1, self.x1)))
        lead_index = () if frames is None else (frames,)
        pairs = ((self.y0, self.x0), (self.y0, self.x1), (self.y1, self.x0), (self.y1, self.x1))
        return tuple(image[(*lead_index, y, x)] for y, x in pairs)

    def interpolate(self, corners: np.ndarray, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Bilinear interpolation from values already read by `corners` ((M, 4[, C]) of the positions `rows`):
        `gather`'s arithmetic, without reading the image again -> (M[, C])."""
        return _blend(corners[:, 0], corners[:, 1], corners[:, 2], corners[:, 3], self.wx[rows], self.wy[rows])

    def nearest_corner(self) -> np.ndarray:
        """(N,) int: which of the four `corners` (order 00, 10, 01, 11) is the nearest pixel, the one whose
        centre is closest."""
        return (self.wx >= 0.5).astype(np.int64) + 2 * (self.wy >= 0.5)


def _blend(c00, c10, c01, c11, wx: np.ndarray, wy: np.ndarray) -> np.ndarray:
    """The bilinear blend of four neighbours (N[, C]) with the x1 / y1 weights `wx`, `wy` (N,)."""
    if c00.ndim == 2:
        wx, wy = wx[:, None], wy[:, None]
    top = c00 * (1 - wx) + c10 * wx
    bottom = c01 * (1 - wx) + c11 * wx
    return top * (1 - wy) + bottom * wy


def bilinear_taps(points: np.ndarray, height: int, width: int) -> BilinearTaps:
    """Neighbours of `points` (N, 2) xy continuous pixel coordinates in an H×W image (edge-clamped)."""
    points = np.asarray(points, dtype=np.float64)
    finite = np.isfinite(points).all(axis=-1)
    safe = np.where(finite[:, None], points, 0.0)
    u = safe[:, 0] - 0.5
    v = safe[:, 1] - 0.5
    inside = finite & (safe[:, 0] >= 0) & (safe[:, 0] < width) & (safe[:, 1] >= 0) & (safe[:, 1] < height)
    u = np.clip(u, 0.0, width - 1.0)
    v = np.clip(v, 0.0, height - 1.0)
    x0 = np.floor(u).astype(np.int64)
    y0 = np.floor(v).astype(np.int64)
    x1 = np.minimum(x0 + 1, width - 1)
    y1 = np.minimum(y0 + 1, height - 1)
    return BilinearTaps(x0, x1, y0, y1, u - x0, v - y0, inside)


def bilinear_sample(image: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample `image` (H, W) or (H, W, C) at `points` (N, 2) pixels -> (values (N[, C]), inside (N,))."""
    taps = bilinear_taps(points, image.shape[0], image.shape[1])
    return taps.gather(image), taps.inside


def pixel_centres(height: int, width: int) -> np.ndarray:
    """(H, W, 2) float32 xy coordinates of the pixel centres, (i + 0.5, j + 0.5) — numpy view of
    `egomono4d.geometry.pixel_grid`."""
    return pixel_grid(height, width, normalized=False, dtype=torch.float32).numpy()


def warp_by_flow(image: np.ndarray, flow: np.ndarray, *, border: str = "zeros") -> tuple[np.ndarray, np.ndarray]:
    """Sample `image` (H, W[, C]) at every pixel centre displaced by `flow` (H, W, 2) pixels.

    Returns (warped (H, W[, C]) float32, inside (H, W) bool: the displaced centre lies in the image).
    `border`: "zeros" (the reference's grid_sample padding) or "replicate".
    """
    h, w = flow.shape[:2]
    gx = np.arange(w, dtype=np.float32)[None, :]
    gy = np.arange(h, dtype=np.float32)[:, None]
    map_x = (flow[..., 0] + gx).astype(np.float32, copy=False)
    map_y = (flow[..., 1] + gy).astype(np.float32, copy=False)
    mode = cv2.BORDER_CONSTANT if border == "zeros" else cv2.BORDER_REPLICATE
    source = np.asarray(image, np.float32)  # no copy when the caller has float32 already
    warped = cv2.remap(source, map_x, map_y, cv2.INTER_LINEAR, borderMode=mode, borderValue=0)
    inside = (map_x >= -0.5) & (map_x < w - 0.5) & (map_y >= -0.5) & (map_y < h - 0.5)
    return warped, inside
