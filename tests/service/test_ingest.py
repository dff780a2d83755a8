"""`shards make`: frame folders, a test-written mp4, depth folders, broken inputs, reruns, Ray tasks."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from egomono4d.io.shard_codec import read_shard
from service.ingest import IngestConfig, Preprocessing, discover, make_shards, plan_clips, read_index
from tests.tolerances import F64_RTOL

H, W = 40, 56


def _frame(t: int) -> np.ndarray:
    """A frame whose mean colour encodes its index (survives JPEG and resizing)."""
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = 10 * t
    image[..., 1] = 255 - 10 * t
    image[:, : W // 2, 2] = 200
    return image


def _write_folder(folder: Path, count: int, start: int = 1) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for t in range(count):
        cv2.imwrite(str(folder / f"frame_{start + t:010d}.jpg"), cv2.cvtColor(_frame(t), cv2.COLOR_RGB2BGR))


def _clips(output: Path) -> dict:
    out = {}
    for tar in sorted(output.glob("*.tar")):
        for clip in read_shard(str(tar)):
            assert not hasattr(clip, "reason"), clip
            out[clip.key] = clip
    return out


@pytest.fixture
def epic(tmp_path) -> Path:
    root = tmp_path / "rgb_frames"
    _write_folder(root / "P01" / "P01_01", 11)
    _write_folder(root / "P02" / "P02_03", 6, start=100)
    return root


def test_epic_layout_native(epic, tmp_path):
    sequences, problems = discover([epic], fps=60)
    assert problems == [] and [s.name for s in sequences] == ["P01/P01_01", "P02/P02_03"]
    cfg = IngestConfig(clip_length=4, frame_step=2, preprocessing=Preprocessing("native"), clips_per_shard=2)
    report = make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", log=lambda *_: None)
    clips = _clips(tmp_path / "out")
    # P01: 11 frames, step 2 -> kept 0,2,..,10 (6) -> clip [0,2,4,6] + tail [8,10] (< 4, dropped)
    # P02: 6 frames, step 2 -> [0,2,4] (< 4) dropped
    assert sorted(clips) == ["P01-P01_01-0000001"]  # key: the first frame's number in its file name
    clip = clips["P01-P01_01-0000001"]
    assert clip.frames.shape == (4, H, W, 3)
    np.testing.assert_allclose(clip.frames[:, :, :, 0].mean((1, 2)), [0, 20, 40, 60], atol=3)
    assert clip.metadata.fps == pytest.approx(30.0) and clip.metadata.start_frame == 1
    assert clip.metadata.extra["frame_indices"] == [1, 3, 5, 7]  # frame_0000000001.jpg, …3, …5, …7
    index = read_index(tmp_path / "out")
    assert index["num_clips"] == 1 and index["num_frames"] == 4 and index["shards"][0]["name"] == "clips-000000.tar"
    assert report.num_clips == 1


def test_reference_preprocessing_and_intrinsics(epic, tmp_path):
    K = np.array([[50.0, 0, 28.0], [0, 45.0, 20.0], [0, 0, 1]])
    (tmp_path / "K.json").write_text(json.dumps({"fx": 50.0, "fy": 45.0, "cx": 28.0, "cy": 20.0}))
    from service.ingest import load_intrinsics

    sequences, _ = discover([epic / "P01"], intrinsics=load_intrinsics(tmp_path / "K.json"))
    cfg = IngestConfig(clip_length=5, clip_stride=3, min_clip_frames=5)
    make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", log=lambda *_: None)
    clips = _clips(tmp_path / "out")
    # 11 frames, length 5, stride 3 -> starts at positions 0, 3, 6 = frames numbered 1, 4, 7
    assert sorted(clips) == ["P01_01-0000001", "P01_01-0000004", "P01_01-0000007"]
    clip = clips["P01_01-0000004"]
    assert clip.frames.shape == (5, 288, 384, 3)
    sx, sy = 400 / W, 300 / H
    expected = np.array([[K[0, 0] * sx, 0, K[0, 2] * sx - 8], [0, K[1, 1] * sy, K[1, 2] * sy - 6], [0, 0, 1]])
    np.testing.assert_allclose(clip.metadata.intrinsics, expected, rtol=F64_RTOL)
    # the left half is blue: after resize + centre crop the boundary sits at 200 - 8 = 192
    assert clip.frames[0, 100, 180, 2] > 150 and clip.frames[0, 100, 200, 2] < 50


def test_video_input_with_target_fps(tmp_path):
    path = tmp_path / "videos" / "cam0.mp4"
    path.parent.mkdir()
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 20.0, (W, H))
    assert writer.isOpened()
    for t in range(12):
        writer.write(cv2.cvtColor(_frame(t), cv2.COLOR_RGB2BGR))
    writer.release()
    sequences, problems = discover([tmp_path / "videos"])
    assert problems == [] and sequences[0].num_frames == 12 and sequences[0].fps == pytest.approx(20.0)
    cfg = IngestConfig(clip_length=3, target_fps=10.0, preprocessing=Preprocessing("native"))
    make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", log=lambda *_: None, )
    clips = _clips(tmp_path / "out")
    # step round(20/10) = 2 -> frames 0,2,...,10 -> clips starting at 0 and 6
    assert sorted(clips) == ["cam0-0000000", "cam0-0000006"]
    clip = clips["cam0-0000006"]
    assert clip.metadata.fps == pytest.approx(10.0) and clip.metadata.source_video.endswith("cam0.mp4")
    np.testing.assert_allclose(clip.frames[:, :, :, 0].mean((1, 2)), [60, 80, 100], atol=6)


def test_depth_folder_npy_and_png(epic, tmp_path):
    depth_root = tmp_path / "depth"
    for t, image in enumerate(sorted((epic / "P02" / "P02_03").glob("*.jpg"))):
        folder = depth_root / "P02" / "P02_03"
        folder.mkdir(parents=True, exist_ok=True)
        depth = np.full((H, W), 1.0 + 0.25 * t, np.float32)
        if t % 2:
            cv2.imwrite(str(folder / f"{image.stem}.png"), np.round(depth * 1000).astype(np.uint16))
        else:
            np.save(folder / f"{image.stem}.npy", depth)
    sequences, _ = discover([epic], depth_root=depth_root)
    p02 = [s for s in sequences if s.name == "P02/P02_03"]
    cfg = IngestConfig(clip_length=6, preprocessing=Preprocessing("native"))
    make_shards(p02, cfg, str(tmp_path / "out"), executor="local", log=lambda *_: None)
    clip = _clips(tmp_path / "out")["P02-P02_03-0000100"]
    np.testing.assert_allclose(clip.depth[:, 0, 0], 1.0 + 0.25 * np.arange(6), atol=1e-6)


def test_broken_inputs_are_reported_by_name_and_skipped(epic, tmp_path):
    broken = sorted((epic / "P01" / "P01_01").glob("*.jpg"))[2]
    broken.write_bytes(b"not a jpeg")
    (tmp_path / "bad.mp4").write_bytes(b"\x00" * 100)
    sequences, problems = discover([epic, tmp_path / "bad.mp4", tmp_path / "missing"])
    assert any("bad.mp4" in p for p in problems) and any("missing" in p for p in problems)
    cfg = IngestConfig(clip_length=4, min_clip_frames=3, preprocessing=Preprocessing("native"))
    report = make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", problems=problems,
                         log=lambda *_: None)  # fmt: skip
    assert any(str(broken) in p for p in report.problems)
    clips = _clips(tmp_path / "out")
    first = clips["P01-P01_01-0000001"]
    assert first.num_frames == 3 and first.metadata.extra["dropped_frames"] == [str(broken)]
    assert "P02-P02_03-0000100" in clips  # the other sequence goes on
    assert any("bad.mp4" in p for p in read_index(tmp_path / "out")["problems"])


def test_rerun_skips_finished_shards_and_redoes_changed_ones(epic, tmp_path):
    sequences, _ = discover([epic])
    cfg = IngestConfig(clip_length=4, clips_per_shard=1, preprocessing=Preprocessing("native"))
    out = str(tmp_path / "out")
    first = make_shards(sequences, cfg, out, executor="local", log=lambda *_: None)
    assert len(first.written) == 3 and first.skipped == []
    (tmp_path / "out" / "clips-000001.tar").unlink()  # a shard lost (or never finished)
    second = make_shards(sequences, cfg, out, executor="local", log=lambda *_: None)
    assert second.written == ["clips-000001.tar"] and len(second.skipped) == 2
    assert [s["name"] for s in second.shards] == [s["name"] for s in first.shards]
    changed = make_shards(sequences, IngestConfig(clip_length=4, clips_per_shard=1, preprocessing=Preprocessing("native"),
                                                  jpeg_quality=80), out, executor="local", log=lambda *_: None)  # fmt: skip
    assert len(changed.written) == 3


def test_plan_is_deterministic_and_validates(epic):
    sequences, _ = discover([epic])
    a = plan_clips(sequences, IngestConfig(clip_length=4))
    b = plan_clips(discover([epic])[0], IngestConfig(clip_length=4))
    assert [c.key for c in a] == [c.key for c in b] == [
        "P01-P01_01-0000001", "P01-P01_01-0000005", "P02-P02_03-0000100",  # 11 frames: tail 8..10 < 4 dropped
    ]  # fmt: skip
    swapped = discover([epic / "P02", epic / "P01"])[0]  # sequences come out sorted by name
    assert [s.name for s in swapped] == ["P01_01", "P02_03"]
    with pytest.raises(ValueError, match="clip_length must be >= 2"):
        IngestConfig(clip_length=1)
    with pytest.raises(ValueError, match="min_clip_frames"):
        IngestConfig(clip_length=4, min_clip_frames=1)


def test_bad_intrinsics_file_names_the_file(tmp_path):
    from service.ingest import load_intrinsics

    (tmp_path / "K.json").write_text(json.dumps({"fx": 1.0}))
    with pytest.raises(ValueError, match=r"K\.json.*missing"):
        load_intrinsics(tmp_path / "K.json")


@pytest.mark.ray
def test_ray_tasks_write_the_same_shards(epic, tmp_path, ray_cluster):
    sequences, _ = discover([epic])
    cfg = IngestConfig(clip_length=4, clips_per_shard=1, preprocessing=Preprocessing("native"))
    on_ray = make_shards(sequences, cfg, str(tmp_path / "ray"), executor="ray", log=lambda *_: None)
    local = make_shards(sequences, cfg, str(tmp_path / "local"), executor="local", log=lambda *_: None)
    assert [s["name"] for s in on_ray.shards] == [s["name"] for s in local.shards]
    for a, b in zip(on_ray.shards, local.shards):
        assert a["keys"] == b["keys"] and a["digest"] == b["digest"]
        assert (tmp_path / "ray" / a["name"]).read_bytes() == (tmp_path / "local" / b["name"]).read_bytes()


def test_target_shard_size_groups_clips(epic, tmp_path):
    from service.ingest.make import estimate_frame_bytes

    sequences, _ = discover([epic])
    native = Preprocessing("native")
    per_frame = estimate_frame_bytes(sequences, IngestConfig(preprocessing=native))
    assert 500 < per_frame < 50_000  # one small JPEG frame (+ header slack)
    # room for ~2 clips of 4 frames per shard
    cfg = IngestConfig(clip_length=4, preprocessing=native, target_shard_mb=2.5 * 4 * per_frame / 1e6)
    report = make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", log=lambda *_: None)
    assert [s["clips"] for s in report.shards] == [2, 1]
    assert all(s["bytes"] <= 2.5 * 4 * per_frame + 20_000 for s in report.shards)


def test_frame_numbers_come_from_file_names(tmp_path):
    """Epic-Kitchens names `frame_0000015420.jpg` → key `…-0015420`, start_frame 15420 (not the folder position 0)."""
    from service.ingest.sources import frame_numbers

    _write_folder(tmp_path / "epic" / "P01" / "P01_01", 12, start=15420)
    sequences, _ = discover([tmp_path / "epic"])
    assert sequences[0].numbers == list(range(15420, 15432))
    cfg = IngestConfig(clip_length=4, frame_step=2, min_clip_frames=2, preprocessing=Preprocessing("native"))
    make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", log=lambda *_: None)
    clips = _clips(tmp_path / "out")
    # step 2 keeps positions 0,2,..,10 -> clips [0,2,4,6] and the tail [8,10] = frames 15420… and 15428…
    assert sorted(clips) == ["P01-P01_01-0015420", "P01-P01_01-0015428"]
    assert clips["P01-P01_01-0015428"].metadata.start_frame == 15428
    assert clips["P01-P01_01-0015420"].metadata.extra["frame_indices"] == [15420, 15422, 15424, 15426]
    # the frames are the right files: the mean colour encodes the position written
    np.testing.assert_allclose(clips["P01-P01_01-0015428"].frames[:, :, :, 0].mean((1, 2)), [80, 100], atol=3)
    # names that do not number the frames (repeats, missing digits) fall back to positions
    assert frame_numbers([Path("a_1_cam3.jpg"), Path("a_2_cam3.jpg")]) is None
    assert frame_numbers([Path("x.jpg"), Path("y.jpg")]) is None
    assert frame_numbers([Path("P01_01_000042.png"), Path("P01_01_000043.png")]) == [42, 43]


def test_dropped_short_tails_are_counted_in_the_index(epic, tmp_path):
    sequences, _ = discover([epic], fps=60)
    cfg = IngestConfig(clip_length=4, frame_step=2, preprocessing=Preprocessing("native"), clips_per_shard=2)
    said = []
    make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", log=said.append, progress=False)
    index = read_index(tmp_path / "out")
    # P01: kept 0,2,..,10 -> clip [0..6] + a tail of 2 (dropped); P02: 3 frames < 4 (dropped)
    assert index["dropped_short_tails"]["count"] == 2
    assert [m.split(":")[0] for m in index["dropped_short_tails"]["clips"]] == ["P01/P01_01", "P02/P02_03"]
    assert any("2 tail clip(s) shorter than min_clip_frames=4 dropped" in line for line in said)


def test_video_inputs_are_read_frame_accurately(tmp_path):
    from tests.egomono4d.datasets.numbered_video import read_number, write_numbered_video

    video = write_numbered_video(tmp_path / "videos" / "long.mp4", 200, 50, gop=48)
    sequences, problems = discover([tmp_path / "videos"])
    assert problems == [] and sequences[0].num_frames == 200
    cfg = IngestConfig(clip_length=10, clip_stride=37, preprocessing=Preprocessing("native"), frame_format="png")
    make_shards(sequences, cfg, str(tmp_path / "out"), executor="local", log=lambda *_: None, progress=False)
    clips = _clips(tmp_path / "out")
    assert video.exists() and sorted(c.metadata.start_frame for c in clips.values()) == [0, 37, 74, 111, 148, 185]
    for clip in clips.values():  # mid-GOP starts: the seek lands on the right frame
        first = clip.metadata.start_frame
        assert [read_number(f) for f in clip.frames] == list(range(first, first + 10))
