"""Simulated model windows: ground-truth windows disturbed the way a network's windows disagree.

`simulated_windows(depth, K, c2w, windows, ...)`: for each window (start, stop), the window's ground
truth re-based to its first frame (frame 0 = identity), multiplied by a random scale s_k drawn
uniformly in [1 − scale_jitter, 1 + scale_jitter] (depths and translations), and with pose noise that
accumulates inside the window like chained relative poses: T(f) = T(f−1) · ΔT_gt(f) · δ_f with δ_f a
rotation of N(0, rotation_noise_deg) per axis and a translation of N(0, translation_noise · s_k) metres
per axis. Confidences are 1 (0 on the moving pixels given by `dynamic`, if any).

A network is wrong in more ways than scale and pose; with their knobs above 0 (default 0: exact shape,
K and masks) each window also gets, from its own random stream (the draws above are unchanged):
  * depth shape: depth × (1 + depth_shape_noise · g(x, y)), g a smooth field of two random cosines
    (0.5–1.5 cycles per image), |g| ≤ 1, drawn per window — a bend one scale cannot undo;
  * K: focal lengths × exp(N(0, focal_noise)) per window (principal point kept); the window's surfaces
    are unprojected with that K, as a network's are;
  * masks: the dynamic mask grown or shrunk by up to `mask_noise_px` pixels per window, blurred
    (σ = mask_noise_px / 2) into soft confidences, with low confidence (0.2) on random blobs of static
    pixels (where a smooth field exceeds 1 − mask_noise_px / 10) — a mask network's mistakes, never the
    exact mask.
Used by `egomono4d bench consistency` (simulated model mode) and the refinement tests.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from egomono4d.geometry import make_transform, normalize_intrinsics, unproject
from egomono4d.model.output import WindowOutput

__all__ = ["random_rotation", "shape_field", "simulated_windows"]


def shape_field(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(H, W) smooth field in [-1, 1]: the normalised sum of two cosines of 0.5–1.5 cycles per image."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    field = np.zeros((height, width))
    for _ in range(2):
        angle = rng.uniform(0, 2 * np.pi)
        cycles = rng.uniform(0.5, 1.5)
        u = (x / width) * np.cos(angle) + (y / height) * np.sin(angle)
        field += np.cos(2 * np.pi * cycles * u + rng.uniform(0, 2 * np.pi))
    return field / max(1e-9, np.abs(field).max())


def _soft_mask(rng: np.random.Generator, dynamic: np.ndarray, radius_px: float) -> np.ndarray:
    """(F, H, W) float confidences in [0, 1] from (F, H, W) bool dynamic masks, disturbed like a network's."""
    import cv2

    grow = round(float(rng.uniform(-radius_px, radius_px)))
    out = []
    blob_field = None
    for mask in np.asarray(dynamic, bool):
        m = mask.astype(np.uint8)
        if grow:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(grow) + 1, 2 * abs(grow) + 1))
            m = cv2.dilate(m, kernel) if grow > 0 else cv2.erode(m, kernel)
        soft = cv2.GaussianBlur(m.astype(np.float32), (0, 0), max(0.5, radius_px / 2))
        if blob_field is None:
            blob_field = shape_field(rng, *mask.shape)
        conf = 1.0 - soft
        conf[blob_field > 1 - 2 * radius_px / 20] = 0.2  # false alarms: a few blobs of low confidence
        out.append(np.clip(conf, 0.0, 1.0))
    return np.stack(out)


def random_rotation(rng: np.random.Generator, sigma_rad: float) -> np.ndarray:
    """(3, 3) rotation by a rotation vector of N(0, sigma_rad) per axis (Rodrigues)."""
    vector = rng.normal(0.0, sigma_rad, 3)
    angle = float(np.linalg.norm(vector))
    if angle == 0:
        return np.eye(3)
    k = vector / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def simulated_windows(
    depth: np.ndarray,
    intrinsics_pixels: np.ndarray,
    extrinsics: np.ndarray,
    windows: Sequence[tuple[int, int]],
    *,
    scale_jitter: float = 0.2,
    rotation_noise_deg: float = 0.0,
    translation_noise: float = 0.0,
    dynamic: np.ndarray | None = None,
    seed: int = 0,
    depth_shape_noise: float = 0.0,
    focal_noise: float = 0.0,
    mask_noise_px: float = 0.0,
) -> tuple[list[WindowOutput], np.ndarray]:
    """(one WindowOutput per window (float64, batch 1), the scales (N,)).

    depth (T, H, W) metres; intrinsics_pixels (3, 3); extrinsics (T, 4, 4) camera-to-world;
    dynamic (T, H, W) bool or None; depth_shape_noise (relative amplitude), focal_noise (std of the log
    focal), mask_noise_px (pixels; needs `dynamic`): the network-like errors of the module docstring."""
    for name, value in (("depth_shape_noise", depth_shape_noise), ("focal_noise", focal_noise),
                        ("mask_noise_px", mask_noise_px)):
        if not value >= 0.0:
            raise ValueError(f"simulated_windows: {name}={value!r} must be >= 0")
    if depth_shape_noise >= 1.0:
        raise ValueError(f"simulated_windows: depth_shape_noise={depth_shape_noise!r} must be < 1 (depth stays > 0)")
    rng = np.random.default_rng(seed)
    network = np.random.default_rng([seed, 1])  # the shape / K / mask errors: their own stream
    _, h, w = depth.shape
    c2w = np.asarray(extrinsics, np.float64)
    k_pix = torch.as_tensor(np.asarray(intrinsics_pixels, np.float64))
    outputs, scales = [], []
    for start, stop in windows:
        scale = float(rng.uniform(1 - scale_jitter, 1 + scale_jitter))
        frames = stop - start
        local = [np.eye(4)]
        for f in range(start + 1, stop):
            step = np.linalg.inv(c2w[f - 1]) @ c2w[f]
            noise = np.eye(4)
            noise[:3, :3] = random_rotation(rng, np.deg2rad(rotation_noise_deg))
            noise[:3, 3] = rng.normal(0.0, translation_noise, 3)
            local.append(local[-1] @ step @ noise)
        local = np.stack(local)
        local[:, :3, 3] *= scale
        d_np = np.asarray(depth[start:stop], np.float64) * scale
        if depth_shape_noise > 0:
            d_np = d_np * (1.0 + depth_shape_noise * shape_field(network, h, w))[None]
        d = torch.as_tensor(d_np)
        k = k_pix.expand(frames, 3, 3)
        if focal_noise > 0:
            k = k.clone()
            factor = float(np.exp(network.normal(0.0, focal_noise)))
            k[:, 0, 0] *= factor
            k[:, 1, 1] *= factor
        conf = torch.ones(frames - 1, h, w, dtype=torch.float64)
        if dynamic is not None and mask_noise_px > 0:
            conf = torch.as_tensor(_soft_mask(network, dynamic[start + 1 : stop], mask_noise_px), dtype=torch.float64)
        elif dynamic is not None:
            conf = conf * torch.as_tensor(~np.asarray(dynamic[start + 1 : stop], bool))
        rotation = torch.as_tensor(local[:, :3, :3])
        outputs.append(
            WindowOutput(
                depths=d[None],
                surfaces=unproject(d, k, normalized=False)[None],
                intrinsics=normalize_intrinsics(k, h, w)[None],
                extrinsics=make_transform(rotation, torch.as_tensor(local[:, :3, 3]))[None],
                weights=conf[None],
                intrinsics_source="predicted",
            )
        )
        scales.append(scale)
    return outputs, np.asarray(scales)
