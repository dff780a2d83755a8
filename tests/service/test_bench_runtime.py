"""The runtime pieces the pipeline benchmark relies on: replica forwards in call order (`_ForwardOrder`),
forward counting, and `WarmPool` (replicas and committers reused across jobs)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from service.reconstruct.worker import _forward_calls, _ForwardOrder, _TurnPredictor
from service.runtime import WarmPool, replica_key


class _Recorder:
    name, checkpoint_hash = "rec", "none"

    def __init__(self):
        self.calls: list[str] = []

    def forward_window(self, tag):
        self.calls.append(tag)
        return tag


def _wait_until(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.005)


def test_forward_order_serves_calls_in_arrival_order():
    inner, order = _Recorder(), _ForwardOrder()
    first, second = order.open(2), order.open(2)
    late = _TurnPredictor(inner, order, second)
    done = threading.Event()

    def run_second():
        late.forward_window("b1")
        late.forward_window("b2")
        done.set()

    thread = threading.Thread(target=run_second)
    thread.start()
    time.sleep(0.05)  # the second call is ready first, but must wait for the first call's forwards
    assert inner.calls == []
    early = _TurnPredictor(inner, order, first)
    early.forward_window("a1")
    early.forward_window("a2")
    thread.join(10)
    assert done.is_set() and inner.calls == ["a1", "a2", "b1", "b2"]


def test_forward_order_close_releases_a_call_that_forwarded_less():
    inner, order = _Recorder(), _ForwardOrder()
    first, second = order.open(5), order.open(1)
    thread = threading.Thread(target=lambda: _TurnPredictor(inner, order, second).forward_window("b"))
    thread.start()
    _TurnPredictor(inner, order, first).forward_window("a")
    order.close(first)  # the first call returned (or failed) after one forward: the next may go
    thread.join(10)
    assert not thread.is_alive() and inner.calls == ["a", "b"]


def test_forward_calls_counts_like_infer_clips():
    clip = SimpleNamespace(windows=[(3 * k, 3 * k + 4) for k in range(13)])
    short = SimpleNamespace(windows=[(0, 2)])
    assert _forward_calls([clip], 4) == 4
    assert _forward_calls([clip, clip], 4) == 7  # windows of several clips share forwards
    assert _forward_calls([clip, short], 4) == 5  # other window lengths go in their own forwards


@pytest.mark.ray
def test_warm_pool_reuses_replicas_and_committers_across_jobs(ray_cluster, tmp_path):
    import ray

    from service.bench.pipeline import _spec, make_shards
    from service.runtime import run_job

    shards = make_shards(tmp_path / "shards", 2, 2, 8, 32, 48)
    pool = WarmPool()
    try:
        spec_a = _spec(shards, str(tmp_path / "out-a"), 0.001, 1, 32, 48, flow=False)
        pool.warm(spec_a)
        assert len(pool) == 1 + spec_a.resources.max_shards_in_flight + 1
        pids = {ray.get(a.pid.remote()) for a in pool._idle[replica_key(spec_a)]}
        first = run_job(spec_a, warm_pool=pool)
        assert first.frames == 2 * 2 * 8 and first.shards_committed == 2
        assert {ray.get(a.pid.remote()) for a in pool._idle[replica_key(spec_a)]} == pids  # handed back
        committers = len(pool.committers)
        assert committers >= 1
        spec_b = _spec(shards, str(tmp_path / "out-b"), 0.001, 1, 32, 48, flow=False)
        assert replica_key(spec_b) == replica_key(spec_a)  # only inputs/output differ
        second = run_job(spec_b, warm_pool=pool)
        assert second.frames == first.frames and second.shards_committed == 2
        assert {ray.get(a.pid.remote()) for a in pool._idle[replica_key(spec_b)]} == pids
        other = _spec(shards, str(tmp_path / "out-c"), 0.002, 1, 32, 48, flow=False)
        assert replica_key(other) != replica_key(spec_a) and pool.take(other) is None  # another model: not shared
    finally:
        pool.shutdown()
    assert len(pool) == 0
