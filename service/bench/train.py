"""`egomono4d bench train`: does training beat what it started from, on scenes it never saw? (prints figures,
asserts nothing).

Every job runs in this process on one Ray cluster (`--address`, or a local 2-CPU one).

1. Synthetic shards (egomono4d.synthetic): `--train-clips` training clips whose room size, layout, textures,
   K (field of view) and head motion are drawn per clip from the TRAINING ranges
   (`egomono4d.synthetic.draw_scene_config(…, "train", seed)`), a validation shard (used inside training
   for checkpoint selection) and the evaluation shard, both drawn from the HELD-OUT ranges (no training
   clip ever draws a value there). Each clip's `{key}.depth.npy` is the renderer's exact depth degraded
   like a monocular prior (`egomono4d.pseudolabel.degrade_depth`: per-frame scale exp(N(0, 0.15²)) and a
   smooth low-frequency distortion); the exact depth, poses and K are in the ground truth.
   Seeds: DEVELOPMENT_HELDOUT_SEEDS (looked at while developing; the validation shard) and
   REPORTING_HELDOUT_SEEDS (the evaluation shard of a reporting run) are disjoint and fixed here;
   `--development` evaluates on the development seeds instead. Both are printed.
2. `kind: pseudolabel` jobs with the `provided` prior (the degraded depth + the clip's K).
3. `kind: train` runs of the `tiny` preset, one per training seed (`--train-seeds`, default 3): the seed
   draws the initial network and the data order.
4. Every method reconstructs the evaluation clips with the same `egomono4d run` settings (DIS flow, windows of
   the spec's defaults, no tracks) and is scored by the same `egomono4d.evaluation` path (its per-clip
   alignment): the trained network (per seed), the initial network (per seed), the degraded prior as it
   is (`depth.source: provided`, supplied K), the prior with its per-frame scale removed (each frame × its
   median(exact / prior): the one error the shape loss ignores by design, removed by a per-frame
   alignment; it reads the exact depth, so it is a strong, privileged baseline), and a static camera (the
   prior's output with every pose set to the identity: the ATE floor any method must beat).
   Mean and spread (min–max) over training seeds.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from egomono4d.evaluation import (
    EvaluationConfig,
    evaluate_clip,
    evaluate_dataset,
    load_ground_truth,
    summarize,
)
from egomono4d.io import open_output
from egomono4d.model.loading import save_checkpoint
from egomono4d.training.optim import init_model
from service.cli.main import main
from service.runtime.cluster import init_ray
from service.train.loop import read_history
from service.train.synthetic import write_synthetic_shard

TRAINING_SEEDS: tuple[int, ...] = (0, 1, 2)
DEVELOPMENT_HELDOUT_BASE = 10_000  # held-out scene seeds 10000… : looked at while developing (validation shard)
REPORTING_HELDOUT_BASE = 20_000  # held-out scene seeds 20000… : the evaluation shard of a reporting run


def heldout_seeds(base: int, count: int) -> list[int]:
    if count > REPORTING_HELDOUT_BASE - DEVELOPMENT_HELDOUT_BASE:
        raise ValueError(f"at most {REPORTING_HELDOUT_BASE - DEVELOPMENT_HELDOUT_BASE} held-out clips")
    return [base + i for i in range(count)]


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
    parser.add_argument("--train-seeds", type=int, nargs="+", default=list(TRAINING_SEEDS),
                        help="training runs (initial network + data order), one each")
    parser.add_argument("--development", action="store_true",
                        help="evaluate on the development held-out seeds instead of the reporting ones")
    parser.add_argument("--address", default=None, help="Ray cluster for every job (default: each starts a local one)")


def _run(cmd: list[str], log) -> None:
    """One `egomono4d ...` command, in this process (they share the bench's Ray cluster)."""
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


def _static_camera(outputs: Path, gt_shards: list[str]) -> dict[str, float]:
    """ATE of a camera that never moves: `outputs`' clips with every pose set to the identity, scored by the
    evaluation's own camera table (the same alignment as every method)."""
    from dataclasses import replace


    gts, _ = load_ground_truth(gt_shards)
    reader = open_output(str(outputs))
    ates = []
    config = EvaluationConfig(pointcloud=False, flow3d=False, depth=False)
    for key in reader.keys():
        pred = reader.clip(key)
        still = replace(pred, extrinsics=np.broadcast_to(np.eye(4), pred.extrinsics.shape).copy())
        ates.append(evaluate_clip(still, gts[key], config, dataset="bench").values["camera"]["ATE_mm"])
    return {"F@2.5cm": float("nan"), "ATE": float(np.mean(ates)), "AbsRel": float("nan"), "clips": float(len(ates))}


def run_bench(args: argparse.Namespace, log=print) -> dict:
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    h, w, T = args.height, args.width, args.frames
    figures: dict = {"config": vars(args).copy()}
    eval_base = DEVELOPMENT_HELDOUT_BASE if args.development else REPORTING_HELDOUT_BASE
    val_seeds = heldout_seeds(DEVELOPMENT_HELDOUT_BASE, args.val_clips)
    eval_seeds = heldout_seeds(eval_base, args.val_clips)
    figures["seeds"] = {"training_runs": list(args.train_seeds), "train_scenes": list(range(args.train_clips)),
                        "validation_scenes (development)": val_seeds,
                        "evaluation_scenes": eval_seeds,
                        "evaluation_set": "development" if args.development else "reporting"}
    log(f"seeds: training runs {list(args.train_seeds)}; train scenes 0..{args.train_clips - 1} (train ranges); "
        f"held-out development scenes {val_seeds} (validation inside training); reporting scenes "
        f"{heldout_seeds(REPORTING_HELDOUT_BASE, args.val_clips)}; this run evaluates on "
        f"{figures['seeds']['evaluation_set']} {eval_seeds}")
    # 1. shards
    t0 = time.perf_counter()
    half = max(1, args.train_clips // 2)
    train_shards = [work / "shards/train-000000.tar", work / "shards/train-000001.tar"]
    val_shard = work / "shards/val-000000.tar"
    eval_name = "dev" if args.development else "report"
    eval_shard = work / f"shards/eval-{eval_name}-000000.tar"
    aligned_shard = work / f"shards/eval-{eval_name}-aligned-000000.tar"
    seeds = list(range(args.train_clips))
    common = {"num_frames": T, "height": h, "width": w}
    if not val_shard.exists():
        write_synthetic_shard(train_shards[0], seeds[:half], prefix="train", split="train", **common)
        write_synthetic_shard(train_shards[1], seeds[half:], prefix="train", split="train", **common)
        write_synthetic_shard(val_shard, val_seeds, prefix="val", split="heldout", **common)
    if not aligned_shard.exists():
        write_synthetic_shard(eval_shard, eval_seeds, prefix="eval", split="heldout", **common)
        write_synthetic_shard(aligned_shard, eval_seeds, prefix="eval", split="heldout", frame_scale_aligned=True,
                              **common)
    log(f"shards: {args.train_clips} train + {args.val_clips} validation + {args.val_clips} evaluation clips, "
        f"{T} frames {w}x{h} ({time.perf_counter() - t0:.0f} s)")
    # 2. pseudo-labels
    for part, shards in (("train", [str(s) for s in train_shards]), ("val", [str(val_shard)])):
        spec = _write_yaml(work / f"pseudolabel-{part}.yaml", {
            "kind": "pseudolabel", "name": f"bench-{part}", "inputs": {"shards": shards},
            "output": {"url": str(work / f"labels-{part}")}, "prior": {"source": "provided"},
            "resolution": {"height": h, "width": w, "resize": "none"},
            "resources": {"cpus_per_decode": 1, "max_shards_in_flight": 2},
        })  # fmt: skip
        _run(["pseudolabel", str(spec), "--no-progress"], log)

    # 3. training, one run per seed
    def train_spec(name: str, seed: int, initial: Path, workers: int, steps: int) -> Path:
        return _write_yaml(work / f"{name}.yaml", {
            "kind": "train", "name": name, "seed": seed,
            "data": {"shards": [str(s) for s in train_shards], "labels": str(work / "labels-train"),
                     "val_shards": [str(val_shard)], "val_labels": str(work / "labels-val"), "track_grid": 12,
                     "max_interval": 2},
            "model": {"preset": "tiny", "init": "checkpoint", "weights": str(initial),
                      "decoder_checkpoint_frames": None},
            "optim": {"steps": steps, "batch_size": 1, "lr": args.lr},
            "scaling": {"num_workers": workers, "cpus_per_worker": 1},
            "checkpoints": {"storage": str(work / "runs"), "every_steps": max(1, steps // 2), "keep_last": 2},
            "validation": {"every_steps": max(1, steps // 4), "max_clips": args.val_clips},
        })  # fmt: skip

    def reconstruct(label: str, shard: Path, overrides: dict) -> dict:
        slug = label.replace(" ", "-").replace(",", "")
        out = work / f"recon-{eval_name}-{slug}"
        spec = {"kind": "reconstruct", "name": f"bench-{slug}", "inputs": {"shards": [str(shard)]},
                "output": {"url": str(out), "on_spec_change": "new_version"}, "flow": {"name": "dis"},
                "tracks": {"enabled": False}, "resolution": {"height": h, "width": w, "resize": "none"},
                "resources": {"model_replicas": 1, "cpus_per_replica": 1, "max_shards_in_flight": 1}, **overrides}  # fmt: skip
        _run(["run", str(_write_yaml(work / f"recon-{eval_name}-{slug}.yaml", spec)), "--no-progress"], log)
        return {"out": out, **_evaluate(out, [str(eval_shard)])}

    import torch

    network = lambda ckpt: {"model": {"name": "egomono4d", "preset": "tiny", "checkpoint": str(ckpt), "device": "cpu"}}
    runs: dict[str, list[dict]] = {"trained": [], "initial": []}
    speed, hist_by_seed = {}, {}
    load0 = os.getloadavg()
    t_train = time.perf_counter()
    for seed in args.train_seeds:
        initial = work / f"initial-s{seed}/model"
        if not initial.with_suffix(".safetensors").exists():
            torch.manual_seed(seed)
            initial.parent.mkdir(parents=True, exist_ok=True)
            save_checkpoint(init_model("tiny", "random"), initial)
        ckpt0 = initial.with_suffix(".safetensors")
        if seed == args.train_seeds[0] and args.scaling_steps > 0:
            name = f"scaling-1w-{args.scaling_steps}-s{seed}"
            _run(["train", str(train_spec(name, seed, ckpt0, 1, args.scaling_steps))], log)
            speed[1] = read_history(str(work / "runs" / name))[-1]
        name = f"train-s{seed}-{args.workers}w-{args.steps}"
        _run(["train", str(train_spec(name, seed, ckpt0, args.workers, args.steps))], log)
        hist = read_history(str(work / "runs" / name))
        hist_by_seed[seed] = hist
        speed.setdefault(args.workers, hist[-1])
        runs["initial"].append(reconstruct(f"initial s{seed}", eval_shard, network(ckpt0)))
        runs["trained"].append(reconstruct(f"trained s{seed}", eval_shard,
                                           network(work / "runs" / name / "final/model.safetensors")))
    figures["train_wall_s"] = time.perf_counter() - t_train
    figures["loadavg"] = {"train_start": list(load0), "train_end": list(os.getloadavg())}
    first = hist_by_seed[args.train_seeds[0]]
    k = min(args.window, max(1, len(first) // 4))
    figures["losses"] = {
        "window_steps": k,
        "start": {n: float(np.mean([np.mean([r[n] for r in h_[:k]]) for h_ in hist_by_seed.values()])) for n in LOSSES},
        "end": {n: float(np.mean([np.mean([r[n] for r in h_[-k:]]) for h_ in hist_by_seed.values()])) for n in LOSSES},
    }  # fmt: skip
    figures["speed"] = {
        str(n): {"samples_per_s": r["samples_per_s"], "s_per_step_per_worker": r["s_per_step"],
                 "data_wait_fraction": r["data_wait_fraction"]} for n, r in speed.items()
    }  # fmt: skip
    # 4. baselines through the same run + evaluation path
    provided = {"model": {"name": "stand_in"}, "depth": {"source": "provided"}, "intrinsics": {"source": "supplied"}}
    prior = reconstruct("degraded prior", eval_shard, provided)
    runs["degraded prior"] = [prior]
    runs["prior, per-frame scale aligned"] = [reconstruct("prior per-frame scale aligned", aligned_shard, provided)]
    runs["static camera"] = [_static_camera(prior["out"], [str(eval_shard)])]
    table = {}
    for label, rows in runs.items():
        entry = {}
        for metric in ("F@2.5cm", "ATE", "AbsRel"):
            v = np.array([r[metric] for r in rows], np.float64)
            entry[metric] = {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v))}
        entry["runs"] = len(rows)
        entry["clips"] = float(rows[0]["clips"])
        table[label] = entry
    figures["reconstruction"] = table
    return figures


def print_figures(fig: dict, log=print) -> None:
    c = fig["config"]
    log(f"\n== configuration: {c['train_clips']} training clips, {c['val_clips']} validation + {c['val_clips']} "
        f"evaluation clips, {c['frames']} frames at {c['width']}x{c['height']}; {c['steps']} steps x "
        f"{c['workers']} worker(s), lr {c['lr']:g}, tiny preset ==")
    log(f"== seeds: {fig['seeds']} ==")
    log(f"== losses (mean over training runs of the first / last {fig['losses']['window_steps']} steps) ==")
    for n in LOSSES:
        s, e = fig["losses"]["start"][n], fig["losses"]["end"][n]
        log(f"  {n:20s} start {s:12.6g}  end {e:12.6g}  {'falls' if e < s else 'DOES NOT FALL'} ({e / s:.3f}x)")
    log(f"== held-out evaluation ({fig['seeds']['evaluation_set']} scenes {fig['seeds']['evaluation_scenes']}): "
        "mean [min, max] over training runs; F-score @ 2.5 cm %, higher is better; ATE mm, AbsRel %, lower ==")
    rec = fig["reconstruction"]
    fmt = lambda m: "      n/a          " if np.isnan(m["mean"]) else \
        f"{m['mean']:7.2f} [{m['min']:6.2f},{m['max']:6.2f}]"
    log(f"  {'method':32s} {'F@2.5cm':>22s} {'ATE':>22s} {'AbsRel':>22s}  runs clips")
    for label, r in rec.items():
        log(f"  {label:32s} {fmt(r['F@2.5cm']):>22s} {fmt(r['ATE']):>22s} {fmt(r['AbsRel']):>22s}  "
            f"{r['runs']:4d} {int(r['clips']):5d}")
    t = rec["trained"]
    for base in ("initial", "degraded prior", "prior, per-frame scale aligned", "static camera"):
        b = rec[base]
        verdict = []
        for metric, sign in (("F@2.5cm", 1.0), ("ATE", -1.0), ("AbsRel", -1.0)):
            if np.isnan(b[metric]["mean"]):
                continue
            gain = sign * (t[metric]["mean"] - b[metric]["mean"])
            verdict.append(f"{metric} {'better' if gain > 0 else 'tie' if gain == 0 else 'NOT better'}")
        log(f"  trained vs {base}: " + ", ".join(verdict))
    log(f"== speed (tiny preset, CPU; load average 1/5/15 min at training start {fig['loadavg']['train_start']}, "
        f"end {fig['loadavg']['train_end']}) ==")
    for n, s in fig["speed"].items():
        log(f"  {n} worker(s): {s['samples_per_s']:.3f} samples/s, {s['s_per_step_per_worker']:.2f} s/step/worker, "
            f"data wait {100 * s['data_wait_fraction']:.0f} %")


def run(args: argparse.Namespace) -> int:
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
