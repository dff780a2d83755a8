"""`service.runtime.records.PreparedClip`, the one prepared-clip record of every job kind, checks its shapes where
the data enters it: a wrong array fails with the clip and the field named (never later inside a replica)."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.io import ClipMetadata
from service.runtime.records import PreparedClip

T, H, W = 3, 8, 10


def test_a_well_formed_clip_of_either_kind():
    frames = np.zeros((T, H, W, 3), np.uint8)
    rc = PreparedClip("s", "k", frames, ClipMetadata(), [(0, 3)], depth=np.ones((T, H, W), np.float32),
                      K_pixels=np.eye(3), intrinsics_source="supplied")  # fmt: skip
    pl = PreparedClip("s", "k", frames, ClipMetadata(), native_hw=(2 * H, 2 * W), dynamic=np.zeros((T, H, W), bool))
    assert rc.num_frames == pl.num_frames == T and pl.windows == [] and rc.flows is None


@pytest.mark.parametrize(("field", "value", "message"), [
    ("frames", np.zeros((T, H, W), np.uint8), r"k: prepared frames must be \(T, H, W, 3\) uint8"),
    ("frames", np.zeros((T, H, W, 3), np.float32), r"k: prepared frames must be \(T, H, W, 3\) uint8"),
    ("depth", np.ones((T, H, W + 1), np.float32), r"k: prepared depth must have shape \(3, 8, 10\)"),
    ("dynamic", np.zeros((T - 1, H, W), bool), r"k: prepared dynamic must have shape \(3, 8, 10\)"),
    ("K_pixels", np.eye(4), r"k: prepared K_pixels must have shape \(3, 3\)"),
])  # fmt: skip
def test_a_wrong_array_is_refused_by_name(field, value, message):
    kwargs = {"frames": np.zeros((T, H, W, 3), np.uint8), field: value}
    with pytest.raises(ValueError, match=message):
        PreparedClip("s", "k", metadata=ClipMetadata(), **kwargs)


def test_the_window_record_checks_its_shapes():
    from service.reconstruct.records import CompactWindows

    n, f = 2, 4
    ok = dict(depths=np.ones((n, f, H, W), np.float32), intrinsics=np.zeros((n, f, 3, 3), np.float32),
              extrinsics=np.zeros((n, f, 4, 4), np.float32), weights=np.zeros((n, f - 1, H, W), np.float16),
              model="m", checkpoint_hash="none")  # fmt: skip
    assert CompactWindows(**ok).depths.shape == (n, f, H, W)
    with pytest.raises(ValueError, match=r"window weights must have shape \(2, 3, 8, 10\)"):
        CompactWindows(**{**ok, "weights": np.zeros((n, f, H, W), np.float16)})
    with pytest.raises(ValueError, match=r"window depths must be \(windows, frames, H, W\)"):
        CompactWindows(**{**ok, "depths": np.ones((f, H, W), np.float32)})
