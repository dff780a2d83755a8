"""`egomono4d inspect SHARD...`: what a clip shard holds and whether a job can read it — its samples, each
sample's members (suffix and bytes) and the keys, then every clip decoded and validated with the job's
limits (`--spec` gives a job's limits and model resolution; default: the default limits at native size).

    shard clips-000000.tar: 2 clip(s), 38 member(s), 1.2 MB
      clip-a   16 frames 400x300 @ 30 fps  K=yes depth=no  gt=no   ok
               members: frames.mp4 (840 kB), meta.json (512 B)
      clip-b   -                                                    INVALID: meta.json: missing "fps"

Exit codes: 0 every clip valid; 3 some clip invalid (the job would fail it); 1 the file is not a readable
shard (a job would quarantine it; a video or a frame folder: make shards with `egomono4d shards make`);
2 bad arguments.
"""

from __future__ import annotations

import argparse
import json
import sys

from service.cli import exit_codes as ec
from service.runtime.dry_run import input_kind_hint


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", nargs="+", help="clip shard(s): path, fsspec URL or glob")
    parser.add_argument("--spec", default=None,
                        help="validate as this job spec's prepare stage would (its limits and model resolution)")
    parser.add_argument("--members", action="store_true", help="list every member of every sample")
    parser.add_argument("--json", action="store_true", help="one JSON object per clip")


def _bytes(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return str(n)


def inspect_clip(url: str, ref, limits, spec=None) -> dict:
    """One sample: its members and the outcome of decoding + validating it (`error` None when valid)."""
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from egomono4d.io import ClipFailure, load_sample, shard_id
    from service.runtime.kinds import get_kind

    row = {"shard": url, "clip": ref.key, "members": [{"suffix": s, "bytes": int(n)} for s, _off, n in ref.members],
           "error": ref.error}
    if ref.error:
        return row
    try:
        clip = load_sample(url, ref, limits)
        row.update(frames=clip.num_frames, height=int(clip.frames.shape[1]), width=int(clip.frames.shape[2]),
                   fps=float(clip.metadata.fps), intrinsics=clip.metadata.intrinsics is not None,
                   depth=clip.depth is not None, ground_truth=clip.ground_truth is not None)
        if spec is not None:  # the job kind's own prepare: decode at model resolution + its checks, no flow
            out = get_kind(spec).prepare(spec, shard_id(url), url, ref, False)
            if isinstance(out, ClipFailure):
                row["error"] = out.reason
    except Exception as exc:  # the reason a job would fail this clip
        row["error"] = f"{type(exc).__name__}: {exc}" if not str(exc) else str(exc)
    return row


def run(args: argparse.Namespace) -> int:
    # torch / pyarrow / ray (seconds): imported when the command runs, so its --help and usage stay instant
    from egomono4d.io import ClipLimits, ShardFormatError, list_shard
    from egomono4d.io.shards import list_shards
    from jobs.spec import SpecError, load_spec
    from service.runtime.kinds import limits_of

    spec = None
    limits = ClipLimits()
    try:
        if args.spec:
            spec = load_spec(args.spec)
            limits = limits_of(spec)
        urls = list_shards(list(args.shards))
    except (SpecError, FileNotFoundError, ValueError) as exc:
        print(f"error: inspect: {exc}", file=sys.stderr)
        return ec.CANNOT_RUN
    unreadable = invalid = 0
    for url in urls:
        try:
            refs = list_shard(url, limits)
        except ShardFormatError as exc:
            unreadable += 1
            print(f"shard {url}: UNREADABLE: {exc}{input_kind_hint(url)}")
            continue
        rows = [inspect_clip(url, ref, limits, spec) for ref in refs]
        invalid += sum(1 for r in rows if r["error"])
        if args.json:
            for r in rows:
                print(json.dumps(r))
            continue
        total = sum(m["bytes"] for r in rows for m in r["members"])
        print(f"shard {url}: {len(rows)} clip(s), {sum(len(r['members']) for r in rows)} member(s), {_bytes(total)}")
        for r in rows:
            if r.get("frames"):
                desc = (f"{r['frames']} frames {r['width']}x{r['height']} @ {r['fps']:g} fps  "
                        f"K={'yes' if r['intrinsics'] else 'no'} depth={'yes' if r['depth'] else 'no'} "
                        f"gt={'yes' if r['ground_truth'] else 'no'}")
            else:
                desc = "-"
            status = f"INVALID: {r['error']}" if r["error"] else "ok"
            print(f"  {r['clip']:<28} {desc:<58} {status}")
            if args.members or r["error"]:
                print("      members: " + ", ".join(f"{m['suffix']} ({_bytes(m['bytes'])})" for m in r["members"]))
    if unreadable:
        return ec.SHARDS_QUARANTINED
    return ec.CLIPS_FAILED if invalid else ec.OK
