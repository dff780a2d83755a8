"""The three fixed jobs of the golden-output test (issue 18): run with whatever code is importable, return
their outputs as plain values. `record.py` stores them from the base commit; `test_golden.py` reruns them.

    reconstruct_job  RGB-D synthetic shard (provided depth, supplied K, DIS flow, flow-chain tracks seeded
                     again every 4 frames, refinement on, points on) through `run_job` → every committed
                     Parquet table, rows sorted, run-dependent columns (`VOLATILE`) dropped
    pseudolabel_job  two synthetic clips, provided prior → every label array of every clip (`LabelStore`)
    train_steps      3 steps of the tiny network (random init, seed 3, batch 1) on those labels, then one
                     validation pass → a digest of every weight tensor (sha256 + float64 projections; the
                     full weights are 8 MB) and the step losses / validation metrics

Everything is seeded; nothing here reads the clock. Needs a connected Ray cluster (the test's `ray_cluster`).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

H, W = 48, 64
T_RECONSTRUCT, T_LABELS = 12, 6
RECONSTRUCT_SEEDS, LABEL_SEEDS = (5, 6), (0, 1)

# Columns whose value depends on the run, not on the data: the attempt, the host, the clock, the paths.
# Each is named with its table; `normalize` applies them to the recorded and the rerun outputs alike.
VOLATILE_COLUMNS = {("clips", "timings_json"): "wall-clock seconds of each stage"}
VOLATILE_JSON_KEYS = {("clips", "refine_json"): ("seconds",)}  # wall-clock seconds of the refinement
URL_HASHED = {("clips", "shard")}  # `<stem>-<8 hex of SHA-1 of the input URL>`: the URL is a temporary path


def _sort_keys(table) -> list[tuple[str, str]]:
    names = [n for n in ("shard", "clip_key", "frame_index", "track_index")
             if n in table.column_names]
    return [(n, "ascending") for n in names]


def read_tables(root: Path) -> dict:
    """{table name: pyarrow.Table} of every Parquet folder under `root` (one file per shard, concatenated),
    rows sorted by their key columns, `VOLATILE` columns dropped."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tables = {}
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        files = sorted(folder.glob("*.parquet"))
        if not files:
            continue
        table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
        tables[folder.name] = normalize(folder.name, table)
    return tables


def normalize(name: str, table):
    """`table` without what depends on the run: `VOLATILE_COLUMNS` dropped, `VOLATILE_JSON_KEYS` removed
    from their JSON objects, `URL_HASHED` ids cut to their stem; rows sorted by their key columns."""
    import json
    import re

    import pyarrow as pa

    table = table.drop_columns([c for c in table.column_names if (name, c) in VOLATILE_COLUMNS])
    for (tname, column), keys in VOLATILE_JSON_KEYS.items():
        if tname == name and column in table.column_names:
            values = [None if v is None else json.dumps({k: x for k, x in json.loads(v).items() if k not in keys})
                      for v in table.column(column).to_pylist()]
            table = table.set_column(table.column_names.index(column), column, pa.array(values, pa.string()))
    for tname, column in URL_HASHED:
        if tname == name and column in table.column_names:
            values = [None if v is None else re.sub(r"-[0-9a-f]{8}$", "", v) for v in table.column(column).to_pylist()]
            table = table.set_column(table.column_names.index(column), column, pa.array(values, pa.string()))
    keys = _sort_keys(table)
    return table.sort_by(keys) if keys else table


def write_rgbd_shard(path: Path) -> None:
    from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth
    from egomono4d.synthetic import SceneConfig, render_clip

    path.parent.mkdir(parents=True, exist_ok=True)
    with ClipShardWriter(str(path), frame_format="png") as w:
        for seed in RECONSTRUCT_SEEDS:
            syn = render_clip(SceneConfig(num_frames=T_RECONSTRUCT, height=H, width=W, num_moving_bodies=1,
                                          track_grid=6), seed=seed)
            K = syn.intrinsics.astype(np.float64)
            w.write(Clip(f"rgbd-{seed}", syn.frames,
                         ClipMetadata(fps=syn.fps, source_video=f"synthetic-{seed}", intrinsics=K),
                         depth=syn.depth,
                         ground_truth=GroundTruth(extrinsics=syn.extrinsics, depth=syn.depth, intrinsics=syn.intrinsics)))


def reconstruct_job(work: Path) -> dict:
    from jobs.spec import load_spec
    from service.runtime import run_job

    shard = work / "rgbd" / "shard-000000.tar"
    write_rgbd_shard(shard)
    out = work / "reconstruct-out"
    spec = load_spec({
        "name": "golden-rgbd",
        "inputs": {"shards": [str(shard)]}, "output": {"url": str(out)},
        "depth": {"source": "provided"}, "intrinsics": {"source": "supplied"},
        "flow": {"name": "dis", "dis_preset": "ultrafast"},
        "tracks": {"enabled": True, "grid_size": 6, "seed_every": 4, "name": "flow_chain"},
        "refine": {"enabled": True},
        "resolution": {"height": H, "width": W, "resize": "none"},
        "products": {"points": True, "tracks3d": True},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 2},
    })  # fmt: skip
    summary = run_job(spec)
    assert summary.shards_committed == 1 and summary.clips_ok == len(RECONSTRUCT_SEEDS), summary
    return read_tables(out)


