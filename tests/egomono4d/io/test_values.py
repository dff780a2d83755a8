"""Values, not only shapes (issue 9, item 8): each bad value is refused with a message naming the
clip's member and the field; old behaviour accepted every one of these."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from egomono4d.io import ClipLimits, ClipValidationError
from egomono4d.io.shard_codec import clip_members, decode_clip
from tests.egomono4d.io.test_shard_codec import make_clip


def members_of(clip, **json_changes):
    members = {name.split(".", 1)[1]: data for name, data in clip_members(clip, "png")}
    meta = json.loads(members["json"])
    meta.update(json_changes)
    members["json"] = json.dumps(meta).encode()
    return members


def npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def K(fx=30.0, fy=30.0, cx=16.0, cy=12.0, last=(0, 0, 1)):
    return [[fx, 0, cx], [0, fy, cy], list(last)]


@pytest.mark.parametrize(
    "changes, needle",
    [
        ({"intrinsics": K(fx=1e-300, fy=1e-300)}, "k.json: intrinsics fx=1e-300 outside the sane range"),
        ({"intrinsics": K(fy=1e6)}, "k.json: intrinsics fy=1e+06 outside the sane range"),
        ({"intrinsics": K(cx=-50)}, "k.json: intrinsics cx=-50 is outside the frame [0, 32]"),
        ({"intrinsics": K(cy=30)}, "k.json: intrinsics cy=30 is outside the frame [0, 24]"),
        ({"intrinsics": K(last=(0, 0, 2))}, "k.json: intrinsics must have last row [0, 0, 1]"),
        ({"intrinsics": K(last=(0.1, 0, 1))}, "k.json: intrinsics must have last row [0, 0, 1]"),
        ({"fps": 1e-300}, "k.json: fps=1e-300 outside the sane range"),
        ({"fps": float("inf")}, "k.json: fps must be a finite positive number"),
        ({"fps": -3}, "k.json: fps must be a finite positive number"),
    ],
)
def test_bad_metadata_values_refused(changes, needle):
    with pytest.raises(ClipValidationError) as info:
        decode_clip("k", members_of(make_clip("k"), **changes))
    assert str(info.value).startswith(needle), str(info.value)


def test_sane_metadata_passes():
    clip = decode_clip("k", members_of(make_clip("k"), intrinsics=K(fx=8.0, cx=0.0, cy=24.0), fps=0.5))
    assert clip.intrinsics[0, 0] == 8.0 and clip.metadata.fps == 0.5


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda d: d.__setitem__((0, 0, 0), -1.0), "k.depth.npy: negative depth -1 (frame 0)"),
        (lambda d: d.__setitem__((1, 2, 3), np.inf), "k.depth.npy: depth contains infinite values"),
        (lambda d: d.__setitem__((2, 0, 0), 1e5), "k.depth.npy: depth 100000 m exceeds 65504 (float16 max"),
    ],
)
def test_bad_depth_values_refused(edit, needle):
    clip = make_clip("k", depth=True)
    edit(clip.depth)
    with pytest.raises(ClipValidationError) as info:
        decode_clip("k", members_of(clip))
    assert str(info.value).startswith(needle), str(info.value)


def test_depth_zero_and_nan_mean_no_depth_and_provided_mode_needs_some():
    clip = make_clip("k", depth=True)
    clip.depth[0, :4] = 0.0
    clip.depth[1, :4] = np.nan
    out = decode_clip("k", members_of(clip), depth_required=True)  # partly invalid: fine
    assert out.depth[0, 0, 0] == 0 and np.isnan(out.depth[1, 0, 0])
    clip.depth[:] = 0.0  # "all-zero depth committed as ok with made-up poses" before
    members = members_of(clip)
    assert decode_clip("k", members).depth is not None  # model mode: the depth member is unused
    with pytest.raises(ClipValidationError, match=r"^k\.depth\.npy: no valid depth \(all values are 0 or NaN\)"):
        decode_clip("k", members, depth_required=True)
    clip.depth[:] = 2.0
    clip.depth[1] = np.nan
    with pytest.raises(ClipValidationError, match=r"^k\.depth\.npy: frames \[1\] have no valid depth"):
        decode_clip("k", members_of(clip), depth_required=True)
    no_depth = members_of(make_clip("k"))
    with pytest.raises(ClipValidationError, match=r"depth\.source='provided' but k\.depth\.npy is missing"):
        decode_clip("k", no_depth, depth_required=True)


def test_npy_header_checked_before_loading():
    members = members_of(make_clip("k"))
    members["depth.npy"] = npy(np.ones((3, 24, 31), np.float32))
    with pytest.raises(ClipValidationError, match=r"k\.depth\.npy: shape \(3, 24, 31\) does not match"):
        decode_clip("k", members)
    members["depth.npy"] = npy(np.ones((3, 24, 32), np.float32))[:-100]  # truncated data
    with pytest.raises(ClipValidationError, match=r"k\.depth\.npy: header declares"):
        decode_clip("k", members)


def test_focal_range_is_configurable():
    members = members_of(make_clip("k"), intrinsics=K(fx=300.0, fy=300.0))
    decode_clip("k", members)  # 300 px for a 32 px frame: ratio 9.4, inside the default 100
    with pytest.raises(ClipValidationError, match="fx=300"):
        decode_clip("k", members, ClipLimits(max_focal_ratio=5.0))
