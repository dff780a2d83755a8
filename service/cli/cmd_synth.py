"""`egomono4d shards synth -o DIR`: synthetic RGB-D clip shards (ray-cast rooms, `egomono4d.synthetic`) with
exact depth, poses and intrinsics in each clip's `gt.npz` — the tiny data the docs and the tests run on.

    egomono4d shards synth -o shards/ --clips 2 --frames 8 --size 96x128
    -> shards/synthetic-000000.tar (clips synthetic-0000, synthetic-0001), shards/index.json

`--degraded-depth` stores a monocular-prior-like depth (`egomono4d.pseudolabel.degrade_depth`) as the clip's
depth instead of the exact one (the training data of `egomono4d bench train`). A rerun with the same settings
skips the shards already there (index.json records the settings; like `shards make`), so a job that read them
keeps them committed. Exit codes: 0 written; 2 bad arguments or an unwritable folder (one line).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from service.cli.folders import refuse_out_folder
from service.runtime.progress import clip_progress
from service.train.synthetic import write_synthetic_shard


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", "-o", required=True, help="folder for the shards (created)")
    parser.add_argument("--clips", type=int, default=2, help="clips to render (2)")
    parser.add_argument("--frames", type=int, default=8, help="frames per clip (8)")
    parser.add_argument("--size", default="96x128", help="clip size HxW (96x128)")
    parser.add_argument("--clips-per-shard", type=int, default=4, help="clips per shard (4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first clip; clip i uses seed+i (0)")
    parser.add_argument("--degraded-depth", action="store_true",
                        help="store a degraded, prior-like depth as the clip depth (exact depth stays in gt.npz)")
    parser.add_argument("--prefix", default="synthetic", help="shard and clip name prefix (synthetic)")


def parse_size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size {text!r}: expected HxW, e.g. 96x128") from None
    if height < 16 or width < 16:
        raise ValueError(f"--size {text!r}: sides must be at least 16 pixels")
    return height, width


def _written(index_path: Path, settings: dict) -> dict[str, list[str]]:
    """{shard name: keys} of a previous run with the same settings (its index.json), else {}."""
    try:
        index = json.loads(index_path.read_text())
    except (OSError, ValueError):
        return {}
    if any(index.get(k) != v for k, v in settings.items()):
        return {}
    return {s["shard"]: s["clips"] for s in index.get("shards", [])}


def run(args: argparse.Namespace) -> int:
    try:
        height, width = parse_size(args.size)
        if args.clips < 1 or args.frames < 2 or args.clips_per_shard < 1:
            raise ValueError("--clips and --clips-per-shard must be >= 1 and --frames >= 2")
    except ValueError as exc:
        print(f"error: shards synth: {exc}", file=sys.stderr)
        return 2
    if refuse_out_folder("shards synth", "--output", args.output):
        return 2
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seed, args.seed + args.clips))
    settings = {"size": [height, width], "frames_per_clip": args.frames, "clips_per_shard": args.clips_per_shard,
                "depth": "degraded" if args.degraded_depth else "exact", "prefix": args.prefix}
    done = _written(out / "index.json", settings)
    shards, skipped = [], 0
    with clip_progress(len(seeds), "shards synth") as bar:
        for index in range(0, len(seeds), args.clips_per_shard):
            path = out / f"{args.prefix}-{index // args.clips_per_shard:06d}.tar"
            chunk = seeds[index: index + args.clips_per_shard]
            keys = [f"{args.prefix}-{seed:04d}" for seed in chunk]
            if done.get(path.name) == keys and path.is_file():
                skipped += 1
            else:
                keys = write_synthetic_shard(path, chunk, num_frames=args.frames, height=height, width=width,
                                             degrade=args.degraded_depth, prefix=args.prefix)
            for _ in keys:
                bar.clip_done(frames=args.frames)
            shards.append({"shard": path.name, "clips": keys})
    index = {"kind": "synthetic", **settings, "shards": shards, "num_clips": len(seeds),
             "num_frames": len(seeds) * args.frames}
    (out / "index.json").write_text(json.dumps(index, indent=1))
    print(f"{len(shards)} shard(s) ({len(shards) - skipped} written, {skipped} already there), {len(seeds)} clip(s) "
          f"of {args.frames} frames {width}x{height} -> {out}/ (next: inputs.shards: [{out}/*.tar] in a job spec)")
    return 0
