"""The scheduler's decisions without Ray: a simulated executor drives `service.runtime.scheduler`."""

from __future__ import annotations

import random

import pytest

from service.runtime import scheduler as sch


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def make(shards: dict[str, list[str]], **cfg):
    clock = Clock()
    cfg = {"backoff_s": 1.0, "backoff_max_s": 8.0, "jitter": 0.0, **cfg}
    s = sch.Scheduler(sch.SchedulerConfig(**cfg), clock=clock)
    handles = {sid: s.add_shard(sid, f"/in/{sid}.tar") for sid in shards}
    s.add_replica("r0", ready=True)
    return s, clock, handles


def run(s: sch.Scheduler, clock: Clock, listing: dict[str, list[str]], *, fail=None, max_steps=10_000):
    """Execute actions at once; `fail(action) -> None | ("clip_error"|"invalid"|"shard", reason)`.
    Returns the log of executed actions."""
    log = []
    for _ in range(max_steps):
        if s.done:
            return log
        actions = s.step()
        if not actions:
            clock.t += 0.5  # nothing to do now: time passes (backoffs expire)
        for a in actions:
            log.append(a)
            outcome = fail(a) if fail else None
            if isinstance(a, sch.ListShard):
                if outcome:
                    s.shard_failed(a.shard, outcome[1], permanent=outcome[0] == "permanent")
                else:
                    s.listed(a.shard, listing[a.shard.id])
            elif isinstance(a, sch.Prepare):
                if outcome and outcome[0] == "invalid":
                    s.clip_invalid(a.clip, outcome[1])
                elif outcome and outcome[0] == "clip_error":
                    s.clip_error(a.clip, outcome[1])
                else:
                    s.prepared(a.clip, windows=2)
            elif isinstance(a, sch.Infer):
                s.call_done(a.replica)
                for c in a.clips:
                    o = fail(("infer", c)) if fail else None
                    if o:
                        s.clip_error(c, o[1])
                    else:
                        s.acked(c, ok=True)
            elif isinstance(a, (sch.AddFailure, sch.Readd)):
                s.acked(a.clip, ok=isinstance(a, sch.Readd))
            elif isinstance(a, sch.Commit):
                if outcome:
                    s.shard_failed(a.shard, outcome[1])
                else:
                    s.committed(a.shard)
    raise AssertionError("scheduler did not finish")


def test_every_clip_once_and_bounded_work():
    listing = {f"s{i}": [f"s{i}-c{j}" for j in range(7)] for i in range(5)}
    s, clock, _ = make(listing, max_shards_in_flight=2, max_clips_in_flight=3, batch_windows=4)
    peak = 0
    orig = s.step

    def step(now=None):
        nonlocal peak
        out = orig(now)
        peak = max(peak, s.clips_in_flight)
        assert sum(1 for x in s.open if x.state in (sch.ShardState.LISTING, sch.ShardState.FEEDING)) <= 2
        return out

    s.step = step
    log = run(s, clock, listing)
    prepared = [a.clip.key for a in log if isinstance(a, sch.Prepare)]
    assert sorted(prepared) == sorted(k for keys in listing.values() for k in keys)  # each clip exactly once
    assert peak <= 3
    assert [a.shard.id for a in log if isinstance(a, sch.Commit)] == sorted(listing)  # in order, once each
    calls = [a for a in log if isinstance(a, sch.Infer)]
    assert all(sum(c.windows for c in a.clips) <= 4 + 1 for a in calls)  # ~batch_windows windows per call
    assert max(len(a.clips) for a in calls) == 2  # 2 windows per clip: two clips share a call


def test_backoff_is_exponential_with_jitter_bounds():
    rng = random.Random(1)
    delays = [sch.backoff_delay(n, 1.0, 60.0, 0.5, rng) for n in range(1, 9)]
    for n, d in enumerate(delays, start=1):
        full = min(60.0, 2.0 ** (n - 1))
        assert full / 2 <= d <= full
    assert sch.backoff_delay(3, 1.0, 60.0, 0.0, rng) == 4.0
    assert len({round(sch.backoff_delay(2, 1.0, 60.0, 1.0, rng), 6) for _ in range(20)}) > 10  # jittered


