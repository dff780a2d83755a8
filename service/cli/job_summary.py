"""The end-of-job summary a person reads (the JSON is `<output>/summary.json`; `--json` prints it instead).

    egomono4d reconstruct: FAILED CLIPS — 0 of 2 clips ok, 2 failed
      failed      2 x resize='none' but the frames are 128x96 (WxH), not 256x192
      shards      1 committed, 0 skipped (already done), 0 quarantined
      frames      0 in 9.1 s (0.0 frames/s), replicas busy 12%
      output      /data/out
      next        egomono4d ls /data/out
"""

from __future__ import annotations

from service.cli import exit_codes as ec

STATUS_WORDS = {ec.OK: "OK", ec.SHARDS_QUARANTINED: "SHARDS QUARANTINED", ec.CLIPS_FAILED: "FAILED CLIPS"}


def next_commands(output: str, code: int) -> list[str]:
    """What a user runs next on this output."""
    if code == ec.SHARDS_QUARANTINED:
        return [f"ls {output}/quarantine/", f"egomono4d ls {output}"]
    if code == ec.CLIPS_FAILED:
        return [f"egomono4d ls {output} --failed"]
    return [f"egomono4d ls {output}", f"egomono4d report {output}", f"egomono4d view {output} --png view.png"]


def summary_lines(summary: dict, code: int, *, kind: str = "reconstruct", reasons: list[str] | None = None) -> list[str]:
    """The human summary of a finished job (`summary`: `JobSummary.to_dict()`; `code`: its exit code)."""
    ok, failed = int(summary.get("clips_ok", 0)), int(summary.get("clips_failed", 0))
    out = [f"egomono4d {kind}: {STATUS_WORDS.get(code, str(code))} — {ok} of {ok + failed} clips ok, {failed} failed"]
    if "output_clips_ok" in summary:
        out[0] += (f" this run; the output: {summary['output_clips_ok']} ok, {summary['output_clips_failed']} failed"
                   " (skipped shards included)")
    for reason, n in ec.top_reasons(reasons or []):
        out.append(f"  failed      {n} x {reason}")
    out.append(f"  shards      {summary.get('shards_committed', 0)} committed, {summary.get('shards_skipped', 0)} "
               f"skipped (already done), {summary.get('shards_quarantined', 0)} quarantined")
    retries = int(summary.get("shard_retries", 0)) + int(summary.get("clip_retries", 0))
    if retries:
        out.append(f"  retries     {summary.get('shard_retries', 0)} shard, {summary.get('clip_retries', 0)} clip")
    busy = summary.get("replica_busy_fraction")
    out.append(f"  frames      {summary.get('frames', 0)} in {float(summary.get('wall_s', 0.0)):.1f} s "
               f"({float(summary.get('frames_per_s', 0.0)):.1f} frames/s)"
               + (f", replicas busy {100 * float(busy):.0f}%" if busy else ""))
    out.append(f"  output      {summary.get('output', '?')}")
    for i, cmd in enumerate(next_commands(str(summary.get("output", "?")), code)):
        out.append(f"  {'next' if i == 0 else '':<10}  {cmd}")
    return out


def failure_lines(summary: dict, code: int, reasons: list[str]) -> list[str]:
    """The stderr lines of a job that did not exit 0: how many failed and why."""
    if code == ec.SHARDS_QUARANTINED:
        return [f"{summary.get('shards_quarantined', 0)} shard(s) quarantined: see {summary.get('output')}/quarantine/"]
    if code == ec.CLIPS_FAILED:
        failed = int(summary.get("output_clips_failed", summary.get("clips_failed", 0)))
        total = failed + int(summary.get("output_clips_ok", summary.get("clips_ok", 0)))
        lines = [f"{failed} of {total} clip(s) failed "
                 f"(exit {ec.CLIPS_FAILED}; --allow-failed-clips to accept some); top reasons:"]
        lines += [f"  {n} x {reason}" for reason, n in ec.top_reasons(reasons)]
        return lines
    return []
