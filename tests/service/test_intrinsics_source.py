"""Supplied intrinsics reach the network: with `intrinsics.source: supplied` the clip's pixel K is
given to `EgoMono4D.forward_window(intrinsics_pixels=...)`, so depths' scale, poses and points follow it,
and the `clips` row records the source the network used. Stages are run directly (no Ray)."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter
from egomono4d.io.outputs import clips_batch
from egomono4d.io.shard_codec import list_shard
from jobs.spec import load_spec
from service.reconstruct import stages
from service.reconstruct.predictors import NetworkPredictor
from tests.service.conftest import render

T_CLIP = 7  # two windows (0, 4), (3, 7): the stitching between them depends on the poses


def run_stages(spec, url: str, predictor=None):
    """decode → correspond → infer → finish for every sample of one shard: {key: (result, row)} or
    {key: ClipFailure}."""
    out = {}
    ok = []
    for ref in list_shard(url):
        prepared = stages.correspond_stage(spec, stages.decode_stage(spec, "s0", url, ref))
        if isinstance(prepared, stages.ClipFailure):
            out[prepared.key] = prepared
        else:
            ok.append(prepared)
    if ok:
        predictor = predictor or NetworkPredictor(spec)
        for prepared, windows in zip(ok, stages.infer_clips(predictor, ok, spec.model.batch_windows)):
            out[prepared.key] = stages.finish_stage(spec, "hash", prepared, windows)
    return out


def model_spec(url: str, out: str, source: str):
    return load_spec(
        {
            "inputs": {"shards": [url]},
            "output": {"url": out},
            "model": {"name": "egomono4d", "preset": "tiny", "device": "cpu", "batch_windows": 4,
                      "allow_random_weights": True},
            "intrinsics": {"source": source},
            "resolution": {"height": 48, "width": 64, "resize": "crop"},
            "tracks": {"enabled": False},
            "flow": {"dis_preset": "ultrafast"},
        }
    )


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    """One shard: `with_k` (pixel K in its JSON, native 96×128) and `no_k` (no intrinsics)."""
    syn = render(seed=7, T=T_CLIP)
    url = str(tmp_path_factory.mktemp("intrinsics") / "shard-000000.tar")
    with ClipShardWriter(url, frame_format="png") as w:
        w.write(Clip("with_k", syn.frames, ClipMetadata(fps=syn.fps, intrinsics=syn.intrinsics.astype(np.float64))))
        w.write(Clip("no_k", syn.frames, ClipMetadata(fps=syn.fps)))
    return url, syn


@pytest.fixture(scope="module")
def runs(shard, tmp_path_factory):
    url, _ = shard
    out = str(tmp_path_factory.mktemp("out"))
    supplied_spec, predicted_spec = model_spec(url, out, "supplied"), model_spec(url, out, "predicted")
    import torch

    torch.manual_seed(0)  # the random-init weights, whatever ran before in this process (the suite's order)
    predictor = NetworkPredictor(supplied_spec)  # the same random-init weights for both runs
    return run_stages(supplied_spec, url, predictor), run_stages(predicted_spec, url, predictor)


def test_supplied_intrinsics_are_used_by_the_network(shard, runs):
    _, syn = shard
    supplied, predicted = runs[0]["with_k"], runs[1]["with_k"]
    (res_s, row_s), (res_p, row_p) = supplied, predicted
    # the clip's K at the model resolution: 96×128 scaled to cover 48×64 = ×0.5, no crop
    K_expected = syn.intrinsics.astype(np.float64).copy()
    K_expected[:2] *= 0.5
    assert res_s.intrinsics.shape == (T_CLIP, 3, 3)
    np.testing.assert_allclose(res_s.intrinsics, np.broadcast_to(K_expected, (T_CLIP, 3, 3)), rtol=1e-5, atol=1e-4)
    assert not np.allclose(res_p.intrinsics, res_s.intrinsics, rtol=1e-3)
    # the network's poses and points follow the camera it was given
    assert np.abs(res_s.extrinsics - res_p.extrinsics).max() > 1e-4
    assert np.abs(res_s.world_point_cloud() - res_p.world_point_cloud()).max() > 1e-3  # (not stored: from depth, K, pose)
    # per-window depths are the network's either way; the stitched scale, the overlap fit of surfaces made with the given K, follows it (measured 0.12 %)
    assert np.abs(res_s.depths - res_p.depths).max() > 1e-4 * np.abs(res_p.depths).max()
    assert row_s["intrinsics_source"] == "supplied" and row_p["intrinsics_source"] == "predicted"
    # model mode produces dynamic masks too (flow residual against the stitched ego-motion)
    assert res_s.dynamic.shape == (T_CLIP, 48, 64) and row_s["dynamic_source"] == "flow_residual"
    assert clips_batch([row_s, row_p]).column("intrinsics_source").to_pylist() == ["supplied", "predicted"]


def test_clip_without_intrinsics_fails_under_supplied(runs):
    failed = runs[0]["no_k"]
    assert isinstance(failed, stages.ClipFailure)
    assert "intrinsics.source='supplied'" in failed.reason and "no_k.json has no intrinsics" in failed.reason
    row = stages.failure_row("hash", failed, model_spec("x.tar", "out", "supplied"))
    assert row["status"] == "failed" and "no intrinsics" in row["error"]
    # the same clip is fine with predicted intrinsics
    assert runs[1]["no_k"][1]["intrinsics_source"] == "predicted"


def test_window_batch_refuses_supplied_source_without_a_camera():
    frames = np.zeros((4, 16, 24, 3), np.uint8)
    prepared = stages.PreparedClip("s", Clip("k", frames, ClipMetadata()), [(0, 4)], intrinsics_source="supplied")
    with pytest.raises(stages.ClipStageError, match=r"k: intrinsics\.source='supplied' but the clip has no intrinsics"):
        stages.window_batch(prepared, NetworkPredictor)


def test_window_batch_gives_the_network_the_clips_intrinsics():
    """The supplied camera travels as the one predictor extra, `intrinsics_pixels` (pixel K); what the network
    makes of it (`EgoMono4D._supplied_intrinsics`, the one conversion) is the hand-normalized K."""
    from egomono4d.model.network import EgoMono4D

    frames = np.zeros((7, 16, 24, 3), np.uint8)
    K = np.array([[20.0, 0, 12], [0, 10.0, 8], [0, 0, 1]])
    prepared = stages.PreparedClip("s", Clip("k", frames, ClipMetadata(), intrinsics=K), [(0, 4), (3, 7)],
                                   intrinsics_source="supplied")  # fmt: skip
    batch = stages.window_batch(prepared, NetworkPredictor)
    assert set(batch.extras) == {"intrinsics_pixels"} and tuple(batch.extras["intrinsics_pixels"].shape) == (2, 4, 3, 3)
    np.testing.assert_array_equal(batch.extras["intrinsics_pixels"][1, 2].numpy(), K)
    normalized = EgoMono4D._supplied_intrinsics(batch.extras["intrinsics_pixels"], 2, 4, 16, 24)
    np.testing.assert_allclose(normalized[1, 2].numpy(), [[20 / 24, 0, 0.5], [0, 10 / 16, 0.5], [0, 0, 1]], rtol=1e-6)
    predicted = stages.PreparedClip("s", Clip("k", frames, ClipMetadata(), intrinsics=K), [(0, 4), (3, 7)])
    assert stages.window_batch(predicted, NetworkPredictor).extras == {}
