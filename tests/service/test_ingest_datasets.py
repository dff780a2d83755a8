"""`shards make --dataset`: EPIC-KITCHENS-100 / Ego4D fixture trees in the publishers' layouts (numbered
H.264 videos at 60 and 50 fps, the official CSV columns / JSON keys) → one clip per segment, read back
with tarfile + json (not the project's shard reader): the first frame is the annotated one, the
annotation rides in `{key}.json`, every edge case is counted by name in index.json, reruns skip."""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.cli.main import main
from tests.egomono4d.datasets.numbered_video import read_number, write_numbered_video

FIXTURES = Path(__file__).parents[1] / "egomono4d" / "datasets" / "fixtures"


def _read_tars(folder: Path) -> dict[str, dict]:
    """{key: {"json": dict, "frames": [(H, W, 3) RGB]}} straight from the tars."""
    out: dict[str, dict] = {}
    for path in sorted(folder.glob("*.tar")):
        with tarfile.open(path) as tar:
            for member in tar.getmembers():
                key, _, ext = member.name.partition(".")
                data = tar.extractfile(member).read()
                entry = out.setdefault(key, {"frames": {}})
                if ext == "json":
                    entry["json"] = json.loads(data.decode("utf-8"))
                elif ext.endswith("jpg") or ext.endswith("png"):
                    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                    entry["frames"][ext] = image[..., ::-1]
    for entry in out.values():
        entry["frames"] = [entry["frames"][k] for k in sorted(entry["frames"])]
    return out


@pytest.fixture
def epic_root(tmp_path) -> Path:
    root = tmp_path / "EPIC-KITCHENS"
    write_numbered_video(root / "P01" / "videos" / "P01_01.MP4", 300, 60, gop=40, first=1)
    write_numbered_video(root / "P01" / "videos" / "P01_101.MP4", 400, 50, gop=40, first=1)
    write_numbered_video(root / "P03" / "videos" / "P03_01.MP4", 300, 30, gop=40, first=1)  # nominal 60
    (root / "P02" / "videos").mkdir(parents=True)  # P02_01 missing
    shutil.copy(FIXTURES / "EPIC_100_train.csv", root / "EPIC_100_train.csv")
    return root


def _make(root: Path, out: Path, *extra: str) -> int:
    return main(["shards", "make", str(root), "--dataset", "epic-kitchens-100", "--annotations",
                 str(root / "EPIC_100_train.csv"), "-o", str(out), "--keep-native", "--no-ray", "--no-progress",
                 "--target-fps", "10", "--context", "0.1", "0", "--max-seconds", "1.5", "--overlap-seconds", "0.2",
                 "--min-clip-frames", "4", "--frame-format", "png", *extra])  # fmt: skip


def test_epic_dataset_to_shards(epic_root, tmp_path, capsys):
    out = tmp_path / "shards"
    assert _make(epic_root, out, "--dry-run") == 0
    dry = capsys.readouterr()
    assert "epic-kitchens-100: 9 clips, 94 frames from 3 videos" in dry.out and "estimated compute" in dry.out
    assert not out.exists()  # nothing decoded or written
    assert "[missing_video]" in dry.err and "P02_01" in dry.err

    assert _make(epic_root, out) == 0
    capsys.readouterr()
    clips = _read_tars(out)
    assert len(clips) == 9
    # the hand-derived plan of tests/egomono4d/datasets/test_plan.py: first position 24 (frame 25 in 1-based
    # numbering) for P01_01_0 (start_frame 31, 0.1 s = 6 frames of context at 60 fps), step 6
    first = clips["P01_01-000000030-P01_01_0"]
    assert [read_number(f) for f in first["frames"]] == list(range(25, 61, 6))
    meta = first["json"]
    assert meta["fps"] == pytest.approx(10.0) and meta["start_frame"] == 25 and meta["source_video"] == "P01_01"
    a = meta["annotation"]
    assert (a["annotation_id"], a["video_id"], a["participant_id"]) == ("P01_01_0", "P01_01", "P01")
    assert (a["start_frame"], a["stop_frame"], a["verb"], a["noun"], a["verb_class"]) == (31, 60, "open", "drawer", 3)
    french = clips["P01_101-000000050-P01_101_0"]
    assert french["json"]["annotation"]["narration"] == "ouvrir le tiroir – café"
    assert [read_number(f) for f in french["frames"]] == list(range(46, 77, 5))  # 50 fps, step 5
    # 30 fps where EPIC's rule says 60: located by timestamps (1.0 s → position 30), context 3, step 3
    slow = clips["P03_01-000000030-P03_01_0"]
    assert read_number(slow["frames"][0]) == 28
    parts = sorted(k for k in clips if "P01_101_3" in k)
    assert [clips[k]["json"]["annotation"]["part"] for k in parts] == [0, 1, 2]
    assert {clips[k]["json"]["annotation"]["parent_id"] for k in parts} == {"P01_101-000000250-P01_101_3"}

    index = json.loads((out / "index.json").read_text(encoding="utf-8"))
    counts = index["dataset"]["counts"]
    for kind in ("missing_video", "stop_before_start", "past_video_end", "too_short", "truncated_at_video_end",
                 "frame_base_mismatch", "fps_differs_from_nominal", "overlapping_segments", "non_ascii_narration",
                 "split_long"):  # fmt: skip
        assert counts[kind] == 1, kind
    assert index["num_clips"] == 9
    names = {(i["kind"], i["annotation_id"]) for i in index["dataset"]["issues"]}
    assert ("past_video_end", "P01_01_4") in names and ("stop_before_start", "P01_01_2") in names

    # resumable: a rerun writes nothing
    assert _make(epic_root, out) == 0
    assert "1 shards (0 written, 1 already done), 9 clips" in capsys.readouterr().out


