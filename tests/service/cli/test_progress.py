"""Issue 20 item 4: progress by clip — a one-shard job moved the bar only when the shard committed; now every
acknowledged clip moves it (frames, fps, an ETA from the listed total), and nothing is drawn off a TTY."""

from __future__ import annotations

import io
import sys
from pathlib import Path

from service.runtime.progress import ClipProgress, JobProgress, estimate_total, progress_enabled

REPO = Path(__file__).resolve().parents[3]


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


def test_under_feeders_every_clip_reaches_the_bar_and_the_summary_counts_each_replicas_clips(
        ray_cluster, synthetic_shards, tmp_path, monkeypatch):
    """Hierarchical dispatch (2 feeders of 1 replica): the feeders' clip events reach the top driver's
    `run_job(progress=True)` bar (one per clip, frames counted) before their shards commit — before, the bar
    moved only when a shard's record came back; and `JobSummary.replicas` says which replica ran how many
    clips (the actors' own counts), `replicas_lost` 0 on a healthy job (test_multinode.py covers a loss)."""
    import service.runtime.reporter as reporter_module
    from jobs.spec import load_spec
    from service.runtime import run_job

    bars: list[ClipProgress] = []

    class Recorded(ClipProgress):  # the runtime's own bar, recorded (drawn off a TTY: enabled=False)
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            bars.append(self)

    monkeypatch.setattr(reporter_module, "ClipProgress", Recorded)
    folder, _ = synthetic_shards(2, 2)
    spec = load_spec({"inputs": {"shards": [f"{folder}/*.tar"]}, "output": {"url": str(tmp_path / "out")},
                      "model": {"name": "stand_in", "stand_in_latency_s": 0.0}, "flow": {"name": "none"},
                      "tracks": {"enabled": False}, "resolution": {"height": 96, "width": 128, "resize": "none"},
                      "resources": {"cpus_per_replica": 0, "cpus_per_decode": 0.25, "cpus_per_finish": 0.25,
                                    "model_replicas": 2, "replicas_per_feeder": 1, "max_shards_in_flight": 1}})
    order: list[tuple[str, int]] = []
    summary = run_job(spec, progress=True, on_event=lambda kind, info: order.append((kind, bars[0].done)))
    assert summary.dispatch == "hierarchical" and len(summary.feeders) == 2 and summary.clips_ok == 4
    (bar,) = bars
    assert bar.done == 4 and bar.failed == 0 and bar.frames == summary.frames == 32 and bar.total == 4
    clips = [(kind, done) for kind, done in order if kind == "clip"]
    assert [done for _, done in clips] == [1, 2, 3, 4]  # the bar had moved when on_event saw each clip
    first_commit = next(i for i, (kind, _) in enumerate(order) if kind == "committed")
    assert order[first_commit][1] >= 2  # a shard's two clips moved the bar before its record came back
    assert summary.replicas_lost == 0
    assert sorted(r["feeder"] for r in summary.replicas) == [1, 2]
    assert sum(r["clips_processed"] for r in summary.replicas) == 4 == sum(r["clips_sent"] for r in summary.replicas)


def test_train_steps_reach_the_drivers_bar_from_another_process(ray_cluster, monkeypatch):
    """`egomono4d train`: rank 0 reports each step (`report_step`, a fire-and-forget actor call from the worker
    process) and the driver's bar moves per step with the loss — before, the driver heard of the run only at
    checkpoints. A restarted worker group redoes steps: the bar never goes back. Quiet: no channel, no call."""
    import ray

    from service.train.driver import make_trainer
    from service.train.progress import TrainProgress, flush_steps, report_step

    monkeypatch.setattr(sys, "stderr", TTY())

    @ray.remote(num_cpus=0)
    def rank0(channel, steps):
        last = None
        for step in steps:
            last = report_step(channel, step, {"loss_total": 1.0 / step}, {"samples_per_s": 2.0})
        flush_steps(last)  # as the loop does when it ends: the last records are in the channel, not in flight
        return True

    with TrainProgress(6, enabled=True) as progress:
        assert progress.channel is not None
        assert ray.get(rank0.remote(progress.channel, [1, 2, 3, 2, 3, 4, 5]))  # 2, 3 redone after a restart
    assert progress.bar.done == 5 == progress.step and progress.loss == 0.2
    drawn = sys.stderr.getvalue()
    assert "5/6" in drawn and "loss=0.2" in drawn

    quiet = TrainProgress(6, enabled=False)
    assert quiet.channel is None and not quiet.bar.enabled
    report_step(None, 1, {"loss_total": 1.0}, {})  # the ranks' hook without a channel: nothing sent

    from jobs.train import load_train_spec
    spec = load_train_spec(str(REPO / "jobs" / "train-tiny-synthetic.yaml"))
    with TrainProgress(6, enabled=True) as progress:  # the channel is what the trainer hands every rank
        assert make_trainer(spec, progress.channel).train_loop_config["progress"] is progress.channel
