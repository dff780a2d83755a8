"""`egomono4d demo`: the bundled demo end to end (sample shards → local Ray job → evaluation → report)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from service.demo import DemoOptions, SyntheticSamples, run_demo


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workdir", default="demo_output", help="shards, outputs and report go here (demo_output)")
    parser.add_argument("--checkpoint", default=None,
                        help="EgoMono4D weights for the real frames (default: $EGOMONO4D_CHECKPOINT)")  # fmt: skip
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray cluster (2)")
    parser.add_argument("--clips", type=int, default=2, help="synthetic clips to render (2)")
    parser.add_argument("--frames", type=int, default=16, help="frames per synthetic clip (16)")
    parser.add_argument("--size", default="192x256", help="synthetic clip size HxW (192x256)")
    parser.add_argument("--no-real", action="store_true", help="skip the real frames of ../shared/data")


def run(args: argparse.Namespace) -> int:
    try:
        height, width = (int(v) for v in args.size.lower().split("x"))
        samples = SyntheticSamples(num_clips=args.clips, num_frames=args.frames, height=height, width=width)
        if samples.num_clips < 1 or samples.num_frames < 4:
            raise ValueError("--clips must be >= 1 and --frames >= 4")
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    options = DemoOptions(workdir=Path(args.workdir), checkpoint=args.checkpoint, num_cpus=args.num_cpus,
                          synthetic=samples, real_frames=not args.no_real)  # fmt: skip
    result = run_demo(options)
    print(f"\nreport: {result.report}")
    failed = result.synthetic_summary.get("clips_failed", 0) or result.synthetic_summary.get("shards_quarantined", 0)
    return 1 if failed or not result.tables else 0
