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


def photometric_masks(frames: np.ndarray, forward: np.ndarray, backward: np.ndarray, power: float = 8.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(forward, backward) (T-1, H, W) float32 `photometric_mask`s of a clip: frames (T, H, W, 3) RGB, pixel
    flows forward / backward (T-1, H, W, 2) (forward[t]: t -> t+1 on frame t's pixels, backward[t]: t+1 -> t
    on frame t+1's). Each frame is converted to float32 once."""
    n = forward.shape[0]
    fwd = np.empty(forward.shape[:3], np.float32)
    bwd = np.empty(forward.shape[:3], np.float32)
    images = [np.asarray(frames[0], np.float32)] if n else []
    for i in range(n):
        images = [images[-1], np.asarray(frames[i + 1], np.float32)]
        fwd[i] = photometric_mask(images[0], images[1], forward[i], power=power)
        bwd[i] = photometric_mask(images[1], images[0], backward[i], power=power)
    return fwd, bwd
