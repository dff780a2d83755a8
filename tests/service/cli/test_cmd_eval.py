"""`egomono4d eval`: `ground_truth` globs and brace ranges are expanded (a glob used to evaluate 0 clips)."""

from __future__ import annotations

import json

import numpy as np
import yaml

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth
from service.cli.main import main
from tests.egomono4d.export.sample_clip import make_clip, write_output_root


def _gt_shard(path, clip) -> None:
    depth = clip.depths.astype(np.float32)
    with ClipShardWriter(str(path), frame_format="png") as writer:
        writer.write(Clip(key=clip.key, frames=clip.frames, metadata=ClipMetadata(fps=30.0), depth=depth,
                          ground_truth=GroundTruth(clip.extrinsics, depth, clip.intrinsics)))  # fmt: skip


def _setup(tmp_path):
    clips = [make_clip(seed=s) for s in range(3)]
    for i, clip in enumerate(clips):
        clip.key = f"clip-{i}"
        _gt_shard(tmp_path / f"gt-{i:03d}.tar", clip)
    write_output_root(tmp_path / "out", clips)
    return clips


def _eval(tmp_path, ground_truth: list[str]) -> int:
    spec = {"datasets": [{"name": "d", "outputs": "out", "ground_truth": ground_truth}], "report": {"url": "report"}}
    (tmp_path / "eval.yaml").write_text(yaml.safe_dump(spec))
    return main(["eval", str(tmp_path / "eval.yaml")])


def test_glob_and_brace_ground_truth_are_expanded(tmp_path, capsys):
    _setup(tmp_path)
    assert _eval(tmp_path, ["gt-*.tar"]) == 0  # relative to the spec's folder, like docs/quickstart.md
    data = json.loads((tmp_path / "report" / "evaluation.json").read_text())
    assert data["tables"]["camera"][0]["clips"] == 3  # every clip of every matched shard
    assert "ground truth: 3 shard(s)" in capsys.readouterr().out
    assert _eval(tmp_path, ["gt-{000..001}.tar", "gt-001.tar"]) == 0  # brace range; duplicates once
    data = json.loads((tmp_path / "report" / "evaluation.json").read_text())
    assert data["tables"]["camera"][0]["clips"] == 2


def test_glob_matching_nothing_names_dataset_and_pattern(tmp_path, capsys):
    _setup(tmp_path)
    assert _eval(tmp_path, ["nothing-*.tar"]) == 1
    err = capsys.readouterr().err
    assert "datasets[d].ground_truth: pattern" in err and "nothing-*.tar" in err and "matches no file" in err


def test_eval_draws_a_bar_per_clip_on_a_terminal(tmp_path, capsys, monkeypatch):
    """Issue 20: `eval` had no progress bar. On a terminal it counts the output's clips as they are evaluated
    (3 of 3 here: the output's clip count), printing each clip's line around it; `--no-progress`: no bar."""
    import io
    import sys

    class TTY(io.StringIO):
        def isatty(self):
            return True

    _setup(tmp_path)
    spec = {"datasets": [{"name": "d", "outputs": "out", "ground_truth": ["gt-*.tar"]}], "report": {"url": "report"}}
    (tmp_path / "eval.yaml").write_text(yaml.safe_dump(spec))
    stream = TTY()
    monkeypatch.setattr(sys, "stderr", stream)
    assert main(["eval", str(tmp_path / "eval.yaml")]) == 0
    assert "egomono4d eval d" in stream.getvalue() and "3/3" in stream.getvalue()
    assert capsys.readouterr().out.count("  d/clip-") == 3
    quiet = TTY()
    monkeypatch.setattr(sys, "stderr", quiet)
    assert main(["eval", str(tmp_path / "eval.yaml"), "--no-progress"]) == 0
    assert "3/3" not in quiet.getvalue()
