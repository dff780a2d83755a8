"""Validation's paper metrics against hand-derived values: a prediction equal to the ground truth up to a
known scale (and expressed relative to its window's first frame) scores AbsRel 0, δ 100 %, ATE 0 and
F-score 100 %; a known depth perturbation gives the AbsRel / δ / RMSE computed by hand below. The same
numbers come out of `validate` through the real training-data pipeline (sampling, sub-clips, batch)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from egomono4d.correspondence import TrackConfig
from egomono4d.geometry import unproject
from egomono4d.io import GroundTruth
from egomono4d.losses import losses_on_batch
from egomono4d.model.output import WindowOutput
from egomono4d.training.data import InMemorySource, PseudoLabelledClip, TrainDataConfig, TrainingData
from egomono4d.training.sampling import SamplingConfig
from egomono4d.training.validation import is_better, validate, window_metrics
from tests.tolerances import F64_RTOL

H, W, T = 24, 36, 8
SCALE = 0.37  # the network's arbitrary window scale
# hand-derived: GT depths {1, 2, 3} m in equal shares, predicted {1, 2, 6} (any scale). Least squares
# g ≈ s p + b: mean p = 3, mean g = 2, cov = 5, var = 14 → s = 5/14, b = 13/14 → d = (9/7, 23/14, 43/14);
# relative errors 2/7, 5/28, 1/42 → AbsRel = 41/252; ratios 9/7 (> 1.25), 28/23, 43/42 → δ = 2/3;
# errors² 16/196, 25/196, 1/196 → RMSE = sqrt(1/14) m.
PERTURBED = {1: 1.0, 2: 2.0, 3: 6.0}
ABS_REL_PCT = 100 * 41 / 252
DELTA_PCT = 100 * 2 / 3
RMSE_MM = 1000 * math.sqrt(1 / 14)


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _ground_truth() -> GroundTruth:
    depth = np.tile(np.array([1.0, 2.0, 3.0], np.float32), W // 3)[None, None].repeat(H, 1).repeat(T, 0)
    E = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):  # a non-degenerate (not collinear) trajectory with some rotation
        E[t, :3, :3] = _rot(1, 3.0 * t) @ _rot(0, 1.5 * t)
        E[t, :3, 3] = [0.5 + 0.08 * t, -0.2 + 0.05 * math.sin(t), 1.0 + 0.01 * t * t]
    K = np.tile(np.array([[0.9, 0, 0.5], [0, 1.3, 0.5], [0, 0, 1]], np.float32), (T, 1, 1))
    return GroundTruth(depth=depth, extrinsics=E, intrinsics=K * np.array([[W], [H], [1]], np.float32))  # pixel K


def _prediction(gt: GroundTruth, indices, depth_map=None):
    """The window's prediction: GT depth (optionally remapped) and poses relative to the window's first
    frame, both × SCALE; GT intrinsics."""
    idx = np.asarray(indices)
    depth = gt.depth[idx].astype(np.float64)
    if depth_map is not None:
        depth = np.vectorize(lambda v: depth_map[round(v)])(depth)
    E = np.linalg.inv(gt.extrinsics[idx[0]]) @ gt.extrinsics[idx]
    E[:, :3, 3] *= SCALE
    return torch.as_tensor(SCALE * depth), torch.as_tensor(E), torch.as_tensor(gt.intrinsics_normalized(H, W)[idx], dtype=torch.float64)


def test_prediction_equal_up_to_scale_scores_perfectly():
    gt = _ground_truth()
    idx = [1, 2, 4, 6]
    m = window_metrics(*_prediction(gt, idx), gt.frames(idx))
    assert m["abs_rel_pct"] == pytest.approx(0.0, abs=1e-6)
    assert m["delta_1.25_pct"] == pytest.approx(100.0)
    assert m["rmse_mm"] == pytest.approx(0.0, abs=1e-4)
    assert m["ate_mm"] == pytest.approx(0.0, abs=1e-4)
    assert m["rpe_rot_deg"] == pytest.approx(0.0, abs=1e-4)
    assert m["fscore_2.5cm_pct"] == pytest.approx(100.0)
    assert m["chamfer_mm"] == pytest.approx(0.0, abs=1e-3)


def test_known_depth_perturbation_gives_the_hand_derived_numbers():
    gt = _ground_truth()
    idx = [0, 1, 2, 3]
    m = window_metrics(*_prediction(gt, idx, PERTURBED), gt.frames(idx))
    assert m["abs_rel_pct"] == pytest.approx(ABS_REL_PCT, rel=F64_RTOL)
    assert m["delta_1.25_pct"] == pytest.approx(DELTA_PCT, rel=F64_RTOL)
    assert m["rmse_mm"] == pytest.approx(RMSE_MM, rel=F64_RTOL)
    assert m["ate_mm"] == pytest.approx(0.0, abs=1e-4)  # the poses are still exact
    assert m["fscore_2.5cm_pct"] < 100.0  # the third of the points at 3 m are off by 1/14 m after the fit


def test_a_window_without_ground_truth_has_no_metrics_and_partial_truth_gives_its_part():
    gt = _ground_truth()
    idx = [0, 1, 2, 3]
    pred = _prediction(gt, idx)
    assert window_metrics(*pred, GroundTruth()) == {}
    depth_only = window_metrics(*pred, GroundTruth(depth=gt.depth[idx]))
    assert set(depth_only) == {"abs_rel_pct", "delta_1.25_pct", "rmse_mm"}
    poses_only = window_metrics(*pred, GroundTruth(extrinsics=gt.extrinsics[idx]))
    assert set(poses_only) == {"ate_mm", "rpe_trans_mm", "rpe_rot_deg"}


def test_best_by_direction():
    assert is_better("loss_total", 1.0, None) and is_better("loss_total", 0.5, 1.0) and not is_better("loss_total", 2, 1)
    assert is_better("fscore_2.5cm_pct", 60.0, 50.0) and not is_better("fscore_2.5cm_pct", 40.0, 50.0)
    assert not is_better("ate_mm", float("nan"), None)


# ------------------------------------------------------------------------------- through `validate`


class _GroundTruthNetwork(nn.Module):
    """Predicts from what the test clip encodes in its colours: red = 50 · GT depth (m), green = 20 · frame
    index; depth (remapped by `depth_map`) and poses relative to the window's first frame, × SCALE."""

    def __init__(self, gt: GroundTruth, depth_map=None):
        super().__init__()
        self.gt, self.depth_map = gt, depth_map
        self.weight = nn.Parameter(torch.zeros(()))
        self.windows: list[list[int]] = []

    def forward_window(self, videos, flows_forward, flows_backward) -> WindowOutput:
        depths, extrinsics, intrinsics = [], [], []
        for video in videos:
            idx = [round(float(v) * 255 / 20) for v in video[:, 1, 0, 0]]
            self.windows.append(idx)
            d, E, K = _prediction(self.gt, idx, self.depth_map)
            depths.append(d)
            extrinsics.append(E)
            intrinsics.append(K)
        depths, extrinsics, intrinsics = (torch.stack(x).float() for x in (depths, extrinsics, intrinsics))
        b, f = depths.shape[:2]
        return WindowOutput(
            depths=depths + 0 * self.weight,
            surfaces=unproject(depths, intrinsics, normalized=True),
            intrinsics=intrinsics,
            extrinsics=extrinsics,
            weights=torch.full((b, f - 1, H, W), 0.5),
        )


