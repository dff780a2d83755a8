"""End to end on synthetic shards (local Ray, 2 CPUs): exactly-once outputs, provided-depth accuracy,
rerun skips committed shards, a changed spec refuses, model mode."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.io import open_output
from jobs.spec import load_spec
from service.runtime import SpecChangedError, run_job
from tests.service.conftest import T

pytestmark = [pytest.mark.ray]


def provided_spec(inputs: str, output: str, **over) -> dict:
    spec = {
        "inputs": {"shards": [inputs]},
        "output": {"url": output},
        "depth": {"source": "provided"},
        "intrinsics": {"source": "supplied"},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "tracks": {"grid_size": 6},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 4},
    }
    for k, v in over.items():
        spec[k] = v
    return spec


def assert_exactly_once(out_dir, expected_keys):
    import duckdb  # a test dependency (`test` extra): never skip the exactly-once check

    con = duckdb.connect()
    rows = con.execute(
        f"SELECT clip_key, count(*), count(DISTINCT frame_index) FROM read_parquet('{out_dir}/frames/*.parquet') GROUP BY 1"
    ).fetchall()
    assert sorted(r[0] for r in rows) == sorted(expected_keys)
    assert all(r[1] == T and r[2] == T for r in rows), rows
    clip_rows = con.execute(f"SELECT clip_key FROM read_parquet('{out_dir}/clips/*.parquet')").fetchall()
    assert len(clip_rows) == len({r[0] for r in clip_rows}) == len(expected_keys)


@pytest.mark.slow
def test_provided_depth_end_to_end(provided_reference, synthetic_shards):
    from egomono4d.metrics.camera import camera_metrics

    folder, _ = synthetic_shards(2, 2)
    spec_dict, out_dir, summary, clips = provided_reference  # the job ran once (test_faults' clean run too)
    spec = load_spec(spec_dict)
    assert summary.shards_committed == 2 and summary.shards_quarantined == 0
    assert summary.clips_ok == 4 and summary.frames == 4 * T
    assert_exactly_once(out_dir, clips)

    out = open_output(str(out_dir))
    assert out.metadata()["egomono4d.depth_units"] == "metric"
    for key, syn in clips.items():
        r = out.clip(key)
        assert r.info["spec_hash"] == summary.spec_hash and r.info["intrinsics_source"] == "supplied"
        cm = camera_metrics(r.extrinsics, syn.extrinsics.astype(np.float64))
        assert cm.ate_rmse_mm / 1000.0 < 1e-3 * syn.scene_extent, (key, cm.ate_rmse_mm, syn.scene_extent)
        # depth is the clip's own metric depth (float16 storage)
        np.testing.assert_allclose(r.depths, syn.depth, rtol=2e-3)
        # 3D tracks, in the first camera's frame, against the ground-truth tracks
        gt_cam0 = (syn.tracks_3d @ np.linalg.inv(syn.extrinsics[0])[:3, :3].T) + np.linalg.inv(syn.extrinsics[0])[:3, 3]
        both = r.tracks.visible & syn.tracks_visible
        err = np.linalg.norm(r.tracks.xyz_camera0 - gt_cam0, axis=-1)[both]
        assert both.mean() > 0.5 and np.median(err) < 0.01 * syn.scene_extent, np.median(err)

    # a rerun of the same spec skips every committed shard and changes nothing
    before = {p.name: p.stat().st_mtime_ns for p in (out_dir / "frames").iterdir()}
    again = run_job(spec)
    assert again.shards_skipped == 2 and again.shards_committed == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out_dir / "frames").iterdir()} == before

    # a changed spec refuses to mix into this output ...
    changed = load_spec(provided_spec(f"{folder}/*.tar", str(out_dir), windows={"size": 5, "overlap": 1}))
    with pytest.raises(SpecChangedError, match="refusing to mix"):
        run_job(changed)
    # ... but more replicas (resources are not part of the hash) is the same job
    same = load_spec(provided_spec(f"{folder}/*.tar", str(out_dir), resources={"model_replicas": 2, "cpus_per_replica": 0}))
    assert run_job(same).shards_skipped == 2


@pytest.mark.slow
def test_model_mode_end_to_end(ray_cluster, synthetic_shards, tmp_path):
    """The network path: the `tiny` preset when egomono4d.model.build_model exists, else the stand-in."""
    try:
        from egomono4d.model import build_model  # noqa: F401

        model = {"name": "egomono4d", "preset": "tiny", "device": "cpu", "batch_windows": 4,
                 "allow_random_weights": True}
    except ImportError:
        model = {"name": "stand_in", "stand_in_latency_s": 0.01}
    folder, clips = synthetic_shards(2, 2)
    out_dir = tmp_path / "out"
    spec = load_spec(
        {
            "inputs": {"shards": [f"{folder}/*.tar"]},
            "output": {"url": str(out_dir)},
            "model": model,
            "resolution": {"height": 64, "width": 96, "resize": "crop"},
            "tracks": {"grid_size": 4},
            "flow": {"dis_preset": "ultrafast"},
            "resources": {"cpus_per_replica": 1},
        }
    )
    summary = run_job(spec)
    assert summary.shards_committed == 2 and summary.clips_ok == 4, summary
    out = open_output(str(out_dir))
    assert out.keys() == sorted(clips)
    r = out.clip(out.keys()[0])
    assert r.depths.shape == (T, 64, 96) and np.isfinite(r.depths).all()
    np.testing.assert_allclose(r.extrinsics[0], np.eye(4), atol=1e-5)
    assert r.info["depth_units"] == "up_to_scale" and r.info["intrinsics_source"] == "predicted"
    expected_model = "egomono4d-tiny" if model["name"] == "egomono4d" else "stand_in"
    assert r.info["model"] == expected_model
    assert r.info["checkpoint_hash"] == ("random-init" if model["name"] == "egomono4d" else "none")
    assert len(r.info["window_start"]) == len(r.info["window_sim3"]) >= 2
    assert out.metadata()["egomono4d.depth_units"] == "up_to_scale"
