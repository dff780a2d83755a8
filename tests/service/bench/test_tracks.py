"""`egomono4d bench tracks`: the T-frame clip is the rendered one played forward and back, and a baseline tree
that is not a checkout is refused by name (the measurement itself runs in `egomono4d bench tracks`)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from service.bench import tracks as bench


def test_the_long_clip_plays_the_rendered_one_forward_and_back(tmp_path):
    r = 4
    rendered = SimpleNamespace(num_frames=r, frames=np.arange(r)[:, None, None, None] * np.ones((1, 2, 3, 3), np.uint8),
                               depth=np.ones((r, 2, 3)), intrinsics=np.eye(3),
                               extrinsics=np.arange(r)[:, None, None] * np.ones((1, 4, 4)))  # fmt: skip
    bench._clip(tmp_path / "clip.npz", rendered, 9)
    with np.load(tmp_path / "clip.npz") as z:
        order = [0, 1, 2, 3, 2, 1, 0, 1, 2]  # by hand: no frame repeated at the turns, so motion is continuous
        assert z["frames"][:, 0, 0, 0].tolist() == order and z["c2w"][:, 0, 0].tolist() == order


def test_a_baseline_that_is_not_a_checkout_is_refused(tmp_path):
    with pytest.raises(ValueError, match="is not a checkout of this project"):
        bench.measure(str(tmp_path), tmp_path / "clip.npz", 4, 3)
