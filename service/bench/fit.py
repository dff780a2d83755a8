"""`egomono4d bench fit`: accuracy and cost of per-clip fitting on synthetic clips with exact ground truth.

For each seed a synthetic egocentric clip (`egomono4d.synthetic.render_clip`, head-mounted camera
motion, moving hands/objects) is rendered; DIS flow and flow-chain 2D tracks are computed as the service
does; then, in the same run, three reconstructions of the same clip:
  * `fit`:       `egomono4d.fitting.fit_clip` (RGB + flow + tracks only; focal by FlowMap's search);
  * `provided`:  the RGB-D path (`ProvidedDepthPredictor` with the clip's GT depth and K) — the upper bound;
  * `constant`:  the RGB-D path on a constant depth (GT K) — the floor (poses of planes, no depth).
Figures per method (mean over seeds, worst in brackets): ATE RMSE after a Sim(3) fit on camera
positions as a fraction of the scene extent; AbsRel after one (median-ratio) scale per clip; focal
error |f − f_gt| / f_gt; 3D-flow ADE (the reconstruction sampled at the GT 2D tracks vs the GT 3D
tracks, Sim(3) on frame 0; `egomono4d.metrics.flow3d_metrics`) as a fraction of the extent; wall
seconds per clip (torch threads = --threads) and fit steps. Goals of issue 12 are printed beside.
Prints; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

GOALS = {"ate_frac": 0.02, "absrel": 0.10, "focal_err": 0.05, "ade_frac": 0.03}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--height", type=int, default=144)
    parser.add_argument("--width", type=int, default=192)
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate of the rendered clip (motion per frame)")
    parser.add_argument("--steps", type=int, default=None, help="fit steps (default: FitConfig's)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the goal is for 2 CPUs)")
    parser.add_argument("--json", type=str, default=None, help="also write the per-clip rows to this JSON file")
    parser.add_argument("--processes", type=int, default=1,
                        help="clips benchmarked in parallel processes (each with --threads); on a shared machine "
                             "report the CPU seconds column")  # fmt: skip


def _metrics(clip, depths, extrinsics, focal_px) -> dict:
    import torch

    from egomono4d.geometry import unproject
    from egomono4d.metrics import camera_metrics, flow3d_metrics, sample_tracks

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


def _bench_seed(job: tuple[argparse.Namespace, int]) -> list[dict]:
    """fit / provided / constant rows of one seed's clip (wall and CPU seconds include flow + tracks)."""
    import torch

    from egomono4d.correspondence import FlowConfig, TrackConfig, get_flow_provider, get_track_provider
    from egomono4d.fitting import FitConfig, fit_clip
    from egomono4d.reconstruction import ProvidedDepthPredictor, reconstruct_clip
    from egomono4d.synthetic import SceneConfig, render_clip

    args, seed = job
    torch.set_num_threads(args.threads)
    config = FitConfig() if args.steps is None else FitConfig(steps=args.steps)
    rows = []
    scene = SceneConfig(num_frames=args.frames, height=args.height, width=args.width, fps=args.fps)
    clip = render_clip(scene, seed=seed)
    t0, c0 = time.perf_counter(), time.process_time()
    flows = get_flow_provider(FlowConfig()).compute(clip.frames)
    tracks = get_track_provider(TrackConfig()).track(clip.frames, flows=flows)
    correspond_s, correspond_cpu = time.perf_counter() - t0, time.process_time() - c0

    t0, c0 = time.perf_counter(), time.process_time()
    fit = fit_clip(clip.frames, flows, config=config, tracks=tracks, key=f"seed{seed}")
    fit_s, fit_cpu = time.perf_counter() - t0, time.process_time() - c0
    rec = fit.reconstruction
    row = {"seed": seed, "method": "fit", "seconds": fit_s + correspond_s, "cpu_seconds": fit_cpu + correspond_cpu,
           "steps": fit.steps, "residual_px": fit.residual_px,
           "initial_residual_px": fit.problems[0]["initial_residual_px"], "focal_px": fit.focal_px,
           "focal_gt_px": float(clip.intrinsics[0, 0]),
           **_metrics(clip, rec.depths.numpy(), rec.extrinsics.numpy(), fit.focal_px)}  # fmt: skip
    rows.append(row)

    for method, depth in (("provided", clip.depth), ("constant", np.full_like(clip.depth, float(np.median(clip.depth))))):
        t0, c0 = time.perf_counter(), time.process_time()
        extras = ProvidedDepthPredictor.clip_extras(depth, clip.intrinsics, flows.backward_valid.astype(np.float32))
        out = reconstruct_clip(clip.frames, ProvidedDepthPredictor(), flows=flows, extras=extras, window=4, overlap=1)
        rows.append({"seed": seed, "method": method, "seconds": time.perf_counter() - t0 + correspond_s,
                     "cpu_seconds": time.process_time() - c0 + correspond_cpu, "steps": 0,
                     "residual_px": float("nan"), "initial_residual_px": float("nan"),
                     **_metrics(clip, out.depths.numpy(), out.extrinsics.numpy(), None)})  # fmt: skip
    print(f"  seed {seed}: " + "; ".join(
        f"{r['method']} ATE {100 * r['ate_frac']:.2f}% AbsRel {r['absrel']:.3f} ADE {100 * r['ade_frac']:.2f}%"
        for r in rows) + f"; fit {fit_s:.0f} s ({fit_cpu:.0f} s CPU), {fit.steps} steps, residual {fit.residual_px:.3f} px "
        f"(from {row['initial_residual_px']:.3f}), focal {fit.focal_px:.1f} vs {clip.intrinsics[0, 0]:.1f} px", flush=True)  # fmt: skip
    return rows


