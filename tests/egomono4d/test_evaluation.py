"""Evaluation: known values on synthetic clips (exact = 0 / 100, a known 3D-flow error, Sim(3) invariance),
missing ground truth reported, and `egomono4d eval SPEC` over real output files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from egomono4d.correspondence import Tracks3D
from egomono4d.evaluation import (
    EvaluationConfig,
    evaluate_clip,
    fit_ground_truth,
    world_points_from_depth,
)
from egomono4d.io import ClipResult, GroundTruth
from egomono4d.metrics import sample_tracks
from egomono4d.synthetic import SceneConfig, render_clip
from tests.tolerances import F64_RTOL

T, H, W = 6, 48, 64


@pytest.fixture(scope="module")
def scene():
    return render_clip(SceneConfig(num_frames=T, height=H, width=W, track_grid=8), 0)


def _gt(scene) -> GroundTruth:
    return GroundTruth(scene.extrinsics.astype(np.float64), scene.depth, scene.intrinsics.astype(np.float64))


def _tracks(xyz: np.ndarray, visible: np.ndarray) -> Tracks3D:
    """(T, N, 3) world trajectories + (T, N) visibility as the clip's `Tracks3D` (spans: first..last visible)."""
    return Tracks3D.from_dense(np.zeros((xyz.shape[1], 2)), 0, xyz, xyz, visible, np.ones(xyz.shape[1]))


def _exact_prediction(scene) -> ClipResult:
    """The ground truth as a prediction; 3D tracks = the GT point maps sampled at the GT 2D tracks."""
    maps = world_points_from_depth(scene.depth, np.broadcast_to(scene.intrinsics, (T, 3, 3)), scene.extrinsics)
    tracks, _ = sample_tracks(maps, torch.as_tensor(scene.tracks_2d, dtype=torch.float64))
    return ClipResult(key="c", depths=scene.depth, intrinsics=scene.intrinsics, extrinsics=scene.extrinsics,
                             flying=np.zeros((T, H, W), bool), tracks=_tracks(tracks.numpy(), scene.tracks_visible),
                             tracks_2d=scene.tracks_2d)  # fmt: skip


def test_exact_prediction_scores_perfectly(scene):
    result = evaluate_clip(_exact_prediction(scene), _gt(scene))
    assert result.missing == {}
    pc, fl, cam, dep = (result.values[t] for t in ("pointcloud", "flow3d", "camera", "depth"))
    assert pc["CD_mm"] < 1e-3 and pc["F@1cm_pct"] == pytest.approx(100.0)
    assert fl["ADE_mm"] < 1e-3 and fl["P5_pct"] == pytest.approx(100.0) and fl["tracks"] > 10
    assert cam["ATE_mm"] < 1e-3 and cam["RPE_R_deg"] < 1e-3
    assert dep["AbsRel_pct"] < 1e-6 and dep["delta<1.025_pct"] == pytest.approx(100.0)


def test_known_3d_flow_error(scene):
    """One track off by 20 cm at the last frame only: FDE = 200/n mm, ADE = 200/(T n) mm, P5 = 100 (1 − 1/(T n))."""
    pred = _exact_prediction(scene)
    n_all = pred.tracks_3d.shape[1]
    keep = np.flatnonzero(scene.tracks_visible.all(0))
    pred.tracks_3d[-1, keep[0], 0] += 0.2
    values = evaluate_clip(pred, _gt(scene)).values["flow3d"]
    n = values["tracks"]
    assert 10 < n <= n_all
    assert values["FDE_mm"] == pytest.approx(200.0 / n, rel=1e-6)
    assert values["ADE_mm"] == pytest.approx(200.0 / (T * n), rel=1e-6)
    assert values["P5_pct"] == pytest.approx(100.0 * (1 - 1 / (T * n)), rel=F64_RTOL)


