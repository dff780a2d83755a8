"""`service.runtime.records.PreparedClip`, the one prepared-clip record of every job kind, checks its shapes where
the data enters it: a wrong array fails with the clip and the field named (never later inside a replica). It
carries the decoded `egomono4d.io.Clip` itself, not copies of its fields."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.io import Clip, ClipMetadata
from service.runtime.records import PreparedClip

T, H, W = 3, 8, 10


def test_a_well_formed_clip_of_either_kind():
    frames = np.zeros((T, H, W, 3), np.uint8)
    clip = Clip("k", frames, ClipMetadata(), depth=np.ones((T, H, W), np.float32), intrinsics=np.eye(3))
    rc = PreparedClip("s", clip, [(0, 3)], intrinsics_source="supplied")
    pl = PreparedClip("s", Clip("k", frames, ClipMetadata(), native_hw=(2 * H, 2 * W), dynamic=np.zeros((T, H, W), bool)))
    assert rc.num_frames == pl.num_frames == T and pl.windows == [] and rc.flows is None
    assert rc.clip is clip and rc.key == "k" and pl.clip.native_hw == (2 * H, 2 * W)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("frames", np.zeros((T, H, W), np.uint8), r"k: prepared frames must be \(T, H, W, 3\) uint8"),
    ("frames", np.zeros((T, H, W, 3), np.float32), r"k: prepared frames must be \(T, H, W, 3\) uint8"),
    ("depth", np.ones((T, H, W + 1), np.float32), r"k: prepared depth must have shape \(3, 8, 10\)"),
    ("dynamic", np.zeros((T - 1, H, W), bool), r"k: prepared dynamic must have shape \(3, 8, 10\)"),
    ("intrinsics", np.eye(4), r"k: prepared intrinsics must have shape \(3, 3\)"),
])  # fmt: skip
def test_a_wrong_array_is_refused_by_name(field, value, message):
    kwargs = {"frames": np.zeros((T, H, W, 3), np.uint8), field: value}
    with pytest.raises(ValueError, match=message):
        PreparedClip("s", Clip("k", metadata=ClipMetadata(), **kwargs))


def test_only_a_decoded_clip_is_carried():
    with pytest.raises(ValueError, match=r"carries an egomono4d\.io\.Clip, got dict"):
        PreparedClip("s", {"frames": np.zeros((T, H, W, 3), np.uint8)})


def test_the_window_record_checks_its_shapes():
    import torch

    from egomono4d.model.output import WindowOutput
    from service.reconstruct.records import ClipWindows

    n, f = 2, 4

    def output(**change):
        parts = dict(depths=torch.ones(n, f, H, W), surfaces=None, intrinsics=torch.zeros(n, f, 3, 3),
                     extrinsics=torch.zeros(n, f, 4, 4), weights=torch.zeros(n, f - 1, H, W, dtype=torch.float16))
        return WindowOutput(**{**parts, **change})

    assert ClipWindows(output(), model="m", checkpoint_hash="none").num_windows == n
    with pytest.raises(ValueError, match=r"window weights must have shape \(2, 3, 8, 10\)"):
        ClipWindows(output(weights=torch.zeros(n, f, H, W)), model="m", checkpoint_hash="none")
    with pytest.raises(ValueError, match=r"window depths must be \(windows, frames, H, W\)"):
        ClipWindows(output(depths=torch.ones(f, H, W)), model="m", checkpoint_hash="none")
    with pytest.raises(ValueError, match=r"window dynamic must have shape \(2, 4, 8, 10\)"):
        ClipWindows(output(), model="m", checkpoint_hash="none", dynamic=np.zeros((n, f - 1, H, W), bool))
    with pytest.raises(ValueError, match="must be a WindowOutput, got dict"):
        ClipWindows({"depths": np.ones((n, f, H, W))}, model="m", checkpoint_hash="none")
