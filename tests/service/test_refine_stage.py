"""The service's finish stage runs the refinement (spec `refine:`), records it in `clips.refine_json`, and
keeps metric scale 1 with provided depth; `tracks.name: klt` and later-seeded tracks reach `tracks3d`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egomono4d.io import ClipShardWriter
from egomono4d.io.outputs import clips_batch, tracks_batch
from egomono4d.io.shard_codec import list_shard
from jobs.spec import load_spec
from service.reconstruct import stages
from service.reconstruct.predictors import get_predictor
from tests.service.conftest import as_clip, render
from tests.tolerances import F32_ATOL

pytest.importorskip("gtsam")
T_CLIP = 13


def _spec(url: str, out: str, **over) -> object:
    spec = {
        "inputs": {"shards": [url]},
        "output": {"url": out},
        "depth": {"source": "provided"},
        "intrinsics": {"source": "supplied"},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "tracks": {"grid_size": 10, "seed_every": 4},
    }
    spec.update(over)
    return load_spec(spec)


def _run(spec, url):
    prepared = [stages.correspond_stage(spec, stages.decode_stage(spec, "s0", url, ref)) for ref in list_shard(url)]
    predictor = get_predictor(spec)
    windows = stages.infer_clips(predictor, prepared, spec.model.batch_windows)
    return [stages.finish_stage(spec, "hash", p, w) for p, w in zip(prepared, windows)]


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    syn = render(seed=5, T=T_CLIP)
    url = str(tmp_path_factory.mktemp("refine") / "shard-000000.tar")
    with ClipShardWriter(url, frame_format="png") as w:
        w.write(as_clip("c", syn))
    return url, syn


@pytest.mark.parametrize("method", ["flow_chain", "klt"])
def test_finish_stage_refines_and_records(shard, tmp_path, method):
    from egomono4d.metrics.camera import camera_metrics

    url, syn = shard
    spec = _spec(url, str(tmp_path), tracks={"grid_size": 10, "seed_every": 4, "name": method})
    (result, row), = _run(spec, url)
    report = json.loads(row["refine_json"])
    assert report["solver"] == "gtsam" and report["fixed_scale"] and report["num_edges"] >= 4
    assert report["num_keyframe_edges"] > 0 and report["frame_posed_frames"] > 0  # the stage passes the frames
    assert not report["rejected"]
    # metric depth: no per-window scale, depth exactly the clip's (float32 of it)
    scales = [np.cbrt(np.linalg.det(np.asarray(m).reshape(4, 4)[:3, :3])) for m in row["window_sim3"]]
    np.testing.assert_allclose(scales, 1.0, atol=F32_ATOL)  # the window fits ran on float32 points: det(R) = 1 to float32 precision
    np.testing.assert_allclose(result.depths, syn.depth, rtol=1e-6)
    cm = camera_metrics(result.extrinsics, syn.extrinsics.astype(np.float64))
    assert cm.ate_rmse_mm / 1000.0 < 1e-3 * syn.scene_extent
    # later-seeded tracks reach the tracks3d table with their start frame
    batch = tracks_batch(result)
    starts = np.asarray(batch.column("start_frame").to_pylist())
    assert (starts > 0).any() and (starts == np.asarray(batch.column("query_frame").to_pylist())).mean() > 0.9
    assert clips_batch([row]).column("refine_json").to_pylist()[0] == row["refine_json"]


def test_refine_disabled_keeps_stitching(shard, tmp_path):
    url, _ = shard
    (_, row), = _run(_spec(url, str(tmp_path), refine={"enabled": False}), url)
    assert row["refine_json"] is None
    scales = [np.cbrt(np.linalg.det(np.asarray(m).reshape(4, 4)[:3, :3])) for m in row["window_sim3"]]
    np.testing.assert_allclose(scales, 1.0, atol=F32_ATOL)  # provided depth: rigid stitching even without refinement
    with pytest.raises(Exception, match=r"refine\.solver"):
        _spec(url, str(tmp_path), refine={"solver": "ceres"})


def test_rejected_refinement_is_recorded_and_keeps_the_stitching(shard, tmp_path):
    """A refinement over its deviation bound is not applied: the clip gets the unrefined stitching (the same
    window placements and poses as `refine.enabled: false`) and refine_json says why."""
    url, _ = shard
    (result, row), = _run(_spec(url, str(tmp_path), refine={"max_deviation": 1e-12, "deviation_per_drift": 0.0}), url)
    report = json.loads(row["refine_json"])
    assert report["rejected"] and "max_deviation" in report["reject_reason"] and report["deviation"] > 1e-12
    (plain, plain_row), = _run(_spec(url, str(tmp_path / "off"), refine={"enabled": False}), url)
    np.testing.assert_allclose(np.asarray(row["window_sim3"]), np.asarray(plain_row["window_sim3"]), atol=1e-12)  # exact: rejected = the unrefined stitching, same code path and inputs
    np.testing.assert_allclose(result.extrinsics, plain.extrinsics, atol=1e-9)  # the same stitching path on the same inputs


def test_the_replica_ships_the_window_output_itself_and_it_finishes_the_same(shard, tmp_path):
    """What crosses replica -> finish is the clip's `WindowOutput`, compact: pickled as Ray ships it, it holds
    depths and float16 weights only (under 6 B per pixel per frame: no surfaces, 12 B more), and the shipped
    record finishes to the same clip, bit for bit, as the one that never left the process."""
    import pickle

    from egomono4d.model.output import WindowOutput

    url, _ = shard
    spec = _spec(url, str(tmp_path))
    (prepared,) = [stages.correspond_stage(spec, stages.decode_stage(spec, "s0", url, ref)) for ref in list_shard(url)]
    (windows,) = stages.infer_clips(get_predictor(spec), [prepared], spec.model.batch_windows)
    assert isinstance(windows.output, WindowOutput) and windows.output.surfaces_derived
    assert windows.output.weights.dtype.itemsize == 2
    wire = pickle.dumps(windows, protocol=5)
    n, f, h, w = windows.output.depths.shape
    assert len(wire) < 6 * n * f * h * w
    here, row_here = stages.finish_stage(spec, "hash", prepared, windows)
    shipped, row_shipped = stages.finish_stage(spec, "hash", prepared, pickle.loads(wire))
    for name in ("depths", "extrinsics", "intrinsics", "confidence", "flying", "world_points", "dynamic"):
        np.testing.assert_array_equal(getattr(shipped, name), getattr(here, name), err_msg=name)
    np.testing.assert_array_equal(shipped.tracks.span_xyz_world, here.tracks.span_xyz_world)

    def timeless(row):  # the clock's readings are the only run-dependent values
        refine = {k: v for k, v in json.loads(row["refine_json"]).items() if k != "seconds"}
        return {**{k: v for k, v in row.items() if k not in ("timings_json", "refine_json")}, "refine": refine}

    assert timeless(row_shipped) == timeless(row_here)


@pytest.mark.parametrize("points", [False, True])
def test_finish_stage_ships_world_points_only_when_stored(shard, tmp_path, points):
    """`products.points: false` (the default): the finished clip leaves without its world points (they are not
    stored); the point cloud that viewers and exporters read is then the unprojection of the stored depth with the
    stored K and pose, which agrees with the stitched points (the same frame poses, within float32 rounding)."""
    import torch

    from egomono4d.geometry import unproject

    url, syn = shard
    (result, _), = _run(_spec(url, str(tmp_path), products={"points": points}), url)
    if points:
        assert result.world_points is not None and result.world_points.shape == (*syn.depth.shape, 3)
        stitched = result.world_points
    else:
        assert result.world_points is None
        (stored, _), = _run(_spec(url, str(tmp_path), products={"points": True}), url)
        stitched = stored.world_points
    cloud = result.world_point_cloud()
    # independent of `world_point_cloud`: x_world = R · unproject(depth, K_pixels) + t, frame by frame
    cam = unproject(torch.from_numpy(result.depths).double(), torch.from_numpy(result.intrinsics).double(),
                    normalized=False).numpy()
    world = np.einsum("tij,thwj->thwi", result.extrinsics[:, :3, :3], cam) + result.extrinsics[:, None, None, :3, 3]
    ok = ~result.flying
    np.testing.assert_allclose(cloud[ok], world[ok], atol=1e-4 * syn.scene_extent)
    np.testing.assert_allclose(stitched[ok], world[ok], atol=1e-4 * syn.scene_extent)
