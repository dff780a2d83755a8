"""Simulated model windows: ground-truth windows disturbed the way a network's windows disagree.

`simulated_windows(depth, K, c2w, windows, ...)`: for each window (start, stop), the window's ground
truth re-based to its first frame (frame 0 = identity), multiplied by a random scale s_k drawn
uniformly in [1 − scale_jitter, 1 + scale_jitter] (depths and translations), and with pose noise that
accumulates inside the window like chained relative poses: T(f) = T(f−1) · ΔT_gt(f) · δ_f with δ_f a
rotation of N(0, rotation_noise_deg) per axis and a translation of N(0, translation_noise · s_k) metres
per axis. Confidences are 1 (0 on the moving pixels given by `dynamic`, if any). Used by
`egomono4d bench consistency` (simulated model mode) and the refinement tests.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from egomono4d.geometry import make_transform, normalize_intrinsics, unproject
from egomono4d.model.output import WindowOutput

__all__ = ["random_rotation", "simulated_windows"]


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
) -> tuple[list[WindowOutput], np.ndarray]:
    """(one WindowOutput per window (float64, batch 1), the scales (N,)).

    depth (T, H, W) metres; intrinsics_pixels (3, 3); extrinsics (T, 4, 4) camera-to-world;
    dynamic (T, H, W) bool or None."""
    rng = np.random.default_rng(seed)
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
        d = torch.as_tensor(np.asarray(depth[start:stop], np.float64) * scale)
        k = k_pix.expand(frames, 3, 3)
        conf = torch.ones(frames - 1, h, w, dtype=torch.float64)
        if dynamic is not None:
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
