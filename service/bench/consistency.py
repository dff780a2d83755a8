"""`egomono4d bench consistency`: long synthetic clips, greedy stitching vs `refine_clip` (prints, asserts nothing).

For each clip length T (default 24 and 400 frames, the project's renderer at 144×192: the head moves back
and forth, so views are revisited) two modes are reconstructed with windows of 4 frames overlapping by 1:
  * provided: `ProvidedDepthPredictor` on the clip's own metric depth + K + DIS flow (RGB-D mode);
    "before" = the old stitching (Umeyama per window: a scale per window), "after" = refine_clip with
    fixed_scale (SE(3) graph, scale 1) and the clip's frames (keyframe, loop and frame-pose edges);
    "after + BA" = the same with `bundle_adjustment: on` (unless --no-ba);
  * simulated model: ground-truth windows with a random scale per window (±20 %), pose noise that
    accumulates inside each window (0.5° and 4 mm per frame) and a network's other errors: a bent depth
    shape (±--sim-shape), a focal off by exp(N(0, --sim-focal²)) per window, soft and wrong dynamic masks
    (--sim-mask-px; `egomono4d.reconstruction.simulate`); "before" = greedy stitching, "after" = refine_clip.
Seeds: DEVELOPMENT_SEEDS (the clips the refinement was designed and tuned on) and REPORTING_SEEDS (never
looked at while developing) are disjoint and fixed here; the default run uses the reporting seeds, and
every run prints both sets and which one it used.
Tracks: flow-chain tracks on the DIS flow, grid 35, seeded every 8 frames. Figures: ATE / extent (RMSE of
camera positions after a Sim(3) fit, `egomono4d.metrics.camera_metrics`), RPE (translation, mm, and
rotation, degrees, per frame), scale drift end-to-start |log(scale of the last window / true)|, the
trajectory's scale error |log s| of the Sim(3) fit (the issue's "6.6 % too large") and the
share of the injected drift removed (1 − ATE_after / ATE_before); seconds of refinement per 100 frames.
Track coverage at the last frame: the share of its textured static pixels (|∇I| > 8 grey levels, not
moving) within 8 px of a visible track, with one query frame and with seeding.
The cost ratio (unless --cost-frames 0): a clip of --cost-frames frames rendered at 288×384, refined in
provided mode; its refinement seconds per window (wall and process CPU) vs one network forward of a
4-frame window at 288×384 (each preset of --model-presets, random weights, wall and process CPU) on this
machine. The refinement's cost is per window (a fixed number of flow pairs and fits per window), so the
per-window ratio is the clip's ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from egomono4d.correspondence import DISFlowProvider, FlowConfig, TrackConfig, get_track_provider
from egomono4d.geometry import plan_windows
from egomono4d.metrics import camera_metrics
from egomono4d.model import build_model
from egomono4d.reconstruction import (
    RefineConfig,
    StitchConfig,
    refine_clip,
    rgbd_window_outputs,
    stitch_windows,
)
from egomono4d.reconstruction.simulate import simulated_windows
from egomono4d.synthetic import SceneConfig, render_clip

__all__ = ["DEVELOPMENT_SEEDS", "REPORTING_SEEDS", "add_arguments", "run", "run_bench"]

DEVELOPMENT_SEEDS: tuple[int, ...] = (0,)  # the refinement's defaults were chosen on seed 0 (docs/conventions.md)
REPORTING_SEEDS: tuple[int, ...] = (1001, 1002, 1003)
assert not set(DEVELOPMENT_SEEDS) & set(REPORTING_SEEDS)


def seed_set_name(seeds) -> str:
    """"reporting", "development" or "mixed/other" for the seeds of a run."""
    seeds = set(seeds)
    if seeds <= set(REPORTING_SEEDS):
        return "reporting"
    if seeds <= set(DEVELOPMENT_SEEDS):
        return "development"
    return "mixed/other"


def _coverage(tracks, clip, radius: float = 8.0) -> float:
    import cv2

    last = clip.frames[-1]
    gray = cv2.cvtColor(last, cv2.COLOR_RGB2GRAY).astype(np.float32)
    grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8, cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8)
    target = (grad > 8.0) & ~clip.dynamic_mask[-1]
    live = tracks.positions[-1][tracks.visible[-1]]
    if not target.any():
        return float("nan")
    if live.size == 0:
        return 0.0
    hit = np.zeros(target.shape, np.uint8)
    for x, y in live:
        cv2.circle(hit, (int(x), int(y)), int(radius), 1, -1)
    return float((hit.astype(bool) & target).sum() / target.sum())


def _metrics(clip, extrinsics, true_last_scale: float | None, recon) -> dict[str, float]:
    gt = torch.from_numpy(clip.extrinsics).double()
    m = camera_metrics(gt[:1] @ torch.as_tensor(extrinsics).double(), gt)
    align_scale = float(np.cbrt(np.linalg.det(np.asarray(m.alignment, np.float64)[:3, :3])))
    out = {"ate_over_extent": m.ate_rmse_mm / 1000.0 / clip.scene_extent, "rpe_mm": float(m.rpe_trans_rmse_mm),
           "rpe_deg": float(m.rpe_rot_rmse_deg), "trajectory_scale_error": abs(float(np.log(align_scale)))}
    if true_last_scale is not None:
        out["scale_drift"] = abs(float(np.log(recon.windows[-1].scale * true_last_scale)))
    return out


def _model_forward_seconds(preset: str, height: int, width: int) -> tuple[float, float]:
    """(wall, process CPU) seconds of one forward_window of a 4-frame window (random weights)."""
    model = build_model(preset)
    videos = torch.rand(1, 4, 3, height, width)
    flows = torch.zeros(1, 3, height, width, 2)
    with torch.no_grad():
        t0, c0 = time.perf_counter(), time.process_time()
        model.forward_window(videos, flows, flows)
        return time.perf_counter() - t0, time.process_time() - c0


def _refine_cost(num_frames: int, seed: int) -> tuple[float, float, int]:
    """(wall, process CPU) seconds of refine_clip per window on a provided-depth clip at 288×384, windows."""
    clip = render_clip(SceneConfig(num_frames=num_frames, height=288, width=384), seed=seed)
    flows = DISFlowProvider(FlowConfig(name="dis")).compute(clip.frames)
    plan = plan_windows(num_frames, 4, 1)
    outs = rgbd_window_outputs(clip.frames, clip.depth, clip.intrinsics, flows)
    t0, c0 = time.perf_counter(), time.process_time()
    refine_clip(outs, plan, frames=clip.frames, config=RefineConfig(), stitch=StitchConfig(fixed_scale=True))
    return (time.perf_counter() - t0) / len(plan), (time.process_time() - c0) / len(plan), len(plan)


def run_bench(args: argparse.Namespace) -> dict[str, object]:
    torch.set_num_threads(args.threads)
    seeds = list(args.seeds) if args.seeds else list(DEVELOPMENT_SEEDS if args.development else REPORTING_SEEDS)
    print(f"seeds: development {list(DEVELOPMENT_SEEDS)}, reporting {list(REPORTING_SEEDS)}; this run: {seeds} "
          f"({seed_set_name(seeds)})", flush=True)
    rows = []
    for seed, num_frames in [(s, n) for s in seeds for n in args.frames]:
        t0 = time.perf_counter()
        clip = render_clip(SceneConfig(num_frames=num_frames, height=args.height, width=args.width), seed=seed)
        flows = DISFlowProvider(FlowConfig(name="dis")).compute(clip.frames)
        single = get_track_provider(TrackConfig(grid_size=35)).track(clip.frames, flows=flows)
        tracks = get_track_provider(TrackConfig(grid_size=35, seed_every=8)).track(clip.frames, flows=flows)
        print(f"T={num_frames}: rendered + flow + tracks in {time.perf_counter() - t0:.1f}s "
              f"({tracks.num_tracks} tracks, {single.num_tracks} without seeding)", flush=True)
        plan = plan_windows(num_frames, 4, 1)
        row: dict[str, object] = {"seed": seed, "frames": num_frames, "windows": len(plan),
                                  "coverage_single": _coverage(single, clip), "coverage_seeded": _coverage(tracks, clip)}
        # provided depth (RGB-D)
        outs = rgbd_window_outputs(clip.frames, clip.depth, clip.intrinsics, flows)
        before = stitch_windows(outs, plan, config=StitchConfig(fixed_scale=False))
        t1, c1 = time.perf_counter(), time.process_time()
        after = refine_clip(outs, plan, tracks=tracks, frames=clip.frames, config=RefineConfig(),
                            stitch=StitchConfig(fixed_scale=True))
        seconds, cpu = time.perf_counter() - t1, time.process_time() - c1
        row["provided_refine_cpu_s_per_100"] = cpu / num_frames * 100
        row["provided_before"] = _metrics(clip, before.extrinsics, None, before)
        row["provided_before"]["scale_drift"] = abs(float(np.log(before.windows[-1].scale)))
        row["provided_after"] = _metrics(clip, after.extrinsics, None, after)
        row["provided_after"]["scale_drift"] = abs(float(np.log(after.windows[-1].scale)))
        row["provided_refine_s_per_100"] = seconds / num_frames * 100
        row["provided_report"] = after.refinement.to_dict()
        if args.ba:
            t1 = time.perf_counter()
            ba = refine_clip(outs, plan, tracks=tracks, frames=clip.frames, config=RefineConfig(bundle_adjustment="on"),
                             stitch=StitchConfig(fixed_scale=True))
            row["provided_ba"] = _metrics(clip, ba.extrinsics, None, ba)
            row["provided_ba"]["scale_drift"] = abs(float(np.log(ba.windows[-1].scale)))
            row["provided_ba_s_per_100"] = (time.perf_counter() - t1) / num_frames * 100
        # simulated model mode
        sim, scales = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.2,
                                        rotation_noise_deg=0.5, translation_noise=0.004, dynamic=clip.dynamic_mask,
                                        seed=seed, depth_shape_noise=args.sim_shape, focal_noise=args.sim_focal,
                                        mask_noise_px=args.sim_mask_px)
        greedy = stitch_windows(sim, plan)
        t1, c1 = time.perf_counter(), time.process_time()
        refined = refine_clip(sim, plan, tracks=tracks, frames=clip.frames)
        seconds, cpu = time.perf_counter() - t1, time.process_time() - c1
        row["simulated_refine_cpu_s_per_100"] = cpu / num_frames * 100
        row["simulated_refine_cpu_s_per_window"] = cpu / len(plan)
        ratio = scales[-1] / scales[0]
        row["simulated_before"] = _metrics(clip, greedy.extrinsics, ratio, greedy)
        row["simulated_after"] = _metrics(clip, refined.extrinsics, ratio, refined)
        row["simulated_removed"] = 1 - row["simulated_after"]["ate_over_extent"] / row["simulated_before"]["ate_over_extent"]
        row["simulated_refine_s_per_100"] = seconds / num_frames * 100
        row["simulated_refine_s_per_window"] = seconds / len(plan)
        row["simulated_report"] = refined.refinement.to_dict()
        if args.ba:
            ba = refine_clip(sim, plan, tracks=tracks, frames=clip.frames, config=RefineConfig(bundle_adjustment="on"))
            row["simulated_ba"] = _metrics(clip, ba.extrinsics, ratio, ba)
        rows.append(row)
        _print_row(row)
    result: dict[str, object] = {"rows": rows, "seeds": seeds, "seed_set": seed_set_name(seeds),
                                 "development_seeds": list(DEVELOPMENT_SEEDS), "reporting_seeds": list(REPORTING_SEEDS)}
    if len(seeds) > 1:
        _print_summary(rows)
    if args.cost_frames > 0:
        wall, cpu, count = _refine_cost(args.cost_frames, seeds[0])
        result["refine_288x384_s_per_window"] = {"wall": wall, "cpu": cpu, "windows": count}
        print(f"\nrefinement at 288x384 ({args.cost_frames} frames, {count} windows, provided depth): "
              f"{wall:.2f} s wall / {cpu:.2f} s CPU per window", flush=True)
        for preset in args.model_presets:
            f_wall, f_cpu = _model_forward_seconds(preset, 288, 384)
            result[f"forward_{preset}_s_per_window"] = {"wall": f_wall, "cpu": f_cpu}
            print(f"network forward ({preset}, 288x384, 4 frames, {args.threads} threads): {f_wall:.2f} s wall / "
                  f"{f_cpu:.2f} s CPU per window -> refinement / inference = {wall / f_wall:.3f} (wall), "
                  f"{cpu / f_cpu:.3f} (CPU)", flush=True)
    return result


def _print_summary(rows: list[dict]) -> None:
    """Mean and spread (min–max) over seeds of ATE/extent per clip length and mode."""
    print("\n== over seeds: ATE/extent, mean [min, max] ==")
    for frames in sorted({r["frames"] for r in rows}):
        group = [r for r in rows if r["frames"] == frames]
        for name in ("provided_before", "provided_after", "simulated_before", "simulated_after"):
            v = np.array([r[name]["ate_over_extent"] for r in group])
            print(f"T={frames:<5}{name:<20}{v.mean():>10.2e} [{v.min():.2e}, {v.max():.2e}]  ({len(v)} seeds)")


def _print_row(row: dict) -> None:
    print(f"\n== seed {row['seed']}, T = {row['frames']} frames ({row['windows']} windows) ==")
    print(f"{'mode':<22}{'ATE/extent':>12}{'RPE mm':>9}{'RPE deg':>9}{'scale drift':>13}{'traj. scale err':>17}")
    for name in ("provided_before", "provided_after", "provided_ba", "simulated_before", "simulated_after",
                 "simulated_ba"):
        if name not in row:
            continue
        m = row[name]
        print(f"{name:<22}{m['ate_over_extent']:>12.2e}{m['rpe_mm']:>9.2f}{m['rpe_deg']:>9.3f}{m.get('scale_drift', float('nan')):>13.2e}"
              f"{m['trajectory_scale_error']:>17.2e}")
    print(f"simulated drift removed: {100 * row['simulated_removed']:.1f} %")
    print(f"refine s / 100 frames (wall | process CPU): provided {row['provided_refine_s_per_100']:.1f} | "
          f"{row['provided_refine_cpu_s_per_100']:.1f}, simulated {row['simulated_refine_s_per_100']:.1f} | "
          f"{row['simulated_refine_cpu_s_per_100']:.1f}")
    rp = row["simulated_report"]
    print(f"edges {rp['num_edges']} (overlap {rp['num_overlap_edges']}, keyframe {rp['num_keyframe_edges']}/"
          f"{rp['keyframe_pairs_tried']}, loop {rp['num_loop_edges']}/{rp['loop_pairs_tried']}, track "
          f"{rp['num_track_edges']}), frames posed {rp['frame_posed_frames']}, tracks {rp['num_tracks']}, solver "
          f"{rp['solver']}, residual {rp['residual_before']:.2e} -> {rp['residual_after']:.2e}, deviation "
          f"{rp['deviation']:.2e}, rejected {rp['rejected']} (provided: {row['provided_report']['rejected']})")
    print(f"track coverage at the last frame: single query {row['coverage_single']:.3f}, seeded {row['coverage_seeded']:.3f}",
          flush=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, nargs="+", default=[24, 400], help="clip lengths")
    parser.add_argument("--height", type=int, default=144)
    parser.add_argument("--width", type=int, default=192)
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help=f"scene seeds (default: the reporting seeds {list(REPORTING_SEEDS)})")
    parser.add_argument("--development", action="store_true",
                        help=f"run the development seeds {list(DEVELOPMENT_SEEDS)} instead")
    parser.add_argument("--sim-shape", type=float, default=0.05, help="simulated model: depth shape bend (relative)")
    parser.add_argument("--sim-focal", type=float, default=0.05, help="simulated model: std of the log focal")
    parser.add_argument("--sim-mask-px", type=float, default=2.0, help="simulated model: mask error (pixels)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--model-presets", nargs="*", default=["tiny", "vits14"],
                        help="networks timed for the cost ratio (tiny, vits14, vitl14)")
    parser.add_argument("--cost-frames", type=int, default=24, help="frames of the 288x384 cost clip (0: skip)")
    parser.add_argument("--no-ba", dest="ba", action="store_false", help="skip the bundle-adjustment rows")


def run(args: argparse.Namespace) -> int:
    run_bench(args)
    return 0
