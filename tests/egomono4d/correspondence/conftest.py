"""Small exact scenes shared by the correspondence tests (rendered once per session)."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.correspondence.planar_scene import PlanarSceneConfig, render_planar_scene


@pytest.fixture(scope="session")
def planar_scene():
    """96×128, 12 frames: textured background plane + a sliding textured patch, exact ground truth."""
    return render_planar_scene(PlanarSceneConfig(height=96, width=128, num_frames=12), seed=3)


@pytest.fixture(scope="session")
def static_scene():
    """96×128, 10 frames, no moving object (every pixel is static)."""
    return render_planar_scene(PlanarSceneConfig(height=96, width=128, num_frames=10, with_object=False), seed=5)


@pytest.fixture(scope="session")
def moving_scene():
    """192×256, 6 frames, the patch moving fast enough (≈4 px/frame against the background) to be seen."""
    return render_planar_scene(PlanarSceneConfig(height=192, width=256, num_frames=6), seed=11)


def translated_clip(shift: tuple[int, int], frames: int = 3, size: tuple[int, int] = (64, 80), seed: int = 0) -> np.ndarray:
    """(frames, H, W, 3) uint8: a smooth random texture moved by integer `shift` (dx, dy) px per frame."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = size
    pad = 40
    big = rng.random((h + 2 * pad, w + 2 * pad, 3)).astype(np.float32)
    big = cv2.GaussianBlur(big, (0, 0), 1.5)
    big = ((big - big.min()) / (big.max() - big.min()) * 255).astype(np.uint8)
    dx, dy = shift
    # content moves by +shift: frame t shows the texture at offset -t*shift
    return np.stack([big[pad - t * dy : pad - t * dy + h, pad - t * dx : pad - t * dx + w] for t in range(frames)])