def test_transient_clip_error_retries_the_clip_alone_after_a_backoff():
    """Old behaviour: any error failed the shard attempt (every clip recomputed) and retried at once."""
    listing = {"s0": ["a", "b", "c"]}
    s, clock, _ = make(listing, clip_attempts=3)
    times = []
    flaky = {"b": 2}  # b's inference fails twice (a lost replica), then succeeds

    def fail(a):
        if isinstance(a, tuple) and a[0] == "infer":
            c = a[1]
            times.append((c.key, clock.t))
            if flaky.get(c.key, 0) > 0:
                flaky[c.key] -= 1
                return ("clip_error", "ActorDiedError: replica lost")
        return None

    log = run(s, clock, listing, fail=fail)
    assert [a.clip.key for a in log if isinstance(a, sch.Prepare)] == ["a", "b", "c"]  # nothing re-decoded
    b_times = [t for k, t in times if k == "b"]
    assert len(b_times) == 3 and b_times[1] - b_times[0] >= 1.0 and b_times[2] - b_times[1] >= 2.0  # 1 s, 2 s
    assert [k for k, _ in times].count("a") == 1 and [k for k, _ in times].count("c") == 1
    assert s.counters["shard_retries"] == 0 and s.counters["clip_retries"] == 2
    assert [a.shard.id for a in log if isinstance(a, sch.Commit)] == ["s0"]


def test_clip_fails_alone_after_its_attempts():
    listing = {"s0": ["a", "b"]}
    s, clock, _ = make(listing, clip_attempts=2)
    log = run(s, clock, listing, fail=lambda a: ("clip_error", "boom") if isinstance(a, sch.Prepare)
              and a.clip.key == "b" else None)
    (failure,) = [a for a in log if isinstance(a, sch.AddFailure)]
    assert failure.clip.key == "b" and "boom" in failure.reason and "after 2 attempts" in failure.reason
    assert s.counters["clips_ok"] == 1 and s.counters["clips_failed"] == 1
    assert any(isinstance(a, sch.Commit) for a in log)


def test_invalid_clip_is_not_retried():
    listing = {"s0": ["a", "bad"]}
    s, clock, _ = make(listing)
    log = run(s, clock, listing, fail=lambda a: ("invalid", "undecodable image") if isinstance(a, sch.Prepare)
              and a.clip.key == "bad" else None)
    assert [a.clip.key for a in log if isinstance(a, sch.Prepare)] == ["a", "bad"]
    assert [a.reason for a in log if isinstance(a, sch.AddFailure)] == ["undecodable image"]


def test_shard_retry_keeps_finished_clips_and_quarantine_after_attempts():
    listing = {"s0": ["a", "b", "c"]}
    s, clock, h = make(listing, max_attempts=3)
    commits = []

    def fail(a):
        if isinstance(a, sch.Commit):
            commits.append(clock.t)
            return ("shard", "committer lost") if len(commits) == 1 else None
        return None

    log = run(s, clock, listing, fail=fail)
    assert [a.clip.key for a in log if isinstance(a, sch.Prepare)] == ["a", "b", "c"]  # no clip recomputed
    assert sorted(a.clip.key for a in log if isinstance(a, sch.Readd)) == ["a", "b", "c"]  # re-added instead
    assert h["s0"].state == sch.ShardState.COMMITTED and h["s0"].attempt == 2
    assert commits[1] - commits[0] >= 1.0  # backed off
    assert [type(a) for a in log].count(sch.DropAttempt) == 1

    s2, clock2, h2 = make(listing, max_attempts=2)
    log2 = run(s2, clock2, listing, fail=lambda a: ("shard", "throttled") if isinstance(a, sch.ListShard) else None)
    (q,) = [a for a in log2 if isinstance(a, sch.Quarantine)]
    assert q.error == "throttled" and h2["s0"].attempt == 2 and h2["s0"].state == sch.ShardState.QUARANTINED


