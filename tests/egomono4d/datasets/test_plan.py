"""The clip plan of an EPIC-KITCHENS-100 annotation file (official columns, 1-based frames, 60 and 50 fps
videos) and of Ego4D narrations / FHO actions equals a hand-written expectation; every edge case is a
named, counted issue and the rest is planned."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from egomono4d.datasets.ego4d import read_ego4d_fho, read_ego4d_metadata, read_ego4d_narrations
from egomono4d.datasets.epic_kitchens import find_epic_videos, nominal_fps, read_epic_annotations
from egomono4d.datasets.plan import SegmentPlanConfig, plan_segment_clips
from egomono4d.datasets.source import SourceVideo

FIXTURES = Path(__file__).parent / "fixtures"
EPIC_CSV = FIXTURES / "EPIC_100_train.csv"


def _epic_videos() -> dict[str, SourceVideo]:
    # P01_01: EK-55, 60 fps, 300 frames; P01_101: extension, 50 fps, 400 frames; P03_01 is nominally 60 fps
    # but really 30 fps; P02_01 is not on disk
    return {
        "P01_01": SourceVideo("P01_01", "video", "P01_01.MP4", 300, 60.0, 60.0),
        "P01_101": SourceVideo("P01_101", "video", "P01_101.MP4", 400, 50.0, 50.0),
        "P03_01": SourceVideo("P03_01", "video", "P03_01.MP4", 300, 30.0, 60.0),
        "P02_01": SourceVideo.missing("P02_01", [Path("P02/videos/P02_01.MP4")], 60.0),
    }


def test_epic_reader_reads_the_official_columns():
    annotations, issues = read_epic_annotations(EPIC_CSV)
    assert issues == [] and len(annotations) == 11
    second = annotations[1]
    assert (second.annotation_id, second.participant_id, second.video_id) == ("P01_01_1", "P01", "P01_01")
    assert (second.start_frame, second.stop_frame, second.frame_base) == (55, 120, 1)
    assert (second.start_time, second.stop_time) == pytest.approx((0.9, 1.983))
    assert (second.verb, second.verb_class, second.noun, second.noun_class) == ("take", 0, "knife", 4)
    assert second.all_nouns == ("knife", "drawer") and second.all_noun_classes == (4, 8)
    assert second.split == "train" and second.instruction == "take knife"
    assert annotations[5].narration == "ouvrir le tiroir – café"
    only = read_epic_annotations(EPIC_CSV, videos=["P03_01"])[0]
    assert [a.annotation_id for a in only] == ["P03_01_0"]
    assert (nominal_fps("P01_01"), nominal_fps("P01_101")) == (60.0, 50.0)


def test_epic_clip_plan_equals_the_hand_written_one():
    annotations, _ = read_epic_annotations(EPIC_CSV)
    config = SegmentPlanConfig(context_before=0.1, target_fps=10, max_seconds=1.5, overlap_seconds=0.2, min_frames=4)
    plan = plan_segment_clips(annotations, _epic_videos(), config)
    # By hand: position = frame - 1; context 0.1 s = 6 frames at 60 fps, 5 at 50, 3 at 30; step = fps / 10.
    expected = {
        "P01_01-000000030-P01_01_0": (range(24, 60, 6), 10.0),  # frames 31-60
        "P01_01-000000054-P01_01_1": (range(48, 120, 6), 10.0),  # overlaps _0, kept
        "P01_01-000000270-P01_01_3": (range(264, 300, 6), 10.0),  # 271-330 cut at the video's end (300)
        "P01_101-000000000-P01_101_1": (range(0, 30, 5), 10.0),  # start_frame 0 in a 1-based file: clamped
        "P01_101-000000050-P01_101_0": (range(45, 76, 5), 10.0),
        # 251-400: 31 frames at 10 fps > 1.5 s: parts of 15 frames overlapping by 2, the last moved back
        "P01_101-000000250-P01_101_3-part00": (range(245, 320, 5), 10.0),
        "P01_101-000000250-P01_101_3-part01": (range(310, 385, 5), 10.0),
        "P01_101-000000250-P01_101_3-part02": (range(325, 400, 5), 10.0),
        # 30 fps where 60 is nominal: located by the timestamps (1.0-2.0 s → 30-60), step 3
        "P03_01-000000030-P03_01_0": (range(27, 61, 3), 10.0),
    }
    assert [c.key for c in plan.clips] == sorted(expected)
    for clip in plan.clips:
        positions, fps = expected[clip.key]
        assert clip.positions == tuple(positions), clip.key
        assert clip.fps == pytest.approx(fps)
    parts = [c.annotation for c in plan.clips if "P01_101_3" in c.key]
    assert [(p.part, p.num_parts, p.parent_id) for p in parts] == [
        (i, 3, "P01_101-000000250-P01_101_3") for i in range(3)
    ]
    assert plan.counts == {
        "duplicate_annotation": 0, "fps_differs_from_nominal": 1, "frame_base_mismatch": 1, "invalid_action": 0,
        "missing_video": 1, "non_ascii_narration": 1, "overlapping_segments": 1, "past_video_end": 1,
        "split_long": 1, "stop_before_start": 1, "too_short": 1, "truncated_at_video_end": 1, "unparsable_row": 0,
    }  # fmt: skip
    named = {i.kind: i.annotation_id for i in plan.issues}
    assert named["missing_video"] == "P02_01_0" and named["stop_before_start"] == "P01_01_2"
    assert named["past_video_end"] == "P01_01_4" and named["too_short"] == "P01_101_2"
    assert named["overlapping_segments"] == "P01_01_1" and named["non_ascii_narration"] == "P01_101_0"
    assert "P02_01" in next(i.message for i in plan.issues if i.kind == "missing_video")
    # the plan is a pure function: same inputs, same plan
    assert plan_segment_clips(list(reversed(annotations)), _epic_videos(), config).clips == plan.clips


def test_epic_unparsable_row_and_missing_columns_are_named(tmp_path):
    bad = tmp_path / "EPIC_100_validation.csv"
    lines = EPIC_CSV.read_text(encoding="utf-8").splitlines()
    bad.write_text("\n".join([lines[0], lines[1], lines[2].replace(",55,", ",fifty-five,")]) + "\n", encoding="utf-8")
    annotations, issues = read_epic_annotations(bad)
    assert [a.annotation_id for a in annotations] == ["P01_01_0"] and annotations[0].split == "validation"
    assert [(i.kind, i.annotation_id) for i in issues] == [("unparsable_row", "P01_01_1")]
    assert "EPIC_100_validation.csv:3" in issues[0].message
    # the test split's timestamps: segments without language, read with blank text
    test = tmp_path / "EPIC_100_test_timestamps.csv"
    test.write_text("narration_id,participant_id,video_id,start_timestamp,stop_timestamp,start_frame,stop_frame\n"
                    "P01_11_0,P01,P01_11,00:00:00.500,00:00:01.000,31,60\n")  # fmt: skip
    (segment,), none = read_epic_annotations(test)
    assert none == [] and (segment.start_frame, segment.split, segment.verb, segment.instruction) == (31, "test", "", "")
    (tmp_path / "EPIC_100_train_no_text.csv").write_text(test.read_text())
    with pytest.raises(ValueError, match=r"missing column\(s\) narration_timestamp"):
        read_epic_annotations(tmp_path / "EPIC_100_train_no_text.csv")
    (tmp_path / "short.csv").write_text("narration_id,video_id\nx,y\n")
    with pytest.raises(ValueError, match=r"short.csv: missing column\(s\) participant_id"):
        read_epic_annotations(tmp_path / "short.csv")


def test_epic_layouts_are_found_and_video_info_fps_wins(tmp_path):
    (tmp_path / "P01" / "rgb_frames" / "P01_01").mkdir(parents=True)
    for n in range(1, 8):
        (tmp_path / "P01" / "rgb_frames" / "P01_01" / f"frame_{n:010d}.jpg").write_bytes(b"")
    (tmp_path / "EPIC_100_video_info.csv").write_text("video_id,duration,fps,resolution\nP01_01,0.1,59.94,456x256\n")
    found = find_epic_videos(tmp_path, ["P01_01", "P04_02"])
    assert (found["P01_01"].kind, found["P01_01"].num_frames, found["P01_01"].fps) == ("frames", 7, 59.94)
    assert found["P04_02"].error.startswith("video P04_02: not found") and "P04/videos/P04_02.MP4" in found["P04_02"].error


def _ego4d_fixture(root: Path) -> None:
    (root / "v2" / "annotations").mkdir(parents=True)
    (root / "ego4d.json").write_text(json.dumps({"videos": [
        {"video_uid": "0a1b-video", "duration_sec": 20.0, "video_metadata": {"fps": 30.0, "num_frames": 600}},
    ]}))  # fmt: skip
    (root / "v2" / "annotations" / "narration.json").write_text(json.dumps({"0a1b-video": {
        "narration_pass_1": {"narrations": [
            {"timestamp_sec": 2.0, "timestamp_frame": 60, "narration_text": "#C C opens the drawer", "annotation_uid": "n-0001"},
            {"timestamp_sec": 19.9, "timestamp_frame": 597, "narration_text": "#C C closes the drawer", "annotation_uid": "n-0002"},
            {"timestamp_sec": 0.2, "timestamp_frame": 6, "narration_text": "#C C looks around", "annotation_uid": "n-0003"},
        ]},
        "narration_pass_2": {"narrations": [
            {"timestamp_sec": 5.0, "timestamp_frame": 150, "narration_text": "#C C picks a cup", "annotation_uid": "n-0101"},
        ]},
    }}))  # fmt: skip
    (root / "v2" / "annotations" / "fho_main.json").write_text(json.dumps({"videos": [{
        "video_uid": "0a1b-video", "annotated_intervals": [{"clip_uid": "c-01", "narrated_actions": [
            {"narration_annotation_uid": "fho-1", "narration_text": "#C C opens the drawer", "start_sec": 1.5,
             "end_sec": 3.5, "start_frame": 45, "end_frame": 105, "structured_verb": "open", "is_valid_action": True,
             "is_rejected": False, "critical_frames": {"pre_frame": 50, "contact_frame": 60, "pnr_frame": 70, "post_frame": 100},
             "frames": [{"boxes": [{"object_type": "object_of_change", "structured_noun": "drawer"}]}]},
            {"narration_annotation_uid": "fho-2", "narration_text": "#C C waves", "start_sec": 6, "end_sec": 7,
             "start_frame": 180, "end_frame": 210, "is_valid_action": False, "is_rejected": False},
            {"narration_annotation_uid": "fho-3", "narration_text": "#C C taps", "start_sec": 8, "end_sec": 9,
             "start_frame": 240, "end_frame": 270, "is_valid_action": True, "is_invalid_annotation": True},
        ]}],
    }]}))  # fmt: skip


def test_ego4d_narration_windows_and_fho_actions(tmp_path):
    _ego4d_fixture(tmp_path)
    metadata = read_ego4d_metadata(tmp_path / "ego4d.json")
    narrations, issues = read_ego4d_narrations(tmp_path / "v2/annotations/narration.json", metadata,
                                               before=1.0, after=0.5, passes=("narration_pass_1", "narration_pass_2"))  # fmt: skip
    assert issues == [] and [a.annotation_id for a in narrations] == ["n-0001", "n-0002", "n-0003", "n-0101"]
    assert (narrations[2].start_frame, narrations[2].start_time) == (0, 0.0)  # clipped at the video's start
    videos = {"0a1b-video": SourceVideo("0a1b-video", "video", "x.mp4", 600, 30.0, 30.0)}
    plan = plan_segment_clips(narrations, videos, SegmentPlanConfig(target_fps=15, min_frames=4))
    # 60 ± (30, 15) frames, step 2; 597 + 15 runs past the 600-frame video: cut at 599
    assert {c.key: c.positions for c in plan.clips} == {
        "0a1b-video-000000030-n-0001": tuple(range(30, 76, 2)),
        "0a1b-video-000000120-n-0101": tuple(range(120, 166, 2)),
        "0a1b-video-000000567-n-0002": tuple(range(567, 600, 2)),
        "0a1b-video-000000000-n-0003": tuple(range(0, 22, 2)),  # 6 + 15
    }
    assert plan.counts["truncated_at_video_end"] == 1 and plan.counts["frame_base_mismatch"] == 0
    fho, fho_issues = read_ego4d_fho(tmp_path / "v2/annotations/fho_main.json")
    assert [(i.kind, i.annotation_id) for i in fho_issues] == [("invalid_action", "fho-2"), ("invalid_action", "fho-3")]
    (action,) = fho
    assert (action.verb, action.noun, action.instruction) == ("open", "drawer", "open drawer")
    assert action.critical_frames == {"pre_frame": 50, "contact_frame": 60, "pnr_frame": 70, "post_frame": 100}
    (clip,) = plan_segment_clips(fho, videos, SegmentPlanConfig()).clips
    assert clip.positions == tuple(range(45, 106)) and clip.annotation.critical_frames["pnr_frame"] == 70


def test_plan_config_refuses_nonsense():
    with pytest.raises(ValueError, match="min_frames must be >= 2"):
        SegmentPlanConfig(min_frames=1)
    with pytest.raises(ValueError, match="target_fps must be > 0"):
        SegmentPlanConfig(target_fps=0)
