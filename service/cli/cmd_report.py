"""`egomono4d report OUTPUT`: the demo's report for any output root — a markdown page with the job's summary,
every clip's status and residual (`egomono4d ls`), and per clip (up to `--clips`) the previews (frame, depth,
confidence), the camera path (Sim(3)-aligned onto the ground truth when `--frames` shards carry it), the
3D-flow overlay and the 4D snapshot.

    egomono4d report out/ --frames shards/*.tar       -> out/report/report.md (+ PNGs)

Exit codes: 0 written; 2 not an output, or an unwritable `--out` (one line).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from egomono4d.export import load_clip
from service.cli.cmd_ls import read_listing
from service.cli.folders import refuse_out_folder
from service.demo.report import clip_pictures, write_markdown
from service.runtime.progress import clip_progress


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("output", help="output root of a reconstruct job (local folder or fsspec URL)")
    parser.add_argument("--frames", nargs="*", default=None, metavar="SHARD",
                        help="the input shards: RGB frames for the pictures, ground truth poses if they have them")
    parser.add_argument("--out", default=None, help="report folder (default: OUTPUT/report for a local output)")
    parser.add_argument("--clips", type=int, default=4, help="clips with pictures (4; the table lists all)")


def _ground_truth(frames: list[str] | None) -> dict:
    if not frames:
        return {}
    try:
        # torch / pyarrow (seconds): imported when the command runs, so its --help and usage stay instant
        from egomono4d.evaluation import load_ground_truth
        from egomono4d.io.shards import list_shards

        gts, _ = load_ground_truth(list_shards(list(frames)))
    except Exception:
        return {}
    return {key: g.extrinsics for key, g in gts.items() if g.extrinsics is not None}


def run(args: argparse.Namespace) -> int:
    listing = read_listing(args.output, "report")
    if listing is None:
        return 2
    rows, quarantined, summary = listing
    if args.out is None and "://" in args.output:
        print("error: report: OUTPUT is a URL: give --out DIR for the report", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.output) / "report"
    if refuse_out_folder("report", "--out", str(out)):
        return 2
    out.mkdir(parents=True, exist_ok=True)
    sections = [f"# egomono4d report: `{args.output}`"]
    if summary:
        keys = ("status", "clips_ok", "clips_failed", "shards_committed", "shards_quarantined", "frames", "wall_s",
                "frames_per_s")
        sections.append("## Last run\n\n| " + " | ".join(keys) + " |\n|" + "---|" * len(keys) + "\n| "
                        + " | ".join(str(round(summary[k], 2) if isinstance(summary.get(k), float) else summary.get(k, ""))
                                     for k in keys) + " |")
    table = ["## Clips", "", "| clip | shard | status | frames | residual | error |", "|---|---|---|---|---|---|"]
    for r in rows:
        res = "" if r["residual"] is None else f"{r['residual']:.4g} ({r['residual_kind']})"
        table.append(f"| {r['clip']} | {r['shard']} | {r['status']} | {r['frames'] or ''} | {res} | "
                     f"{(r['error'] or '').replace('|', '/')} |")
    for q in quarantined:
        table.append(f"| (shard) | {q['shard_id']} | quarantined | | | {str(q['error']).replace('|', '/')} |")
    sections.append("\n".join(table))
    gt = _ground_truth(args.frames)
    ok = [r["clip"] for r in rows if r["status"] == "ok"][: max(0, args.clips)]
    with clip_progress(len(ok), "report") as bar:
        for key in ok:
            clip = load_clip(args.output, key, args.frames)
            pictures = clip_pictures(clip, gt.get(key), out / "pictures")
            images = "\n\n".join(f"![{name}](pictures/{file})" for name, file in pictures.files.items())
            aligned = " (camera path Sim(3)-aligned onto the ground truth)" if key in gt else ""
            sections.append(f"### {key}{aligned}\n\n{images}")
            bar.clip_done(frames=clip.num_frames)
    path = write_markdown(out / "report.md", sections)
    (out / "clips.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {path} ({len(rows)} clip(s), pictures of {len(ok)})")
    return 0
