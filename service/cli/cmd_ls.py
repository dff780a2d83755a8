"""`egomono4d ls OUTPUT`: the clips of an output root with their status, size and residuals, and its
quarantined shards — what `summary.json` counts, clip by clip.

    clip                 shard         status  frames  size     residual  windows  error
    synthetic-room-000   synthetic-0…  ok      16      256x192  0.0031    5
    clip-b               clips-000000  failed  -       -        -         -        resize='none' but ...

residual: the median over the clip's windows of the stitching residual (Sim(3) alignment of overlapping
windows, in the clip's depth units); with `depth.source: fit`, the fit's final induced-flow error (pixels). `--failed`:
only the failed clips; `--json`: one JSON object per clip. Exit codes: 0 listed; 2 not an output.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from typing import NamedTuple

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("output", help="output root of a job (folder or fsspec URL)")
    parser.add_argument("--failed", action="store_true", help="only the failed clips")
    parser.add_argument("--json", action="store_true", help="one JSON object per clip (JSON lines)")


class Listing(NamedTuple):
    """What `ls` and `report` show of an output: one dict per clip of the committed shards (failed first),
    the quarantine records, summary.json (None before a job finished)."""

    rows: list[dict]
    quarantined: list[dict]
    summary: dict | None


def read_listing(output: str, command: str) -> Listing | None:
    """The output's `Listing`, or None after one line on stderr saying why it is not one (the command exits 2)."""
    try:
        return clip_rows(output)
    except (FileNotFoundError, OSError, ValueError) as exc:
        print(f"error: {command}: {exc}", file=sys.stderr)
        return None


def clip_rows(output: str) -> Listing:
    """The output's clips rows and quarantine records (`Listing`); raises what `open_output` raises."""
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from egomono4d.io import open_output

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = open_output(output)
        columns = ["clip_key", "shard", "status", "error", "num_frames", "height", "width", "window_residual",
                   "window_drift", "fit_json", "depth_units"]
        table = reader.dataset("clips").to_table(columns=columns).to_pylist() if reader.manifests else []
    rows = []
    for r in table:
        residuals = [v for v in (r.get("window_residual") or []) if v is not None and np.isfinite(v)]
        fit = json.loads(r["fit_json"]) if r.get("fit_json") else {}
        residual, unit = fit.get("residual_px"), "px (fit: induced-flow error)" if fit else None
        if residual is None and residuals:
            residual, unit = float(np.median(residuals)), "stitching (median over windows)"
        rows.append({
            "clip": r["clip_key"], "shard": r["shard"], "status": r["status"], "error": r.get("error") or "",
            "frames": r.get("num_frames"), "height": r.get("height"), "width": r.get("width"),
            "residual": residual, "residual_kind": unit, "windows": len(r.get("window_residual") or []),
            "drifting_windows": int(sum(bool(v) for v in (r.get("window_drift") or []))),
            "depth_units": r.get("depth_units"),
        })
    rows.sort(key=lambda d: (d["status"] == "ok", d["clip"]))
    return Listing(rows, quarantine_records(reader), reader.summary)


def quarantine_records(reader) -> list[dict]:
    """The output's `quarantine/*.json` records (shard, input, attempts, error)."""
    out = []
    base = f"{reader._root}/quarantine"
    try:
        names = sorted(reader.fs.glob(f"{base}/*.json"))
    except Exception:
        return out
    for path in names:
        try:
            with reader.fs.open(path, "rb") as f:
                rec = json.loads(f.read())
            out.append({k: rec.get(k) for k in ("shard_id", "input_url", "attempts", "error")})
        except Exception:
            continue
    return out


def _cell(v, width: int) -> str:
    text = "-" if v in (None, "") else (f"{v:.4g}" if isinstance(v, float) else str(v))
    return text if len(text) <= width else text[: width - 1] + "…"


def run(args: argparse.Namespace) -> int:
    listing = read_listing(args.output, "ls")
    if listing is None:
        return 2
    rows, quarantined, summary = listing
    if args.failed:
        rows = [r for r in rows if r["status"] != "ok"]
    if args.json:
        for r in rows:
            print(json.dumps(r))
        for q in quarantined:
            print(json.dumps({"quarantined": q}))
        return 0
    widths = (("clip", 28), ("shard", 16), ("status", 7), ("frames", 6), ("size", 9), ("residual", 9),
              ("windows", 7), ("error", 60))
    print("  ".join(f"{name:<{w}}" for name, w in widths).rstrip())
    for r in rows:
        size = f"{r['width']}x{r['height']}" if r["status"] == "ok" and r["width"] else None
        values = (r["clip"], r["shard"], r["status"], r["frames"] if r["status"] == "ok" else None, size,
                  r["residual"], r["windows"] or None, r["error"])
        print("  ".join(f"{_cell(v, w):<{w}}" for v, (_, w) in zip(values, widths)).rstrip())
    ok = sum(r["status"] == "ok" for r in rows)
    line = f"{len(rows)} clip(s): {ok} ok, {len(rows) - ok} failed"
    if quarantined:
        line += f"; {len(quarantined)} shard(s) quarantined"
    if summary and not args.failed:
        line += f" (last run: {summary.get('status', '?')}, {summary.get('frames', 0)} frames)"
    print(line)
    for q in quarantined:
        print(f"quarantined {q['shard_id']} ({q['input_url']}, {q['attempts']} attempt(s)): {q['error']}")
    return 0
