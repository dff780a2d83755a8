"""Model replicas: long-lived actors that hold a job kind's model — the network (reconstruct) or the depth
prior (pseudolabel) — (and, with `flow.device: cuda`, run the clip's correspondence next to it, on the same
GPU) and serve batched calls with clip-level isolation. The kind's worker (`ReconstructWorker`,
`PriorWorker`) does the work; `ModelReplica` is the same actor for every kind."""

from __future__ import annotations

import collections
import itertools
import os
import time

import numpy as np
import ray

from service import stages
from service.runtime.metrics import metric, record_latency


class _ForwardOrder:
    """Replica calls forward in arrival order: call k's forwards wait until every earlier call has made
    all its forwards (or returned). One call's host-side work (window tensors before, output copies
    after) then overlaps the other call's forwards, instead of two calls sharing the accelerator in
    lockstep and preparing at the same moments (when the accelerator would idle)."""

    def __init__(self):
        import threading

        self._cond = threading.Condition()
        self._next = 0
        self._remaining: dict[int, int] = {}  # ticket -> forwards still to make

    def open(self, forwards: int) -> int:
        with self._cond:
            ticket = self._next
            self._next += 1
            self._remaining[ticket] = max(1, forwards)
            return ticket

    def wait_turn(self, ticket: int) -> None:
        with self._cond:
            self._cond.wait_for(lambda: min(self._remaining, default=ticket) >= ticket)

    def forwarded(self, ticket: int) -> None:
        with self._cond:
            if ticket in self._remaining:
                self._remaining[ticket] -= 1
                if self._remaining[ticket] <= 0:
                    del self._remaining[ticket]
                    self._cond.notify_all()

    def close(self, ticket: int) -> None:
        with self._cond:
            if self._remaining.pop(ticket, None) is not None:
                self._cond.notify_all()


class _TurnPredictor:
    """The replica's predictor as seen by one call: each forward waits for the call's turn."""

    def __init__(self, inner, order: _ForwardOrder, ticket: int):
        self.inner, self.order, self.ticket = inner, order, ticket
        self.name, self.checkpoint_hash = inner.name, inner.checkpoint_hash
        self.device = getattr(inner, "device", None)
        self.window_extras = getattr(inner, "window_extras", lambda prepared: None)
        self.per_clip = getattr(inner, "per_clip", False)
        if self.per_clip:
            self.predict_clip = inner.predict_clip

    def forward_window(self, *args, **kwargs):
        self.order.wait_turn(self.ticket)
        try:
            return self.inner.forward_window(*args, **kwargs)
        finally:
            self.order.forwarded(self.ticket)


