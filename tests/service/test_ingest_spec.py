"""The spec form of dataset ingestion (`kind: ingest`, jobs/ingest.py): the ready ingest specs load, a
spec run gives the same shards as the equivalent command-line flags, bad specs are named."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from jobs.errors import SpecError
from jobs.ingest import load_ingest_spec
from service.cli.main import main
from tests.egomono4d.datasets.numbered_video import write_numbered_video

REPO = Path(__file__).parents[2]
CSV = REPO / "tests" / "egomono4d" / "datasets" / "fixtures" / "EPIC_100_train.csv"


@pytest.mark.parametrize("name", ["epic-kitchens-actions", "ego4d-narrations", "hoi4d-rgbd"])
def test_ready_ingest_specs_load_and_pair_with_a_reconstruct_job(name):
    spec = load_ingest_spec(REPO / "jobs" / f"{name}.ingest.yaml")
    assert spec.kind == "ingest" and spec.name == name
    job = yaml.safe_load((REPO / "jobs" / f"{name}.yaml").read_text())
    # the reconstruct job reads the shards the ingest spec writes
    assert job["inputs"]["shards"][0].startswith(spec.shards.output + "/")


def test_spec_run_equals_the_flags(tmp_path, capsys):
    root = tmp_path / "EPIC"
    write_numbered_video(root / "P01" / "videos" / "P01_01.MP4", 300, 60, gop=40, first=1)
    shutil.copy(CSV, root / "EPIC_100_train.csv")
    spec = {"kind": "ingest", "dataset": {"name": "epic-kitchens-100", "root": "EPIC", "annotations": ["EPIC/EPIC_100_train.csv"],
                                         "videos": ["P01_01"]},
            "clips": {"target_fps": 10, "context": [0.1, 0.0], "min_frames": 4},
            "shards": {"output": "by-spec", "frame_format": "png", "preprocessing": "native"}}  # fmt: skip
    (tmp_path / "ingest.yaml").write_text(yaml.safe_dump(spec))
    assert main(["shards", "make", "--spec", str(tmp_path / "ingest.yaml"), "--no-ray"]) == 0
    assert main(["shards", "make", str(root), "--dataset", "epic-kitchens-100", "--annotations",
                 str(root / "EPIC_100_train.csv"), "--videos", "P01_01", "--target-fps", "10", "--context", "0.1", "0",
                 "--min-clip-frames", "4", "--frame-format", "png", "--keep-native", "--no-ray",
                 "-o", str(tmp_path / "by-flags")]) == 0  # fmt: skip
    capsys.readouterr()
    a, b = (json.loads((tmp_path / d / "index.json").read_text()) for d in ("by-spec", "by-flags"))
    assert a["keys"] == b["keys"] and [s["digest"] for s in a["shards"]] == [s["digest"] for s in b["shards"]]
    assert a["num_clips"] == 3 and a["dataset"]["counts"] == b["dataset"]["counts"]


def test_bad_ingest_specs_are_named(tmp_path, capsys):
    with pytest.raises(SpecError, match=r"kind: ingest.*egomono4d run SPEC"):
        load_ingest_spec(REPO / "jobs" / "hoi4d-rgbd.yaml")
    with pytest.raises(SpecError, match=r"dataset\.name"):
        load_ingest_spec({"kind": "ingest", "dataset": {"name": "epic", "root": "/x"}, "shards": {"output": "/o"}})
    with pytest.raises(SpecError, match=r"clips\.fps"):
        load_ingest_spec({"kind": "ingest", "dataset": {"name": "hoi4d", "root": "/x"}, "clips": {"fps": 3},
                          "shards": {"output": "/o"}})  # fmt: skip
    (tmp_path / "s.yaml").write_text("kind: train\n")
    assert main(["shards", "make", "--spec", str(tmp_path / "s.yaml")]) == 2
    assert "egomono4d train SPEC" in capsys.readouterr().err
