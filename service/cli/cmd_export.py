"""`egomono4d export OUTPUT --format colmap|ply|tum|depth-png|general-flow --out DIR`: outputs → files other
tools read, one folder per clip under DIR (COLMAP: `DIR/<clip>/colmap/sparse/0/{cameras,images,points3D}.txt`
and `DIR/<clip>/colmap/images/`). Exit codes (docs/operations.md): 0 every clip exported; 1 some clip
failed; 2 nothing could be exported (bad output, format or --out) — one line on stderr. A near-empty
export (a COLMAP model with a handful of points) is exported with a `warning:` line."""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

from egomono4d.export import FORMATS, get_exporter, load_clip, make_export_config
from egomono4d.export.exporters import INDEX_FILE, NearEmptyExportWarning
from egomono4d.export.general_flow import video_splits_of_output
from service.cli.folders import refuse_out_folder
from service.runtime.progress import clip_progress


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("output", help="output root of a reconstruct job (folder or fsspec URL)")
    parser.add_argument("--format", "-f", required=True, choices=FORMATS, metavar="FORMAT",
                        help="one of: " + ", ".join(FORMATS) + " (docs/formats.md)")
    parser.add_argument("--clip", action="append", default=None, help="clip key (repeatable; default: all clips)")
    parser.add_argument("--out", "-o", required=True, help="folder to write into (one sub-folder per clip)")
    parser.add_argument("--frames", nargs="*", default=None, metavar="SHARD",
                        help="input shards to take RGB frames from (PLY colours, COLMAP images)")  # fmt: skip
    parser.add_argument("--points", choices=("all", "static", "dynamic"), default="all", help="PLY: which pixels")
    parser.add_argument("--stride", type=int, default=1, help="PLY: keep every n-th pixel per frame")
    parser.add_argument("--merged-stride", type=int, default=2, help="PLY: pixel stride of the merged cloud")
    parser.add_argument("--min-confidence", type=float, default=0.0, help="PLY: drop pixels below this confidence")
    parser.add_argument("--mask-flying", action="store_true", help="depth-png: write 0 at flying pixels")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (also off when not a TTY)")
    gf = parser.add_argument_group("general-flow (egomono4d/export/general_flow.py, docs/datasets.md)")
    gf.add_argument("--action", default="", help="instruction verb (default: each clip's annotation verb)")
    gf.add_argument("--object", default="", help="instruction object (default: each clip's annotation noun)")
    gf.add_argument("--horizon-seconds", type=float, default=1.5, help="trajectory span after the query frame (1.5)")
    gf.add_argument("--steps", type=int, default=4, help="positions per trajectory (4)")
    gf.add_argument("--query-every-seconds", type=float, default=None,
                    help="a sample every this many seconds of each clip while the horizon fits (default: one, frame 0)")  # fmt: skip
    gf.add_argument("--queries", choices=("dynamic", "visible"), default="dynamic",
                    help="tracks on the hand / manipulated object (default) or every visible track")  # fmt: skip
    gf.add_argument("--split", choices=("auto", "train", "val", "test"), default="auto",
                    help="auto: train / val / test by video (80/10/10, every split non-empty from 3 videos)")  # fmt: skip
    gf.add_argument("--depth-colors", action="store_true", help="without --frames: colour by depth (flagged)")
    gf.add_argument("--allow-up-to-scale", action="store_true", help="export up-to-scale depth (flagged)")


def _options(args: argparse.Namespace) -> dict:
    if args.format == "ply":
        return {"points": args.points, "stride": args.stride, "merged_stride": args.merged_stride,
                "min_confidence": args.min_confidence}  # fmt: skip
    if args.format == "depth-png":
        return {"mask_flying": args.mask_flying}
    if args.format == "general-flow":
        splits = video_splits_of_output(args.output) if args.split == "auto" else {}
        return {"action": args.action, "object": args.object, "horizon_seconds": args.horizon_seconds,
                "steps": args.steps, "query_every_seconds": args.query_every_seconds, "queries": args.queries, "split": args.split, "video_splits": splits,
                "colors": "depth" if args.depth_colors else "frames", "allow_up_to_scale": args.allow_up_to_scale}  # fmt: skip
    return {}


def run(args: argparse.Namespace) -> int:
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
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
    if refuse_out_folder("export", "--out", args.out):
        return 2
    failures, first = 0, None
    with clip_progress(len(keys), "export", enabled=not args.no_progress) as bar:
        for key in keys:
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", NearEmptyExportWarning)
                    clip = load_clip(args.output, key, args.frames)
                    written = exporter(clip, args.out)
            except (KeyError, ValueError) as error:
                bar.write(f"error: {key}: {error.args[0] if error.args else error}", err=True)
                failures += 1
                bar.clip_done(ok=False)
                continue
            for w in caught:
                if issubclass(w.category, NearEmptyExportWarning):
                    bar.write(f"warning: {w.message}", err=True)
            where = os.path.commonpath([str(Path(p).parent) for p in written]) if written else args.out
            bar.write(f"{key}: {len(written)} files ({args.format}) in {where}/")
            bar.clip_done(ok=True, frames=clip.num_frames)
            first = first or where
    print(f"export: {len(keys) - failures} of {len(keys)} clip(s) exported as {args.format} to {args.out}/ "
          f"(folders by key: {Path(args.out) / INDEX_FILE})")
    if first is not None:
        print(f"  next        {NEXT.get(args.format, 'ls {where}').format(where=first)}")
    return 1 if failures else 0


# What a user runs next on an export (`{where}`: the first clip's folder)
NEXT = {"colmap": "colmap model_analyzer --path {where}/sparse/0   # or: colmap gui, File > Import model",
        "ply": "open {where}/*.ply in MeshLab or Open3D (o3d.io.read_point_cloud)",
        "tum": "evo_traj tum {where}/*.tum.txt --plot   # camera-to-world, TUM's t x y z qx qy qz qw"}

