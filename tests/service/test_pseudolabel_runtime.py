"""The pseudo-label job on the service runtime (`service.pseudolabel.kind.PseudoLabelKind`): over synthetic
shards with the `provided` prior each shard is committed exactly once (through the sink: lease, manifest
last), a clip without depth fails alone with its reason, an unreadable shard is quarantined with its reason, a second driver on the same output is refused by
the lease, a rerun resumes without recomputing anything, the training dataset reads the labels, and the
dashboard counters move by what was committed. Checked against the input shards read back with
tarfile + np.load (an independent reader) and against the manifests on disk."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pytest

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter

H, W, T = 48, 64, 6


def _members(tar_path: Path) -> dict[str, bytes]:
    with tarfile.open(tar_path) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar if m.isfile()}


def _npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    from service.train.synthetic import write_synthetic_shard

    root = tmp_path_factory.mktemp("pl")
    write_synthetic_shard(root / "a-000000.tar", [0, 1], num_frames=T, height=H, width=W, prefix="a")
    write_synthetic_shard(root / "b-000000.tar", [2], num_frames=T, height=H, width=W, prefix="b")
    # a third shard: one good clip and one without depth (cannot be labelled with the provided prior)
    write_synthetic_shard(root / "c-000000.tar", [3], num_frames=T, height=H, width=W, prefix="c")
    good = _members(root / "c-000000.tar")
    with ClipShardWriter(str(root / "c-000000.tar"), frame_format="png") as w:
        K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
        w.write(Clip(key="c-nodepth", frames=np.zeros((T, H, W, 3), np.uint8),
                     metadata=ClipMetadata(fps=30.0, intrinsics=K)))  # fmt: skip
    with tarfile.open(root / "c-000000.tar", "a") as tar:  # add the good clip back (same members)
        for name, data in sorted(good.items()):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    (root / "d-000000.tar").write_bytes(b"not a tar file" * 100)  # an unreadable shard: quarantined, never retried
    return root


def _spec(root: Path, out: str) -> dict:
    return {
        "kind": "pseudolabel", "name": "pl-test",
        "inputs": {"shards": [str(root / "*-000000.tar")]}, "output": {"url": str(root / out)},
        "prior": {"source": "provided", "batch_frames": 12},
        "flow": {"name": "dis", "dis_preset": "ultrafast"},
        "resolution": {"height": H, "width": W, "resize": "none"},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 4},
        "retries": {"max_attempts": 2, "backoff_s": 0.05},
    }  # fmt: skip


def test_kind_registry_picks_the_spec_kind():
    from jobs.pseudolabel import load_pseudolabel_spec
    from jobs.spec import load_spec
    from service.runtime.kinds import KINDS, get_kind, kind_named

    pl = load_pseudolabel_spec({"inputs": {"shards": ["/a.tar"]}, "output": {"url": "/o"}})
    rc = load_spec({"inputs": {"shards": ["/a.tar"]}, "output": {"url": "/o"},
                    "model": {"name": "stand_in"}, "flow": {"name": "none"}, "tracks": {"enabled": False}})  # fmt: skip
    assert get_kind(pl) is KINDS["pseudolabel"] and get_kind(rc) is KINDS["reconstruct"]
    assert get_kind(pl).scheduler_batch(pl) == pl.prior.batch_frames
    assert get_kind(rc).writer_options(rc) == {"depth_units": "up_to_scale", "include_points": False}
    with pytest.raises(ValueError, match="unknown job kind 'train'"):
        kind_named("train")


def test_prior_worker_batches_clips_and_a_bad_clip_fails_alone():
    """UniDepth-like batching: frames of all clips of a call in one prior pass; a failing pass is retried
    clip by clip, so only the clip that cannot be labelled fails (with its reason)."""
    from jobs.pseudolabel import load_pseudolabel_spec
    from service.pseudolabel.worker import PriorWorker
    from service.runtime.kinds import KINDS
    from service.runtime.records import PreparedClip

    spec = load_pseudolabel_spec({"inputs": {"shards": ["/a.tar"]}, "output": {"url": "/o"}})

    class Prior:
        name = "fake"
        calls: list[int] = []

        def predict(self, frames, depth=None, K_pixels=None, key="clip"):
            self.calls.append(len(frames))
            if (frames == 255).all(axis=(1, 2, 3)).any():
                raise ValueError(f"{key}: white frames")
            t = len(frames)
            return np.full((t, H, W), float(frames[0, 0, 0, 0]) + 1, np.float32), np.tile(np.eye(3, dtype=np.float32),
                                                                                          (t, 1, 1))

    worker = PriorWorker.__new__(PriorWorker)
    worker.spec, worker.kind, worker.prior, worker.correspond, worker.busy_s = spec, KINDS["pseudolabel"], Prior(), \
        False, 0.0
    import threading

    worker.lock = threading.Lock()
    clips = [PreparedClip("s", Clip(k, np.full((n, H, W, 3), v, np.uint8), ClipMetadata()))
             for k, n, v in (("a", 3, 1), ("bad", 2, 255), ("c", 4, 7))]  # fmt: skip
    out = worker.process(clips)
    assert Prior.calls == [9, 3, 2, 4]  # one pass over all 9 frames, then clip by clip
    assert [type(o).__name__ for o in out] == ["PriorOutput", "ClipFailure", "PriorOutput"]
    assert out[1].key == "bad" and "white frames" in out[1].reason and out[1].reason.startswith("prior:")
    assert out[0].depth.shape == (3, H, W) and out[0].depth[0, 0, 0] == 2 and out[2].depth[0, 0, 0] == 8


def test_pseudolabel_job_on_the_runtime(shards, ray_cluster, monkeypatch):
    from egomono4d.commit import open_sink
    from egomono4d.pseudolabel import LabelStore
    from egomono4d.training.data import SamplingConfig, TrainDataConfig, TrainingData
    from jobs.pseudolabel import load_pseudolabel_spec, pseudolabel_hash
    from service.pseudolabel.job import run_pseudolabel_job
    from service.runtime import JobError
    from service.runtime import metrics as rm

    counts: dict[tuple, float] = {}

    class Recorder:
        def __init__(self, name):
            self.name = name

        def inc(self, value=1.0, tags=None):
            key = (self.name, tuple(sorted((tags or {}).items())))
            counts[key] = counts.get(key, 0.0) + value

        def set(self, value, tags=None):
            pass

    monkeypatch.setattr(rm, "metric", lambda kind, name, *a, **k: Recorder(name))
    spec = load_pseudolabel_spec(_spec(shards, "labels"))
    events: list[tuple[str, str]] = []
    summary = run_pseudolabel_job(spec, progress=False,
                                  on_event=lambda kind, info: events.append((kind, info.get("shard"))))
    root = shards / "labels"
    manifests = {p.stem: json.loads(p.read_text()) for p in (root / "manifests").glob("*.json")}
    assert summary.shards_total == 4 and summary.shards_committed == 3 and summary.shards_quarantined == 1
    (record,) = [json.loads(p.read_text()) for p in (root / "quarantine").glob("*.json")]
    assert record["input_url"].endswith("d-000000.tar") and record["attempts"] == 1 and "d-000000.tar" in record["error"]
    committed = [sid for kind, sid in events if kind == "committed"]
    assert sorted(committed) == sorted(manifests) and len(set(committed)) == 3  # each shard exactly once
    c = next(m for m in manifests.values() if "c-nodepth" in m["clips_failed"])
    # the bad clip failed alone, with its reason; its neighbour in the same shard was labelled
    assert c["clips_ok"] == ["c-0003"] and "c-nodepth.depth.npy" in c["clips_failed"]["c-nodepth"]
    assert all(m["kind"] == "pseudolabel" and m["spec_hash"] == pseudolabel_hash(spec) and m["fingerprint"]
               and m["provenance"]["package_version"] for m in manifests.values())  # fmt: skip
    # labels == the input's own depth (provided prior), read back from both tars with tarfile + np.load
    inp, out = _members(shards / "a-000000.tar"), _members(root / manifests[next(
        s for s, m in manifests.items() if "a-0001" in m["clips_ok"])]["files"]["labels"])
    np.testing.assert_array_equal(_npy(out["a-0001.prior_depth.npy"]),
                                  _npy(inp["a-0001.depth.npy"]).astype(np.float16))
    K = np.asarray(json.loads(inp["a-0001.json"])["intrinsics"], np.float64)
    np.testing.assert_allclose(_npy(out["a-0001.prior_intrinsics.npy"])[0], K / [[W], [H], [1]], rtol=1e-6)
    assert _npy(out["a-0001.static.npy"]).shape == (T, H, W)
    # dashboard counters moved by what the manifests record
    ok = sum(len(m["clips_ok"]) for m in manifests.values())
    assert counts[("egomono4d_pseudolabel_clips", (("job", "pl-test"), ("status", "ok")))] == ok == 4
    assert counts[("egomono4d_pseudolabel_clips", (("job", "pl-test"), ("status", "failed")))] == 1
    assert counts[("egomono4d_pseudolabel_shards", (("job", "pl-test"), ("status", "committed")))] == 3
    assert counts[("egomono4d_pseudolabel_shards", (("job", "pl-test"), ("status", "quarantined")))] == 1
    assert counts[("egomono4d_frames_total", ())] == ok * T

    # a second driver on the same output is refused by the lease (its owner named)
    other = open_sink(str(root), spec_hash=pseudolabel_hash(spec), owner="other-driver", heartbeat=False,
                      sweep=False)
    try:
        with pytest.raises(JobError, match="other-driver"):
            run_pseudolabel_job(spec, progress=False)
    finally:
        other.close()

    # the rerun resumes: every committed shard skipped, no manifest rewritten (the unreadable one is tried again)
    before = {p.name: p.stat().st_mtime_ns for p in (root / "manifests").glob("*.json")}
    again = run_pseudolabel_job(spec, progress=False)
    assert (again.shards_skipped, again.shards_committed, again.shards_quarantined, again.clips_ok) == (3, 0, 1, 0)
    assert {p.name: p.stat().st_mtime_ns for p in (root / "manifests").glob("*.json")} == before

    # the training data reader reads what the job wrote
    store = LabelStore(str(root))
    assert sorted(store.shard_of) == ["a-0000", "a-0001", "b-0002", "c-0003"] and "c-nodepth" in store.failed
    data = TrainingData(TrainDataConfig(sampling=SamplingConfig(p_flip=0, p_reverse=0, jitter=0)),
                        sorted(str(p) for p in shards.glob("[abc]-000000.tar")), str(root))
    assert sorted(data.source.keys) == ["a-0000", "a-0001", "b-0002", "c-0003"]
    assert "c-nodepth.depth.npy" in data.excluded["c-nodepth"]
    loaded = data.source.load("b-0002")
    np.testing.assert_array_equal(loaded.prior_depth, store.get("b-0002").prior_depth)
    assert loaded.frames.shape == (T, H, W, 3)


def test_spec_errors_name_the_field(tmp_path, ray_cluster):
    from jobs.pseudolabel import load_pseudolabel_spec
    from jobs.spec import SpecError
    from service.pseudolabel.job import run_pseudolabel_job

    base = {"inputs": {"shards": [str(tmp_path / "a.tar")]}, "output": {"url": str(tmp_path / "out")}}
    with pytest.raises(SpecError, match=r"GMFlow needs a weights file, or model\.checkpoint"):  # the shared check
        load_pseudolabel_spec({**base, "flow": {"name": "gmflow"}})
    with pytest.raises(SpecError, match="gpus_per_replica=0"):
        load_pseudolabel_spec({**base, "prior": {"source": "unidepth", "weights": "/w.bin", "device": "cuda"}})
    with pytest.raises(SpecError, match=r"flow\.device='cuda' but neither"):
        load_pseudolabel_spec({**base, "flow": {"name": "gmflow", "weights": "/g.pth", "device": "cuda"}})
    assert load_pseudolabel_spec({**base, "flow": {"name": "gmflow", "weights": "/g.pth", "device": "cuda"},
                                  "resources": {"gpus_per_replica": 1}}).flow.device == "cuda"
    ok = load_pseudolabel_spec({**base, "flow": {"name": "gmflow"}, "model": {"checkpoint": "rel/ptr.ckpt"}})
    assert ok.model.checkpoint == str(Path.cwd() / "rel/ptr.ckpt")
    # a missing weight file is a spec error naming the field when the job starts (its contents are hashed)
    spec = load_pseudolabel_spec({**base, "prior": {"source": "unidepth", "weights": str(tmp_path / "no.bin")}})
    with pytest.raises(SpecError, match=r"prior\.weights: .*no\.bin.*file not found"):
        run_pseudolabel_job(spec, progress=False)
    assert not (tmp_path / "out").exists()


def test_cli_dry_run_checks_the_plan_and_starts_nothing(shards, tmp_path, capsys):
    """`egomono4d pseudolabel --dry-run` is `egomono4d run --dry-run` for this kind: inputs, the plan against the
    cluster (a replica that needs a GPU the machine lacks is refused with the numbers), nothing written."""
    import argparse

    import yaml

    from service.pseudolabel import cmd_pseudolabel

    def main(*argv) -> int:
        parser = argparse.ArgumentParser()
        cmd_pseudolabel.add_arguments(parser)
        return cmd_pseudolabel.run(parser.parse_args(list(argv)))

    path = tmp_path / "pl.yaml"
    path.write_text(yaml.safe_dump(_spec(shards, "dry-labels")))
    assert main(str(path), "--dry-run", "--num-cpus", "2") == 3  # the clip without depth fails, as in the run
    out = capsys.readouterr().out
    assert "prior.source='provided' but the clip has no c-nodepth.depth.npy" in out
    assert main(str(path), "--dry-run", "--num-cpus", "2", "--allow-failed-clips", "50%") == 0
    out = capsys.readouterr().out
    assert "feasible on 1 node(s)" in out and not (shards / "dry-labels").exists()
    assert main(str(path), "--dry-run", "--num-cpus", "2", "--num-gpus", "0", "--set",
                "resources.gpus_per_replica=1") == 2
    assert "model replica needs {GPU: 1}, but no node offers it" in capsys.readouterr().err and not (shards / "dry-labels").exists()


def test_pseudolabel_flow_is_the_checkpoints_gmflow(tmp_path):
    """The pseudolabel kind builds its flow with the reconstruct job's builder: `flow.weights`, else the released
    checkpoint's own GMFlow (`flow_predictor.model.*`) — the old job built its provider directly and ignored it."""
    import torch

    from egomono4d.model import GMFlow, build_model
    from jobs.pseudolabel import load_pseudolabel_spec
    from service.runtime.kinds import KINDS

    torch.manual_seed(11)
    inside = GMFlow().state_dict()
    ckpt = {"state_dict": {**{f"model.{k}": v for k, v in build_model("tiny").state_dict().items()},
                           **{f"flow_predictor.model.{k}": v for k, v in inside.items()}}}  # fmt: skip
    torch.save(ckpt, tmp_path / "ptr_all_350k.ckpt")
    spec = load_pseudolabel_spec({"inputs": {"shards": ["/a.tar"]}, "output": {"url": str(tmp_path / "o")},
                                  "flow": {"name": "gmflow"}, "model": {"checkpoint": str(tmp_path / "ptr_all_350k.ckpt")}})
    state = KINDS["pseudolabel"].flow(spec).model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in inside.items())