def _clip(key: str, gt: GroundTruth | None) -> PseudoLabelledClip:
    truth = _ground_truth()
    rng = np.random.default_rng(0)
    frames = np.zeros((T, H, W, 3), np.uint8)
    frames[..., 0] = (50 * truth.depth).astype(np.uint8)
    frames[..., 1] = (20 * np.arange(T))[:, None, None]
    frames[..., 2] = rng.integers(0, 255, (H, W))[None]  # texture for the flow
    ones = np.ones((T, H, W), bool)
    return PseudoLabelledClip(key, frames, truth.depth.copy(), truth.intrinsics_normalized(H, W).astype(np.float32), ones, ones.copy(), ground_truth=gt)


def _held_out(with_gt: bool, clips: int = 3) -> TrainingData:
    cfg = TrainDataConfig(sampling=SamplingConfig(frames=4, max_interval=2, p_reverse=0.0, p_flip=0.0, jitter=0.0),
                          tracker=TrackConfig(name="flow_chain", grid_size=4), prefetch=0)  # fmt: skip
    gt = _ground_truth() if with_gt else None
    return TrainingData(cfg, source=InMemorySource([_clip(f"held-{i}", gt) for i in range(clips)]))


@pytest.mark.parametrize("perturbed", [False, True])
def test_validate_reports_the_metrics_of_every_window_through_the_data_pipeline(perturbed):
    model = _GroundTruthNetwork(_ground_truth(), PERTURBED if perturbed else None)
    model.train()
    out = validate(model, _held_out(True), losses_on_batch, seed=3, max_clips=3)
    assert model.training  # mode restored
    assert len(model.windows) == 6 and all(len(w) == 4 for w in model.windows)
    assert len({tuple(w) for w in model.windows}) > 1  # sampled sub-clips, not one fixed window
    assert out["metric_windows"] == 6
    assert {"loss_total", "loss_shape"} <= set(out) and math.isfinite(out["loss_total"])
    assert out["ate_mm"] == pytest.approx(0.0, abs=1e-3)
    if perturbed:
        assert out["abs_rel_pct"] == pytest.approx(ABS_REL_PCT, rel=1e-5)
        assert out["delta_1.25_pct"] == pytest.approx(DELTA_PCT, rel=1e-5)
        assert out["rmse_mm"] == pytest.approx(RMSE_MM, rel=1e-5)
    else:
        assert out["abs_rel_pct"] == pytest.approx(0.0, abs=1e-4)
        assert out["delta_1.25_pct"] == pytest.approx(100.0)
        assert out["fscore_2.5cm_pct"] == pytest.approx(100.0)