def test_scaled_and_moved_prediction_is_aligned_away(scene):
    """A prediction in another similarity frame (scale 2.5, rotated, shifted) scores like the exact one."""
    s, angle = 2.5, 0.7
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    t = np.array([1.0, -2.0, 0.5])
    exact = _exact_prediction(scene)
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, :3] = R @ scene.extrinsics[:, :3, :3]
    poses[:, :3, 3] = s * scene.extrinsics[:, :3, 3] @ R.T + t
    moved = ClipResult(key="c", depths=s * scene.depth, intrinsics=scene.intrinsics, extrinsics=poses,
                              flying=exact.flying, tracks_2d=scene.tracks_2d,
                              tracks=_tracks(s * exact.tracks_3d @ R.T + t, exact.tracks_visible))  # fmt: skip
    values = evaluate_clip(moved, _gt(scene)).values
    assert values["pointcloud"]["CD_mm"] < 1e-3
    assert values["flow3d"]["ADE_mm"] < 1e-3
    assert values["camera"]["ATE_mm"] < 1e-3
    assert values["depth"]["AbsRel_pct"] < 1e-4  # float32 depths: ~1e-7 relative


def test_missing_ground_truth_parts_are_reported(scene):
    gt = _gt(scene)
    gt.depth = None
    result = evaluate_clip(_exact_prediction(scene), gt)
    assert set(result.values) == {"camera"}
    assert "ground-truth depth" in result.missing["depth"] and "pointcloud" in result.missing


def test_fit_ground_truth_to_output_resolution(scene):
    gt = fit_ground_truth(_gt(scene), 24, 24)  # 48x64 -> cover 24x32 -> crop 24x24 (left 4)
    assert gt.depth.shape == (T, 24, 24)
    np.testing.assert_allclose(gt.intrinsics[0, 2], scene.intrinsics[0, 2] * 0.5 - 4)
    np.testing.assert_allclose(gt.depth[:, 0, 0], scene.depth[:, 0, 8])


def test_eval_command_writes_the_tables(scene, tmp_path, capsys):
    from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth
    from service.cli.main import main
    from tests.egomono4d.export.sample_clip import write_output_root

    with ClipShardWriter(str(tmp_path / "gt.tar"), frame_format="png") as writer:
        for key in ("synthetic-a", "synthetic-no-output"):
            writer.write(Clip(key=key, frames=scene.frames, metadata=ClipMetadata(fps=30.0), depth=scene.depth,
                              ground_truth=GroundTruth(scene.extrinsics, scene.depth, scene.intrinsics)))  # fmt: skip
    exact = _exact_prediction(scene)
    exact.key = "synthetic-a"
    extra = _exact_prediction(scene)
    extra.key = "no-gt-clip"
    write_output_root(tmp_path / "out", [exact, extra])
    spec = {"datasets": [{"name": "synthetic", "outputs": "out", "ground_truth": ["gt.tar"]}], "report": {"url": "report"}}
    (tmp_path / "eval.yaml").write_text(yaml.safe_dump(spec))
    assert main(["eval", str(tmp_path / "eval.yaml")]) == 0
    captured = capsys.readouterr()
    assert "no-gt-clip has no ground truth" in captured.err and "synthetic-no-output" in captured.err
    report = tmp_path / "report"
    for table in ("pointcloud", "flow3d", "camera", "depth"):
        assert (report / f"{table}.csv").exists() and (report / f"{table}.md").exists()
    data = json.loads((report / "evaluation.json").read_text())
    pc = data["tables"]["pointcloud"][0]
    assert pc["dataset"] == "synthetic" and pc["clips"] == 1
    assert pc["CD_mm"] < 2.0  # float16 depth storage in the outputs (~1 mm at 2 m)
    assert data["tables"]["camera"][0]["ATE_mm"] < 1e-3
    assert "no-gt-clip" in (report / "evaluation.md").read_text()


def test_eval_command_bad_spec(tmp_path, capsys):
    from service.cli.main import main

    (tmp_path / "e.yaml").write_text(yaml.safe_dump({"datasets": [], "report": {"url": "r"}}))
    assert main(["eval", str(tmp_path / "e.yaml")]) == 2
    assert "datasets" in capsys.readouterr().err


def test_config_validation():
    with pytest.raises(ValueError, match="camera_statistic"):
        EvaluationConfig(camera_statistic="median")