def _forward_calls(clips, batch_windows: int) -> int:
    """Forwards `stages.infer_clips` makes for clips: windows grouped by window length, batch_windows each."""
    per_length = collections.Counter()
    for c in clips:
        windows = getattr(c, "windows", None) or [(0, 1)]
        per_length[windows[0][1] - windows[0][0]] += len(windows)
    return sum(-(-n // max(1, batch_windows)) for n in per_length.values())


def correspond_on_replica(spec) -> bool:
    """Correspondence on a GPU runs inside the model replica (which holds the GPU), unless the spec
    declares a GPU fraction for separate correspondence tasks (`resources.gpus_per_correspond`)."""
    return spec.flow.device == "cuda" and spec.resources.gpus_per_correspond is None


class ReconstructWorker:
    """The reconstruct kind's replica work: the predictor (weights loaded once) and, with correspondence on the
    replica (`correspond_on_replica`), flows and tracks computed here and shipped with the windows. Two calls
    run at once (threads) so one call's host-side work overlaps the other's forwards; forwards are serialized
    (one accelerator) in call order (`_ForwardOrder`)."""

    def __init__(self, spec):
        from egomono4d.reconstruction import predict_windows  # noqa: F401  (imports paid at start-up, not in a job)
        from service.predictors import SerializedPredictor, get_predictor

        self.spec = spec
        self.predictor = SerializedPredictor(get_predictor(spec))
        self.correspond = correspond_on_replica(spec)
        self.order = _ForwardOrder()

    @property
    def busy_s(self) -> float:
        return self.predictor.busy_s

    def process(self, clips: list) -> list:
        failed: dict[int, object] = {}
        if self.correspond:
            for i, c in enumerate(clips):
                out = stages.correspond_stage(self.spec, c)
                if isinstance(out, stages.ClipFailure):
                    failed[i] = out
        ok = [c for i, c in enumerate(clips) if i not in failed]
        batch_windows = self.spec.model.batch_windows
        ticket = self.order.open(_forward_calls(ok, batch_windows))
        try:
            results = stages.infer_isolated(_TurnPredictor(self.predictor, self.order, ticket), ok, batch_windows)
        finally:
            self.order.close(ticket)
        it = iter(results)
        out = []
        for i, c in enumerate(clips):
            r = failed[i] if i in failed else next(it)
            if self.correspond and isinstance(r, stages.CompactWindows):
                r.flows, r.tracks2d = c.flows, c.tracks2d
            out.append(r)
        return out


class PriorWorker:
    """The pseudolabel kind's replica work: the depth + intrinsics prior (`egomono4d.pseudolabel.get_prior`:
    UniDepth V2 loaded once, on the replica's GPU or CPU, or `provided`), and the flow when it runs on the
    replica's GPU (`flow.device: cuda`). Frames of all clips of a call go through the prior together,
    `prior.batch_frames` per forward; when that batched call fails, each clip is run alone, so a bad clip
    fails alone (`ClipFailure` with its reason) and the others of the call succeed."""

    def __init__(self, spec, kind):
        import threading

        from egomono4d.pseudolabel import get_prior

        self.spec, self.kind = spec, kind
        self.prior = get_prior(spec.prior)
        self.correspond = correspond_on_replica(spec)
        self.lock = threading.Lock()  # one accelerator: forwards of concurrent calls never interleave
        self.busy_s = 0.0

    def _predict(self, clips: list) -> list:
        """One prior pass over the frames of `clips` (same resolution) -> one PriorOutput per clip."""
        from service.runtime.kinds import PriorOutput

        t0 = time.perf_counter()
        if self.prior.name == "provided" or len(clips) == 1:
            outs = [self.prior.predict(c.frames, c.depth, c.K_pixels, key=c.key) for c in clips]
        else:
            depth, K = self.prior.predict(np.concatenate([c.frames for c in clips]), key="+".join(c.key for c in clips))
            bounds = np.cumsum([0] + [c.num_frames for c in clips])
            outs = [(depth[a:b], K[a:b]) for a, b in itertools.pairwise(bounds)]
        dt = (time.perf_counter() - t0) / max(1, len(clips))
        return [PriorOutput(d, k, self.prior.name, prior_s=dt) for d, k in outs]

    def process(self, clips: list) -> list:
        failed: dict[int, object] = {}
        if self.correspond:
            for i, c in enumerate(clips):
                out = self.kind.correspond(self.spec, c)
                if isinstance(out, stages.ClipFailure):
                    failed[i] = out
        ok = [c for i, c in enumerate(clips) if i not in failed]
        t0 = time.perf_counter()
        with self.lock:
            try:
                results = self._predict(ok) if ok else []
            except Exception:
                results = []
                for c in ok:
                    try:
                        results.extend(self._predict([c]))
                    except Exception as exc:
                        results.append(stages.clip_failure(c.shard_id, c.key,
                                                           f"prior: {stages.describe_exception(exc)['error']}",
                                                           c.metadata))
            self.busy_s += time.perf_counter() - t0
        it = iter(results)
        out = []
        for i, c in enumerate(clips):
            r = failed[i] if i in failed else next(it)
            if self.correspond and not isinstance(r, stages.ClipFailure):
                r.flows, c.flows = c.flows, None  # shipped with the prior's answer, not back in the clip
            out.append(r)
        return out


@ray.remote(max_restarts=-1, max_task_retries=0, max_concurrency=2)
class ModelReplica:
    """A long-lived inference actor of any job kind: builds its kind's worker once
    (`service.runtime.kinds.get_kind(spec).build_worker(spec)`: the network's predictor, or the
    pseudo-label prior), then serves `infer(*prepared_clips)` calls.

    Returns one output per clip: the kind's output (`CompactWindows`, `PriorOutput`), or a `ClipFailure`
    for a clip that failed alone (a failed batched call is retried clip by clip). Two calls run at once
    (threads). `max_task_retries=0`: a call to a replica that died fails at once (its clips are retried
    elsewhere by the scheduler) instead of waiting for a restart that may never come."""

    def __init__(self, spec, index: int):
        from service.runtime.kinds import get_kind

        self.spec = spec
        self.index = index
        self.kind = get_kind(spec)
        self.worker = self.kind.build_worker(spec)
        self.started = time.perf_counter()
        self.busy_s = 0.0
        self.clips = 0

    def pid(self) -> int:
        return os.getpid()

    def where(self) -> dict:
        return {"pid": os.getpid(), "node_id": ray.get_runtime_context().get_node_id()}

    def infer(self, *clips):
        t0 = time.perf_counter()
        out = self.worker.process(list(clips))
        dt = time.perf_counter() - t0
        self.busy_s = self.worker.busy_s
        self.clips += len(clips)
        try:
            record_latency("infer", dt)
            metric("gauge", "egomono4d_replica_busy_fraction", "fraction of time a replica spends in forward",
                   ("replica",)).set(self.busy_s / max(1e-9, time.perf_counter() - self.started),
                                     tags={"replica": str(self.index)})
        except Exception:
            pass
        return out[0] if len(out) == 1 else tuple(out)

    def stats(self) -> dict:
        return {"busy_s": self.busy_s, "alive_s": time.perf_counter() - self.started, "clips": self.clips}
