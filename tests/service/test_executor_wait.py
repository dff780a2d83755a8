"""`service.runtime.executor.wait_ready`: the one wait + batched get of every driver loop. `first=True` (the top
driver of hierarchical dispatch, whose feeders' `run` calls stay pending for the whole job) ends at the first
answer instead of lasting the whole timeout — before, the top loop turned 20 times a second at rest."""

from __future__ import annotations

import collections
import time

import pytest

pytestmark = pytest.mark.ray


def test_first_ends_at_the_first_answer_and_sweeps_the_rest(ray_cluster):
    import ray

    from service.runtime.executor import wait_ready

    @ray.remote(num_cpus=0)
    def answer(value, after_s=0.0):
        time.sleep(after_s)
        return value

    slow = answer.remote("slow", 120.0)  # like a feeder's `run`: pending all along
    fast, also = answer.remote("fast"), answer.remote("also")
    ray.get([fast, also])
    calls = collections.Counter()
    t0 = time.monotonic()
    got = wait_ready({slow: "run", fast: "exchange", also: "list"}, 60.0, calls, first=True)
    assert time.monotonic() - t0 < 30  # not the 60 s timeout: it woke on an answer
    assert sorted(v for _, v, e in got if e is None) == ["also", "fast"]  # both ready ones, one get
    assert calls == {"wait": 2, "get": 1}

    calls.clear()
    assert wait_ready({slow: "run"}, 0.2, calls, first=True) == []  # nothing answers: [] after the timeout
    assert calls == {"wait": 1}

    calls.clear()
    got = wait_ready({slow: "run", fast: "exchange"}, 0.2, calls)  # the batching loops: as before
    assert [v for _, v, _ in got] == ["fast"] and calls == {"wait": 1, "get": 1}
    ray.cancel(slow, force=True)
