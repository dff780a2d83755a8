"""Hierarchical dispatch on the local cluster (2 feeders, stand-in replicas): a job run through feeders
commits every clip exactly once with the single loop's outputs, a duplicate clip key across shards
that different feeders handle is still caught (the check is job-wide), and a feeder SIGKILLed mid-job
loses and duplicates nothing."""

from __future__ import annotations

import os
import signal
import tarfile

import numpy as np
import pytest

from egomono4d.io import open_output
from egomono4d.io.shard_codec import add_tar_member, clip_members
from jobs.spec import load_spec
from service.runtime import run_job
from tests.service.conftest import as_clip, render
from tests.service.test_faults import stand_in_spec
from tests.service.test_pipeline import assert_exactly_once

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def _spec(inputs, output: str, *, feeders: bool, latency: float = 0.0, **over):
    res = {"cpus_per_replica": 0, "cpus_per_decode": 0.25, "cpus_per_finish": 0.25, "model_replicas": 2,
           "max_clips_in_flight": 4, "max_shards_in_flight": 1}
    if feeders:
        res["replicas_per_feeder"] = 1  # 2 replicas -> 2 feeders of 1 replica each
    spec = stand_in_spec(inputs, output, latency=latency, resources=res, **over)
    if isinstance(inputs, list):
        spec["inputs"] = {"shards": inputs}
    return load_spec(spec)


def test_feeders_match_the_single_loop_and_catch_duplicates_across_feeders(ray_cluster, synthetic_shards, tmp_path):
    folder, _ = synthetic_shards(1, 2)
    d = tmp_path / "in"
    d.mkdir()
    (d / "a.tar").write_bytes((folder / "shard-000000.tar").read_bytes())
    with tarfile.open(d / "dup.tar", "w") as tar:  # clip000_01 is also in a.tar (same frames: render(seed=1))
        for name, data in clip_members(as_clip("clip000_01", render(1)), "png") + clip_members(
                as_clip("fresh", render(2)), "png"):
            add_tar_member(tar, name, data)
    inputs = [str(d / "a.tar"), str(d / "dup.tar")]

    single = run_job(_spec(inputs, str(tmp_path / "single"), feeders=False))
    assert single.dispatch == "single" and single.clips_ok == 3

    committed_by: dict[str, int] = {}

    def record(kind, info):
        if kind == "committed":
            committed_by[info["shard"]] = info["record"]["feeder"]

    hier = run_job(_spec(inputs, str(tmp_path / "hier"), feeders=True), on_event=record)
    assert hier.dispatch == "hierarchical" and len(hier.feeders) == 2
    assert hier.shards_committed == 2 and hier.clips_ok == 3 and hier.shards_quarantined == 0
    # the two shards went to different feeders, and the key they share was still caught (job-wide check)
    assert sorted(committed_by.values()) == [1, 2]
    (dup,) = hier.duplicate_clips
    assert dup["clip_key"] == "clip000_01" and {s.split("-")[0] for s in dup["shards"]} == {"a", "dup"}
    assert committed_by[dup["shards"][0]] != committed_by[dup["shards"][1]]
    a, b = open_output(str(tmp_path / "single")), open_output(str(tmp_path / "hier"))
    assert a.keys() == b.keys() == ["clip000_00", "clip000_01", "fresh"]
    rows = b.table("clips").to_pylist()
    assert sorted(r["clip_key"] for r in rows) == b.keys()  # every clip exactly once
    for key in a.keys():
        ca, cb = a.clip(key), b.clip(key)
        np.testing.assert_array_equal(ca.depths, cb.depths)
        np.testing.assert_allclose(ca.extrinsics, cb.extrinsics, atol=1e-6)
        np.testing.assert_allclose(ca.intrinsics, cb.intrinsics, atol=1e-6)


def test_a_feeder_killed_mid_job_loses_and_duplicates_nothing(ray_cluster, synthetic_shards, tmp_path):
    folder, clips = synthetic_shards(6, 1)
    killed: list[int] = []
    lost: list[dict] = []

    def kill_a_busy_feeder(kind, info):
        drv = info["driver"]
        if kind == "feeder_lost":
            lost.append(info)
        if kind != "committed" or killed:
            return
        fs = drv.feeder_set
        busy = [f for f in fs.feeders.values() if drv.dispatch.assigned_to(f["index"])]
        if busy:
            pid = ray_cluster.get(busy[0]["actor"].pid.remote())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    spec = _spec(f"{folder}/*.tar", str(tmp_path / "out"), feeders=True, latency=0.2)
    summary = run_job(spec, on_event=kill_a_busy_feeder)
    assert killed and lost, "no feeder was killed mid-job"
    assert summary.shards_committed == 6 and summary.shards_quarantined == 0
    assert summary.clips_ok == 6  # each committed shard counted once (recovered ones from their manifest)
    assert len(summary.feeders) == 3 and sum(1 for f in summary.feeders if "lost" in f) == 1  # a fresh one
    assert lost[0]["reassigned"] or lost[0]["recovered"]
    assert_exactly_once(tmp_path / "out", clips)
