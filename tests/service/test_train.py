"""The training job end to end on a 2-CPU local Ray cluster (tiny preset, 48x64 synthetic clips):
pseudo-labels (resumable, a clip that cannot be labelled fails alone), a 2-worker Ray Train run that
writes checkpoints, a worker killed mid-run and a driver killed mid-run both resuming to exactly the
weights of the uninterrupted run, and the trained checkpoint reconstructing a clip in a reconstruct job."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

REPO = Path(__file__).resolve().parents[2]
# 2 steps, a checkpoint after each: a kill at the second step resumes from the first checkpoint (the least
# that exercises a restart; every run here costs a worker-group start plus ~2-4 s per step on 2 CPUs)
STEPS, EVERY = 2, 1


@pytest.fixture(scope="module")
def ray_cluster():
    """The session's local cluster when one is up; else a local 2-CPU one for this module, whose start is
    retried (on an overloaded machine the raylet can time out waiting for its agents)."""
    import ray

    if ray.is_initialized():
        yield ray
        return
    for attempt in range(5):
        try:
            ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
                     configure_logging=False, object_store_memory=1_500_000_000)  # fmt: skip
            break
        except Exception:
            ray.shutdown()
            if attempt == 4:
                raise
            time.sleep(5)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def data(tmp_path_factory, ray_cluster):
    from egomono4d.io import Clip, ClipMetadata, ClipShardWriter
    from jobs.pseudolabel import load_pseudolabel_spec
    from service.pseudolabel.job import run_pseudolabel_job
    from service.train.synthetic import write_synthetic_shard

    root = tmp_path_factory.mktemp("train")
    write_synthetic_shard(root / "train-000000.tar", [0, 1, 2], num_frames=8, height=48, width=64, prefix="tr")
    frames = np.zeros((3, 48, 64, 3), np.uint8)
    with ClipShardWriter(str(root / "train-000001.tar"), frame_format="png") as w:  # no depth: cannot be labelled
        w.write(Clip(key="nodepth", frames=frames, metadata=ClipMetadata(fps=30.0)))
    write_synthetic_shard(root / "val-000000.tar", [50], num_frames=8, height=48, width=64, prefix="va")
    # one pseudo-label job (one set of actor starts) labels the training and the held-out shards into one store
    shards = ["train-000000.tar", "train-000001.tar", "val-000000.tar"]
    spec = load_pseudolabel_spec({
        "inputs": {"shards": [str(root / s) for s in shards]}, "output": {"url": str(root / "labels")},
        "prior": {"source": "provided"}, "resolution": {"height": 48, "width": 64, "resize": "none"},
    })  # fmt: skip
    summary = run_pseudolabel_job(spec, progress=False)
    assert summary.shards_committed == len(shards)
    return root


def _spec(root: Path, name: str, **faults) -> dict:
    return {
        "kind": "train", "name": name, "seed": 3,
        "data": {"shards": [str(root / "train-00000{0..1}.tar")], "labels": str(root / "labels"),
                 "val_shards": [str(root / "val-000000.tar")], "val_labels": str(root / "labels"),
                 "track_grid": 6, "max_interval": 2, "frames": 3},
        "model": {"preset": "tiny", "init": "random"},
        "optim": {"steps": STEPS, "batch_size": 1, "lr": 1e-3},
        "scaling": {"num_workers": 2, "cpus_per_worker": 1},
        "checkpoints": {"storage": str(root / "runs"), "every_steps": EVERY, "keep_last": 2},
        "validation": {"every_steps": 2, "max_clips": 1, "best_by": "abs_rel_pct"},
        "faults": {"max_failures": 2, **faults},
    }  # fmt: skip


def _weights(run: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(run / "final/model.safetensors"))


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_pseudolabel_job_resumes_and_records_the_failed_clip(data, ray_cluster):
    from egomono4d.commit import SpecChangedError
    from jobs.pseudolabel import load_pseudolabel_spec
    from service.pseudolabel.job import run_pseudolabel_job

    manifests = sorted((data / "labels/manifests").glob("*.json"))
    failed = {k: v for m in manifests for k, v in json.loads(m.read_text())["clips_failed"].items()}
    assert list(failed) == ["nodepth"] and "depth.npy" in failed["nodepth"]
    shards = [str(data / s) for s in ("train-000000.tar", "train-000001.tar", "val-000000.tar")]
    spec = {"inputs": {"shards": shards}, "output": {"url": str(data / "labels")}, "prior": {"source": "provided"},
            "resolution": {"height": 48, "width": 64, "resize": "none"}}  # the fixture's job  # fmt: skip
    again = run_pseudolabel_job(load_pseudolabel_spec(spec), progress=False)
    assert (again.shards_skipped, again.shards_committed) == (3, 0)  # committed shards are not redone
    with pytest.raises(SpecChangedError, match="refusing to mix"):  # the sink's spec-change policy
        run_pseudolabel_job(load_pseudolabel_spec({**spec, "static": {"quantile": 0.7}}), progress=False)


def test_dry_run_counts_and_starts_nothing(data, tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump(_spec(data, "dry")))
    proc = subprocess.run([sys.executable, "-m", "service.cli.main", "train", str(path), "--dry-run"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "training clips with pseudo-labels: 3; held-out clips: 1" in proc.stdout
    assert f"steps: {STEPS} x 2 worker(s) x 1 sample(s) = {2 * STEPS} samples" in proc.stdout
    assert "skipped clip nodepth:" in proc.stdout
    assert not (data / "runs/dry").exists()


@pytest.fixture(scope="module")
def uninterrupted(data, ray_cluster):
    from jobs.train import load_train_spec
    from service.train.driver import run_training

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    stderr, sys.stderr = sys.stderr, Terminal()  # the per-step bar draws only on a terminal
    try:
        result = run_training(load_train_spec(_spec(data, "plain")), progress=True)
        result["drawn"] = sys.stderr.getvalue()
    finally:
        sys.stderr = stderr
    return data / "runs/plain", result


def test_two_worker_run_writes_checkpoints_metrics_and_the_skip_log(uninterrupted):
    from egomono4d.model.loading import load_checkpoint
    from service.train.loop import read_history

    run, result = uninterrupted
    checkpoints = sorted(p for p in run.iterdir() if p.name.startswith("checkpoint_") and p.is_dir())
    assert len(checkpoints) == 2  # keep_last
    steps = sorted(json.loads((c / "state.json").read_text())["step"] for c in checkpoints)
    assert steps == [STEPS - EVERY, STEPS]
    assert result["metrics"]["step"] == STEPS
    assert f"{STEPS}/{STEPS}" in result["drawn"]  # the driver's bar heard rank 0's last step (flush_steps)
    history = read_history(str(run))
    assert [r["step"] for r in history] == list(range(1, STEPS + 1))
    for r in history:
        assert all(np.isfinite(r[k]) for k in ("loss_total", "loss_shape", "loss_flow_3d", "grad_norm"))
    assert any("val_loss_total" in r for r in history)
    # the held-out clip has ground truth ({key}.gt.npz): the paper's metrics, best/ chosen by AbsRel
    vals = [r for r in history if "val_loss_total" in r]
    for r in vals:
        assert all(np.isfinite(r[f"val_{k}"]) for k in ("abs_rel_pct", "delta_1.25_pct", "ate_mm", "fscore_2.5cm_pct"))
        assert 0 <= r["val_fscore_2.5cm_pct"] <= 100 and r["val_metric_windows"] == 2
    best = json.loads((run / "best/state.json").read_text())
    assert best["best_by"] == "abs_rel_pct" and best["best_val"] == min(r["val_abs_rel_pct"] for r in vals)
    assert (run / "best/model.safetensors").is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run / "tensorboard"))
    events.Reload()
    tb = events.Scalars("val/abs_rel_pct")
    assert [e.step for e in tb] == [r["step"] for r in vals]
    assert [e.value for e in tb] == pytest.approx([r["val_abs_rel_pct"] for r in vals], rel=1e-6)
    skipped = json.loads((run / "skipped/rank0.json").read_text())
    assert [s["key"] for s in skipped] == ["nodepth"] and "depth.npy" in skipped[0]["reason"]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    model = load_checkpoint(run / "final/model")  # strict; the weights moved away from the random init
    torch.manual_seed(3)
    from egomono4d.model.network import build_model

    init = build_model("tiny")
    moved = [k for k, v in init.state_dict().items()
             if v.is_floating_point() and not torch.equal(v, model.state_dict()[k])]  # fmt: skip
    assert any(k.startswith("backbone.unidepth.pixel_decoder.") for k in moved)
    assert not any(k.startswith("backbone.unidepth.pixel_encoder.") for k in moved)  # frozen


def test_killed_worker_restarts_from_the_last_checkpoint_with_identical_weights(data, uninterrupted, ray_cluster):
    from jobs.train import load_train_spec
    from service.train.driver import run_training

    run_training(load_train_spec(_spec(data, "killed-worker", inject_kill_rank=1, inject_kill_at_step=1)))
    run = data / "runs/killed-worker"
    assert (run / "faults/killed-rank1-step1").is_file()  # the worker did die at its second step
    state = json.loads((run / "final/state.json").read_text())
    assert state["step"] == STEPS and state["restarts"] == 1
    assert _same(_weights(run), _weights(uninterrupted[0]))


def test_killed_driver_resumes_with_the_same_command(data, uninterrupted, tmp_path, ray_cluster):
    path = tmp_path / "driver.yaml"
    path.write_text(yaml.safe_dump(_spec(data, "killed-driver")))
    # both drivers join this module's running cluster (no cluster start per run; the token is the machine's
    # ~/.ray/auth_token): killing the driver kills its process group only, the cluster stays, as in production
    address = ray_cluster.get_runtime_context().gcs_address
    cmd = [sys.executable, "-m", "service.cli.main", "train", str(path), "--address", address]
    run = data / "runs/killed-driver"
    env = {**os.environ, "EGOMONO4D_RAY_INIT_ATTEMPTS": "10"}
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env=env)  # fmt: skip
    try:
        deadline = time.time() + 400
        while time.time() < deadline and not any(run.glob("checkpoint*/state.json")):
            if proc.poll() is not None:
                pytest.fail(f"the training driver exited early ({proc.returncode})")
            time.sleep(0.5)
        assert any(run.glob("checkpoint*/state.json")), "no checkpoint within 400 s"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver (the cluster stays: its Ray Train workers die with their job)
        proc.wait()
    assert not (run / "final").exists()
    again = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=1200, env=env)
    assert again.returncode == 0, again.stderr[-3000:]
    state = json.loads((run / "final/state.json").read_text())
    assert state["step"] == STEPS and state["restarts"] >= 1
    assert _same(_weights(run), _weights(uninterrupted[0]))


def test_trained_checkpoint_reconstructs_a_clip(data, uninterrupted, ray_cluster):
    from egomono4d.io import open_output
    from jobs.spec import load_spec
    from service.runtime import run_job

    final = uninterrupted[0] / "final/model.safetensors"
    spec = load_spec({
        "inputs": {"shards": [str(data / "val-000000.tar")]}, "output": {"url": str(data / "recon")},
        "model": {"name": "egomono4d", "preset": "tiny", "checkpoint": str(final), "device": "cpu"},
        "flow": {"name": "dis"}, "tracks": {"enabled": False},
        "resolution": {"height": 48, "width": 64, "resize": "none"},
        "resources": {"model_replicas": 1, "cpus_per_replica": 1, "max_shards_in_flight": 1},
    })  # fmt: skip
    summary = run_job(spec, progress=False)
    assert (summary.shards_committed, summary.clips_ok, summary.clips_failed) == (1, 1, 0)
    reader = open_output(str(data / "recon"))
    clip = reader.clip("va-0050")
    assert clip.depths.shape == (8, 48, 64) and np.isfinite(clip.depths).all()
