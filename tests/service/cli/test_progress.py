"""Issue 20 item 4: progress by clip — a one-shard job moved the bar only when the shard committed; now every
acknowledged clip moves it (frames, fps, an ETA from the listed total), and nothing is drawn off a TTY."""

from __future__ import annotations

import io

from service.cli.progress import ClipProgress, JobProgress, estimate_total, progress_enabled


class TTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_quiet_unless_asked_and_on_a_terminal():
    assert progress_enabled(True, TTY()) and not progress_enabled(False, TTY())
    assert not progress_enabled(True, io.StringIO())  # a pipe or a log file: no bar


def test_the_total_is_extrapolated_from_the_listed_shards():
    assert estimate_total(10, 2, 6) == 30 and estimate_total(0, 0, 6) is None and estimate_total(7, 3, 3) == 7


def test_a_one_shard_job_moves_the_bar_per_clip_before_the_commit(ray_cluster, synthetic_shards, tmp_path):
    from jobs.spec import load_spec
    from service.runtime import run_job

    folder, _ = synthetic_shards(1, 2)
    spec = load_spec({"inputs": {"shards": [f"{folder}/*.tar"]}, "output": {"url": str(tmp_path / "out")},
                      "model": {"name": "stand_in", "stand_in_latency_s": 0.0}, "flow": {"name": "none"},
                      "tracks": {"enabled": False}, "resolution": {"height": 96, "width": 128, "resize": "none"},
                      "resources": {"cpus_per_replica": 0}})
    bar = ClipProgress(None, "reconstruct", enabled=False)
    progress = JobProgress(bar)
    seen: list[tuple[str, int, int | None]] = []

    def on_event(kind, info):
        progress(kind, info)
        seen.append((kind, bar.done, bar.total))

    summary = run_job(spec, on_event=on_event)
    assert summary.clips_ok == 2
    committed = next(i for i, (kind, _, _) in enumerate(seen) if kind == "committed")
    assert seen[committed][1] == 2  # both clips counted before their shard committed
    first_clip = next(i for i, (kind, _, _) in enumerate(seen) if kind == "clip")
    assert seen[first_clip][1] == 1 and seen[first_clip][2] == 2  # moved after one clip, total known from listing
    assert bar.frames == summary.frames == 16


def test_a_terminal_without_a_size_still_gets_a_bar(monkeypatch):
    """A pty that reports 0x0 (`script`, some CI runners): tqdm alone draws nothing there."""
    import os
    import shutil
    import sys

    stream = TTY()
    monkeypatch.setattr(sys, "stderr", stream)
    monkeypatch.setattr(shutil, "get_terminal_size", lambda fallback=(80, 24): os.terminal_size((0, 0)))
    bar = ClipProgress(3, "reconstruct", enabled=True)
    bar.clip_done(frames=8)
    bar.close()
    assert "1/3" in stream.getvalue() and "frames=8" in stream.getvalue()