def test_acks_of_a_dropped_attempt_are_ignored():
    """A committer's acks still in flight when its shard attempt fails belong to that attempt: arriving while
    the next attempt has the same clips in flight, they must not mark them done (the new committer never got
    those rows, so committing then would lose them) nor count a retry."""
    listing = {"s0": ["a", "b"]}
    s, clock, h = make(listing)
    shard, held = h["s0"], []  # (clip, attempt) of the acks in flight

    def execute(actions):
        for a in actions:
            if isinstance(a, sch.ListShard):
                s.listed(a.shard, listing[a.shard.id])
            elif isinstance(a, sch.Prepare):
                s.prepared(a.clip, windows=1)
            elif isinstance(a, sch.Infer):
                s.call_done(a.replica)
                held.extend((c, c.shard.attempt) for c in a.clips)
            elif isinstance(a, sch.Commit):
                s.committed(a.shard)

    for _ in range(50):  # attempt 1: both clips sent to the replica, their acks not back yet
        execute(s.step())
        if len(held) == 2:
            break
    first, held[:] = list(held), []
    assert [at for _, at in first] == [1, 1]
    s.shard_failed(shard, "committer died")
    assert any(isinstance(a, sch.DropAttempt) for a in s.step())
    for _ in range(200):  # attempt 2, after the backoff: the same clips in flight again
        clock.t += 0.5
        execute(s.step())
        if len(held) == 2:
            break
    assert shard.attempt == 2 and [at for _, at in held] == [2, 2]

    for clip, attempt in first:  # the first attempt's answers arrive late
        s.acked(clip, ok=True, attempt=attempt)
        s.clip_error(clip, "lost object", attempt=attempt)
    assert all(c.state == sch.ClipState.INFERRING for c, _ in held) and s.counters["clip_retries"] == 0
    assert not any(isinstance(a, sch.Commit) for a in s.step())
    for clip, attempt in held:  # the current attempt's acks: now the shard commits
        s.acked(clip, ok=True, attempt=attempt)
    assert [a.shard for a in s.step() if isinstance(a, sch.Commit)] == [shard]


def test_permanent_shard_error_quarantines_at_once_and_others_go_on():
    listing = {"bad": [], "good": ["x"]}
    s, clock, h = make(listing, max_attempts=5)
    log = run(s, clock, listing,
              fail=lambda a: ("permanent", "not a tar") if isinstance(a, sch.ListShard) and a.shard.id == "bad" else None)
    assert h["bad"].state == sch.ShardState.QUARANTINED and h["bad"].attempt == 1
    assert h["good"].state == sch.ShardState.COMMITTED
    assert sum(isinstance(a, sch.ListShard) and a.shard.id == "bad" for a in log) == 1


def test_duplicate_keys_across_shards_are_reported_not_run():
    listing = {"s0": ["a", "b"], "s1": ["b", "c"]}
    s, clock, _ = make(listing, max_shards_in_flight=1)
    log = run(s, clock, listing)
    assert sorted(a.clip.key for a in log if isinstance(a, sch.Prepare)) == ["a", "b", "c"]
    assert s.duplicates == [{"clip_key": "b", "shards": ["s0", "s1"], "skipped_in": "s1"}]
    # a key committed by an earlier run counts too
    s2 = sch.Scheduler(sch.SchedulerConfig(), known_keys={"c": "old-shard"})
    s2.add_shard("s1", "/in/s1.tar")
    s2.add_replica("r", ready=True)
    log2 = run(s2, Clock(), {"s1": ["b", "c"]})
    assert [a.clip.key for a in log2 if isinstance(a, sch.Prepare)] == ["b"]
    assert s2.duplicates[0]["shards"] == ["old-shard", "s1"]


def test_only_ready_replicas_get_calls_and_lost_ones_stop():
    listing = {"s0": ["a", "b", "c", "d"]}
    clock = Clock()
    s = sch.Scheduler(sch.SchedulerConfig(batch_windows=1, calls_per_replica=1), clock=clock)
    s.add_shard("s0", "/x")
    s.add_replica("slow")  # not ready yet (starting, or on a node that is gone)
    s.add_replica("up", ready=True)
    s.step()
    s.listed(s.open[0], listing["s0"])
    for a in s.step():
        s.prepared(a.clip, 1)
    calls = [a for a in s.step() if isinstance(a, sch.Infer)]
    assert [a.replica for a in calls] == ["up"]  # one slot, ready replica only
    s.replica_ready("slow")
    assert [a.replica for a in s.step() if isinstance(a, sch.Infer)] == ["slow"]
    s.replica_lost("slow")
    s.call_done("slow")
    s.call_done("up")
    assert [a.replica for a in s.step() if isinstance(a, sch.Infer)] == ["up"]