def _label_spec(work: Path) -> dict:
    return {"name": "golden-labels", "inputs": {"shards": [str(work / "labels-in" / "syn-000000.tar")]},
            "output": {"url": str(work / "labels-out")}, "prior": {"source": "provided"},
            "flow": {"name": "dis", "dis_preset": "ultrafast"},
            "resolution": {"height": H, "width": W, "resize": "none"},
            "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 2}}  # fmt: skip


def pseudolabel_job(work: Path) -> dict[str, np.ndarray]:
    """{"<clip key>/<field>": array} of every label array the job committed."""
    from egomono4d.pseudolabel import LabelStore
    from jobs.pseudolabel import load_pseudolabel_spec
    from service.pseudolabel.job import run_pseudolabel_job
    from service.train.synthetic import write_synthetic_shard

    write_synthetic_shard(work / "labels-in" / "syn-000000.tar", list(LABEL_SEEDS), num_frames=T_LABELS,
                          height=H, width=W, prefix="syn")
    summary = run_pseudolabel_job(load_pseudolabel_spec(_label_spec(work)), progress=False)
    assert summary.shards_committed == 1, summary
    store = LabelStore(str(work / "labels-out"))
    arrays = {}
    for key in sorted(store.shard_of):
        labels = store.get(key)
        for name, value in sorted(vars(labels).items()):
            if isinstance(value, np.ndarray):
                arrays[f"{key}/{name}"] = value
    return arrays


def _digest(name: str, t) -> dict:
    a = t.detach().cpu().contiguous().numpy()
    flat = a.astype(np.float64).ravel()
    rng = np.random.default_rng(int.from_bytes(hashlib.sha256(name.encode()).digest()[:4], "little"))
    proj = rng.standard_normal((4, flat.size)) @ flat if flat.size else np.zeros(4)
    return {"sha256": hashlib.sha256(a.tobytes()).hexdigest(), "shape": list(a.shape), "dtype": str(a.dtype),
            "sum": float(flat.sum()), "abs_sum": float(np.abs(flat).sum()), "projection": [float(p) for p in proj]}


def train_steps(work: Path, steps: int = 3) -> dict:
    """3 training steps on the labels of `pseudolabel_job(work)` (run it first), one validation pass:
    {"weights": {name: digest}, "losses": [{loss: value} per step], "validation": {metric: value}}."""
    import torch

    from egomono4d.losses import losses_on_batch
    from egomono4d.training.optim import freeze_for_training, init_model, make_optimizer, trainable_parameters
    from egomono4d.training.step import train_step
    from egomono4d.training.validation import validate
    from jobs.train import TrainJob
    from service.train.loop import iterate_batches, make_training_data

    shards = [str(work / "labels-in" / "syn-000000.tar")]
    labels = str(work / "labels-out")
    spec = TrainJob.model_validate({
        "kind": "train", "name": "golden-train", "seed": 3,
        "data": {"shards": shards, "labels": labels, "val_shards": shards, "val_labels": labels,
                 "track_grid": 6, "max_interval": 2, "frames": 3},
        "model": {"preset": "tiny", "init": "random"},
        "optim": {"steps": steps, "batch_size": 1, "lr": 1e-3},
        "scaling": {"num_workers": 1, "cpus_per_worker": 1},
        "checkpoints": {"storage": str(work / "runs"), "every_steps": steps},
    })  # fmt: skip
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(spec.seed)
        m = spec.model
        model = init_model(m.preset, m.init, m.weights, m.unidepth_config)
        freeze_for_training(model)
        optimizer = make_optimizer(model, spec.optim.lr)
        params = trainable_parameters(model)
        data = make_training_data(spec.data, spec.data.shards, spec.data.labels)
        val_data = make_training_data(spec.data, spec.data.val_shards, spec.data.val_labels, augment=False)
        model.train()
        losses = []
        for step, batch, skipped, _ in iterate_batches(data, spec.seed, 0, 1, 1, 0, steps):
            assert not skipped, skipped
            outcome = train_step(lambda b=batch: losses_on_batch(model, b), optimizer, params, spec.optim.grad_clip)
            assert outcome.applied, step
            losses.append({k: float(v) for k, v in sorted(outcome.losses.items())})
        val = validate(model, val_data, losses_on_batch, seed=spec.seed + 7919, max_clips=2)
        weights = {name: _digest(name, t) for name, t in sorted(model.state_dict().items())}
    finally:
        torch.set_num_threads(threads)
    return {"weights": weights, "losses": losses, "validation": {k: float(v) for k, v in sorted(val.items())}}
