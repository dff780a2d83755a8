"""`egomono4d bench correspondence`: accuracy and speed of flow, tracks, masks and 3D flow labels
on a clip with exact ground truth.

Scene: `egomono4d.synthetic.render_clip` (default) or the small two-plane scene of
`planar_scene` (`--scene planar`, also the fallback when the synthetic package is missing).
Figures printed (and written with `--json`):
- flow end-point error (px), median and mean, on static pixels, static textured pixels (7×7 grey
  std ≥ 4 levels) and dynamic pixels, where the ground-truth flow is valid (not occluded);
- milliseconds per frame pair: DIS forward + backward + forward-backward check (median and fastest
  wall time, process CPU time), and the full `compute` (adds the photometric masks), with the cv2
  thread count and the machine's load. The goal is checked on min(median wall, CPU): on a shared
  machine wall time measures the neighbours, and CPU time bounds the wall time of an idle one;
- 2D tracks over the clip (default 40 frames, grid 35×35 queried at frame 0): median error where
  both are visible; among tracks visible in ground truth in every frame, the share that is still
  tracked in every frame with ADE ≤ 3 px ("survive"); the share of ground-truth occlusions flagged;
- mask IoU against the ground-truth dynamic mask: epipolar (LMedS, RANSAC), flow residual (exact
  depth and poses);
- 3D-flow ADE (metres and % of the scene extent) of the estimated 2D tracks lifted onto the exact
  world points, on frames visible in both.
Goals (issue 3) are checked and reported as PASS / MISS; `--strict` makes a MISS exit 1.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch

from egomono4d import geometry
from egomono4d.correspondence.consistency import forward_backward_valid
from egomono4d.correspondence.flow import FlowConfig, get_flow_provider
from egomono4d.correspondence.lift import lift_tracks_to_3d
from egomono4d.correspondence.masks import epipolar_dynamic_masks, flow_residual_dynamic_masks
from egomono4d.correspondence.planar_scene import PlanarSceneConfig, render_planar_scene
from egomono4d.correspondence.tracks import TrackConfig, Tracks2D, get_track_provider, query_grid
from egomono4d.synthetic import SceneConfig, render_clip

GOALS = {
    "pair_ms_dis_fb_unloaded_bound": ("≤", 40.0),
    "epe_static_textured_median": ("≤", 0.5),
    "tracks_survive_fraction": ("≥", 0.70),
    "flow3d_ade_fraction_of_extent": ("≤", 0.01),
}


@dataclass
class BenchScene:
    """What the bench needs, from either scene generator (arrays as in `SyntheticClip`)."""

    source: str
    frames: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    dynamic_mask: np.ndarray
    flow_forward: np.ndarray
    flow_forward_valid: np.ndarray
    query_points: np.ndarray
    query_frame: int
    tracks_2d: np.ndarray
    tracks_visible: np.ndarray
    tracks_3d: np.ndarray
    world_points: np.ndarray
    scene_extent: float


def world_points_from_depth(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) world points from z-depth, pixel K and camera-to-world poses (geometry functions)."""
    t, h, w = depth.shape
    cam = geometry.unproject(torch.from_numpy(depth).double(), torch.from_numpy(np.asarray(intrinsics)).double(), normalized=False)
    world = geometry.transform_points(torch.from_numpy(np.asarray(extrinsics)).double(), cam.reshape(t, h * w, 3))
    return world.reshape(t, h, w, 3).float().numpy()


def make_scene(kind: str, frames: int, height: int, width: int, grid: int, seed: int) -> BenchScene:
    if kind == "synthetic":
        clip = render_clip(SceneConfig(num_frames=frames, height=height, width=width, track_grid=grid), seed)
        return BenchScene(
            "egomono4d.synthetic.render_clip", clip.frames, clip.depth, clip.intrinsics, clip.extrinsics,
            clip.dynamic_mask, clip.flow_forward, clip.flow_forward_valid, clip.query_points, int(clip.query_frame),
            clip.tracks_2d, clip.tracks_visible, clip.tracks_3d,
            world_points_from_depth(clip.depth, clip.intrinsics, clip.extrinsics), float(clip.scene_extent),
        )
    scene = render_planar_scene(PlanarSceneConfig(height=height, width=width, num_frames=frames), seed)
    queries = query_grid(height, width, grid)
    positions, visible, points = scene.tracks(queries, 0)
    flat = scene.world_points.reshape(-1, 3)
    return BenchScene(
        "correspondence.planar_scene", scene.frames, scene.depth, scene.intrinsics, scene.extrinsics,
        scene.dynamic_mask, scene.flow_forward, scene.flow_forward_valid, queries, 0, positions, visible, points,
        scene.world_points, float(np.linalg.norm(flat.max(axis=0) - flat.min(axis=0))),
    )


def _textured(frames: np.ndarray, min_std: float = 4.0) -> np.ndarray:
    """(T, H, W) bool: 7×7 grey-level standard deviation ≥ min_std."""
    out = []
    for frame in frames:
        grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float32)
        mean = cv2.blur(grey, (7, 7))
        var = cv2.blur(grey * grey, (7, 7)) - mean * mean
        out.append(np.sqrt(np.maximum(var, 0)) >= min_std)
    return np.stack(out)


