"""`egomono4d bench fit`: accuracy and cost of per-clip fitting on synthetic clips with exact ground truth.

Seeds: the fit was developed on `DEVELOPMENT_SEEDS` (every default of `FitConfig` was chosen on them);
the table is reported on `REPORTING_SEEDS`, disjoint and fixed here, never used while developing
(`--split report`, the default; `--split development` reruns the development clips; `--seeds` any
others, labelled "custom"). Both lists are printed. The reporting clips are also not the development
clips' camera: each reporting seed draws its horizontal field of view from U(60°, 80°) (development
clips: the renderer's 70°), so a focal tuned to one camera shows.

For each seed a synthetic egocentric clip (`egomono4d.synthetic.render_clip`: head-mounted camera
motion, 2 moving bodies) is rendered; DIS flow and flow-chain 2D tracks are computed with the
service's defaults (`jobs.spec.TracksSpec`: grid 35, new queries every 8 frames where no track is);
then, in the same run and on the same flow and tracks, four reconstructions of the same clip:
  * `fit`:          `egomono4d.fitting.fit_clip` with today's `FitConfig()` (RGB + flow + tracks only,
                    intrinsics not supplied: FlowMap's focal search);
  * `fit (rounding twin)`: today's defaults with the Huber delta 1 + 1e-6 times as large (`ROUNDING_EPS`): the
                    same fit up to float rounding. How far it lands from `fit` is the noise floor of every
                    comparison in the table; a line under the table prints it per clip and for the mean;
  * `fit (previous)`: the same with the previous defaults (`PREVIOUS_DEFAULTS`; only when they differ);
  * `fit (tried)`:  the variant measured beside the defaults (`TRIED`: 150 steps, the 3D track loss off, the
                    2D track loss at 3);
  * `fit (tried + bundle)`: `TRIED`, then the bundle-adjustment stage (`BUNDLE`: the poses free parameters for
                    100 more steps, only the coarsest depth grid moving, IRLS from then on);
  * `fit (tried, from prior)`: with `--prior CHECKPOINT` — `TRIED` started from the depth of a bootstrapped
                    prior network (`egomono4d.fitting.bootstrap.prior_depth`, one forward pass over the clip,
                    counted in its CPU seconds) instead of a constant;
  * `provided`:     the RGB-D path (`ProvidedDepthPredictor` with the clip's GT depth and K) — the upper bound;
  * `constant`:     the RGB-D path on a constant depth (GT K) — the floor (poses of planes, no depth).
Figures per method (mean over seeds, worst in brackets): ATE RMSE after a Sim(3) fit on camera
positions as a fraction of the scene extent; AbsRel after one (median-ratio) scale per clip; focal
error |f − f_gt| / f_gt; 3D-flow ADE (the reconstruction sampled at the GT 2D tracks vs the GT 3D
tracks, Sim(3) on frame 0; `egomono4d.metrics.flow3d_metrics`) as a fraction of the extent; CPU
seconds per clip (`time.process_time`, all threads; the figure to compare on a shared machine — wall
seconds are printed beside, with the load average at the start and the end). Goals of issue 23 beside.
Prints; asserts nothing.

`--train-prior OUT` builds such a prior instead (issue 23's bootstrapped prior): the `BOOTSTRAP_SEEDS` clips
(development side, disjoint from the reporting seeds) are fitted with `TRIED`, and the `tiny` network is trained
on those fits with the project's training losses (`egomono4d.fitting.bootstrap.train_prior`, `--prior-steps`);
saved with `egomono4d.model.save_checkpoint` at OUT (`.safetensors` + `.json`).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import torch

from egomono4d.correspondence import FlowConfig, get_flow_provider, get_track_provider
from egomono4d.fitting import FitConfig, fit_clip
from egomono4d.fitting.bootstrap import BootstrapConfig, fit_labels, prior_depth, train_prior
from egomono4d.geometry import unproject
from egomono4d.metrics import camera_metrics, flow3d_metrics, sample_tracks
from egomono4d.model import load_checkpoint, save_checkpoint
from egomono4d.reconstruction import ProvidedDepthPredictor, reconstruct_clip
from egomono4d.synthetic import SceneConfig, render_clip
from jobs.spec import TracksSpec

GOALS = {"ate_frac": 0.01, "absrel": 0.10, "focal_err": 0.05, "ade_frac": 0.03, "cpu_seconds": 60.0}
#: clips every default of FitConfig was developed on (this and earlier sessions)
DEVELOPMENT_SEEDS = (0, 1, 2)
#: clips the table is reported on: disjoint from DEVELOPMENT_SEEDS, never used while developing; 7304-7306 added on
#: 22 December (fifth session) before any fit had been run on them, with the adoption rule of that day's defaults
REPORTING_SEEDS = (7301, 7302, 7303, 7304, 7305, 7306)
REPORTING_FOV_DEG = (60.0, 80.0)
#: FitConfig fields whose defaults changed with issue 23, at their previous values (22 December, fifth session: the
#: bundle stage with the 3D track loss became the default) — "fit (previous)" runs only when this differs from
#: FitConfig()
PREVIOUS_DEFAULTS: dict = {"steps": 300, "track2d_weight": 1.0, "bundle_steps": 0, "irls": False}
#: the variant issue 23 measured beside the defaults: 150 steps, the 3D track loss off, the 2D track loss at 3, no
#: bundle stage (on development seed 0 better than the same cost at weight 1; 2.5x cheaper than the previous defaults)
TRIED = {"steps": 150, "track_weight": 0.0, "track2d_weight": 3.0, "bundle_steps": 0, "irls": False}
#: TRIED followed by the bundle-adjustment stage (`FitConfig.bundle_steps`: the poses free for 100 more steps, only
#: the coarsest depth grid moving, each frame's scale held, IRLS from then on) — today's defaults without the 3D
#: track loss; not adopted, its 3D flow failed on one reporting clip (docs/fitting.md, *The bundle-adjustment stage*)
BUNDLE = {**TRIED, "bundle_steps": 100, "bundle_depth_levels": 1, "irls": True}
BUNDLE_METHOD = "fit (tried + bundle)"
#: the rounding twin: a change of the objective at float32 rounding level. A 250-step Adam fit lands elsewhere by
#: up to ±0.01 AbsRel and ±0.7 ADE points per clip (22 December, sixth session), so a difference between two
#: rows smaller than the twin's is not a result
ROUNDING_METHOD = "fit (rounding twin)"
ROUNDING_EPS = 1e-6
#: the bootstrapped prior's training clips (`--train-prior`): development side, never reporting seeds
BOOTSTRAP_SEEDS = (0, 1, 2, 3)
PRIOR_METHOD = "fit (tried, from prior)"
METHODS = ("fit", ROUNDING_METHOD, "fit (previous)", "fit (tried)", BUNDLE_METHOD, PRIOR_METHOD, "provided", "constant")

assert not set(DEVELOPMENT_SEEDS) & set(REPORTING_SEEDS), "development and reporting seeds must be disjoint"
assert not set(BOOTSTRAP_SEEDS) & set(REPORTING_SEEDS), "the prior never trains on a reporting seed"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--split", choices=("report", "development"), default="report",
                        help=f"report: seeds {list(REPORTING_SEEDS)} (default); development: {list(DEVELOPMENT_SEEDS)}")  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="other seeds (labelled custom)")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--height", type=int, default=144)
    parser.add_argument("--width", type=int, default=192)
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate of the rendered clip (motion per frame)")
    parser.add_argument("--steps", type=int, default=None, help="fit steps of both fits (default: FitConfig's)")
    parser.add_argument("--fits", nargs="*", choices=("fit", "rounding", "previous", "tried", "bundle"),
                        default=["fit", "rounding", "previous", "tried", "bundle"],
                        help="which fits to run: today's defaults, their rounding twin (the noise floor), the "
                             "previous defaults (when they differ), the tried variant (TRIED), TRIED + the bundle "
                             "stage (BUNDLE); none with --prior: only the prior's row")  # fmt: skip
    parser.add_argument("--previous-json", type=str, default=None,
                        help="take the rows of the fits this run does not run (e.g. the previous defaults) from this "
                             "earlier --json of the same seeds and sizes (printed with that run's load)")  # fmt: skip
    parser.add_argument("--prior", type=str, default=None,
                        help=f"a bootstrapped prior checkpoint (from --train-prior): adds the {PRIOR_METHOD!r} row")  # fmt: skip
    parser.add_argument("--train-prior", type=str, default=None, metavar="OUT",
                        help=f"fit the BOOTSTRAP_SEEDS {list(BOOTSTRAP_SEEDS)} clips with TRIED, train the tiny network "
                             "on the fits, save it at OUT; no table")  # fmt: skip
    parser.add_argument("--prior-steps", type=int, default=200, help="training steps of --train-prior (200)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per clip")
    parser.add_argument("--json", type=str, default=None, help="also write the per-clip rows to this JSON file")
    parser.add_argument("--processes", type=int, default=1,
                        help="clips benchmarked in parallel processes (each with --threads); on a shared machine "
                             "compare the CPU seconds column")  # fmt: skip


def scene_for(seed: int, frames: int, height: int, width: int, fps: float):
    """The `SceneConfig` of a benchmark clip: reporting seeds draw their field of view (see the module docstring)."""
    fov = 70.0
    if seed not in DEVELOPMENT_SEEDS:
        fov = float(np.random.default_rng([seed, 23]).uniform(*REPORTING_FOV_DEG))
    return SceneConfig(num_frames=frames, height=height, width=width, fps=fps, horizontal_fov_deg=fov)


def fit_configs(steps: int | None = None):
    """{"fit": today's FitConfig, ROUNDING_METHOD: the same with the Huber delta × (1 + ROUNDING_EPS), "fit
    (previous)": the previous defaults (only when they differ from today's), "fit (tried)": `TRIED`, BUNDLE_METHOD:
    `BUNDLE`} (steps overridden when given)."""
    extra = {} if steps is None else {"steps": steps}
    configs = {"fit": FitConfig(**extra)}
    configs[ROUNDING_METHOD] = replace(configs["fit"], huber_delta_px=configs["fit"].huber_delta_px * (1 + ROUNDING_EPS))
    previous = FitConfig(**{**PREVIOUS_DEFAULTS, **extra})
    if previous != configs["fit"]:
        configs["fit (previous)"] = previous
    configs["fit (tried)"] = FitConfig(**{**TRIED, **extra})
    configs[BUNDLE_METHOD] = FitConfig(**{**BUNDLE, **extra})
    return configs


def _metrics(clip, depths, extrinsics, focal_px) -> dict:


    extent = float(clip.scene_extent)
    cam = camera_metrics(np.asarray(extrinsics, np.float64), clip.extrinsics.astype(np.float64))
    gt = clip.depth.astype(np.float64)
    pred = np.asarray(depths, np.float64)
    valid = (gt > 0) & np.isfinite(pred) & (pred > 0)
    scale = np.median(gt[valid] / pred[valid])
    absrel = float(np.mean(np.abs(scale * pred[valid] - gt[valid]) / gt[valid]))
    K = torch.as_tensor(clip.intrinsics, dtype=torch.float64) if focal_px is None else None
    # world points of the reconstruction: its depth unprojected with its own K, moved by its own poses
    K_used = torch.tensor([[focal_px, 0, clip.width / 2], [0, focal_px, clip.height / 2], [0, 0, 1.0]],
                          dtype=torch.float64) if K is None else K  # fmt: skip
    cam_points = unproject(torch.as_tensor(pred), K_used, normalized=False)
    poses = torch.as_tensor(np.asarray(extrinsics, np.float64))
    world = cam_points @ poses[:, None, :3, :3].transpose(-1, -2) + poses[:, None, None, :3, 3]
    tracks, inside = sample_tracks(world, clip.tracks_2d)
    visible = torch.as_tensor(clip.tracks_visible) & inside
    flow = flow3d_metrics(tracks, clip.tracks_3d.astype(np.float64), visible)
    f_gt = float(clip.intrinsics[0, 0])
    f = f_gt if focal_px is None else float(focal_px)
    return {
        "ate_frac": cam.ate_rmse_mm / 1000 / extent,
        "absrel": absrel,
        "focal_err": abs(f - f_gt) / f_gt,
        "ade_frac": flow.ade_mm / 1000 / extent,
    }


def _correspondences(clip):
    """DIS flow and flow-chain tracks of a rendered clip, with the service's defaults."""
    flows = get_flow_provider(FlowConfig()).compute(clip.frames)
    return flows, get_track_provider(TracksSpec().config()).track(clip.frames, flows=flows)


