"""A clip whose stages cannot fit `max_clip_memory_bytes` (240 bytes per pixel per frame at the model's
resolution) is refused from its headers, before any frame is decoded, with the numbers in the reason;
one that fits exactly decodes; jobs decode with the default bound (16 GiB)."""

from __future__ import annotations

import cv2
import pytest

from egomono4d.io import Clip, ClipFailure, ClipLimits, read_shard
from egomono4d.io import decode as decode_mod
from egomono4d.io.clip import CLIP_BYTES_PER_PIXEL_FRAME, clip_memory_bytes
from egomono4d.io.shard_codec import clip_members
from tests.egomono4d.io.test_shard_codec import make_clip, write_members

T, H, W = 6, 24, 32


@pytest.fixture
def imdecode_calls(monkeypatch):
    calls: list[int] = []
    real = cv2.imdecode

    def spy(buf, flags):
        calls.append(len(buf))
        return real(buf, flags)

    monkeypatch.setattr(decode_mod.cv2, "imdecode", spy)
    return calls


@pytest.fixture
def shard(tmp_path):
    clip = make_clip("m", T=T)
    assert clip.frames.shape == (T, H, W, 3)
    write_members(tmp_path / "s.tar", clip_members(Clip("m", clip.frames, clip.metadata), "png"))
    return str(tmp_path / "s.tar")


def test_clip_memory_is_the_stated_cost_per_pixel_frame():
    assert CLIP_BYTES_PER_PIXEL_FRAME == 240
    assert clip_memory_bytes(1600, 288, 384) == 1600 * 288 * 384 * 240  # 42.5 GB: refused by the default 16 GiB
    assert clip_memory_bytes(1600, 288, 384) > ClipLimits().max_clip_memory_bytes
    assert clip_memory_bytes(400, 288, 384) < ClipLimits().max_clip_memory_bytes


def test_a_clip_that_cannot_fit_is_refused_before_decoding_with_the_numbers(shard, imdecode_calls):
    need = T * H * W * 240  # 1,105,920 bytes
    (fail,) = read_shard(shard, ClipLimits(max_clip_memory_bytes=need - 1))
    assert isinstance(fail, ClipFailure) and imdecode_calls == []
    assert fail.reason.startswith("m:")
    assert f"{T} frames at {W}x{H}" in fail.reason and "240 bytes per pixel per frame" in fail.reason
    assert f"max_clip_memory_bytes={need - 1}" in fail.reason and f"at most {T - 1} frames fit" in fail.reason
    (ok,) = read_shard(shard, ClipLimits(max_clip_memory_bytes=need))
    assert isinstance(ok, Clip) and ok.frames.shape == (T, H, W, 3)


def test_jobs_decode_with_the_default_bound():
    from jobs.spec import load_spec
    from service.runtime.kinds import limits_of

    spec = load_spec({"inputs": {"shards": ["x-*.tar"]}, "output": {"url": "/tmp/o"}, "model": {"name": "stand_in"}})
    assert limits_of(spec).max_clip_memory_bytes == 16 * 1024**3


def test_a_job_sets_the_bound_in_its_limits_section(shard, imdecode_calls):
    from egomono4d.io.shard_codec import list_shard
    from jobs.spec import load_spec
    from service.reconstruct.stages import decode_stage

    need = T * H * W * 240
    base = {"inputs": {"shards": [shard]}, "output": {"url": "/tmp/o"}, "model": {"name": "stand_in"},
            "resolution": {"height": H, "width": W, "resize": "none"}}
    spec = load_spec({**base, "limits": {"max_clip_memory_bytes": need - 1}})
    (ref,) = list_shard(shard)
    fail = decode_stage(spec, "s", shard, ref)
    assert isinstance(fail, ClipFailure) and imdecode_calls == []
    assert f"max_clip_memory_bytes={need - 1}" in fail.reason
    ok = decode_stage(load_spec({**base, "limits": {"max_clip_memory_bytes": need}}), "s", shard, ref)
    assert not isinstance(ok, ClipFailure) and ok.clip.frames.shape == (T, H, W, 3)
    with pytest.raises(Exception, match="max_clip_memory_bytes"):
        load_spec({**base, "limits": {"max_clip_memory_bytes": 10}})  # below the field's minimum (1024)
