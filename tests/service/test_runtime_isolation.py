"""Issue 9 failures on the runtime side, each checked against the old behaviour it replaces:
batch poisoning, one shard under several URL spellings, clip keys in two shards, job-level errors
(exit 2, one line), quarantine reasons without a doubled prefix, a second driver on one output,
random weights, the GPU plan that deadlocked."""

from __future__ import annotations

import json
import os
import tarfile

import numpy as np
import pytest

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, open_output
from egomono4d.io.shard_codec import add_tar_member, clip_members
from jobs.spec import load_spec
from service.reconstruct.stages import infer_isolated
from tests.service.conftest import as_clip, render
from tests.service.test_stages import Recording, prepared

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def stand_in(inputs: list[str], output: str, **over) -> dict:
    spec = {
        "inputs": {"shards": inputs},
        "output": {"url": output},
        "model": {"name": "stand_in", "stand_in_latency_s": 0.0, "batch_windows": 64},
        "flow": {"name": "none"},
        "tracks": {"enabled": False},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 8},
        "retries": {"max_attempts": 2, "backoff_s": 0.05},
    }
    spec.update(over)
    return spec


# ----------------------------------------------------------------------------- without Ray


def test_a_failed_batch_is_retried_clip_by_clip():
    """Old behaviour: one exception failed every clip of the replica call (and their shards)."""

    class Poisoned(Recording):
        def forward_window(self, videos, flows_forward, flows_backward, **extras):
            if float(videos.max()) > 0.9:  # the poisoned clip's frames are white
                raise RuntimeError("CUDA error: an illegal memory access")
            return super().forward_window(videos, flows_forward, flows_backward, **extras)

    clips = [prepared("a", 7, [(0, 4), (3, 7)]), prepared("bad", 7, [(0, 4), (3, 7)]), prepared("c", 7, [(0, 4)])]
    clips[1].clip.frames[:] = 255
    pred = Poisoned()
    out = infer_isolated(pred, clips, batch_windows=8)
    assert [type(o).__name__ for o in out] == ["ClipWindows", "ClipFailure", "ClipWindows"]
    assert out[1].key == "bad" and "illegal memory access" in out[1].reason and out[1].reason.startswith("inference:")
    assert out[0].output.depths.shape == (2, 4, 16, 24) and out[2].output.depths.shape == (1, 4, 16, 24)


def test_feasibility_names_the_numbers_and_the_gpu_plan_no_longer_deadlocks():
    """Old behaviour: every correspondence task of jobs/epic-kitchens-frames.yaml asked for a whole GPU
    while 8 one-GPU replicas held all 8: the job waited forever. Now correspondence runs on the replica."""
    from service.runtime.plan import check_feasibility, stage_demands

    spec = load_spec(os.path.join(REPO, "jobs", "epic-kitchens-frames.yaml"))
    assert spec.flow.device == "cuda" and spec.resources.gpus_per_replica == 1
    assert "GPU" not in stage_demands(spec)["prepare"]  # no GPU task beside the replicas
    gpu_nodes = {f"gpu-{i}": {"CPU": 8, "GPU": 1} for i in range(8)}
    assert check_feasibility(spec, gpu_nodes) == []
    half = {f"gpu-{i}": {"CPU": 8, "GPU": 1} for i in range(4)}
    (problem,) = check_feasibility(spec, half)
    assert "model_replicas=8" in problem and "GPU: 8" in problem and "GPU: 4" in problem
    # a declared GPU fraction for separate correspondence tasks must still fit beside the replicas
    frac = load_spec(os.path.join(REPO, "jobs", "epic-kitchens-frames.yaml"),
                     {"resources.gpus_per_correspond": 0.5, "resources.model_replicas": 1})
    (problem,) = check_feasibility(frac, {"gpu-0": {"CPU": 8, "GPU": 1}})
    assert "leaves no room for the prepare" in problem and "GPU: 0.5" in problem
    assert check_feasibility(frac, {"gpu-0": {"CPU": 8, "GPU": 2}}) == []
    # CPU-only: a replica that takes the node's only CPU would starve decoding
    cpu = load_spec(stand_in(["/x.tar"], "/o", resources={"cpus_per_replica": 1}))
    assert check_feasibility(cpu, {"n": {"CPU": 1}}) and check_feasibility(cpu, {"n": {"CPU": 2}}) == []


def test_dry_run_refuses_an_impossible_plan_and_an_unwritable_output(synthetic_shards, tmp_path, capsys):
    from service.cli.main import main

    folder, _ = synthetic_shards(2, 2)
    spec = tmp_path / "job.yaml"
    import yaml

    spec.write_text(yaml.safe_dump(stand_in([f"{folder}/*.tar"], str(tmp_path / "out"),
                                            resources={"gpus_per_replica": 1, "cpus_per_replica": 0})))
    assert main(["run", str(spec), "--dry-run", "--num-cpus", "2"]) == 2
    err = capsys.readouterr().err
    assert "a model replica needs {GPU: 1}" in err and "no node offers it" in err
    (tmp_path / "file").write_text("x")
    spec.write_text(yaml.safe_dump(stand_in([f"{folder}/*.tar"], str(tmp_path / "file" / "out"))))
    assert main(["run", str(spec), "--dry-run", "--num-cpus", "2"]) == 2
    assert "regular file" in capsys.readouterr().err  # the sink's check_writable names the problem
    spec.write_text(yaml.safe_dump(stand_in([f"{folder}/*.tar"], str(tmp_path / "out"))))
    assert main(["run", str(spec), "--dry-run", "--num-cpus", "2"]) == 0
    assert "plan             feasible on 1 node(s) (CPU: 2)" in capsys.readouterr().out


