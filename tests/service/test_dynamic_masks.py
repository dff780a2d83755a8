"""Dynamic masks in the `frames` table: flow residual against the stitched ego-motion, supplied
`{key}.dynamic.npy` masks taking precedence, validation of that member. Stages run directly (no Ray)."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter
from egomono4d.io.outputs import decode_frames, frames_batch
from jobs.spec import load_spec
from service.reconstruct import stages
from service.reconstruct.predictors import ProvidedDepthWindowPredictor, StandInPredictor
from tests.service.test_intrinsics_source import run_stages

H, W, T = 96, 128, 8
# measured IoU of the stored mask vs the ground truth on these scenes (fps 10, body_size 0.15,
# DIS "medium" flow): seeds 0-3 gave 0.745, 0.652, 0.745, 0.613
IOU_BOUND = 0.55


def moving_scene(seed: int):
    from egomono4d.synthetic import SceneConfig, render_clip

    cfg = SceneConfig(num_frames=T, height=H, width=W, fps=10.0, num_moving_bodies=2, body_size=0.15, track_grid=6)
    return render_clip(cfg, seed=seed)


def rgbd_clip(key: str, syn, dynamic=None) -> Clip:
    meta = ClipMetadata(fps=syn.fps, intrinsics=syn.intrinsics.astype(np.float64))
    return Clip(key, syn.frames, meta, depth=syn.depth, dynamic=dynamic)


def provided_spec(url: str, out: str, **over):
    spec = {
        "inputs": {"shards": [url]},
        "output": {"url": out},
        "depth": {"source": "provided"},
        "intrinsics": {"source": "supplied"},
        "resolution": {"height": H, "width": W, "resize": "none"},
        "tracks": {"enabled": False},
    }
    spec.update(over)
    return load_spec(spec)


def supplied_mask() -> np.ndarray:
    """A box on frames 0-3, nothing on frames 4-7 (there the estimate is kept)."""
    mask = np.zeros((T, H, W), bool)
    mask[:4, 10:30, 20:60] = True
    return mask


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dynamic")
    url = str(folder / "shard-000000.tar")
    scenes = {f"seed{s}": moving_scene(s) for s in (0, 2)}
    bad = np.zeros((T, H // 2, W), np.uint8)
    with ClipShardWriter(url, frame_format="png") as w:
        for key, syn in scenes.items():
            w.write(rgbd_clip(key, syn))
        w.write(rgbd_clip("supplied", scenes["seed0"], supplied_mask().astype(np.uint8)))
        w.write(rgbd_clip("misshaped", scenes["seed0"], bad))
    spec = provided_spec(url, str(folder / "out"))
    return scenes, run_stages(spec, url, ProvidedDepthWindowPredictor(spec))


def test_stored_dynamic_mask_matches_moving_bodies(outputs):
    scenes, results = outputs
    for key, syn in scenes.items():
        result, row = results[key]
        assert row["dynamic_source"] == "flow_residual"
        stored = decode_frames(_table(result))["dynamic"]
        gt = syn.dynamic_mask
        iou = (stored & gt).sum() / (stored | gt).sum()
        assert iou > IOU_BOUND, (key, iou)


def _table(result):
    import pyarrow as pa

    return pa.Table.from_batches([frames_batch(result)])


def test_supplied_mask_takes_precedence_frame_by_frame(outputs):
    _, results = outputs
    (with_mask, row), (estimated, _) = results["supplied"], results["seed0"]
    assert row["dynamic_source"] == "supplied>flow_residual"
    mask = supplied_mask()
    np.testing.assert_array_equal(with_mask.dynamic[:4], mask[:4])  # the supplied masks where they mark pixels
    np.testing.assert_array_equal(with_mask.dynamic[4:], estimated.dynamic[4:])  # the estimate elsewhere
    assert estimated.dynamic[4:].any()


def test_misshaped_mask_member_fails_the_clip(outputs):
    failed = outputs[1]["misshaped"]
    assert isinstance(failed, stages.ClipFailure)
    assert "misshaped.dynamic.npy: shape (8, 48, 128) does not match frames (T,H,W)=(8, 96, 128)" in failed.reason


def test_without_flow_only_supplied_masks_are_stored(tmp_path):
    syn = moving_scene(1)
    url = str(tmp_path / "shard-000000.tar")
    with ClipShardWriter(url, frame_format="png") as w:
        w.write(Clip("plain", syn.frames, ClipMetadata(fps=syn.fps)))
        w.write(Clip("masked", syn.frames, ClipMetadata(fps=syn.fps), dynamic=supplied_mask()))
    spec = load_spec(
        {
            "inputs": {"shards": [url]},
            "output": {"url": str(tmp_path / "out")},
            "model": {"name": "stand_in", "stand_in_latency_s": 0.0},
            "flow": {"name": "none"},
            "tracks": {"enabled": False},
            "resolution": {"height": H // 2, "width": W // 2, "resize": "crop"},
        }
    )
    results = run_stages(spec, url, StandInPredictor(0.0))
    plain, plain_row = results["plain"]
    masked, masked_row = results["masked"]
    assert plain.dynamic is None and plain_row["dynamic_source"] == "none"
    assert masked_row["dynamic_source"] == "supplied"
    expected = np.zeros((T, H // 2, W // 2), bool)
    expected[:4, 5:15, 10:30] = True  # the box at half resolution (nearest-neighbour)
    np.testing.assert_array_equal(masked.dynamic, expected)
