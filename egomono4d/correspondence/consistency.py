"""Forward-backward consistency and the reference's photometric flow mask."""

from __future__ import annotations

import cv2
import numpy as np

from .sampling import warp_by_flow


def _squared_norm(vectors: np.ndarray) -> np.ndarray:
    """|v|² of (..., 2) vectors (slices, not a reduction over the short last axis: ~10× faster)."""
    return vectors[..., 0] * vectors[..., 0] + vectors[..., 1] * vectors[..., 1]


def forward_backward_valid(
    flow: np.ndarray, reverse: np.ndarray, *, alpha: float = 0.01, beta: float = 0.5
) -> np.ndarray:
    """Consistency of `flow` (H, W, 2) pixels a -> b with `reverse` (H, W, 2) pixels b -> a.

    A pixel p of frame a is valid when p + flow(p) lands inside frame b and
    |flow(p) + reverse(p + flow(p))|² < alpha (|flow(p)|² + |reverse(p + flow(p))|²) + beta
    (Sundaram et al. 2010; beta in px²). Returns (H, W) bool on frame a's pixels.
    """
    reverse_at_target, inside = warp_by_flow(reverse, flow, border="replicate")
    error = _squared_norm(flow + reverse_at_target)
    bound = alpha * (_squared_norm(flow) + _squared_norm(reverse_at_target)) + beta
    return inside & (error < bound)


def photometric_mask(source: np.ndarray, target: np.ndarray, flow: np.ndarray, *, power: float = 8.0) -> np.ndarray:
    """The reference's flow mask on `source`'s pixels: (1 - max_c |source - target(p + flow)|)^power.

    source, target: (H, W, 3) RGB, uint8 or the same values as float32 (a clip converted once; compared in
    [0, 1]); flow (H, W, 2) pixels source -> target. Samples outside `target` read zero (the reference's
    grid_sample zero padding). -> (H, W) float32.
    """
    warped, _ = warp_by_flow(target, flow, border="zeros")
    delta = cv2.absdiff(np.asarray(source, np.float32), warped)
    largest = np.maximum(np.maximum(delta[..., 0], delta[..., 1]), delta[..., 2]) * np.float32(1 / 255)
    return np.power(np.clip(1.0 - largest, 0.0, 1.0), np.float32(power)).astype(np.float32)