def _stats(values: np.ndarray) -> tuple[float, float]:
    return (float(np.median(values)), float(values.mean())) if values.size else (float("nan"), float("nan"))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else float("nan")


def time_pairs(frames: np.ndarray, cfg: FlowConfig, pairs: int) -> dict[str, float]:
    """Per frame pair timings (ms): DIS forward + backward + forward-backward check — the median and
    the fastest wall time over the pairs and the process CPU time — and the wall time of the full
    `compute` (adds the photometric masks). Wall time grows with other processes' load on a shared
    machine; CPU time does not (it sums over cv2's threads, so on an idle machine wall ≤ CPU)."""
    pairs = max(1, min(pairs, frames.shape[0] - 1))
    clip = frames[: pairs + 1]
    provider = get_flow_provider(cfg)
    dis = cv2.DISOpticalFlow_create({"ultrafast": 0, "fast": 1, "medium": 2}[cfg.dis_preset])
    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in clip]
    dis.calc(grey[0], grey[1], None)  # warm-up
    walls = []
    cpu_start = time.process_time()
    for i in range(pairs):
        start = time.perf_counter()
        fwd = dis.calc(grey[i], grey[i + 1], None)
        bwd = dis.calc(grey[i + 1], grey[i], None)
        forward_backward_valid(fwd, bwd, alpha=cfg.fb_alpha, beta=cfg.fb_beta)
        forward_backward_valid(bwd, fwd, alpha=cfg.fb_alpha, beta=cfg.fb_beta)
        walls.append((time.perf_counter() - start) * 1000)
    cpu = (time.process_time() - cpu_start) * 1000 / pairs
    start = time.perf_counter()
    provider.compute(clip)
    full = (time.perf_counter() - start) * 1000 / pairs
    return {
        "pair_ms_dis_fb": float(np.median(walls)),
        "pair_ms_dis_fb_fastest": float(np.min(walls)),
        "pair_cpu_ms_dis_fb": cpu,
        "pair_ms_full_compute": full,
        # the goal's figure: measured wall time, or CPU time when the shared machine inflates wall time
        "pair_ms_dis_fb_unloaded_bound": float(min(np.median(walls), cpu)),
    }


def track_figures(tracks: Tracks2D, scene: BenchScene, max_ade: float = 3.0) -> dict[str, float]:
    error = np.linalg.norm(tracks.positions - scene.tracks_2d, axis=-1)
    gt_visible = scene.tracks_visible
    both = gt_visible & tracks.visible
    always = gt_visible.all(axis=0)
    ade = np.where(gt_visible, error, 0.0).sum(axis=0) / np.maximum(gt_visible.sum(axis=0), 1)
    survive = tracks.visible.all(axis=0) & (ade <= max_ade)
    occluded = ~gt_visible
    return {
        "median_error_px": _stats(error[both])[0],
        "mean_error_px": _stats(error[both])[1],
        "tracks_always_visible_in_gt": int(always.sum()),
        "tracks_survive_fraction": float(survive[always].mean()) if always.any() else float("nan"),
        "survivors_ade_px": float(ade[always & survive].mean()) if (always & survive).any() else float("nan"),
        "occlusions_flagged_fraction": float((~tracks.visible[occluded]).mean()) if occluded.any() else float("nan"),
    }