def test_epic_dataset_errors_are_named(tmp_path, capsys):
    (tmp_path / "root").mkdir()
    code = main(["shards", "make", str(tmp_path / "root"), "--dataset", "epic-kitchens-100", "-o", str(tmp_path / "o")])
    assert code == 2 and "--annotations" in capsys.readouterr().err
    code = main(["shards", "make", str(tmp_path / "root"), "--dataset", "epic-kitchens-100", "--annotations",
                 str(tmp_path / "nope.csv"), "-o", str(tmp_path / "o")])  # fmt: skip
    assert code == 2 and "nope.csv: cannot open" in capsys.readouterr().err
    code = main(["shards", "make", str(tmp_path / "root"), "--dataset", "hoi4d", "--clip-length", "8", "--fps", "15",
                 "-o", str(tmp_path / "o")])  # fmt: skip
    assert code == 2 and "--clip-length, --fps do not apply" in capsys.readouterr().err


def test_ego4d_narrations_to_shards(tmp_path, capsys):
    root = tmp_path / "ego4d"
    write_numbered_video(root / "v2" / "full_scale" / "vid-1.mp4", 150, 30, gop=30)
    (root / "ego4d.json").write_text(json.dumps({"videos": [
        {"video_uid": "vid-1", "duration_sec": 5.0, "video_metadata": {"fps": 30.0, "num_frames": 150}},
        {"video_uid": "vid-gone", "duration_sec": 5.0, "video_metadata": {"fps": 30.0, "num_frames": 150}},
    ]}))  # fmt: skip
    (root / "v2" / "annotations").mkdir(parents=True)
    (root / "v2" / "annotations" / "narration.json").write_text(json.dumps({
        "vid-1": {"narration_pass_1": {"narrations": [
            {"timestamp_sec": 2.0, "timestamp_frame": 60, "narration_text": "#C C opens the drawer", "annotation_uid": "u-1"}]}},
        "vid-gone": {"narration_pass_1": {"narrations": [
            {"timestamp_sec": 1.0, "timestamp_frame": 30, "narration_text": "#C C waits", "annotation_uid": "u-2"}]}},
    }))  # fmt: skip
    out = tmp_path / "shards"
    code = main(["shards", "make", str(root), "--dataset", "ego4d", "--narrations", "--window", "0.5", "0.5",
                 "-o", str(out), "--keep-native", "--no-ray", "--frame-format", "png"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    clips = _read_tars(out)
    (key,) = clips
    assert key == "vid-1-000000045-u-1"
    assert [read_number(f) for f in clips[key]["frames"]] == list(range(45, 76))
    assert clips[key]["json"]["annotation"]["narration"] == "#C C opens the drawer"
    assert json.loads((out / "index.json").read_text())["dataset"]["counts"]["missing_video"] == 1



def test_dataset_shards_are_sized_by_bytes_and_keep_a_videos_clips_together():
    from egomono4d.datasets.source import SourceVideo
    from service.ingest import ClipPlan, IngestConfig, plan_shards

    videos = {v: SourceVideo(v, "video", f"{v}.MP4", 1000, 50.0) for v in ("P01_01", "P01_02")}
    lengths = [("P01_01", 40), ("P01_01", 30), ("P01_01", 50), ("P01_02", 20), ("P01_02", 60)]
    clips = [ClipPlan(f"{v}-{i:09d}-x", v, list(range(n)), 10.0, source=videos[v]) for i, (v, n) in enumerate(lengths)]
    # 1 MB per frame, 100 MB shards: 40+30 | 50+20 | 60 — consecutive clips (sorted by key: video, time)
    shards = plan_shards(clips, IngestConfig(target_shard_mb=100), frame_bytes=1_000_000)
    assert [[len(c.indices) for c in s.clips] for s in shards] == [[40, 30], [50, 20], [60]]
    assert [s.name for s in shards] == ["clips-000000.tar", "clips-000001.tar", "clips-000002.tar"]
    assert [c.key for s in shards for c in s.clips] == [c.key for c in clips]


def test_dry_run_budget_from_a_bench_result(epic_root, tmp_path, capsys):
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"pipeline": {"replicas_1": {"end_to_end_fps": 20.0}}}))
    assert _make(epic_root, tmp_path / "o", "--dry-run") == 0
    assert "at 0.25 s/frame (assumed;" in capsys.readouterr().out
    assert _make(epic_root, tmp_path / "o", "--dry-run", "--bench-json", str(bench)) == 0
    # 94 frames x 1/20 s = 4.7 s = 0.0013 h
    assert f"estimated compute: 0.00 replica-hours at 0.05 s/frame (measured: {bench})" in capsys.readouterr().out
    bench.write_text("{}")
    assert _make(epic_root, tmp_path / "o", "--dry-run", "--bench-json", str(bench)) == 2
    assert "no positive end_to_end_fps" in capsys.readouterr().err


