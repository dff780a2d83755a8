"""`egomono4d view OUTPUT --clip KEY`: a Rerun `.rrd` recording (optional extra) or a `--png` snapshot.

Exit codes (docs/operations.md): 0 written; 2 nothing written — an unknown clip or output, `--frames`
that are not clip shards, a PNG path under a file, the `viewer` extra missing for `.rrd` (one line)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from egomono4d.export import load_clip
from egomono4d.viewer import ViewerExtraMissing, export_rrd, snapshot, write_png
from service.cli.folders import refuse_out_folder


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("output", help="output root of a reconstruct job (folder or fsspec URL)")
    parser.add_argument("--clip", default=None, help="clip key (default: the first committed clip)")
    parser.add_argument("--png", default=None, metavar="PATH", help="write a static PNG snapshot (no viewer needed)")
    parser.add_argument("--rrd", default=None, metavar="PATH",
                        help="write a Rerun recording (needs the 'viewer' extra); default <clip>.rrd")  # fmt: skip
    parser.add_argument("--frames", nargs="*", default=None, metavar="SHARD",
                        help="input shards to take the RGB frames from (colours)")  # fmt: skip
    parser.add_argument("--frame", type=int, default=None,
                        help="frame shown in the PNG's 2D panels (default: 1, the first with a confidence)")


def run(args: argparse.Namespace) -> int:
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from egomono4d.io import ShardFormatError

    for flag, path in (("--png", args.png), ("--rrd", args.rrd)):
        if path and refuse_out_folder("view", flag, path, str(Path(path).parent)):
            return 2
    try:
        clip = load_clip(args.output, args.clip, args.frames)
    except ShardFormatError as error:
        print(f"error: --frames: {error} (give the clip shards the job read, e.g. shards/*.tar; a video or a "
              "frame folder becomes shards with `egomono4d shards make`)", file=sys.stderr)
        return 2
    except (KeyError, FileNotFoundError, ValueError) as error:
        print(f"error: {error.args[0] if error.args else error}", file=sys.stderr)
        return 2
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in clip.key)
    if args.png:
        path = Path(args.png)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_png(path, snapshot(clip, frame=args.frame))
        print(f"wrote {path} ({clip.key}: {clip.num_frames} frames)")
    if args.rrd or not args.png:
        path = Path(args.rrd or f"{safe}.rrd")
        try:
            export_rrd(clip, path)
        except ViewerExtraMissing as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        print(f"wrote {path}; open it with: rerun {path}")
    return 0