def run_bench(args: argparse.Namespace) -> dict[str, object]:
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    t0 = time.perf_counter()
    scene = make_scene(args.scene, args.frames, args.height, args.width, args.grid, args.seed)
    figures: dict[str, object] = {
        "scene": scene.source, "frames": int(scene.frames.shape[0]), "size": list(scene.frames.shape[1:3]),
        "render_s": round(time.perf_counter() - t0, 2), "cv2_threads": cv2.getNumThreads(),
        "load_average_1min": os.getloadavg()[0], "dis_preset": args.preset,
    }
    cfg = FlowConfig(dis_preset=args.preset)
    figures.update(time_pairs(scene.frames, cfg, args.timing_pairs))

    flows = get_flow_provider(cfg).compute(scene.frames)
    error = np.linalg.norm(flows.forward - scene.flow_forward, axis=-1)
    valid = scene.flow_forward_valid
    static = valid & ~scene.dynamic_mask[:-1]
    dynamic = valid & scene.dynamic_mask[:-1]
    textured = static & _textured(scene.frames[:-1])
    for name, mask in (("static", static), ("static_textured", textured), ("dynamic", dynamic)):
        figures[f"epe_{name}_median"], figures[f"epe_{name}_mean"] = _stats(error[mask])
    figures["static_textured_pixel_fraction"] = float(textured.sum() / max(static.sum(), 1))
    figures["flow_valid_agreement"] = float((flows.forward_valid == valid).mean())

    start = time.perf_counter()
    tracks = get_track_provider(TrackConfig(grid_size=args.grid)).track(
        scene.frames, scene.query_points, scene.query_frame, flows=flows
    )
    figures["track_s_flow_chain"] = round(time.perf_counter() - start, 3)
    figures.update({f"tracks_{k}" if not k.startswith("tracks_") else k: v for k, v in track_figures(tracks, scene).items()})
    strict = get_track_provider(TrackConfig(grid_size=args.grid, appearance_reference="query")).track(
        scene.frames, scene.query_points, scene.query_frame, flows=flows
    )
    figures.update({f"query_appearance_{k}": v for k, v in track_figures(strict, scene).items()})
    if args.klt:
        start = time.perf_counter()
        klt = get_track_provider(TrackConfig(name="klt", grid_size=args.grid)).track(
            scene.frames, scene.query_points, scene.query_frame
        )
        figures["track_s_klt"] = round(time.perf_counter() - start, 3)
        figures.update({f"klt_{k}": v for k, v in track_figures(klt, scene).items()})

    for estimator in ("lmeds", "ransac"):
        masks = epipolar_dynamic_masks(flows, estimator=estimator)
        figures[f"mask_iou_epipolar_{estimator}"] = _iou(masks.dynamic, scene.dynamic_mask)
    # the reference's threshold (binary_open_value 5000) is tuned for Epic-Kitchens' large hands;
    # small moving bodies are found with a lower threshold (H·W / 50000)
    loose = epipolar_dynamic_masks(flows, binary_open_value=50000.0)
    figures["mask_iou_epipolar_lmeds_open50000"] = _iou(loose.dynamic, scene.dynamic_mask)
    residual = flow_residual_dynamic_masks(flows, scene.depth, scene.intrinsics, scene.extrinsics)
    figures["mask_iou_flow_residual"] = _iou(residual.dynamic, scene.dynamic_mask)
    figures["dynamic_pixel_fraction"] = float(scene.dynamic_mask.mean())

    lifted = lift_tracks_to_3d(tracks, scene.world_points, scene.extrinsics, scene.depth)
    both = lifted.visible & scene.tracks_visible
    error_3d = np.linalg.norm(lifted.xyz_world - scene.tracks_3d, axis=-1)[both]
    figures["flow3d_ade_m"], figures["flow3d_median_m"] = float(error_3d.mean()), float(np.median(error_3d))
    figures["scene_extent_m"] = scene.scene_extent
    figures["flow3d_ade_fraction_of_extent"] = float(error_3d.mean() / scene.scene_extent)
    exact = Tracks2D.from_dense(scene.tracks_2d, scene.tracks_visible, scene.query_points, tracks.query_frames)
    exact_lift = lift_tracks_to_3d(exact, scene.world_points, scene.extrinsics, scene.depth)
    exact_both = exact_lift.visible & scene.tracks_visible
    figures["flow3d_ade_m_exact_2d_tracks"] = float(
        np.linalg.norm(exact_lift.xyz_world - scene.tracks_3d, axis=-1)[exact_both].mean()
    )
    figures["total_s"] = round(time.perf_counter() - t0, 2)
    return figures


def check_goals(figures: dict[str, object]) -> dict[str, bool]:
    verdict = {}
    for key, (op, bound) in GOALS.items():
        value = float(figures[key])
        verdict[key] = bool(value <= bound) if op == "≤" else bool(value >= bound)
    return verdict


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", choices=["synthetic", "planar"], default="synthetic", help="ground-truth scene generator")
    parser.add_argument("--frames", type=int, default=40, help="clip length (frames)")
    parser.add_argument("--height", type=int, default=288)
    parser.add_argument("--width", type=int, default=384)
    parser.add_argument("--grid", type=int, default=35, help="track query grid size (grid × grid)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", choices=["ultrafast", "fast", "medium"], default="medium", help="DIS preset")
    parser.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)")
    parser.add_argument("--timing-pairs", type=int, default=20, help="frame pairs timed")
    parser.add_argument("--klt", action="store_true", help="also bench the KLT tracker")
    parser.add_argument("--json", default=None, help="write the figures to this JSON file")
    parser.add_argument("--strict", action="store_true", help="exit 1 when a goal is missed")


def run(args: argparse.Namespace) -> int:
    if args.frames < 2 or args.grid < 1:
        print(f"bench correspondence: need --frames ≥ 2 and --grid ≥ 1, got {args.frames}, {args.grid}")
        return 2
    figures = run_bench(args)
    verdict = check_goals(figures)
    figures["goals"] = {key: {"bound": f"{GOALS[key][0]} {GOALS[key][1]}", "met": met} for key, met in verdict.items()}
    width = max(len(k) for k in figures)
    for key, value in figures.items():
        if key == "goals":
            continue
        shown = f"{value:.4g}" if isinstance(value, float) else str(value)
        goal = f"   goal {GOALS[key][0]} {GOALS[key][1]}: {'PASS' if verdict[key] else 'MISS'}" if key in GOALS else ""
        print(f"{key:<{width}}  {shown}{goal}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(figures, handle, indent=2, default=lambda o: asdict(o) if hasattr(o, "__dataclass_fields__") else str(o))
    return 1 if args.strict and not all(verdict.values()) else 0
