"""Per-step progress of a `kind: train` run: rank 0 -> the driver's bar (`egomono4d train`), through one tiny actor.

Ray Train V2 runs the loop in worker processes and hands the driver only what `ray.train.report` gives at
checkpoints. So rank 0 sends each step's record (step, total loss, samples/s) to a `StepChannel` actor with a
fire-and-forget call (`report_step`: one actor-call submission, ~0.2 ms, nothing waited for: a step never
waits on the driver), and the driver (`TrainProgress`) drains the channel twice a second on a thread while
`trainer.fit()` blocks, moving THE progress bar (`service.runtime.progress.ClipProgress`, unit "step") with
the loss in its postfix. With `--no-progress`, or stderr not a terminal, no channel is made and the ranks
make no call at all.
"""

from __future__ import annotations

import threading

import ray

from service.runtime.progress import ClipProgress, progress_enabled

POLL_S = 0.5


@ray.remote(num_cpus=0, max_restarts=0)
class StepChannel:
    """Step records from rank 0, kept until the driver drains them."""

    def __init__(self):
        self.records: list[dict] = []

    def put(self, record: dict) -> None:
        self.records.append(record)

    def drain(self) -> list[dict]:
        out, self.records = self.records, []
        return out


def report_step(channel, step: int, losses: dict, scalars: dict):
    """Rank 0, after each step: the record to the driver's bar (no-op without a channel; never waits).

    Returns the call's reference (None without a channel), for `flush_steps` at the end of the run."""
    if channel is None:
        return None
    loss = losses.get("loss_total")
    return channel.put.remote({"step": int(step), "loss": None if loss is None else float(loss),
                               "samples_per_s": float(scalars.get("samples_per_s", 0.0))})


def flush_steps(last_put, timeout_s: float = 5.0) -> None:
    """Rank 0, once, when the loop ends: wait (at most `timeout_s`) until the channel holds the last record.

    `report_step` never waits, so without this the last steps can still be in flight when the driver drains
    the channel for the last time, and its bar stops short. A channel's calls from one caller run in order, so
    the last put done means every put done. A slow or gone channel costs the bar, never the run."""
    if last_put is None:
        return
    try:
        ray.wait([last_put], timeout=timeout_s)
    except Exception:
        pass


class TrainProgress:
    """The driver's step bar over `total_steps`, fed from a `StepChannel` (`channel`: what the ranks get,
    None when quiet). A context manager: drains on a thread while the body (`trainer.fit()`) runs."""

    def __init__(self, total_steps: int, *, enabled: bool = True, stream=None):
        self.bar = ClipProgress(total_steps, "train", enabled=progress_enabled(enabled, stream), unit="step")
        self.channel = StepChannel.remote() if self.bar.enabled else None
        self.step = 0  # the newest step shown (a restarted worker group redoes steps: the bar never goes back)
        self.loss: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def show(self, records: list[dict]) -> None:
        for rec in records:
            if rec["step"] <= self.step:
                continue
            self.loss = rec.get("loss")
            loss = "nan" if self.loss is None else f"{self.loss:.4g}"
            self.bar.step_done(rec["step"] - self.step, postfix=f"loss={loss} {rec.get('samples_per_s', 0):.2f} samples/s")
            self.step = rec["step"]

    def _drain(self) -> None:
        try:
            self.show(ray.get(self.channel.drain.remote(), timeout=10))
        except Exception:  # a slow or gone channel costs the bar a turn, never the run
            pass

    def _poll(self) -> None:
        while not self._stop.wait(POLL_S):
            self._drain()

    def __enter__(self) -> TrainProgress:
        if self.channel is not None:
            self._thread = threading.Thread(target=self._poll, name="egomono4d-train-progress", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=15)
            self._drain()  # the last steps
        self.bar.close()
        if self.channel is not None:
            try:
                ray.kill(self.channel, no_restart=True)
            except Exception:
                pass
