"""A small hand-made reconstructed clip (no other package needed) for the exporter tests."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.export import ReconstructedClip


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def make_clip(num_frames: int = 5, height: int = 24, width: int = 32, seed: int = 0) -> ReconstructedClip:
    """A camera moving and turning in front of static points and one moving track."""
    rng = np.random.default_rng(seed)
    K = np.array([[30.0, 0, width / 2], [0, 31.0, height / 2], [0, 0, 1]])
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    for t in range(num_frames):
        poses[t, :3, :3] = _rotation(np.array([0.2, 1.0, 0.1]), 0.05 * t)
        poses[t, :3, 3] = [0.05 * t, -0.02 * t, 0.03 * t]
    depths = rng.uniform(1.0, 3.0, (num_frames, height, width)).astype(np.float32)
    dynamic = np.zeros((num_frames, height, width), bool)
    dynamic[:, :8, :8] = True
    flying = np.zeros_like(dynamic)
    flying[:, -2:, :] = True
    static = np.concatenate([rng.uniform(-0.2, 0.2, (12, 2)), rng.uniform(2.0, 3.0, (12, 1))], 1)
    tracks = np.repeat(static[None], num_frames, 0)
    moving = np.zeros((num_frames, 3))
    moving[:, 0], moving[:, 2] = 0.05 * np.arange(num_frames), 2.0
    tracks = np.concatenate([tracks, moving[:, None]], 1)
    visible = np.ones(tracks.shape[:2], bool)
    visible[0, 0] = False
    frames = rng.integers(0, 256, (num_frames, height, width, 3), dtype=np.uint8)
    return ReconstructedClip(
        key="kitchen/P01_01-000000",
        depths=depths,
        intrinsics=K,
        extrinsics=poses,
        confidence=rng.uniform(0, 1, depths.shape).astype(np.float32),
        flying=flying,
        dynamic=dynamic,
        frames=frames,
        tracks_3d=tracks,
        tracks_visible=visible,
        fps=10.0,
    )


@pytest.fixture
def clip() -> ReconstructedClip:
    return make_clip()
