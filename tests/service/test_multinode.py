"""Many nodes on one machine (`ray.cluster_utils.Cluster`, 1-CPU nodes, a custom `replica_slot`
resource for the "GPU" nodes): every scenario runs on one cluster in one subprocess
(tests/service/multinode_job.py, started once for the module), each test checks its scenario's result."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from egomono4d.io import open_output
from tests.service.test_pipeline import assert_exactly_once

# the module fixture runs every scenario (~1.5 min on a quiet machine): the per-test timeout covers all three
pytestmark = [pytest.mark.ray, pytest.mark.slow, pytest.mark.timeout(2700)]
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenarios(synthetic_shards, tmp_path_factory):
    """(results by scenario name, output folder, clips of the 4x2 shards, clips of the 1x2 shard)."""
    many, many_clips = synthetic_shards(4, 2)  # 8 clips: the second replica is sent some before the job ends
    one, one_clips = synthetic_shards(1, 2)
    out = tmp_path_factory.mktemp("multinode")
    env = {**os.environ, "RAY_raylet_start_wait_time_s": "120"}  # a loaded machine: Ray's 30 s node-start window
    proc = subprocess.run([sys.executable, "-m", "tests.service.multinode_job", str(out), f"{many}/*.tar",
                           f"{one}/*.tar"], cwd=REPO, env=env, capture_output=True, text=True, timeout=2400)  # fmt: skip
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):]), out, many_clips, one_clips


def _result(scenarios, name: str) -> dict:
    r = scenarios[0][name]
    assert "error" not in r, r["error"]
    return r


def test_node_removed_mid_job_completes_with_a_clean_runs_outputs(scenarios):
    """The node is removed while its replica has calls in flight: those clips are retried (the fault
    hit running work), the replica is marked lost, and the output equals a clean run's."""
    r, out, clips = _result(scenarios, "node_removed"), scenarios[1], scenarios[2]
    assert r["removed"] and r["removed"]["inflight_calls"] > 0, r["removed"]
    faulty, clean = r["faulty"], r["clean"]
    lost = [rep for rep in faulty["replicas"] if rep["lost"]]
    # the removed node's replica counted lost (the job's own summary), and only it
    assert faulty["replicas_lost"] >= 1 and [rep["index"] for rep in lost] == [r["removed"]["index"]], faulty["replicas"]
    assert clean["clip_retries"] == 0 and not clean["shards_redone"] and clean["replicas_lost"] == 0
    assert faulty["clip_retries"] > 0 or faulty["shard_retries"] > 0, faulty  # lost work redone
    assert faulty["shards_committed"] == 4 and faulty["shards_quarantined"] == 0
    assert faulty["clips_ok"] == clean["clips_ok"] == 8
    assert_exactly_once(out / "faulty", clips)
    a, b = open_output(str(out / r["clean_dir"])), open_output(str(out / "faulty"))  # node_joins' run, fault-free
    assert a.keys() == b.keys() == sorted(clips)
    for key in a.keys():
        ca, cb = a.clip(key), b.clip(key)
        np.testing.assert_array_equal(ca.depths, cb.depths)
        np.testing.assert_allclose(ca.extrinsics, cb.extrinsics, atol=1e-6)
        np.testing.assert_allclose(ca.tracks.xyz_world, cb.tracks.xyz_world, atol=1e-5)


def test_replicas_follow_the_cluster_when_a_node_joins(scenarios):
    r, out, clips = _result(scenarios, "node_joins"), scenarios[1], scenarios[2]
    s = r["summary"]
    assert r["joined"] and s["shards_committed"] == 4 and s["clips_ok"] == 8
    assert s["replicas_started"] == 2  # auto: one per node with the replica resource, the second after the join
    on_joined = [p for p in s["replicas"] if p["node"] == r["joined"]]
    # the new replica did work: its actor's own count of the clips it ran in this job
    assert len(on_joined) == 1 and on_joined[0]["clips_processed"] >= 1, s["replicas"]
    assert sum(p["clips_processed"] for p in s["replicas"]) >= 8
    assert_exactly_once(out / "joins", clips)


def test_one_fake_gpu_with_gpu_flow_does_not_deadlock(scenarios):
    """Old behaviour: the replica held the only GPU and every correspondence task waited for a whole GPU
    (`num_gpus=1 if flow.device == "cuda"`): the job never finished. Correspondence now runs on the replica."""
    r, out, clips = _result(scenarios, "fake_gpu"), scenarios[1], scenarios[3]
    assert r["summary"]["shards_committed"] == 1 and r["summary"]["clips_ok"] == 2
    gpu = open_output(str(out / "gpu"))
    assert gpu.keys() == sorted(clips) and gpu.clip(gpu.keys()[0]).tracks is not None
