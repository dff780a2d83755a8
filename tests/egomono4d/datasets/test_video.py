"""Frame-accurate segment reads: fixture videos carry each frame's number painted as a block code; the
first frame decoded for an EPIC segment is the annotated one, at 50 and 60 fps, in the video, frame
folder and tar layouts (EPIC frame numbers are 1-based: frame_0000000001.jpg is position 0)."""

from __future__ import annotations

import tarfile
from pathlib import Path

import cv2
import pytest

from egomono4d.datasets.epic_kitchens import find_epic_videos
from egomono4d.datasets.plan import SegmentPlanConfig, plan_segment_clips
from egomono4d.datasets.source import read_source_frames
from egomono4d.datasets.video import probe_video, read_video_segment
from egomono4d.io.annotation import Annotation
from tests.egomono4d.datasets.numbered_video import paint_number, read_number, write_numbered_video


def _segment(video_id: str, start: int, stop: int) -> Annotation:
    return Annotation("epic-kitchens-100", f"{video_id}_7", video_id, start, stop, frame_base=1, verb="open", noun="drawer")


@pytest.mark.parametrize(("video_id", "fps"), [("P01_01", 60), ("P01_101", 50)])
def test_first_decoded_frame_is_the_annotated_one(tmp_path, video_id, fps):
    # frame i of the file shows i + 1 (the EPIC number); keyframes every 48 frames, so the segment
    # starts mid-GOP and the reader must seek back and count by timestamp
    write_numbered_video(tmp_path / "P01" / "videos" / f"{video_id}.MP4", 10 * fps, fps, gop=48, first=1)
    sources = find_epic_videos(tmp_path, [video_id])
    assert (sources[video_id].num_frames, sources[video_id].fps) == (10 * fps, fps)
    start, stop = 7 * fps + 13, 8 * fps + 2  # 1-based, inclusive
    plan = plan_segment_clips([_segment(video_id, start, stop)], sources, SegmentPlanConfig(target_fps=fps / 2))
    (clip,) = plan.clips
    frames, problems = read_source_frames(sources[video_id], list(clip.positions))
    assert problems == []
    numbers = [read_number(frames[p]) for p in clip.positions]
    assert numbers[0] == start
    assert numbers == list(range(start, stop + 1, 2))


def test_segment_past_the_real_end_is_named(tmp_path):
    path = write_numbered_video(tmp_path / "v.mp4", 60, 30, gop=10)
    frames = read_video_segment(path, [55, 58, 59, 60, 61])
    assert {p: read_number(f) for p, f in frames.items()} == {55: 55, 58: 58, 59: 59}


def test_frame_folder_and_tar_layouts_read_the_same_frames(tmp_path):
    folder = tmp_path / "P02" / "rgb_frames" / "P02_03"
    folder.mkdir(parents=True)
    for n in range(1, 41):
        cv2.imwrite(str(folder / f"frame_{n:010d}.jpg"), paint_number(n))
    tar_root = tmp_path / "tarred"
    (tar_root / "P02" / "rgb_frames").mkdir(parents=True)
    with tarfile.open(tar_root / "P02" / "rgb_frames" / "P02_03.tar", "w") as tar:
        for path in sorted(folder.iterdir()):
            tar.add(path, arcname=f"./{path.name}")
    for root, kind in ((tmp_path, "frames"), (tar_root, "tar")):
        source = find_epic_videos(root, ["P02_03"])["P02_03"]
        assert (source.kind, source.num_frames, source.fps) == (kind, 40, 60.0)
        (clip,) = plan_segment_clips([_segment("P02_03", 21, 30)], {"P02_03": source}, SegmentPlanConfig()).clips
        frames, problems = read_source_frames(source, list(clip.positions))
        assert problems == [] and [read_number(frames[p]) for p in clip.positions] == list(range(21, 31))


def test_unreadable_video_is_a_named_missing_video(tmp_path):
    bad = tmp_path / "P05" / "videos" / "P05_01.MP4"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a video at all" * 10)
    source = find_epic_videos(tmp_path, ["P05_01"])["P05_01"]
    assert "P05_01.MP4: cannot open this video" in source.error
    plan = plan_segment_clips([_segment("P05_01", 1, 30)], {"P05_01": source}, SegmentPlanConfig())
    assert plan.clips == [] and plan.counts["missing_video"] == 1
    assert "cannot open this video" in plan.issues[0].message
    with pytest.raises(ValueError, match="no such video file"):
        probe_video(tmp_path / "absent.mp4")


def test_missing_frame_files_are_named(tmp_path):
    folder = tmp_path / "P02" / "rgb_frames" / "P02_04"
    folder.mkdir(parents=True)
    for n in range(1, 11):
        cv2.imwrite(str(folder / f"frame_{n:010d}.jpg"), paint_number(n))
    (folder / "frame_0000000005.jpg").unlink()
    (folder / "frame_0000000006.jpg").write_bytes(b"broken")
    source = find_epic_videos(tmp_path, ["P02_04"])["P02_04"]
    frames, problems = read_source_frames(source, list(range(3, 8)))
    assert sorted(frames) == [3, 6, 7] and [read_number(frames[p]) for p in (3, 6, 7)] == [4, 7, 8]
    assert [Path(p.split(":")[0]).name for p in problems] == ["frame_0000000005.jpg", "frame_0000000006.jpg"]


def test_missing_pyav_names_the_extra(monkeypatch):
    import sys

    from egomono4d.datasets.video import require_av

    monkeypatch.setitem(sys.modules, "av", None)
    with pytest.raises(ImportError, match=r"egomono4d\[video\]"):
        require_av()


def test_a_zero_based_frame_folder_is_read_by_position_and_named(tmp_path):
    folder = tmp_path / "P03" / "rgb_frames" / "P03_02"
    folder.mkdir(parents=True)
    for n in range(12):  # extracted 0-based: frame_0000000000.jpg is the first frame
        cv2.imwrite(str(folder / f"frame_{n:010d}.jpg"), paint_number(n))
    source = find_epic_videos(tmp_path, ["P03_02"])["P03_02"]
    assert (source.first_number, source.num_frames) == (0, 12)
    plan = plan_segment_clips([_segment("P03_02", 5, 9)], {"P03_02": source}, SegmentPlanConfig())
    (clip,) = plan.clips
    assert plan.counts["frame_base_mismatch"] == 1 and "numbered from 0" in plan.issues[0].message
    frames, _ = read_source_frames(source, list(clip.positions))
    # EPIC frame 5 (1-based) is the fifth frame: file frame_0000000004.jpg here
    assert [read_number(frames[p]) for p in clip.positions] == [4, 5, 6, 7, 8]
