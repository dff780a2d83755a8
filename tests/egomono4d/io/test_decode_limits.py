"""Bounded-memory decoding (issue 9, item 4; item 8's decoder errors): sizes come from headers and
a bomb is refused before anything is decoded or allocated; every decoder error is the clip's own
one-line failure; frames decode straight into one array at model resolution."""

from __future__ import annotations

import io
import struct
import tarfile
import tracemalloc
import zlib

import cv2
import numpy as np
import pytest

from egomono4d.io import Clip, ClipFailure, ClipLimits, ShardFormatError, read_shard
from egomono4d.io import decode as decode_mod
from egomono4d.io.preprocess import Preprocessing
from egomono4d.io.shard_codec import add_tar_member, clip_members, decode_clip
from tests.egomono4d.io.test_shard_codec import make_clip, write_members


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def bomb_png(width: int, height: int) -> bytes:
    """A valid-looking PNG of a few dozen bytes that declares width x height RGB pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 16)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


@pytest.fixture
def imdecode_calls(monkeypatch):
    """Every buffer the decoder hands to OpenCV (a refused clip must hand it none)."""
    calls: list[int] = []
    real = cv2.imdecode

    def spy(buf, flags):
        calls.append(len(buf))
        return real(buf, flags)

    monkeypatch.setattr(decode_mod.cv2, "imdecode", spy)
    return calls


def _replace(members, suffix, data):
    return [(n, data if n.endswith(suffix) else d) for n, d in members]


def by_key(path, limits=None):
    return {o.key: o for o in read_shard(str(path), limits or ClipLimits())}


def test_png_declaring_100k_square_is_refused_without_decoding(tmp_path, imdecode_calls):
    bomb = bomb_png(100_000, 100_000)
    assert len(bomb) < 100
    members = _replace(clip_members(make_clip("bomb"), "png"), ".0001.png", bomb) + clip_members(make_clip("ok"), "png")
    write_members(tmp_path / "s.tar", members)
    out = by_key(tmp_path / "s.tar")
    assert isinstance(out["bomb"], ClipFailure)
    assert "mismatched frame sizes" in out["bomb"].reason and "100000x100000" in out["bomb"].reason
    assert isinstance(out["ok"], Clip)  # the neighbour is decoded
    assert len(imdecode_calls) == 3  # only the good clip's 3 frames reached OpenCV
    # a clip whose every frame is the bomb: refused by max_side, again before decoding
    write_members(tmp_path / "t.tar", [(n, bomb if n.endswith(".png") else d)
                                       for n, d in clip_members(make_clip("b2"), "png")])
    imdecode_calls.clear()
    tracemalloc.start()
    (fail,) = read_shard(str(tmp_path / "t.tar"))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert "max_side" in fail.reason and fail.reason.startswith("b2.0000.png:") and imdecode_calls == []
    assert peak < 2 * 1024 * 1024  # the 3 x 30 GB the headers declare were never allocated


def test_many_black_pngs_refused_by_declared_decoded_bytes(tmp_path, imdecode_calls):
    frames = np.zeros((12, 256, 256, 3), np.uint8)
    clip = make_clip("black")
    clip = Clip("black", frames, clip.metadata)
    write_members(tmp_path / "s.tar", clip_members(clip, "png"))
    limits = ClipLimits(max_decoded_bytes=1024 * 1024)  # 12 * 256 * 256 * 3 = 2.36 MB declared
    (fail,) = read_shard(str(tmp_path / "s.tar"), limits)
    assert isinstance(fail, ClipFailure)
    assert "2359296 bytes" in fail.reason and "max_decoded_bytes=1048576" in fail.reason
    assert imdecode_calls == []


def test_video_refused_from_its_declared_size_before_reading(tmp_path, monkeypatch):
    reads = []
    real = cv2.VideoCapture

    class Spy:
        def __init__(self, path):
            self.cap = real(path)

        def read(self):
            reads.append(1)
            return self.cap.read()

        def __getattr__(self, name):
            return getattr(self.cap, name)

    monkeypatch.setattr(decode_mod.cv2, "VideoCapture", Spy)
    write_members(tmp_path / "s.tar", clip_members(make_clip("v", T=4), "mp4"))
    (fail,) = read_shard(str(tmp_path / "s.tar"), ClipLimits(max_decoded_bytes=4 * 24 * 32 * 3 - 1))
    assert isinstance(fail, ClipFailure) and "max_decoded_bytes" in fail.reason and reads == []
    (ok,) = read_shard(str(tmp_path / "s.tar"))
    assert isinstance(ok, Clip) and ok.frames.shape == (4, 24, 32, 3) and len(reads) >= 4


def test_npz_bomb_refused_by_decompressed_size(tmp_path):
    buf = io.BytesIO()
    np.savez_compressed(buf, depth=np.zeros((3, 24, 32 * 200), np.float32))  # wrong shape AND big
    members = [*clip_members(make_clip("g"), "png"), ("g.gt.npz", buf.getvalue())]
    assert len(buf.getvalue()) < 20_000
    write_members(tmp_path / "s.tar", members)
    (fail,) = read_shard(str(tmp_path / "s.tar"), ClipLimits(max_npz_bytes=1024 * 1024))
    assert "g.gt.npz" in fail.reason and "exceeds max_npz_bytes=1048576" in fail.reason


def test_tar_member_count_bounded(tmp_path):
    with tarfile.open(tmp_path / "s.tar", "w") as tar:
        for i in range(30):
            add_tar_member(tar, f"k{i}.json", b"{}")
    with pytest.raises(ShardFormatError, match="max_members_per_shard=10"):
        list(read_shard(str(tmp_path / "s.tar"), ClipLimits(max_members_per_shard=10)))
    assert len(list(read_shard(str(tmp_path / "s.tar")))) == 30


@pytest.mark.parametrize(
    "data, expected",
    [
        (b"", "k.0001.png: undecodable image: empty (0 bytes)"),
        (b"\x89PNG\r\n\x1a\n", "k.0001.png: undecodable image: truncated PNG header"),
        (bomb_png(32, 24)[:33] + b"garbage" * 10, "k.0001.png"),  # right header, broken body
        (b"\xff\xd8\xff\xe0\x00\x10JFIF", "k.0001.png: undecodable image"),
    ],
)
def test_decoder_errors_are_the_clips_own_one_line_failure(tmp_path, data, expected):
    """Old behaviour: a 0-byte frame raised cv2.error out of the codec (shard quarantined, ANSI traceback)."""
    members = _replace(clip_members(make_clip("k"), "png"), ".0001.png", data) + clip_members(make_clip("ok"), "png")
    write_members(tmp_path / "s.tar", members)
    out = by_key(tmp_path / "s.tar")
    fail = out["k"]
    assert isinstance(fail, ClipFailure) and fail.reason.startswith(expected), fail.reason
    assert fail.member == "k.0001.png"
    assert "\x1b" not in fail.reason and "\n" not in fail.reason and "error: error" not in fail.reason.lower()
    assert isinstance(out["ok"], Clip)


def test_frames_decode_into_one_array_at_model_resolution():
    clip = make_clip("r", T=3, H=48, W=64, depth=True)
    members = {name.split(".", 1)[1]: data for name, data in clip_members(clip, "png")}
    def plan(hw):
        return Preprocessing.to_resolution(hw, (24, 24), "crop")

    out = decode_clip("r", members, resize=plan)
    pre = plan((48, 64))
    # independent path: decode at native size, then resize each frame (what the service did before)
    native = decode_clip("r", members)
    np.testing.assert_array_equal(out.frames, np.stack([pre.image(f) for f in native.frames]))
    np.testing.assert_array_equal(out.depth, np.stack([pre.depth(d) for d in native.depth]))
    np.testing.assert_allclose(out.intrinsics, pre.intrinsics(clip.metadata.intrinsics, (48, 64)))
    np.testing.assert_allclose(out.metadata.intrinsics, clip.metadata.intrinsics)  # the JSON's stays native
    assert out.frames.shape == (3, 24, 24, 3) and out.native_hw == (48, 64) and out.frames.flags.c_contiguous
