"""`egomono4d export OUTPUT --format colmap|ply|tum|depth-png`: outputs → files other tools read."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from egomono4d.export import FORMATS

    parser.add_argument("output", help="output root of a reconstruct job (folder or fsspec URL)")
    parser.add_argument("--format", "-f", required=True, choices=FORMATS)
    parser.add_argument("--clip", action="append", default=None, help="clip key (repeatable; default: all clips)")
    parser.add_argument("--out", "-o", required=True, help="folder to write into")
    parser.add_argument("--frames", nargs="*", default=None, metavar="SHARD",
                        help="input shards to take RGB frames from (PLY colours, COLMAP images)")  # fmt: skip
    parser.add_argument("--points", choices=("all", "static", "dynamic"), default="all", help="PLY: which pixels")
    parser.add_argument("--stride", type=int, default=1, help="PLY: keep every n-th pixel per frame")
    parser.add_argument("--merged-stride", type=int, default=2, help="PLY: pixel stride of the merged cloud")
    parser.add_argument("--min-confidence", type=float, default=0.0, help="PLY: drop pixels below this confidence")
    parser.add_argument("--mask-flying", action="store_true", help="depth-png: write 0 at flying pixels")


def _options(args: argparse.Namespace) -> dict:
    if args.format == "ply":
        return {"points": args.points, "stride": args.stride, "merged_stride": args.merged_stride,
                "min_confidence": args.min_confidence}  # fmt: skip
    if args.format == "depth-png":
        return {"mask_flying": args.mask_flying}
    return {}


def run(args: argparse.Namespace) -> int:
    from egomono4d.export import get_exporter, load_clip, make_export_config
    from egomono4d.io import open_output

    try:
        exporter = get_exporter(make_export_config(args.format, **_options(args)))
        keys = args.clip or open_output(args.output).keys()
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if not keys:
        print(f"error: {args.output} has no committed clips to export", file=sys.stderr)
        return 2
    failures = 0
    for key in keys:
        try:
            clip = load_clip(args.output, key, args.frames)
            written = exporter(clip, args.out)
        except (KeyError, ValueError) as error:
            print(f"error: {key}: {error.args[0] if error.args else error}", file=sys.stderr)
            failures += 1
            continue
        print(f"{key}: {len(written)} files ({args.format}) under {args.out}")
    return 1 if failures else 0
