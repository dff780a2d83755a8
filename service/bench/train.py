"""`egomono4d bench train`: proof that training trains, on synthetic shards (prints figures, asserts nothing).

Every job runs in this process on one Ray cluster (`--address`, or a local 2-CPU one).

1. Synthetic shards (egomono4d.synthetic): `--train-clips` training clips, `--val-clips` held-out clips (other
   seeds, never trained on). Each clip's `{key}.depth.npy` is the renderer's exact depth degraded like a
   monocular prior (`egomono4d.pseudolabel.degrade_depth`: per-frame scale exp(N(0, 0.15²)) and a smooth
   low-frequency multiplicative distortion 1 + 0.12·g(x, y, t), |g| ≤ 1, three drifting cosines); the exact
   depth, poses and intrinsics are in `{key}.gt.npz`.
2. `kind: pseudolabel` jobs with the `provided` prior (the degraded depth + the clip's K), epipolar static masks.
3. A 1-worker and a 2-worker `kind: train` run of the `tiny` preset from the same initial checkpoint
   (the 1-worker run short, for the scaling figure); every loss at start and end (mean of the first and
   the last `--window` steps).
4. `egomono4d run` on the held-out clips with the initial and the trained checkpoint (`model.checkpoint`), and
   with `depth.source: provided` (the degraded prior itself, supplied K); point-cloud F-score @ 2.5 cm, ATE and
   AbsRel (egomono4d.evaluation) of each.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

LOSSES = ("loss_shape", "loss_flow_3d", "loss_tracking_3d", "loss_cc", "loss_dynamic_area", "loss_total")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workdir", default="bench_output/train", help="folder for shards, labels, runs, outputs")
    parser.add_argument("--train-clips", type=int, default=16)
    parser.add_argument("--val-clips", type=int, default=3)
    parser.add_argument("--frames", type=int, default=12, help="frames per synthetic clip")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=96)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--scaling-steps", type=int, default=20, help="steps of the 1-worker scaling run (0: skip)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--lr", type=float, default=5e-4, help="Adam lr (the reference's 5e-5 is for 350k steps)")
    parser.add_argument("--window", type=int, default=20, help="steps averaged for the start/end losses")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--address", default=None, help="Ray cluster for every job (default: each starts a local one)")


def _run(cmd: list[str], log) -> None:
    """One `egomono4d ...` command, in this process (they share the bench's Ray cluster)."""
    from service.cli.main import main

    log("  $ egomono4d " + " ".join(cmd))
    t0 = time.perf_counter()
    rc = main(list(cmd))
    if rc != 0:
        raise RuntimeError(f"egomono4d {' '.join(cmd)} failed (exit code {rc})")
    log(f"    done in {time.perf_counter() - t0:.0f} s")


def _write_yaml(path: Path, data: dict) -> Path:
    import yaml

    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _evaluate(outputs: Path, gt_shards: list[str]) -> dict[str, float]:
    from egomono4d.evaluation import EvaluationConfig, evaluate_dataset, summarize

    evals, _problems = evaluate_dataset("bench", str(outputs), gt_shards,
                                        EvaluationConfig(flow3d=False), log=lambda *a: None)  # fmt: skip
    tables = summarize(evals)

    def pick(table: str, column: str) -> float:
        row = (tables.get(table) or [{}])[0]
        return float(row.get(column, float("nan")))

    return {
        "F@2.5cm": pick("pointcloud", "F@2.5cm_pct"),
        "ATE": pick("camera", "ATE_mm"),
        "AbsRel": pick("depth", "AbsRel_pct"),
        "clips": float((tables.get("depth") or [{"clips": 0}])[0]["clips"]),
        "_tables": tables,
    }


def run_bench(args: argparse.Namespace, log=print) -> dict:
    from egomono4d.model.loading import save_checkpoint
    from egomono4d.training.optim import init_model
    from service.train.loop import read_history
    from service.train.synthetic import write_synthetic_shard

    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    exe: list[str] = []
    where: list[str] = []
    h, w, T = args.height, args.width, args.frames
    figures: dict = {"config": vars(args).copy()}
    # 1. shards
    t0 = time.perf_counter()
    half = max(1, args.train_clips // 2)
    train_shards = [work / "shards/train-000000.tar", work / "shards/train-000001.tar"]
    val_shard = work / "shards/val-000000.tar"
    seeds = list(range(args.train_clips))
    if not val_shard.exists():
        write_synthetic_shard(train_shards[0], seeds[:half], num_frames=T, height=h, width=w, prefix="train")
        write_synthetic_shard(train_shards[1], seeds[half:], num_frames=T, height=h, width=w, prefix="train")
        write_synthetic_shard(val_shard, [10_000 + i for i in range(args.val_clips)], num_frames=T, height=h,
                              width=w, prefix="val")  # fmt: skip
    log(f"shards: {args.train_clips} train + {args.val_clips} held-out clips, {T} frames {w}x{h} "
        f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip
    # 2. pseudo-labels
    for part, shards in (("train", [str(s) for s in train_shards]), ("val", [str(val_shard)])):
        spec = _write_yaml(work / f"pseudolabel-{part}.yaml", {
            "kind": "pseudolabel", "name": f"bench-{part}", "inputs": {"shards": shards},
            "output": {"url": str(work / f"labels-{part}")}, "prior": {"source": "provided"},
            "resolution": {"height": h, "width": w, "resize": "none"},
            "resources": {"cpus_per_decode": 1, "max_shards_in_flight": 2},
        })  # fmt: skip
        _run([*exe, "pseudolabel", str(spec), *where, "--no-progress"], log)
    # 3. training
    initial = work / "initial/model"
    if not initial.with_suffix(".safetensors").exists():
        import torch

        torch.manual_seed(args.seed)
        initial.parent.mkdir(parents=True, exist_ok=True)
        save_checkpoint(init_model("tiny", "random"), initial)

    def train_spec(name: str, workers: int, steps: int) -> Path:
        return _write_yaml(work / f"{name}.yaml", {
            "kind": "train", "name": name, "seed": args.seed,
            "data": {"shards": [str(s) for s in train_shards], "labels": str(work / "labels-train"),
                     "val_shards": [str(val_shard)], "val_labels": str(work / "labels-val"), "track_grid": 12,
                     "max_interval": 2},
            "model": {"preset": "tiny", "init": "checkpoint", "weights": str(initial.with_suffix(".safetensors")),
                      "decoder_checkpoint_frames": None},
            "optim": {"steps": steps, "batch_size": 1, "lr": args.lr},
            "scaling": {"num_workers": workers, "cpus_per_worker": 1},
            "checkpoints": {"storage": str(work / "runs"), "every_steps": max(1, steps // 2), "keep_last": 2},
            "validation": {"every_steps": max(1, steps // 4), "max_clips": args.val_clips},
        })  # fmt: skip

    speed = {}
    if args.scaling_steps > 0:
        name = f"scaling-1w-{args.scaling_steps}"
        _run([*exe, "train", str(train_spec(name, 1, args.scaling_steps)), *where], log)
        hist = read_history(str(work / "runs" / name))
        speed[1] = hist[-1]
        figures["loadavg_scaling_end"] = list(os.getloadavg())
    name = f"train-{args.workers}w-{args.steps}"
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    _run([*exe, "train", str(train_spec(name, args.workers, args.steps)), *where], log)
    figures["train_wall_s"] = time.perf_counter() - t0
    figures["loadavg"] = {"train_start": list(load0), "train_end": list(os.getloadavg())}
    hist = read_history(str(work / "runs" / name))
    speed[args.workers] = hist[-1]
    k = min(args.window, max(1, len(hist) // 4))
    start = {n: float(np.mean([r[n] for r in hist[:k]])) for n in LOSSES}
    end = {n: float(np.mean([r[n] for r in hist[-k:]])) for n in LOSSES}
    figures["losses"] = {"start": start, "end": end, "window_steps": k}
    figures["val"] = [{kk: v for kk, v in r.items() if kk.startswith("val_") or kk == "step"} for r in hist
                      if "val_loss_total" in r]  # fmt: skip
    figures["speed"] = {
        str(n): {"samples_per_s": r["samples_per_s"], "s_per_step_per_worker": r["s_per_step"],
                 "data_wait_fraction": r["data_wait_fraction"]} for n, r in speed.items()
    }  # fmt: skip
    # 4. reconstruct the held-out clips and evaluate
    final = work / "runs" / name / "final/model.safetensors"
    results = {}
    for label, overrides in (
        ("degraded prior", {"model": {"name": "stand_in"}, "depth": {"source": "provided"},
                            "intrinsics": {"source": "supplied"}}),
        ("initial", {"model": {"name": "egomono4d", "preset": "tiny", "checkpoint": str(initial) + ".safetensors",
                               "device": "cpu"}}),
        ("trained", {"model": {"name": "egomono4d", "preset": "tiny", "checkpoint": str(final), "device": "cpu"}}),
    ):  # fmt: skip
        out = work / f"recon-{label.replace(' ', '-')}-{name}"
        spec = {"kind": "reconstruct", "name": f"bench-{label.replace(' ', '-')}", "inputs": {"shards": [str(val_shard)]},
                "output": {"url": str(out), "on_spec_change": "new_version"}, "flow": {"name": "dis"},
                "tracks": {"enabled": False}, "resolution": {"height": h, "width": w, "resize": "none"},
                "resources": {"model_replicas": 1, "cpus_per_replica": 1, "max_shards_in_flight": 1}, **overrides}  # fmt: skip
        _run([*exe, "run", str(_write_yaml(work / f"recon-{label.replace(' ', '-')}.yaml", spec)), *where,
              "--no-progress"], log)  # fmt: skip
        results[label] = _evaluate(out, [str(val_shard)])
    figures["reconstruction"] = {k: {m: v for m, v in r.items() if not m.startswith("_")} for k, r in results.items()}
    figures["tables"] = {k: r["_tables"] for k, r in results.items()}
    return figures


def print_figures(fig: dict, log=print) -> None:
    log(f"\n== losses (mean of the first / last {fig['losses']['window_steps']} steps) ==")
    for n in LOSSES:
        s, e = fig["losses"]["start"][n], fig["losses"]["end"][n]
        log(f"  {n:20s} start {s:12.6g}  end {e:12.6g}  {'falls' if e < s else 'DOES NOT FALL'} ({e / s:.3f}x)")
    if fig.get("val"):
        log("== validation (held-out clips) ==")
        for r in fig["val"]:
            extra = "".join(f", {k[4:]} {r[k]:.4g}" for k in ("val_abs_rel_pct", "val_delta_1.25_pct", "val_ate_mm",
                                                             "val_fscore_2.5cm_pct") if k in r)  # fmt: skip
            log(f"  step {r['step']}: val loss_total {r['val_loss_total']:.6g}{extra}")
    log("== held-out reconstruction (F-score @ 2.5 cm in %, higher is better; ATE mm, AbsRel %, lower) ==")
    rec = fig["reconstruction"]
    for label, r in rec.items():
        log(f"  {label:15s} F@2.5cm {r['F@2.5cm']:7.2f}  ATE {r['ATE']:8.2f}  AbsRel {r['AbsRel']:7.2f}  "
            f"({int(r['clips'])} clips)")  # fmt: skip
    i, t = rec["initial"], rec["trained"]
    log(f"  trained vs initial: F {'better' if t['F@2.5cm'] > i['F@2.5cm'] else 'NOT better'}, "
        f"ATE {'better' if t['ATE'] < i['ATE'] else 'NOT better'}, "
        f"AbsRel {'better' if t['AbsRel'] < i['AbsRel'] else 'NOT better'}")
    log(f"== speed (tiny preset, CPU; load average 1/5/15 min at the {fig['config']['workers']}-worker run's start "
        f"{fig['loadavg']['train_start']}, end {fig['loadavg']['train_end']}) ==")
    for n, s in fig["speed"].items():
        log(f"  {n} worker(s): {s['samples_per_s']:.3f} samples/s, {s['s_per_step_per_worker']:.2f} s/step/worker, "
            f"data wait {100 * s['data_wait_fraction']:.0f} %")
    if "1" in fig["speed"] and len(fig["speed"]) > 1:
        n = max(fig["speed"], key=int)
        log(f"  scaling 1 -> {n} workers: {fig['speed'][n]['samples_per_s'] / fig['speed']['1']['samples_per_s']:.2f}x "
            "samples/s")


def run(args: argparse.Namespace) -> int:
    from service.runtime.cluster import init_ray

    started = init_ray(args.address, 2, attempts=10)  # one cluster for every job of the bench
    try:
        fig = run_bench(args)
    finally:
        if started:
            import ray

            ray.shutdown()
    print_figures(fig)
    out = Path(args.workdir) / "figures.json"
    out.write_text(json.dumps(fig, indent=1, default=str))
    print(f"figures: {out}")
    return 0