def test_stall_is_reported_with_what_waits():
    clock = Clock()
    s = sch.Scheduler(sch.SchedulerConfig(stall_s=30), clock=clock)
    s.add_shard("s0", "/x")  # no replica at all
    s.step()
    s.listed(s.open[0], ["a"])
    for a in s.step():
        s.prepared(a.clip, 1)
    s.step()
    clock.t += 31
    assert s.stalled()
    text = " ".join(s.describe())
    assert "s0" in text and "wait for a replica" in text


@pytest.mark.parametrize("n", [1, 8, 64])
def test_many_replicas_share_the_work(n):
    listing = {f"s{i}": [f"{i}-{j}" for j in range(32)] for i in range(4)}
    clock = Clock()
    s = sch.Scheduler(sch.SchedulerConfig(max_shards_in_flight=4, max_clips_in_flight=256, batch_windows=2),
                      clock=clock)
    for sid in listing:
        s.add_shard(sid, sid)
    for r in range(n):
        s.add_replica(r, ready=True)
    log = run(s, clock, listing)
    used = {a.replica for a in log if isinstance(a, sch.Infer)}
    assert len(used) == min(n, 64)


# ----------------------------------------------------------------------------- the top driver (feeders)

from service.runtime import feeder_dispatch as fd  # noqa: E402


def top(shards: int, feeders: int, **cfg):
    clock = Clock()
    cfg = {"backoff_s": 1.0, "backoff_max_s": 8.0, "jitter": 0.0, **cfg}
    d = fd.Dispatcher(fd.DispatchConfig(**cfg), clock=clock)
    for i in range(shards):
        d.add_shard(f"s{i}", f"/in/s{i}.tar")
    for f in range(feeders):
        d.add_feeder(f"f{f}")
    return d, clock


def hand_out(d: fd.Dispatcher, listing: dict[str, list[str]], lists: list | None = None) -> list[fd.Assign]:
    """One step with every listing answered at once; returns the Assign actions (of this and the next step)."""
    assigns = []
    for a in d.step():
        if isinstance(a, fd.ListShard):
            if lists is not None:
                lists.append(a.shard.id)
            d.listed(a.shard, listing[a.shard.id])
        elif isinstance(a, fd.Assign):
            assigns.append(a)
    assigns += [a for a in d.step() if isinstance(a, fd.Assign)]
    return assigns


def test_top_lists_ahead_only_as_far_as_the_backlogs_need_and_hands_out_round_robin():
    d, _ = top(100, 2, backlog=3, listing=4)
    listing = {f"s{i}": [f"s{i}-c{j}" for j in range(2)] for i in range(100)}
    first = d.step()
    assert [type(a) for a in first] == [fd.ListShard] * 4  # at most `listing` list calls at once
    for a in first:
        d.listed(a.shard, listing[a.shard.id])
    lists: list[str] = []
    for _ in range(5):
        hand_out(d, listing, lists)
    # each feeder holds `backlog` shards; READY + LISTING ahead never exceeds what the backlogs need
    assert [len(d.assigned_to(f)) for f in ("f0", "f1")] == [3, 3]
    assert len(d.ready) + d.listing <= 3 and 4 + len(lists) <= 6 + 3
    assert [s.id for s in d.assigned_to("f0")] == ["s0", "s2", "s4"]  # one at a time, alternating
    assert [s.id for s in d.assigned_to("f1")] == ["s1", "s3", "s5"]
    d.finished("s0", {"status": "committed", "clips_ok": 2})
    (assign,) = hand_out(d, listing)
    assert assign.feeder == "f0" and [s.id for s in assign.shards] == ["s6"]