def run(args: argparse.Namespace) -> int:
    from egomono4d.fitting import FitConfig

    config = FitConfig() if args.steps is None else FitConfig(steps=args.steps)
    print(f"bench fit: {len(args.seeds)} synthetic clips, {args.frames} frames at {args.height}x{args.width}, "
          f"{args.fps:g} fps, torch threads {args.threads}; fit config: steps={config.steps}, "
          f"parametrization={config.parametrization}, track_weight={config.track_weight}, "
          f"track2d_weight={config.track2d_weight}, points_per_pair={config.points_per_pair}, "
          f"resample_points={config.resample_points}; processes {args.processes}")  # fmt: skip
    rows: list[dict] = []
    if args.processes > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(args.processes, mp_context=multiprocessing.get_context("spawn")) as pool:
            for seed_rows in pool.map(_bench_seed, [(args, seed) for seed in args.seeds]):
                rows.extend(seed_rows)
    else:
        for seed in args.seeds:
            rows.extend(_bench_seed((args, seed)))
    print()
    print("| method | ATE / extent | AbsRel (1 scale) | focal error | 3D-flow ADE / extent | s per clip | CPU s per clip | steps |")
    print("|---|---|---|---|---|---|---|---|")
    for method in ("fit", "provided", "constant"):
        sel = [r for r in rows if r["method"] == method]

        def cell(key: str, pct: bool = True, sel=sel) -> str:
            values = np.array([r[key] for r in sel])
            if pct:
                return f"{100 * values.mean():.2f} % ({100 * values.max():.2f})"
            return f"{values.mean():.3f} ({values.max():.3f})"

        focal = cell("focal_err") if method == "fit" else "given"
        steps = f"{np.mean([r['steps'] for r in sel]):.0f}" if method == "fit" else "–"
        print(f"| {method} | {cell('ate_frac')} | {cell('absrel', False)} | {focal} | {cell('ade_frac')} | "
              f"{np.mean([r['seconds'] for r in sel]):.1f} | {np.mean([r['cpu_seconds'] for r in sel]):.1f} | {steps} |")  # fmt: skip
    print(f"| goal (fit) | ≤ {100 * GOALS['ate_frac']:.0f} % | ≤ {GOALS['absrel']:.2f} | ≤ {100 * GOALS['focal_err']:.0f} % | "
          f"≤ {100 * GOALS['ade_frac']:.0f} % | ≤ 300 (idle 2 CPUs) | | |")  # fmt: skip
    print("(mean over seeds, worst in brackets; seconds include flow + tracks; the provided/constant rows use the GT K; "
          "CPU s = process CPU time, all threads)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