def _fit_training_seed(job: tuple[argparse.Namespace, int]):
    """A `BOOTSTRAP_SEEDS` clip fitted with `TRIED`, as the prior's training labels, and its figures."""
    args, seed = job
    torch.set_num_threads(args.threads)
    clip = render_clip(scene_for(seed, args.frames, args.height, args.width, args.fps), seed=seed)
    c0 = time.process_time()
    flows, tracks = _correspondences(clip)
    config = FitConfig(**{**TRIED, **({} if args.steps is None else {"steps": args.steps})})
    fit = fit_clip(clip.frames, flows, config=config, tracks=tracks, key=f"seed{seed}")
    rec = fit.reconstruction
    figures = {"seed": seed, "cpu_seconds": time.process_time() - c0, "residual_px": fit.residual_px,
               **_metrics(clip, rec.depths.numpy(), rec.extrinsics.numpy(), fit.focal_px)}  # fmt: skip
    return fit_labels(f"seed{seed}", clip.frames, fit), figures


def train_prior_run(args: argparse.Namespace) -> int:
    """`--train-prior OUT`: fit the BOOTSTRAP_SEEDS clips, train the prior on the fits, save it."""
    load_start = os.getloadavg()
    print(f"bench fit --train-prior: fitting {list(BOOTSTRAP_SEEDS)} (TRIED {TRIED}), {args.frames} frames at "
          f"{args.height}x{args.width}; load average {load_start[0]:.1f}", flush=True)  # fmt: skip
    jobs = [(args, seed) for seed in BOOTSTRAP_SEEDS]
    if args.processes > 1:
        with ProcessPoolExecutor(args.processes, mp_context=multiprocessing.get_context("spawn")) as pool:
            fitted = list(pool.map(_fit_training_seed, jobs))
    else:
        fitted = [_fit_training_seed(job) for job in jobs]
    for _labels, figures in fitted:
        print(f"  seed {figures['seed']}: AbsRel {figures['absrel']:.3f}, ATE {100 * figures['ate_frac']:.2f} %, "
              f"focal {100 * figures['focal_err']:.1f} %, {figures['cpu_seconds']:.0f} CPU s", flush=True)  # fmt: skip
    torch.set_num_threads(args.threads)
    config = BootstrapConfig(steps=args.prior_steps)
    c0 = time.process_time()

    def progress(step: int, record: dict) -> None:
        if step % 10 == 0 or step == config.steps - 1:
            print(f"  train step {step}: total {record['loss_total']:.4f} shape {record['loss_shape']:.4f} flow3d "
                  f"{record['loss_flow_3d']:.4f} tracks {record['loss_tracking_3d']:.4f}", flush=True)  # fmt: skip

    network, _history = train_prior([labels for labels, _ in fitted], config, progress)
    weights, _ = save_checkpoint(network, args.train_prior)
    print(f"prior trained: {config.steps} steps in {time.process_time() - c0:.0f} CPU s -> {weights}; load average "
          f"{load_start[0]:.1f} -> {os.getloadavg()[0]:.1f}")  # fmt: skip
    return 0


