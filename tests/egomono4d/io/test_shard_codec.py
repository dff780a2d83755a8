"""The clip-sample codec: round trips and every validation failure names its reason."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest

from egomono4d.io import (
    Clip,
    ClipFailure,
    ClipLimits,
    ClipMetadata,
    ClipShardWriter,
    GroundTruth,
    ShardFormatError,
    read_shard,
)
from egomono4d.io.shard_codec import add_tar_member, clip_members


def make_clip(key: str, T: int = 3, H: int = 24, W: int = 32, depth: bool = False, gt: bool = False) -> Clip:
    rng = np.random.default_rng(abs(hash(key)) % 2**32)
    yy, xx = np.mgrid[0:H, 0:W]
    frames = np.stack(
        [np.stack([(xx * 8 + t * 10) % 256, (yy * 8) % 256, np.full_like(xx, 100 + t)], -1) for t in range(T)]
    ).astype(np.uint8)
    K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    d = rng.uniform(1, 3, (T, H, W)).astype(np.float32) if depth else None
    g = GroundTruth(extrinsics=np.tile(np.eye(4), (T, 1, 1)), intrinsics=K) if gt else None
    return Clip(key, frames, ClipMetadata(fps=10.0, source_video="v.mp4", start_frame=5, intrinsics=K), d, g)


def write_members(path, members):
    with tarfile.open(path, "w") as tar:
        for name, data in members:
            add_tar_member(tar, name, data)


def read_all(path, limits=None):
    return list(read_shard(str(path), limits or ClipLimits()))


@pytest.mark.parametrize("fmt", ["png", "jpg", "mp4"])
def test_round_trip(tmp_path, fmt):
    clips = [make_clip("a", depth=True, gt=True), make_clip("b")]
    with ClipShardWriter(str(tmp_path / "s.tar"), frame_format=fmt) as w:
        for c in clips:
            w.write(c)
    assert not (tmp_path / "s.tar.tmp").exists()
    out = read_all(tmp_path / "s.tar")
    assert [o.key for o in out] == ["a", "b"]
    assert all(isinstance(o, Clip) for o in out)
    a = out[0]
    assert a.frames.shape == (3, 24, 32, 3) and a.frames.dtype == np.uint8
    if fmt == "png":
        np.testing.assert_array_equal(a.frames, clips[0].frames)
    else:
        assert np.abs(a.frames.astype(int) - clips[0].frames).mean() < 20
    np.testing.assert_array_equal(a.depth, clips[0].depth)
    np.testing.assert_allclose(a.metadata.intrinsics, clips[0].metadata.intrinsics)
    assert a.metadata.fps == 10.0 and a.metadata.start_frame == 5 and a.metadata.source_video == "v.mp4"
    assert a.ground_truth.extrinsics.shape == (3, 4, 4)
    assert out[1].depth is None and out[1].ground_truth is None


def _members(key, **kw):
    return clip_members(make_clip(key, **kw), "png")


def test_non_adjacent_members_fail_that_clip_only(tmp_path):
    a, b = _members("a"), _members("b")
    write_members(tmp_path / "s.tar", a[:2] + b + a[2:])
    out = {o.key: o for o in read_all(tmp_path / "s.tar")}
    assert isinstance(out["a"], ClipFailure) and "not adjacent" in out["a"].reason
    assert isinstance(out["b"], Clip)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda m: [x for x in m if not x[0].endswith(".0001.png")], "missing frames [1]"),
        (lambda m: [*m, ("k.0001.jpg", m[2][1])], "duplicate frame 1"),
        (lambda m: [x if not x[0].endswith(".0001.png") else (x[0], b"not an image") for x in m], "undecodable"),
        (lambda m: [x for x in m if x[0].endswith(".json")], "empty clip"),
        (lambda m: [x for x in m if not x[0].endswith(".json")], "missing k.json"),
        (lambda m: [(n, b"{bad json") if n.endswith(".json") else (n, d) for n, d in m], "not valid JSON"),
        (lambda m: [(n, json.dumps({"fps": -1}).encode()) if n.endswith(".json") else (n, d) for n, d in m], "fps"),
        (lambda m: [*m, ("k.weird.bin", b"x")], "unknown members"),
    ],
)
def test_bad_samples_fail_with_reason(tmp_path, mutate, reason):
    write_members(tmp_path / "s.tar", mutate(_members("k")) + _members("ok"))
    out = {o.key: o for o in read_all(tmp_path / "s.tar")}
    assert isinstance(out["k"], ClipFailure), out["k"]
    assert reason in out["k"].reason
    assert isinstance(out["ok"], Clip)


def test_mismatched_sizes_and_depth_shape(tmp_path):
    small = _members("k", H=16, W=16)
    big = _members("k")
    write_members(tmp_path / "s.tar", [*big[:2], small[2], *big[3:]])
    (fail,) = read_all(tmp_path / "s.tar")
    assert "mismatched frame sizes" in fail.reason
    buf = io.BytesIO()
    np.save(buf, np.zeros((3, 5, 5), np.float32))
    write_members(tmp_path / "d.tar", [*_members("k"), ("k.depth.npy", buf.getvalue())])
    (fail,) = read_all(tmp_path / "d.tar")
    assert "depth.npy: shape (3, 5, 5)" in fail.reason


def test_limits(tmp_path):
    write_members(tmp_path / "s.tar", _members("k", T=5))
    (fail,) = read_all(tmp_path / "s.tar", ClipLimits(max_frames=4))
    assert "max_frames=4" in fail.reason
    (fail,) = read_all(tmp_path / "s.tar", ClipLimits(max_side=16))
    assert "max_side=16" in fail.reason
    (fail,) = read_all(tmp_path / "s.tar", ClipLimits(max_member_bytes=10))
    assert "max_member_bytes" in fail.reason
    (fail,) = read_all(tmp_path / "s.tar", ClipLimits(min_frames=6))
    assert "min_frames=6" in fail.reason


def test_not_a_tar_and_truncated(tmp_path):
    (tmp_path / "x.tar").write_bytes(b"hello, this is not a tar file at all" * 40)
    with pytest.raises(ShardFormatError, match=r"not a readable tar|no members"):
        read_all(tmp_path / "x.tar")
    (tmp_path / "e.tar").write_bytes(b"")
    with pytest.raises(ShardFormatError, match="empty file"):
        read_all(tmp_path / "e.tar")
    write_members(tmp_path / "s.tar", _members("a") + _members("b"))
    data = (tmp_path / "s.tar").read_bytes()
    (tmp_path / "t.tar").write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardFormatError, match=r"truncated|not a readable"):
        read_all(tmp_path / "t.tar")
    with pytest.raises(ShardFormatError, match="not found"):
        read_all(tmp_path / "missing.tar")


def test_writer_refuses_duplicate_key_and_dotted_key(tmp_path):
    with ClipShardWriter(str(tmp_path / "s.tar")) as w:
        w.write(make_clip("a"))
        with pytest.raises(ValueError, match="already written"):
            w.write(make_clip("a"))
        with pytest.raises(ValueError, match="contain no"):
            w.write(make_clip("a.b"))


def test_random_access_listing_and_loading(tmp_path):
    from egomono4d.io.shard_codec import ClipValidationError, list_shard, load_sample

    a, b = _members("a"), _members("b")
    write_members(tmp_path / "s.tar", a + b + [a[1]])  # a's frame 0 again, after b: not adjacent
    refs = {r.key: r for r in list_shard(str(tmp_path / "s.tar"))}
    assert refs["a"].error and "not adjacent" in refs["a"].error and refs["b"].error is None
    clip = load_sample(str(tmp_path / "s.tar"), refs["b"])
    assert clip.key == "b" and clip.frames.shape == (3, 24, 32, 3)
    with pytest.raises(ClipValidationError, match="not adjacent"):
        load_sample(str(tmp_path / "s.tar"), refs["a"])
    with pytest.raises(ShardFormatError, match="not found"):
        list_shard(str(tmp_path / "nope.tar"))


def _npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def test_dynamic_mask_member_round_trip_and_validation(tmp_path):
    clip = make_clip("m")
    mask = np.zeros((3, 24, 32), bool)
    mask[1, 2:5, 3:9] = True
    clip.dynamic = mask
    with ClipShardWriter(str(tmp_path / "ok.tar"), frame_format="png") as w:
        w.write(clip)
    (back,) = read_all(tmp_path / "ok.tar")
    assert back.dynamic.dtype == bool
    np.testing.assert_array_equal(back.dynamic, mask)
    # uint8 0/1 is accepted as bool
    write_members(tmp_path / "u8.tar", [*_members("k"), ("k.dynamic.npy", _npy(mask.astype(np.uint8)))])
    (back,) = read_all(tmp_path / "u8.tar")
    np.testing.assert_array_equal(back.dynamic, mask)
    for name, bad, reason in [
        ("shape", np.zeros((3, 24, 31), bool), "k.dynamic.npy: shape (3, 24, 31) does not match frames"),
        ("dtype", np.zeros((3, 24, 32), np.float32), "k.dynamic.npy: dtype float32 is not bool or uint8"),
        ("values", np.full((3, 24, 32), 2, np.uint8), "k.dynamic.npy: values must be 0 or 1"),
    ]:
        write_members(tmp_path / f"{name}.tar", [*_members("k"), ("k.dynamic.npy", _npy(bad))])
        (fail,) = read_all(tmp_path / f"{name}.tar")
        assert reason in fail.reason, (name, fail.reason)