@pytest.mark.ray
def test_dataset_shards_on_ray_tasks_equal_the_local_ones(epic_root, tmp_path, ray_cluster):
    from egomono4d.datasets.plan import SegmentPlanConfig
    from service.ingest import IngestConfig, Preprocessing, make_shards
    from service.ingest.datasets import EpicKitchensConfig, get_dataset_plan

    cfg = EpicKitchensConfig(root=str(epic_root), annotations=(str(epic_root / "EPIC_100_train.csv"),))
    plan = get_dataset_plan(cfg, SegmentPlanConfig(target_fps=10, min_frames=4))
    ingest = IngestConfig(preprocessing=Preprocessing("native"), clips_per_shard=3, frame_format="png")
    reports = {ex: make_shards([], ingest, str(tmp_path / ex), executor=ex, clips=plan.clips, dataset=plan.report(),
                               log=lambda *_: None, progress=False) for ex in ("ray", "local")}  # fmt: skip
    assert len(reports["ray"].shards) == 3
    for a, b in zip(reports["ray"].shards, reports["local"].shards):
        assert a["keys"] == b["keys"] and a["digest"] == b["digest"]
        assert (tmp_path / "ray" / a["name"]).read_bytes() == (tmp_path / "local" / b["name"]).read_bytes()


def test_ego4d_fho_in_the_canonical_clips(tmp_path, capsys):
    root = tmp_path / "ego4d"
    write_numbered_video(root / "v2" / "clips" / "clip-7.mp4", 300, 30, gop=30)  # only the canonical clip
    (root / "ego4d.json").write_text(json.dumps({"videos": [{"video_uid": "vid-9", "video_metadata": {"fps": 30.0}}]}))
    (root / "v2" / "annotations").mkdir(parents=True)
    (root / "v2" / "annotations" / "fho_main.json").write_text(json.dumps({"videos": [{
        "video_uid": "vid-9", "annotated_intervals": [{"clip_uid": "clip-7", "narrated_actions": [{
            "narration_annotation_uid": "fho-9", "narration_text": "#C C opens the tap", "structured_verb": "open",
            "start_frame": 5100, "end_frame": 5130, "clip_start_frame": 100, "clip_end_frame": 130,
            "start_sec": 170.0, "end_sec": 171.0, "clip_start_sec": 3.333, "clip_end_sec": 4.333,
            "critical_frames": {"pnr_frame": 5115}, "clip_critical_frames": {"pnr_frame": 115},
            "is_valid_action": True, "is_rejected": False,
            "frames": [{"boxes": [{"object_type": "object_of_change", "structured_noun": "tap"}]}]}]}]}]}))  # fmt: skip
    out = tmp_path / "shards"
    code = main(["shards", "make", str(root), "--dataset", "ego4d", "--fho", "--canonical-clips", "-o", str(out),
                 "--keep-native", "--no-ray", "--frame-format", "png"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    (clip,) = _read_tars(out).values()
    assert [read_number(f) for f in clip["frames"]] == list(range(100, 131))
    a = clip["json"]["annotation"]
    assert (a["video_id"], a["critical_frames"], a["verb"], a["noun"]) == ("clip-7", {"pnr_frame": 115}, "open", "tap")
    code = main(["shards", "make", str(root), "--dataset", "ego4d", "--canonical-clips", "-o", str(tmp_path / "n")])
    assert code == 2 and "--canonical-clips needs --fho" in capsys.readouterr().err