# ----------------------------------------------------------------------------- one Ray job


@pytest.fixture
def inputs(synthetic_shards, tmp_path):
    """a.tar (2 clips); the same file as file:// URL and via a symlink; mixed.tar (clips alternating
    with and without intrinsics); dup.tar (a key of a.tar + a new one); junk.tar (not a tar)."""
    folder, _ = synthetic_shards(1, 2)
    d = tmp_path / "in"
    d.mkdir()
    a = d / "a.tar"
    a.write_bytes((folder / "shard-000000.tar").read_bytes())
    os.symlink(a, d / "link.tar")
    with ClipShardWriter(str(d / "mixed.tar"), frame_format="png") as w:
        for i in range(4):
            syn = render(seed=40 + i)
            K = syn.intrinsics.astype(np.float64) if i % 2 == 0 else None
            w.write(Clip(f"mixed{i}", syn.frames, ClipMetadata(fps=syn.fps, intrinsics=K)))
    with tarfile.open(d / "dup.tar", "w") as tar:
        for name, data in clip_members(as_clip("clip000_01", render(1)), "png") + clip_members(
                as_clip("fresh", render(2)), "png"):
            add_tar_member(tar, name, data)
    (d / "junk.tar").write_bytes(b"\x1b[31mnot a tar\x1b[0m" * 64)
    return d


@pytest.mark.ray
def test_isolation_identity_duplicates_and_quarantine_reasons(ray_cluster, inputs, tmp_path, capsys):
    """Old behaviour: mixed.tar was quarantined ("batch has extras"), a.tar ran three times and then
    open_output refused the output, clip000_01 committed twice, the junk shard's reason read
    "RayTaskError(ShardFormatError): ShardFormatError: ..." with ANSI codes."""
    from service.cli.cmd_run import run_spec

    d = inputs
    out = tmp_path / "out"
    spec = load_spec(stand_in([str(d / "a.tar"), f"file://{d / 'a.tar'}", str(d / "link.tar"), str(d / "mixed.tar"),
                               str(d / "dup.tar"), str(d / "junk.tar")], str(out)))
    assert run_spec(spec, progress=False) == 1  # junk.tar quarantined
    summary = json.loads((out / "summary.json").read_text())
    assert summary["shards_total"] == 4  # a.tar once, whatever its spelling
    assert summary["shards_committed"] == 3 and summary["shards_quarantined"] == 1
    reader = open_output(str(out))
    assert reader.keys() == sorted(["clip000_00", "clip000_01", "mixed0", "mixed1", "mixed2", "mixed3", "fresh"])
    rows = reader.table("clips").to_pylist()
    assert sorted(r["clip_key"] for r in rows) == reader.keys()  # every clip exactly once
    (dup,) = summary["duplicate_clips"]
    assert dup["clip_key"] == "clip000_01" and dup["shards"][0].startswith("a-") and dup["shards"][1].startswith("dup-")
    (record,) = [json.loads(p.read_text()) for p in (out / "quarantine").iterdir()]
    assert record["error"].startswith("ShardFormatError: ") and "\x1b" not in record["error"]
    assert record["error"].count("ShardFormatError") == 1 and "junk.tar" in record["error"]


@pytest.mark.ray
def test_job_level_errors_exit_2_with_one_line(ray_cluster, synthetic_shards, tmp_path, capsys):
    """Old behaviour: an output under a regular file gave a traceback and exit 1 ("quarantined")."""
    from egomono4d.commit import open_sink
    from service.cli.cmd_run import run_spec
    from service.runtime import JobError, run_job

    folder, _ = synthetic_shards(1, 2)
    (tmp_path / "file").write_text("x")
    spec = load_spec(stand_in([f"{folder}/*.tar"], str(tmp_path / "file" / "out")))
    assert run_spec(spec, progress=False) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "regular file" in err[0] and "Traceback" not in err[0]
    # a second driver on one output refuses, naming the lease owner (B's lease), and changes nothing
    out = tmp_path / "out"
    spec = load_spec(stand_in([f"{folder}/*.tar"], str(out)))
    from jobs.spec import spec_hash

    holder = open_sink(str(out), spec_hash=spec_hash(spec), spec={}, owner="driver-one", heartbeat=False)
    try:
        with pytest.raises(JobError, match="driver-one"):
            run_job(spec)
        assert run_spec(spec, progress=False) == 2
        assert "driver-one" in capsys.readouterr().err
    finally:
        holder.close()
    assert not (out / "manifests").exists() or not list((out / "manifests").iterdir())