def test_top_checks_clip_keys_job_wide_across_feeders():
    d, _ = top(3, 2, backlog=1)
    d.keys["old"] = "committed-earlier"
    listing = {"s0": ["a", "b"], "s1": ["b", "c", "old"], "s2": ["d"]}
    assigns = hand_out(d, listing)
    owners = {s.id: a.feeder for a in assigns for s in a.shards}
    assert owners["s0"] != owners["s1"]  # handled by different feeders ...
    assert d.shards["s1"].keys == ["c"]  # ... and the shared key is still not handed out twice
    assert d.duplicates == [{"clip_key": "b", "shards": ["s0", "s1"], "skipped_in": "s1"},
                            {"clip_key": "old", "shards": ["committed-earlier", "s1"], "skipped_in": "s1"}]


def test_a_lost_feeder_hands_back_only_its_uncommitted_shards():
    d, _ = top(4, 2, backlog=2, max_attempts=2)
    listing = {f"s{i}": [f"k{i}"] for i in range(4)}
    hand_out(d, listing)
    mine = [s.id for s in d.assigned_to("f0")]
    assert mine == ["s0", "s2"]
    back = d.feeder_lost("f0", committed={"s0": {"status": "committed", "clips_ok": 1}}, reason="node died")
    assert [s.id for s in back] == ["s2"] and d.shards["s0"].state == fd.ShardState.COMMITTED
    assert d.shards["s2"].attempt == 2 and d.shards["s2"].state == fd.ShardState.READY
    assert d.live_feeders == ["f1"]
    assert d.finished("s2", {"status": "committed"}) is None  # a stale report of the dead feeder: ignored
    d.add_feeder("f2")  # its replacement
    (assign,) = hand_out(d, listing)
    assert assign.feeder == "f2" and [s.id for s in assign.shards] == ["s2"]
    # losing a second feeder with it exhausts its attempts: quarantined (a shard that kills feeders)
    assert d.feeder_lost("f2") == []
    (q,) = [a for a in d.step() if isinstance(a, fd.Quarantine)]
    assert q.shard.id == "s2" and "lost 2 feeder(s)" in q.error
    for sid in ("s1", "s3"):
        d.finished(sid, {"status": "committed"})
    assert d.done and d.counters["feeders_lost"] == 2 and d.counters["shards_reassigned"] == 1


def test_top_listing_failures_back_off_then_quarantine():
    d, clock = top(2, 1, max_attempts=2, listing=2)
    s0, s1 = (a.shard for a in d.step())
    d.list_failed(s0, "throttled")
    d.list_failed(s1, "not a tar", permanent=True)
    (q,) = d.step()
    assert isinstance(q, fd.Quarantine) and q.shard is s1 and q.error == "not a tar"
    assert s0.state == fd.ShardState.BACKOFF and d.step() == []  # 1 s backoff
    clock.t = 1.0
    (again,) = d.step()
    assert isinstance(again, fd.ListShard) and again.shard is s0 and s0.attempt == 2
    d.list_failed(s0, "throttled")
    assert s0.state == fd.ShardState.QUARANTINED and d.done is False
    d.step()
    assert d.done


def test_feeder_count_and_split():
    assert fd.feeder_count(1, 64) == fd.feeder_count(64, 64) == 1  # single loop up to replicas_per_feeder
    assert fd.feeder_count(65, 64) == 2 and fd.feeder_count(1000, 64) == 16
    assert fd.split_replicas(1000, 16) == [63] * 8 + [62] * 8 and sum(fd.split_replicas(7, 3)) == 7


def test_a_shard_listing_a_clip_key_twice_is_refused_with_the_keys():
    """A tar that holds two members sets with the same key: the listing is refused (permanently, by the
    driver loop and the feeder set alike) with the shard URL and the repeated keys; unique keys pass."""
    from service.runtime.executor import listed_twice

    assert listed_twice("s3://b/a.tar", ["k1", "k2", "k3"]) is None
    assert listed_twice("s3://b/a.tar", ["k2", "k1", "k2", "k3", "k1"]) == (
        "s3://b/a.tar: clip keys listed twice in the shard: ['k1', 'k2']")
