"""The reconstruct kind's replica work (`ReconstructWorker`, built once per `ModelReplica`): the predictor,
and the clip's correspondence when it runs on the replica's GPU; calls forward in arrival order."""

from __future__ import annotations

import collections
import threading

from egomono4d.io import ClipFailure
from egomono4d.reconstruction import predict_windows  # noqa: F401  (imports paid at replica start-up, not in a job)
from service.reconstruct import stages
from service.reconstruct.predictors import SerializedPredictor, get_predictor
from service.reconstruct.records import ClipWindows
from service.runtime.kinds import correspond_on_replica


class _ForwardOrder:
    """Replica calls forward in arrival order: call k's forwards wait until every earlier call has made
    all its forwards (or returned). One call's host-side work (window tensors before, output copies
    after) then overlaps the other call's forwards, instead of two calls sharing the accelerator in
    lockstep and preparing at the same moments (when the accelerator would idle)."""

    def __init__(self):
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


class ReconstructWorker:
    """The reconstruct kind's replica work: the predictor (weights loaded once) and, with correspondence on the
    replica (`correspond_on_replica`), flows and tracks computed here and shipped with the windows. Two calls
    run at once (threads) so one call's host-side work overlaps the other's forwards; forwards are serialized
    (one accelerator) in call order (`_ForwardOrder`)."""

    def __init__(self, spec):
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
                if isinstance(out, ClipFailure):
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
            if self.correspond and isinstance(r, ClipWindows):
                r.flows, r.tracks2d = c.flows, c.tracks2d
            out.append(r)
        return out