def _bench_seed(job: tuple[argparse.Namespace, int]) -> list[dict]:
    """The rows (one per method) of one seed's clip (wall and CPU seconds include flow + tracks)."""
    args, seed = job
    torch.set_num_threads(args.threads)
    rows = []
    clip = render_clip(scene_for(seed, args.frames, args.height, args.width, args.fps), seed=seed)
    t0, c0 = time.perf_counter(), time.process_time()
    flows, tracks = _correspondences(clip)
    correspond_s, correspond_cpu = time.perf_counter() - t0, time.process_time() - c0

    configs = fit_configs(args.steps)
    if "fit" not in args.fits:
        configs.pop("fit")
    if "rounding" not in args.fits:
        configs.pop(ROUNDING_METHOD)
    if "previous" not in args.fits or args.previous_json:
        configs.pop("fit (previous)", None)
    if "tried" not in args.fits:
        configs.pop("fit (tried)")
    if "bundle" not in args.fits:
        configs.pop(BUNDLE_METHOD)
    network = None
    if args.prior:
        network = load_checkpoint(args.prior)
        configs[PRIOR_METHOD] = FitConfig(**{**TRIED, **({} if args.steps is None else {"steps": args.steps})})
    for method, config in configs.items():
        t0, c0 = time.perf_counter(), time.process_time()
        start = None
        if method == PRIOR_METHOD:
            start = prior_depth(network, clip.frames, flows)
        fit = fit_clip(clip.frames, flows, config=config, tracks=tracks, initial_depth=start, key=f"seed{seed}")
        fit_s, fit_cpu = time.perf_counter() - t0, time.process_time() - c0
        rec = fit.reconstruction
        row = {"seed": seed, "method": method, "seconds": fit_s + correspond_s, "cpu_seconds": fit_cpu + correspond_cpu,
               "steps": fit.steps, "residual_px": fit.residual_px,
               "initial_residual_px": fit.problems[0]["initial_residual_px"], "focal_px": fit.focal_px,
               "focal_gt_px": float(clip.intrinsics[0, 0]), "gaps": fit.problems[0]["gaps"],
               **_metrics(clip, rec.depths.numpy(), rec.extrinsics.numpy(), fit.focal_px)}  # fmt: skip
        if fit.dynamic is not None:
            gt, est = clip.dynamic_mask.astype(bool), fit.dynamic.numpy()
            row["dynamic_iou"] = float((gt & est).sum() / max(1, (gt | est).sum()))
        if start is not None:
            row["start_absrel"] = _metrics(clip, start.numpy(), rec.extrinsics.numpy(), fit.focal_px)["absrel"]
        rows.append(row)
        print(f"  seed {seed} {method}: ATE {100 * row['ate_frac']:.2f} % AbsRel {row['absrel']:.3f} focal "
              f"{fit.focal_px:.1f} vs {clip.intrinsics[0, 0]:.1f} px ADE {100 * row['ade_frac']:.2f} %; "
              f"{fit_cpu:.0f} s CPU ({fit_s:.0f} s wall), {fit.steps} steps, residual {fit.residual_px:.3f} px "
              f"(from {row['initial_residual_px']:.3f}), gaps {row['gaps']}"
              + (f", dynamic-mask IoU {row['dynamic_iou']:.2f}" if "dynamic_iou" in row else ""), flush=True)  # fmt: skip

    for method, depth in (("provided", clip.depth), ("constant", np.full_like(clip.depth, float(np.median(clip.depth))))):
        t0, c0 = time.perf_counter(), time.process_time()
        extras = ProvidedDepthPredictor.clip_extras(depth, clip.intrinsics, flows.backward_valid.astype(np.float32))
        out = reconstruct_clip(clip.frames, ProvidedDepthPredictor(), flows=flows, extras=extras, window=4, overlap=1)
        rows.append({"seed": seed, "method": method, "seconds": time.perf_counter() - t0 + correspond_s,
                     "cpu_seconds": time.process_time() - c0 + correspond_cpu, "steps": 0,
                     "residual_px": float("nan"), "initial_residual_px": float("nan"),
                     **_metrics(clip, out.depths.numpy(), out.extrinsics.numpy(), None)})  # fmt: skip
    return rows


