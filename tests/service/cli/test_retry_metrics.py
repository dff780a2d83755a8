"""Issue 20 item 10: clip retries reach the dashboard — `summary.json`'s `clip_retries` moved nothing on
`egomono4d_retries_total` (only shard retries did), although the docs call its `unit` label the unit of retry.
A replica killed mid-job: every clip retry is counted as retries{unit="clip"}, as many as the summary says."""

from __future__ import annotations

from tests.service.conftest import replica_killer


def test_clip_retries_move_the_retries_metric(ray_cluster, synthetic_shards, tmp_path, monkeypatch):
    from jobs.spec import load_spec
    from service.runtime import run_job
    from service.runtime.metrics import DriverMetrics

    counted: list[tuple[str, float, dict]] = []
    original = DriverMetrics.inc

    def recording_inc(self, name, value=1.0, **tags):
        counted.append((name, value, tags))
        return original(self, name, value, **tags)

    monkeypatch.setattr(DriverMetrics, "inc", recording_inc)
    kill_replica, killed = replica_killer(ray_cluster)

    folder, _ = synthetic_shards(2, 2)
    spec = load_spec({"inputs": {"shards": [f"{folder}/*.tar"]}, "output": {"url": str(tmp_path / "out")},
                      "model": {"name": "stand_in", "stand_in_latency_s": 0.3, "batch_windows": 1},
                      "flow": {"name": "none"}, "tracks": {"enabled": False},
                      "resolution": {"height": 96, "width": 128, "resize": "none"},
                      "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 1}})
    summary = run_job(spec, on_event=kill_replica)
    assert killed and summary.clips_ok == 4
    clip_retries = sum(v for name, v, tags in counted if name == "retries" and tags.get("unit") == "clip")
    assert summary.clip_retries >= 1 and clip_retries == summary.clip_retries
