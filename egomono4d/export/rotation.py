"""Rotation matrix ↔ unit quaternion (Hamilton, scalar-last `(qx, qy, qz, qw)` as TUM writes it)."""

from __future__ import annotations

import numpy as np


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation → (..., 4) unit quaternion `(qx, qy, qz, qw)` with qw ≥ 0.

    Shepperd's method: picks the largest of the four squared components for stability.
    """
    r = np.asarray(rotation, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = np.stack([1 + 2 * m00 - trace, 1 + 2 * m11 - trace, 1 + 2 * m22 - trace, 1 + trace], -1)
    best = np.argmax(candidates, axis=-1)
    q = np.empty((*r.shape[:-2], 4), dtype=np.float64)
    for index in range(4):
        sel = best == index
        if not np.any(sel):
            continue
        rs = r[sel]
        s = np.sqrt(np.maximum(candidates[sel][:, index], 1e-300))  # s = 2 |q_index|
        if index == 3:
            qw = s / 2
            qx = (rs[:, 2, 1] - rs[:, 1, 2]) / (2 * s)
            qy = (rs[:, 0, 2] - rs[:, 2, 0]) / (2 * s)
            qz = (rs[:, 1, 0] - rs[:, 0, 1]) / (2 * s)
        elif index == 0:
            qx = s / 2
            qw = (rs[:, 2, 1] - rs[:, 1, 2]) / (2 * s)
            qy = (rs[:, 0, 1] + rs[:, 1, 0]) / (2 * s)
            qz = (rs[:, 0, 2] + rs[:, 2, 0]) / (2 * s)
        elif index == 1:
            qy = s / 2
            qw = (rs[:, 0, 2] - rs[:, 2, 0]) / (2 * s)
            qx = (rs[:, 0, 1] + rs[:, 1, 0]) / (2 * s)
            qz = (rs[:, 1, 2] + rs[:, 2, 1]) / (2 * s)
        else:
            qz = s / 2
            qw = (rs[:, 1, 0] - rs[:, 0, 1]) / (2 * s)
            qx = (rs[:, 0, 2] + rs[:, 2, 0]) / (2 * s)
            qy = (rs[:, 1, 2] + rs[:, 2, 1]) / (2 * s)
        q[sel] = np.stack([qx, qy, qz, qw], -1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_rotation(quaternion: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion `(qx, qy, qz, qw)` (any norm > 0) → (..., 3, 3) rotation."""
    q = np.asarray(quaternion, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("quaternion of zero length")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
