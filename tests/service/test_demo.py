"""The bundled demo end to end on the shared local Ray cluster (small synthetic clips + the real sample frames)."""

from __future__ import annotations

import json

import pytest

from service.demo import DemoOptions, SyntheticSamples, run_demo
from service.demo.samples import shared_data_dir

REAL_FRAMES = 16  # one real clip (the demo's real_clip_length): the per-clip fit is the demo's cost (~45 s for all 5)


def one_real_clip(tmp_path, monkeypatch) -> None:
    """Point the demo at a copy of ../shared/data holding only the first 16 Epic-Kitchens frames (links), so the
    demo ingests and fits ONE real clip instead of the five of all 68 frames: the same path, a fifth of its time."""
    data = shared_data_dir()
    if data is None:
        return
    frames = sorted((data / "epic_kitchens_example").glob("*.jpg"))[:REAL_FRAMES]
    folder = tmp_path / "shared" / "data" / "epic_kitchens_example"
    folder.mkdir(parents=True)
    for frame in frames:
        (folder / frame.name).symlink_to(frame)
    monkeypatch.setenv("EGOMONO4D_SHARED", str(tmp_path / "shared"))


@pytest.mark.slow
@pytest.mark.ray
def test_demo_end_to_end(tmp_path, ray_cluster, monkeypatch):
    monkeypatch.delenv("EGOMONO4D_CHECKPOINT", raising=False)
    one_real_clip(tmp_path, monkeypatch)
    samples = SyntheticSamples(num_clips=1, num_frames=8, height=96, width=128, track_grid=10)
    result = run_demo(DemoOptions(workdir=tmp_path / "demo", synthetic=samples), log=lambda *_: None)
    text = result.report.read_text()
    assert "No EgoMono4D checkpoint was given" in text  # says so plainly
    assert "provided" in text and "## Metrics" in text and "## Where the outputs are" in text
    images = tmp_path / "demo" / "report" / "images"
    for kind in ("previews", "flow3d", "trajectory", "snapshot"):
        assert (images / f"synthetic-room-000-{kind}.png").stat().st_size > 1000
    assert "](images/synthetic-room-000-trajectory.png)" in text
    tables = json.loads((tmp_path / "demo" / "report" / "tables" / "evaluation.json").read_text())["tables"]
    assert set(tables) == {"pointcloud", "flow3d", "camera", "depth"}
    # provided depth on exact RGB-D: the cameras come back to a few mm on a ~5 m scene
    assert tables["camera"][0]["ATE_mm"] < 20.0
    assert tables["depth"][0]["AbsRel_pct"] < 1.0
    assert result.synthetic_summary["clips_ok"] >= 1 and result.real_summary is None
    if (tmp_path / "demo" / "shards" / "real").exists():  # ../shared/data present
        assert "were **not reconstructed by the network**: no checkpoint" in text
        # ... but fitted clip by clip (depth.source fit), labelled as such, with residuals in pixels
        assert "## Real frames — per-clip fit (experimental)" in text and "residual px" in text
        assert result.real_fit_summary is not None and result.real_fit_summary["clips_ok"] >= 1
        assert json.loads((tmp_path / "demo" / "shards" / "real" / "index.json").read_text())["num_clips"] == 1
        assert result.real_fit_summary["clips_ok"] == 1 and result.real_fit_summary["frames"] == REAL_FRAMES


def test_demo_cli_rejects_bad_size(capsys):
    from service.cli.main import main

    assert main(["demo", "--size", "big"]) == 2
    assert "error" in capsys.readouterr().err


def test_demo_real_spec_takes_the_checkpoint(tmp_path):
    from jobs.spec import load_spec
    from service.demo.run import JOBS

    spec = load_spec(JOBS / "demo-real.yaml", overrides={"inputs.shards": [str(tmp_path / "clips-000000.tar")],
                                                         "output.url": str(tmp_path / "out"),
                                                         "model.checkpoint": "/models/egomono4d.ckpt"})  # fmt: skip
    assert spec.model.name == "egomono4d" and spec.model.checkpoint == "/models/egomono4d.ckpt"
    assert spec.depth.source == "model" and (spec.resolution.height, spec.resolution.width) == (288, 384)
    synthetic = load_spec(JOBS / "demo.yaml")
    assert synthetic.depth.source == "provided" and synthetic.intrinsics.source == "supplied"