def test_validate_without_ground_truth_reports_only_losses():
    model = _GroundTruthNetwork(_ground_truth())
    out = validate(model, _held_out(False, clips=2), losses_on_batch, seed=0, max_clips=5)
    assert "metric_windows" not in out and "abs_rel_pct" not in out and "loss_total" in out


def test_shard_source_brings_the_ground_truth_to_the_labels_resolution(tmp_path):
    """{key}.gt.npz at 2× the labels' resolution: depth of 2×2 blocks → the block values, pixel K → the
    same normalized K, poses unchanged (values derived from the construction, not from the resize code)."""
    from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth
    from egomono4d.pseudolabel import LabelShardWriter, PseudoLabels

    truth = _ground_truth()
    rng = np.random.default_rng(1)
    blocks = rng.uniform(1.0, 4.0, (T, H, W)).astype(np.float32)
    native_depth = blocks.repeat(2, 1).repeat(2, 2)
    K_px = np.array([[60.0, 0, 36.0], [0, 70.0, 24.0], [0, 0, 1]])  # at the native 2H x 2W = 48 x 72
    frames = rng.integers(0, 255, (T, 2 * H, 2 * W, 3)).astype(np.uint8)
    shard = str(tmp_path / "val-000000.tar")
    with ClipShardWriter(shard, frame_format="png") as writer:
        writer.write(Clip("held", frames, ClipMetadata(fps=10.0, intrinsics=K_px),
                          ground_truth=GroundTruth(extrinsics=truth.extrinsics, depth=native_depth, intrinsics=K_px)))
    labels = LabelShardWriter(str(tmp_path / "labels"), "val-000000", spec_hash="test", input_url=shard)
    ones = np.ones((T, H, W), bool)
    K_norm = np.tile(np.array([[60 / 72, 0, 0.5], [0, 70 / 48, 0.5], [0, 0, 1]], np.float32), (T, 1, 1))
    labels.add("held", PseudoLabels(blocks.astype(np.float16), K_norm, ones, ones,
                                    {"height": H, "width": W, "resize": "crop", "native_height": 2 * H,
                                     "native_width": 2 * W, "num_frames": T}))  # fmt: skip
    labels.commit()
    data = TrainingData(TrainDataConfig(), [shard], str(tmp_path / "labels"))
    gt = data.ground_truth(0)
    np.testing.assert_array_equal(gt.depth, blocks)
    np.testing.assert_allclose(gt.intrinsics_normalized(H, W), K_norm, atol=1e-6)
    np.testing.assert_allclose(gt.intrinsics, np.tile(K_px / [[2], [2], [1]], (T, 1, 1)), rtol=1e-12)  # pixel K, halved
    np.testing.assert_array_equal(gt.extrinsics, truth.extrinsics)
