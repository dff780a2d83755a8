"""Many nodes on one machine (`ray.cluster_utils.Cluster`, 1-CPU nodes, a custom `replica_slot`
resource for the "GPU" nodes), each scenario in a subprocess (tests/service/multinode_job.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from egomono4d.io import open_output
from tests.service.test_pipeline import assert_exactly_once

pytestmark = [pytest.mark.ray, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[2]


def scenario(name: str, pattern: str, out: Path, timeout: float = 840) -> dict:
    proc = subprocess.run([sys.executable, "-m", "tests.service.multinode_job", name, pattern, str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):])


def test_node_removed_mid_job_completes_with_a_clean_runs_outputs(synthetic_shards, tmp_path):
    """The node is removed while its replica has calls in flight: those clips are retried (the fault
    hit running work), the replica is marked lost, and the output equals a clean run's."""
    # 8 clips: enough work that the second replica (ready a few seconds after the first) is sent some
    # before the job ends, on a quiet machine too (with 4 the first replica took them all: nothing to hit)
    folder, clips = synthetic_shards(4, 2)
    r = scenario("node_removed", f"{folder}/*.tar", tmp_path)
    assert r["removed"] and r["removed"]["inflight_calls"] > 0, r["removed"]
    assert r["removed"]["index"] in r["lost"], r  # the removed node's replica counted lost
    assert r["clean"]["clip_retries"] == 0 and not r["clean"]["shards_redone"]
    assert r["faulty"]["clip_retries"] > 0 or r["faulty"]["shard_retries"] > 0, r["faulty"]  # lost work redone
    assert r["faulty"]["shards_committed"] == 4 and r["faulty"]["shards_quarantined"] == 0
    assert r["faulty"]["clips_ok"] == r["clean"]["clips_ok"] == 8
    assert_exactly_once(tmp_path / "faulty", clips)
    a, b = open_output(str(tmp_path / "clean")), open_output(str(tmp_path / "faulty"))
    assert a.keys() == b.keys() == sorted(clips)
    for key in a.keys():
        ca, cb = a.clip(key), b.clip(key)
        np.testing.assert_array_equal(ca.depths, cb.depths)
        np.testing.assert_allclose(ca.extrinsics, cb.extrinsics, atol=1e-6)
        np.testing.assert_allclose(ca.tracks.xyz_world, cb.tracks.xyz_world, atol=1e-5)


def test_replicas_follow_the_cluster_when_a_node_joins(synthetic_shards, tmp_path):
    folder, clips = synthetic_shards(4, 2)
    r = scenario("node_joins", f"{folder}/*.tar", tmp_path)
    s = r["summary"]
    assert r["joined"] and s["shards_committed"] == 4 and s["clips_ok"] == 8
    assert s["replicas_started"] == 2  # auto: one per node with the replica resource, the second after the join
    on_joined = [p for p in r["processed"] if p["node"] == r["joined"]]
    assert len(on_joined) == 1 and on_joined[0]["clips"] >= 1, r["processed"]  # the new replica did work
    assert sum(p["clips"] for p in r["processed"]) >= 8
    assert_exactly_once(tmp_path / "joins", clips)


def test_one_fake_gpu_with_gpu_flow_does_not_deadlock(synthetic_shards, tmp_path):
    """Old behaviour: the replica held the only GPU and every correspondence task waited for a whole GPU
    (`num_gpus=1 if flow.device == "cuda"`): the job never finished. Correspondence now runs on the replica."""
    folder, clips = synthetic_shards(1, 2)
    r = scenario("fake_gpu", f"{folder}/*.tar", tmp_path)
    assert r["summary"]["shards_committed"] == 1 and r["summary"]["clips_ok"] == 2
    out = open_output(str(tmp_path / "gpu"))
    assert out.keys() == sorted(clips) and out.clip(out.keys()[0]).tracks is not None
