"""Faults: poison inputs are quarantined or failed with reasons while the rest commits; a killed
replica is replaced with identical outputs; a killed driver + rerun loses and duplicates nothing."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from egomono4d.io import open_output
from egomono4d.io.shard_codec import add_tar_member, clip_members
from jobs.spec import load_spec
from service.runtime import run_job
from tests.service.conftest import as_clip, render, replica_killer
from tests.service.test_pipeline import assert_exactly_once, provided_spec

pytestmark = [pytest.mark.ray]
REPO = Path(__file__).resolve().parents[2]


def stand_in_spec(inputs: str, output: str, latency: float = 0.01, **over) -> dict:
    spec = {
        "inputs": {"shards": [inputs]},
        "output": {"url": output},
        "model": {"name": "stand_in", "stand_in_latency_s": latency},
        "flow": {"name": "none"},
        "tracks": {"enabled": False},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 2},
        "retries": {"max_attempts": 2, "backoff_s": 0.05},
    }
    spec.update(over)
    return spec


def test_poison_inputs(ray_cluster, synthetic_shards, tmp_path):
    import tarfile

    folder, _clips = synthetic_shards(2, 2)
    inputs = tmp_path / "in"
    inputs.mkdir()
    good = (folder / "shard-000000.tar").read_bytes()
    (inputs / "a-good.tar").write_bytes(good)
    (inputs / "b-truncated.tar").write_bytes(good[: len(good) // 2])
    (inputs / "c-not-a-tar.tar").write_bytes(b"this is a text file, not a tar archive\n" * 50)
    members = clip_members(as_clip("ok_clip", render(7)), "png")
    bad_frame = [(n, b"\xff\xd8 not an image") if n.endswith(".0003.png") else (n, d)
                 for n, d in clip_members(as_clip("bad_frame", render(8)), "png")]
    empty = [(n, d) for n, d in clip_members(as_clip("empty_clip", render(9)), "png") if n.endswith(".json")]
    with tarfile.open(inputs / "d-mixed.tar", "w") as tar:
        for name, data in members + bad_frame + empty:
            add_tar_member(tar, name, data)

    out_dir = tmp_path / "out"
    from service.cli.cmd_run import run_spec

    spec = load_spec(stand_in_spec(f"{inputs}/*.tar", str(out_dir)))
    assert run_spec(spec, progress=False) == 1  # non-zero: something was quarantined
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["shards_committed"] == 2 and summary["shards_quarantined"] == 2
    quarantine = {p.name.split("-")[0] + "-" + p.name.split("-")[1]: json.loads(p.read_text())
                  for p in (out_dir / "quarantine").iterdir()}
    assert set(quarantine) == {"b-truncated", "c-not"}
    assert "truncated" in quarantine["b-truncated"]["error"]
    assert "not a readable tar" in quarantine["c-not"]["error"] or "no members" in quarantine["c-not"]["error"]
    assert quarantine["b-truncated"]["traceback"]

    out = open_output(str(out_dir))
    assert out.keys() == sorted(["clip000_00", "clip000_01", "ok_clip"])
    assert out.failed_keys() == ["bad_frame", "empty_clip"]
    rows = {r["clip_key"]: r for r in out.table("clips").to_pylist()}
    assert "undecodable image" in rows["bad_frame"]["error"] and rows["bad_frame"]["status"] == "failed"
    assert "empty clip" in rows["empty_clip"]["error"]


@pytest.mark.slow
def test_killed_replica_gives_identical_outputs(ray_cluster, synthetic_shards, provided_reference, tmp_path):
    folder, clips = synthetic_shards(2, 2)
    pattern = f"{folder}/*.tar"
    _, clean_dir, clean, _ = provided_reference  # the same spec's fault-free run (test_pipeline's end-to-end job)
    assert clean.clips_ok == 4

    kill_replica, killed = replica_killer(ray_cluster)

    spec = load_spec(provided_spec(pattern, str(tmp_path / "faulty"), resources={"cpus_per_replica": 0,
                                                                                   "max_clips_in_flight": 1}))
    summary = run_job(spec, on_event=kill_replica)
    assert killed and summary.shards_committed == 2 and summary.shards_quarantined == 0
    # the clip is the unit of retry (old behaviour: the killed call failed its clips' shard attempt and the
    # whole shard was recomputed at once)
    assert summary.shard_retries == 0 and summary.clip_retries >= 1
    assert_exactly_once(tmp_path / "faulty", clips)
    a, b = open_output(str(clean_dir)), open_output(str(tmp_path / "faulty"))
    assert a.keys() == b.keys()
    for key in a.keys():
        ca, cb = a.clip(key), b.clip(key)
        np.testing.assert_array_equal(ca.depths, cb.depths)
        np.testing.assert_allclose(ca.extrinsics, cb.extrinsics, atol=1e-6)
        np.testing.assert_allclose(ca.tracks.xyz_world, cb.tracks.xyz_world, atol=1e-5)


@pytest.mark.slow
def test_killed_driver_then_rerun(ray_cluster, synthetic_shards, tmp_path):
    folder, clips = synthetic_shards(4, 1)
    out_dir = tmp_path / "out"
    spec_dict = stand_in_spec(f"{folder}/*.tar", str(out_dir), latency=0.4)
    spec_path = tmp_path / "job.yaml"
    spec_path.write_text(yaml.safe_dump(spec_dict))
    address = ray_cluster.get_runtime_context().gcs_address  # the driver joins the session's cluster (no start)
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli.main", "run", str(spec_path), "--address", address, "--no-progress"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 420  # a loaded machine can take minutes to the first commit (at load ~45: > 120 s)
        while time.time() < deadline and proc.poll() is None:
            manifests = list((out_dir / "manifests").glob("*.json")) if (out_dir / "manifests").exists() else []
            if manifests:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the job ended before it could be killed"
        proc.send_signal(signal.SIGKILL)  # the driver dies mid-job
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    committed_before = len(list((out_dir / "manifests").glob("*.json")))
    assert 1 <= committed_before < 4
    summary = run_job(load_spec(spec_dict))
    assert summary.shards_skipped == committed_before
    assert summary.shards_committed == 4 - committed_before
    assert_exactly_once(out_dir, clips)
    assert len(open_output(str(out_dir))) == 4


def test_dead_committer_retries_shard_and_recycled_replicas(ray_cluster, synthetic_shards, tmp_path):
    """A stage actor lost mid-shard fails that attempt: the shard is retried and commits once;
    replicas recycled after every clip still serve every window."""
    folder, clips = synthetic_shards(2, 2)
    killed = []

    def kill_committer(kind, info):
        if kind == "clip" and not killed:
            run = next(r for r in info["driver"].active_runs if r.data.get("committer") is not None)
            ray_cluster.kill(run.data["committer"], no_restart=True)
            killed.append(run.id)

    spec = load_spec(stand_in_spec(f"{folder}/*.tar", str(tmp_path / "out"),
                                   resources={"cpus_per_replica": 0, "recycle_replica_after_clips": 1,
                                              "max_clips_in_flight": 2}))
    summary = run_job(spec, on_event=kill_committer)
    assert killed and summary.shard_retries >= 1
    assert summary.shards_committed == 2 and summary.shards_quarantined == 0 and summary.clips_ok == 4
    assert_exactly_once(tmp_path / "out", clips)
    manifest = json.loads((tmp_path / "out" / "manifests" / f"{killed[0]}.json").read_text())
    assert manifest["attempt_number"] >= 2


def test_repeated_failures_quarantine_with_traceback(ray_cluster, synthetic_shards, tmp_path):
    folder, _ = synthetic_shards(2, 2)

    def kill_always(kind, info):
        if kind == "listed":
            for r in info["driver"].active_runs:
                if r.id == info["shard"] and r.data.get("committer") is not None:
                    ray_cluster.kill(r.data["committer"], no_restart=True)

    spec = load_spec(stand_in_spec(f"{folder}/shard-000000.tar", str(tmp_path / "out")))
    summary = run_job(spec, on_event=kill_always)
    assert summary.shards_quarantined == 1 and summary.shards_committed == 0
    (record,) = [json.loads(p.read_text()) for p in (tmp_path / "out" / "quarantine").iterdir()]
    assert record["attempts"] == 2 and "Actor" in record["error"] and record["traceback"]


def test_changed_spec_new_version_directory(ray_cluster, synthetic_shards, tmp_path):
    folder, _ = synthetic_shards(2, 2)
    out_dir = tmp_path / "out"
    first = run_job(load_spec(stand_in_spec(f"{folder}/shard-000000.tar", str(out_dir))))
    changed = stand_in_spec(f"{folder}/shard-000000.tar", str(out_dir), windows={"size": 5, "overlap": 2})
    changed["output"]["on_spec_change"] = "new_version"
    second = run_job(load_spec(changed))
    assert second.spec_hash != first.spec_hash
    assert second.output == f"{out_dir}/v-{second.spec_hash}" and second.shards_committed == 1
    assert open_output(str(out_dir)).keys() == open_output(second.output).keys() == ["clip000_00", "clip000_01"]
    assert open_output(second.output).clip("clip000_00").info["window_stop"][0] == 5
