"""Time the metrics on a synthetic sequence: `egomono4d bench metrics [--frames 40] [--nn torch]`.

Renders a clip (default 40 frames at 288×384), builds a prediction equal to the ground truth up to
a Sim(3) plus noise (depth noise, pose noise), and prints each metric's wall time and values.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from egomono4d.geometry import flying_pixel_mask, transform_points, unproject
from egomono4d.metrics import camera_metrics, flow3d_metrics, pointcloud_metrics, video_depth_metrics
from egomono4d.synthetic import SceneConfig, render_clip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `egomono4d bench metrics`."""
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--height", type=int, default=288)
    parser.add_argument("--width", type=int, default=384)
    parser.add_argument("--nn", choices=["auto", "kdtree", "torch"], default="auto", help="NN backend")
    parser.add_argument("--seed", type=int, default=0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """Render the clip, time every metric, print figures (asserts nothing)."""
    start, cpu = time.perf_counter(), time.process_time()
    clip = render_clip(
        SceneConfig(num_frames=args.frames, height=args.height, width=args.width), seed=args.seed
    )
    print(
        f"render_clip {args.frames}x{args.height}x{args.width}: {time.perf_counter() - start:.2f} s wall, "
        f"{time.process_time() - cpu:.2f} s CPU"
    )

    rng = np.random.default_rng(args.seed)
    depth = torch.from_numpy(clip.depth).double()
    K = torch.from_numpy(clip.intrinsics).double()
    gt_c2w = torch.from_numpy(clip.extrinsics).double()
    noisy_depth = depth * (1.0 + 0.01 * torch.from_numpy(rng.normal(size=clip.depth.shape)))
    pred_c2w = gt_c2w.clone()
    pred_c2w[:, :3, 3] += torch.from_numpy(rng.normal(scale=0.003, size=(args.frames, 3)))
    scale = 0.37  # an arbitrary global scale the alignment must undo
    pred_world = transform_points(pred_c2w, unproject(noisy_depth, K, normalized=False)) * scale
    gt_world = transform_points(gt_c2w, unproject(depth, K, normalized=False))
    valid = ~flying_pixel_mask(depth, 0.03)
    pred_c2w[:, :3, 3] *= scale

    def timed(name: str, fn) -> None:
        t0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        values = ", ".join(f"{k}={v:.4g}" for k, v in result.as_dict().items())
        print(
            f"{name}: {time.perf_counter() - t0:.2f} s wall, {time.process_time() - c0:.2f} s CPU  {values}"
        )

    n_points = int(valid.sum())
    timed(
        f"pointcloud_metrics ({n_points} points, nn={args.nn})",
        lambda: pointcloud_metrics(pred_world, gt_world, valid, backend=args.nn),
    )
    timed("camera_metrics", lambda: camera_metrics(pred_c2w, gt_c2w))
    timed("video_depth_metrics", lambda: video_depth_metrics(noisy_depth * scale, depth, valid))
    pred_tracks = torch.from_numpy(clip.tracks_3d).double() + torch.from_numpy(
        rng.normal(scale=0.01, size=clip.tracks_3d.shape)
    )
    timed("flow3d_metrics", lambda: flow3d_metrics(pred_tracks, clip.tracks_3d, clip.tracks_visible))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
