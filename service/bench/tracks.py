"""`egomono4d bench tracks`: tracks over their visible span only (issue 19) — `tracks3d` bytes, memory held and
tracking / lifting CPU against clip length (prints, asserts nothing).

For each clip length T (default 100 / 400 / 1600 frames at 96×128) one RGB-D clip: the project's renderer draws
--rendered frames on the loop path (`SceneConfig(camera_path="loop")`, seed --seed; exact depth and poses) once,
played forward and back (0..R-1, R-2..1, ...) to T frames — the camera goes round and back, a real clip of T
frames with exact geometry, without rendering 1600 frames (minutes on this machine); DIS flow (not measured), flow-chain tracks
(grid --grid, re-seeded every --seed-every frames: the reconstruct job's default, so the number of tracks grows
with T) and `lift_tracks_to_3d` onto the clip's exact world points run in a fresh process with one thread, and
the clip's `tracks3d` table is written by the tree's own `tracks_batch` (Parquet, in memory). Figures per T:
tracks N, visible 3D positions P, CPU ms per frame of tracking and lifting (`time.process_time`), the bytes held
by the `Tracks2D` / `Tracks3D` arrays, the `tracks3d` Parquet bytes and bytes per visible position.
`--baseline-tree DIR` runs the same measurement, same inputs and same process set-up, on another checkout (e.g. a
worktree of 8ad2807, dense T·N tracks) in the same run, so before/after come from one machine and one load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from egomono4d.synthetic import SceneConfig, render_clip

__all__ = ["add_arguments", "run"]

# Runs inside a fresh interpreter with PYTHONPATH=<tree>: only APIs both layouts share (tracker, lifting, writer).
_MEASURE = r"""
import io, json, resource, sys, time
import numpy as np, torch, cv2
torch.set_num_threads(1); cv2.setNumThreads(1)
import pyarrow as pa, pyarrow.parquet as pq
from egomono4d.correspondence import FlowConfig, TrackConfig, get_flow_provider, get_track_provider, lift_tracks_to_3d
from egomono4d.io.outputs import ClipResult, tracks_batch
z = np.load(sys.argv[1]); grid, seed_every = int(sys.argv[2]), int(sys.argv[3])
frames, depth, K, c2w = z["frames"], z["depth"], z["K"], z["c2w"]
t, h, w = depth.shape
v, u = np.mgrid[0:h, 0:w] + 0.5
rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
cam = depth[..., None] * rays[None]
world = (np.einsum("tij,thwj->thwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]).astype(np.float32)
flows = get_flow_provider(FlowConfig()).compute(frames)
tracker = get_track_provider(TrackConfig(grid_size=grid, seed_every=seed_every))
c0 = time.process_time(); tracks = tracker.track(frames, flows=flows); c1 = time.process_time()
lifted = lift_tracks_to_3d(tracks, world, c2w, depth=depth); c2 = time.process_time()
def held(obj):
    total = 0
    for value in vars(obj).values():
        if isinstance(value, np.ndarray):
            total += value.nbytes
        elif hasattr(value, "__dataclass_fields__"):
            total += held(value)
    return total
one = np.ones((t, 1, 1), np.float32)
result = ClipResult(key="bench", depths=one, confidence=one, intrinsics=np.tile(K, (t, 1, 1)), extrinsics=c2w,
                    flying=np.zeros((t, 1, 1), bool), tracks=lifted)
buf = io.BytesIO(); pq.write_table(pa.Table.from_batches([tracks_batch(result)]), buf); c3 = time.process_time()
vis3 = np.asarray(lifted.visible)
print(json.dumps({"frames": t, "tracks": int(vis3.shape[1]), "visible_3d": int(vis3.sum()),
                  "visible_2d": int(np.asarray(tracks.visible).sum()),
                  "track_ms_per_frame": 1e3 * (c1 - c0) / t, "lift_ms_per_frame": 1e3 * (c2 - c1) / t,
                  "write_ms_per_frame": 1e3 * (c3 - c2) / t,
                  "held_2d_bytes": held(tracks), "held_3d_bytes": held(lifted), "parquet_bytes": buf.tell(),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, nargs="+", default=[100, 400, 1600], help="clip lengths T")
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--grid", type=int, default=35, help="track grid (the reconstruct job's default)")
    parser.add_argument("--seed-every", type=int, default=8, help="re-seed every K frames (the job's default)")
    parser.add_argument("--seed", type=int, default=1001, help="renderer seed (any; nothing is tuned on it)")
    parser.add_argument("--rendered", type=int, default=100, help="frames rendered, played forward and back to T")
    parser.add_argument("--baseline-tree", default=None, help="also measure this checkout (before/after in one run)")
    parser.add_argument("--json", default=None, help="write the figures here")


def _render(frames: int, height: int, width: int, seed: int):
    return render_clip(SceneConfig(num_frames=frames, height=height, width=width, camera_path="loop"), seed=seed)


def _clip(path: Path, rendered, frames: int) -> None:
    """T = `frames` frames of the rendered clip played forward and back."""
    r = rendered.num_frames
    cycle = np.concatenate([np.arange(r), np.arange(r - 2, 0, -1)]) if r > 1 else np.zeros(1, np.int64)
    index = cycle[np.arange(frames) % len(cycle)]
    np.savez(path, frames=rendered.frames[index], depth=rendered.depth[index].astype(np.float64),
             K=rendered.intrinsics.astype(np.float64), c2w=rendered.extrinsics[index].astype(np.float64))


def measure(tree: str, clip: Path, grid: int, seed_every: int) -> dict:
    """One measurement in a fresh one-thread process on checkout `tree`."""
    if not (Path(tree) / "egomono4d" / "correspondence").is_dir():
        raise ValueError(f"bench tracks: {tree!r} is not a checkout of this project (no egomono4d/correspondence)")
    env = {**os.environ, "PYTHONPATH": tree, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _MEASURE, str(clip), str(grid), str(seed_every)], cwd=tree, env=env,
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"bench tracks: the measurement failed in {tree}:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def run(args: argparse.Namespace) -> int:
    here = str(Path(__file__).resolve().parents[2])
    trees = [("after", here)] + ([("before", str(Path(args.baseline_tree).resolve()))] if args.baseline_tree else [])
    rows = []
    started = time.time()
    rendered = _render(args.rendered, args.height, args.width, args.seed)
    print(f"rendered {args.rendered} frames at {args.height}x{args.width} in {time.time() - started:.1f} s", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for frames in args.frames:
            clip = Path(tmp) / f"clip{frames}.npz"
            _clip(clip, rendered, frames)
            for name, tree in trees:
                row = {"tree": name, **measure(tree, clip, args.grid, args.seed_every)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    load = os.getloadavg()
    print(f"\ntracks over their span (issue 19): grid {args.grid}, seeded every {args.seed_every}, "
          f"{args.height}x{args.width}, one thread; load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")
    head = (f"{'tree':7} {'T':>5} {'tracks':>6} {'visible 3D':>10} {'track ms/fr':>11} {'lift ms/fr':>10} "
            f"{'held 2D+3D MB':>13} {'tracks3d KB':>11} {'B/visible':>9}")
    print(head)
    for r in rows:
        print(f"{r['tree']:7} {r['frames']:5d} {r['tracks']:6d} {r['visible_3d']:10d} {r['track_ms_per_frame']:11.2f} "
              f"{r['lift_ms_per_frame']:10.2f} {(r['held_2d_bytes'] + r['held_3d_bytes']) / 1e6:13.2f} "
              f"{r['parquet_bytes'] / 1e3:11.1f} {r['parquet_bytes'] / max(r['visible_3d'], 1):9.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "load": load, "args": vars(args)}, indent=1, default=str))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
