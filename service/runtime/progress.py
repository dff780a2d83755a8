"""THE progress bar of every long command: one tqdm bar on stderr, moved per unit of work as it finishes.

Jobs (`run`, `pseudolabel`: `run_job(spec, progress=True)` — the `Reporter` drives a `JobProgress` from its
events, under hierarchical dispatch too) show clips done / total, frames, frames/s, failed clips and an ETA;
`export`, `report`, `shards synth` and `eval` count clips, `train` counts steps with the loss in its postfix.

Quiet (nothing drawn; `write` still prints) with `--no-progress` and when stderr is not a TTY, so logs
and pipes get the summary only. A job's total may grow while it lists its shards (`set_total`);
`estimate_total` extrapolates it from the shards listed so far so the ETA is meaningful early.
"""

from __future__ import annotations

import shutil
import sys
import time
from contextlib import contextmanager

from tqdm import tqdm


def progress_enabled(requested: bool = True, stream=None) -> bool:
    """Draw a bar only when asked and when `stream` (default stderr) is a terminal."""
    stream = sys.stderr if stream is None else stream
    return bool(requested) and bool(getattr(stream, "isatty", lambda: False)())


class ClipProgress:
    """A clip-level bar: `clip_done(ok, frames)` per finished clip; `write(line)` prints around the bar."""

    def __init__(self, total: int | None, desc: str, *, enabled: bool, unit: str = "clip"):
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.done = self.failed = self.frames = 0
        self.total = total
        self.bar = None
        if enabled:
            # a terminal that reports a 0x0 size (a pty without one: `script`, some CI runners) would get no bar
            # at all from tqdm: $COLUMNS/$LINES, else the terminal's size, else 100x20
            size = shutil.get_terminal_size((100, 20))
            self.bar = tqdm(total=total, desc=f"egomono4d {desc}", unit=unit, file=sys.stderr,
                            ncols=size.columns or 100, nrows=size.lines or 20, smoothing=0.1)

    def set_total(self, total: int) -> None:
        self.total = total
        if self.bar is not None and total != self.bar.total:
            self.bar.total = total
            self.bar.refresh()

    def clip_done(self, *, ok: bool = True, frames: int = 0) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        self.frames += int(frames)
        if self.bar is not None:
            fps = self.frames / max(1e-9, time.perf_counter() - self.t0)
            self.bar.set_postfix_str(f"frames={self.frames} {fps:.1f} fps failed={self.failed}", refresh=False)
            self.bar.update(1)

    def step_done(self, n: int = 1, *, postfix: str = "") -> None:
        """`n` units that are not clips (training steps): the bar moves, `postfix` (e.g. the loss) is shown."""
        self.done += n
        if self.bar is not None:
            if postfix:
                self.bar.set_postfix_str(postfix, refresh=False)
            self.bar.update(n)

    def set_postfix(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text)

    def write(self, line: str, *, err: bool = False) -> None:
        stream = sys.stderr if err else sys.stdout
        if self.bar is not None:
            self.bar.write(line, file=stream)
        else:
            print(line, file=stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


@contextmanager
def clip_progress(total: int | None, desc: str, *, enabled: bool = True, unit: str = "clip"):
    bar = ClipProgress(total, desc, enabled=progress_enabled(enabled), unit=unit)
    try:
        yield bar
    finally:
        bar.close()


def estimate_total(listed_clips: int, listed_shards: int, shards_todo: int) -> int | None:
    """Clips of the job: those listed so far plus the unlisted shards at the listed shards' mean."""
    if listed_shards == 0:
        return None
    rest = max(0, shards_todo - listed_shards)
    return listed_clips + round(rest * listed_clips / listed_shards)


class JobProgress:
    """Drives a `ClipProgress` from a job's events (the `Reporter` calls it before `on_event`): "listed"
    (a shard's clip count: the total), "clip" (one clip acknowledged — by the single loop or, re-emitted by
    the top driver, by a feeder: the bar moves; frames from the driver's live counts), "quarantined" (its
    shard's clips leave the total)."""

    def __init__(self, bar: ClipProgress, shards_todo: int | None = None):
        self.bar = bar
        self.shards_todo = shards_todo
        self.listed_shards = 0
        self.listed_clips = 0
        self._frames_seen = 0

    def __call__(self, kind: str, info: dict) -> None:
        summary = info.get("summary")
        if self.shards_todo is None and summary is not None:
            self.shards_todo = int(summary.shards_total) - int(summary.shards_skipped)
        if kind == "listed":
            self.listed_shards += 1
            self.listed_clips += int(info.get("clips", 0))
            total = estimate_total(self.listed_clips, self.listed_shards, self.shards_todo or self.listed_shards)
            if total is not None:
                self.bar.set_total(total)
        elif kind == "clip":
            live = info.get("live") or getattr(info.get("driver"), "summary_live", None) or {}
            frames = int(live.get("frames", self._frames_seen))
            self.bar.clip_done(ok=bool(info.get("ok", True)), frames=frames - self._frames_seen)
            self._frames_seen = frames
        elif kind == "quarantined":
            self.shards_todo = max(self.listed_shards, (self.shards_todo or 1) - 1)
            self.bar.write(f"quarantined {info.get('shard')}: {info.get('error')}", err=True)
