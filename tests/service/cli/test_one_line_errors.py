"""Issue 20 items 5-6: the cases that printed a traceback, the wrong usage or a misleading error now say one
line naming the input and the problem, and exit 2 (docs/operations.md "Exit codes")."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from service.cli.main import main
from tests.egomono4d.export.sample_clip import make_clip, write_output_root

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture
def output(tmp_path):
    clip = make_clip()
    return write_output_root(tmp_path / "out", [clip]), clip


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "FILE"
    path.write_text("x")
    return path


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_shards_make_under_a_file(a_file, capsys):
    """Before: NotADirectoryError traceback."""
    frames = a_file.parent / "seq" / "rgb"
    frames.mkdir(parents=True)
    import cv2
    import numpy as np

    for i in range(4):
        cv2.imwrite(str(frames / f"{i:04d}.jpg"), np.full((32, 48, 3), 40 * i, np.uint8))
    assert main(["shards", "make", str(frames.parent), "-o", str(a_file / "x"), "--no-ray", "--clip-length", "2",
                 "--min-clip-frames", "2", "--keep-native"]) == 2
    err = capsys.readouterr().err
    assert "error: shards make" in err and str(a_file / "x") in err and "Traceback" not in err


def test_export_out_under_a_file(output, a_file, capsys):
    root, _ = output
    assert main(["export", root, "--format", "tum", "--out", str(a_file / "x")]) == 2
    assert f"{str(a_file)!r} is a file, so nothing can be created under it" in one_line_error(capsys)


def test_view_png_under_a_file(output, a_file, capsys):
    """Before: FileExistsError traceback."""
    root, _ = output
    assert main(["view", root, "--png", str(a_file / "x.png")]) == 2
    assert "view --png" in one_line_error(capsys)


def test_view_frames_from_a_video(output, tmp_path, capsys):
    """Before: ShardFormatError traceback."""
    root, _ = output
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 64)
    assert main(["view", root, "--frames", str(video), "--png", str(tmp_path / "v.png")]) == 2
    err = one_line_error(capsys)
    assert "--frames" in err and "egomono4d shards make" in err


def test_submit_validates_the_spec_before_any_connection(tmp_path):
    """Before: a typo'd or missing spec said "cannot reach the Ray Jobs API" (the client was built first)."""
    spec = tmp_path / "job.yaml"
    spec.write_text(yaml.safe_dump({"inputs": {"shards": ["x.tar"]}, "output": {"url": "o"},
                                    "model": {"allow_random_weights": True, "chekpoint": "w"}}))
    for path, expect in ((spec, 'did you mean "checkpoint"'), (tmp_path / "missing.yaml", "file not found")):
        proc = subprocess.run([sys.executable, "-m", "service.cli.main", "submit", str(path), "--address",
                               "http://127.0.0.1:9"], cwd=REPO, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and expect in proc.stderr and "cannot reach" not in proc.stderr, proc.stderr


def test_run_on_a_train_spec_names_the_train_command(tmp_path, capsys):
    spec = tmp_path / "t.yaml"
    spec.write_text(yaml.safe_dump({"kind": "train", "data": {"shards": ["x.tar"], "labels": "l"}}))
    assert main(["run", str(spec)]) == 2
    assert "is a `kind: train` spec — use `egomono4d train SPEC`" in one_line_error(capsys)


def test_a_typod_flag_prints_the_commands_usage_and_the_closest_flag(capsys):
    """Before: `run --dryrun` printed the top-level usage."""
    with pytest.raises(SystemExit) as info:
        main(["run", "jobs/demo.yaml", "--dryrun"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "usage: egomono4d run" in err and "--dryrun (did you mean --dry-run?)" in err
    assert "COMMAND" not in err  # not the top-level usage


def test_would_wait_forever_names_the_fix(tmp_path, synthetic_shards, capsys):
    folder, _ = synthetic_shards(1, 2)
    spec = tmp_path / "job.yaml"
    spec.write_text(yaml.safe_dump({"inputs": {"shards": [f"{folder}/*.tar"]}, "output": {"url": str(tmp_path / "o")},
                                    "model": {"name": "stand_in"}, "flow": {"name": "none"},
                                    "tracks": {"enabled": False}, "resources": {"cpus_per_replica": 2}}))
    assert main(["run", str(spec), "--dry-run", "--num-cpus", "2"]) == 2
    err = capsys.readouterr().err
    assert "would wait forever" in err and "--num-cpus" in err and "resources.cpus_per_replica" in err