def table(rows: list[dict]) -> list[str]:
    """Markdown lines of the table (mean over the seeds, worst in brackets) and the goals."""
    lines = ["| method | ATE / extent | AbsRel (1 scale) | focal error | 3D-flow ADE / extent | CPU s per clip | wall s per clip | steps |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for method in METHODS:
        sel = [r for r in rows if r["method"] == method]
        if not sel:
            continue

        def cell(key: str, pct: bool = True, sel=sel) -> str:
            values = np.array([r[key] for r in sel])
            if pct:
                return f"{100 * values.mean():.2f} % ({100 * values.max():.2f})"
            return f"{values.mean():.3f} ({values.max():.3f})"

        fitted = method.startswith("fit")
        focal = cell("focal_err") if fitted else "given"
        steps = f"{np.mean([r['steps'] for r in sel]):.0f}" if fitted else "–"
        cpu = np.array([r["cpu_seconds"] for r in sel])
        lines.append(f"| {method} | {cell('ate_frac')} | {cell('absrel', False)} | {focal} | {cell('ade_frac')} | "
                     f"{cpu.mean():.1f} ({cpu.max():.1f}) | {np.mean([r['seconds'] for r in sel]):.1f} | {steps} |")  # fmt: skip
    lines.append(f"| goal (fit) | ≤ {100 * GOALS['ate_frac']:.0f} % | ≤ {GOALS['absrel']:.2f} | ≤ {100 * GOALS['focal_err']:.0f} % | "
                 f"≤ {100 * GOALS['ade_frac']:.0f} % | ≤ {GOALS['cpu_seconds']:.0f} | | |")  # fmt: skip
    return lines


def rounding_noise(rows: list[dict]) -> list[str]:
    """The line(s) under the table: how far the rounding twin lands from `fit`, on the seeds that have both.

    Per clip: mean and largest |difference| of AbsRel, of the ADE, ATE and focal error (percentage points); and the
    |difference| of the means over those clips (what a row-against-row comparison of the table sees)."""
    fits = {r["seed"]: r for r in rows if r["method"] == "fit"}
    twins = {r["seed"]: r for r in rows if r["method"] == ROUNDING_METHOD}
    seeds = sorted(set(fits) & set(twins))
    if not seeds:
        return []
    parts = []
    for key, name, scale, digits in (("absrel", "AbsRel", 1.0, 3), ("ade_frac", "ADE", 100.0, 2),
                                     ("ate_frac", "ATE", 100.0, 2), ("focal_err", "focal", 100.0, 2)):  # fmt: skip
        a = np.array([fits[s][key] for s in seeds]) * scale
        b = np.array([twins[s][key] for s in seeds]) * scale
        d = np.abs(a - b)
        unit = "" if scale == 1.0 else " points"
        parts.append(f"{name} {d.mean():.{digits}f} (largest {d.max():.{digits}f}; of the mean "
                     f"{abs(a.mean() - b.mean()):.{digits}f}){unit}")
    return [f"rounding noise, `fit` against its twin (Huber delta × (1 + {ROUNDING_EPS:g})) on {len(seeds)} clips, "
            f"|difference| per clip: " + "; ".join(parts) + ". Row differences below these are not results."]


def run(args: argparse.Namespace) -> int:
    # the CLI's namespace carries its handler and parser; the clips' processes get the plain options only
    args = argparse.Namespace(**{k: v for k, v in vars(args).items() if isinstance(v, (str, int, float, list, type(None)))})
    if args.train_prior:
        return train_prior_run(args)
    if args.seeds is not None:
        seeds, split = list(args.seeds), "custom"
        if set(seeds) & set(DEVELOPMENT_SEEDS):
            split = "custom, includes development seeds"
    elif args.split == "development":
        seeds, split = list(DEVELOPMENT_SEEDS), "development"
    else:
        seeds, split = list(REPORTING_SEEDS), "reporting"
    configs = fit_configs(args.steps)
    load_start = os.getloadavg()
    print(f"bench fit: {len(seeds)} synthetic clips ({split} seeds {seeds}; development seeds {list(DEVELOPMENT_SEEDS)}, "
          f"reporting seeds {list(REPORTING_SEEDS)}), {args.frames} frames at {args.height}x{args.width}, {args.fps:g} fps, "
          f"torch threads {args.threads}, processes {args.processes}; load average {load_start[0]:.1f}")  # fmt: skip
    print(f"  fit: {configs['fit']}")
    print(f"  {ROUNDING_METHOD}: the same with huber_delta_px × (1 + {ROUNDING_EPS:g}) (the noise floor)")
    print(f"  fit (previous): the same with {PREVIOUS_DEFAULTS}" if "fit (previous)" in configs
          else "  fit (previous): not run (the previous defaults are today's)")
    print(f"  fit (tried): the same with {TRIED}")
    print(f"  {BUNDLE_METHOD}: the same with {BUNDLE}")
    if args.prior:
        print(f"  {PRIOR_METHOD}: the same, started from the depth of the prior {args.prior}")
    rows: list[dict] = []
    if args.processes > 1:
        with ProcessPoolExecutor(args.processes, mp_context=multiprocessing.get_context("spawn")) as pool:
            for seed_rows in pool.map(_bench_seed, [(args, seed) for seed in seeds]):
                rows.extend(seed_rows)
    else:
        for seed in seeds:
            rows.extend(_bench_seed((args, seed)))
    load_end = os.getloadavg()
    note = ""
    if args.previous_json:
        with open(args.previous_json) as f:
            earlier = json.load(f)
        same = (earlier["seeds"] == seeds and earlier.get("size") == [args.frames, args.height, args.width, args.fps]
                and earlier.get("steps") == args.steps)  # fmt: skip
        if not same:
            raise SystemExit(f"--previous-json {args.previous_json}: another run's seeds or sizes ({earlier['seeds']}, "
                             f"{earlier.get('size')}, steps {earlier.get('steps')}), not {seeds}")  # fmt: skip
        ran = {r["method"] for r in rows}
        taken = [{**r, "from": r.get("from", args.previous_json)} for r in earlier["rows"] if r["method"] not in ran]
        rows.extend(taken)
        names = ", ".join(sorted({r["method"] for r in taken})) or "none"
        note = (f"; the rows of {names} are from an earlier run of this bench ({args.previous_json}, load average "
                f"{earlier['load_average'][0]:.1f} -> {earlier['load_average'][1]:.1f})")  # fmt: skip
    print()
    print("\n".join(table(rows)))
    print(f"(mean over the {split} seeds {seeds}, worst in brackets; seconds include flow + tracks; intrinsics not "
          "supplied to the fits, the provided/constant rows use the GT K; CPU s = process CPU time, all threads; "
          f"load average {load_start[0]:.1f} at the start, {load_end[0]:.1f} at the end{note})")  # fmt: skip
    for line in rounding_noise(rows):
        print(line)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"split": split, "seeds": seeds, "development_seeds": list(DEVELOPMENT_SEEDS),
                       "reporting_seeds": list(REPORTING_SEEDS), "load_average": [load_start[0], load_end[0]],
                       "size": [args.frames, args.height, args.width, args.fps], "steps": args.steps,
                       "rows": rows}, f, indent=1)  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
