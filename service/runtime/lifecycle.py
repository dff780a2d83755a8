"""The shard lifecycle both schedulers share — the job loop's `Scheduler` (service.runtime.scheduler) and the
top driver's `Dispatcher` (service.runtime.feeder_dispatch) — with no Ray in it:

    PENDING -> LISTING -> ... (each level's own states) ... -> COMMITTED
       ^          \\-> BACKOFF (attempt + 1, exponential backoff with jitter) -> PENDING
       |           \\-> QUARANTINED (a permanent failure, or `max_attempts` attempts)
       \\_ a shard waits in `ShardQueue.pending` (first come, first listed; woken retries go first)

The job loop adds FEEDING -> DRAINING -> COMMITTING after LISTING; the top driver adds READY -> ASSIGNED
(a feeder holds it) and takes a feeder's record as COMMITTED or QUARANTINED. Clip keys are unique across
the job at both levels (`claim_keys`).
"""

from __future__ import annotations

import collections
import enum
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field


class ShardState(enum.Enum):
    PENDING = "pending"
    LISTING = "listing"
    BACKOFF = "backoff"
    QUARANTINED = "quarantined"
    COMMITTED = "committed"
    # the job loop (Scheduler)
    FEEDING = "feeding"
    DRAINING = "draining"
    COMMITTING = "committing"
    # the top driver (Dispatcher)
    READY = "ready"
    ASSIGNED = "assigned"


@dataclass(eq=False)
class ShardBase:
    """What every level knows of a shard: its id and URL, where it is in its lifecycle, its attempt
    (1 = first), when a retry may start, its last error, and the executor's opaque handles (`data`)."""

    id: str
    url: str
    state: ShardState = ShardState.PENDING
    attempt: int = 1
    not_before: float = 0.0
    error: str | None = None
    data: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class ListShard:
    shard: ShardBase


@dataclass(frozen=True, slots=True)
class Quarantine:
    shard: ShardBase
    error: str


def backoff_delay(attempt: int, base_s: float, max_s: float, jitter: float, rng: random.Random) -> float:
    """Delay before retry number `attempt` (1 = first retry): min(max_s, base_s * 2**(attempt-1)),
    of which the share `jitter` is drawn uniformly (equal jitter), so clients that failed together
    do not retry together."""
    d = min(max_s, base_s * (2.0 ** max(0, attempt - 1)))
    return d * (1.0 - jitter) + d * jitter * rng.random()


def claim_keys(owners: dict[str, str], duplicates: list[dict], shard_id: str, keys: Iterable[str]) -> list[str]:
    """Job-wide clip-key uniqueness: the keys of `keys` (listing order) that `shard_id` owns. A key that
    another shard listed or committed first (`owners`: key -> shard id, updated here) is appended to
    `duplicates` as {"clip_key", "shards": [owner, shard_id], "skipped_in"} and left out."""
    own = []
    for key in keys:
        owner = owners.get(key)
        if owner is not None and owner != shard_id:
            duplicates.append({"clip_key": key, "shards": [owner, shard_id], "skipped_in": shard_id})
            continue
        owners[key] = shard_id
        own.append(key)
    return own


class ShardQueue:
    """The shards waiting to be listed, and the retry rule. `cfg`: `max_attempts`, `backoff_s`,
    `backoff_max_s`, `jitter` (a `SchedulerConfig` or `DispatchConfig`); `counters` gets `shard_retries`
    and `shards_quarantined`."""

    def __init__(self, cfg, rng: random.Random, clock: Callable[[], float], counters: collections.Counter):
        self.cfg, self.rng, self.clock, self.counters = cfg, rng, clock, counters
        self.pending: collections.deque[ShardBase] = collections.deque()
        self.backoff: list[ShardBase] = []

    def __bool__(self) -> bool:
        return bool(self.pending or self.backoff)

    def add(self, shard: ShardBase) -> None:
        self.pending.append(shard)

    def next(self) -> ListShard:
        """The next pending shard goes LISTING: its list action."""
        s = self.pending.popleft()
        s.state = ShardState.LISTING
        return ListShard(s)

    def failed(self, shard: ShardBase, error: str, *, permanent: bool = False) -> Quarantine | None:
        """The shard's attempt failed: BACKOFF (attempt + 1) and None, or QUARANTINED (`permanent`, or
        `max_attempts` reached) and its quarantine action."""
        shard.error = error
        if permanent or shard.attempt >= self.cfg.max_attempts:
            return self.quarantine(shard, error)
        shard.state = ShardState.BACKOFF
        shard.not_before = self.clock() + backoff_delay(shard.attempt, self.cfg.backoff_s, self.cfg.backoff_max_s,
                                                         self.cfg.jitter, self.rng)
        shard.attempt += 1
        self.counters["shard_retries"] += 1
        self.backoff.append(shard)
        return None

    def quarantine(self, shard: ShardBase, error: str) -> Quarantine:
        shard.state = ShardState.QUARANTINED
        shard.error = error
        self.counters["shards_quarantined"] += 1
        return Quarantine(shard, error)

    def wake(self, now: float) -> None:
        """Shards whose backoff is over are PENDING again, ahead of the others."""
        if not self.backoff:
            return
        still = []
        for s in self.backoff:
            if s.not_before <= now:
                s.state = ShardState.PENDING
                self.pending.appendleft(s)
            else:
                still.append(s)
        self.backoff = still


class ShardMachine:
    """What both decision machines (`Scheduler`, `Dispatcher`) hold: their config, a clock (injectable: the
    tests' fake clock), a seeded rng (backoff jitter), counters, the `ShardQueue`, the job-wide clip-key
    owners (`keys`: key -> shard id, committed earlier or listed first) and reported `duplicates`, the time
    of the last progress, and the actions events produced for the next `step()` (`_outbox`)."""

    def __init__(self, config, *, clock: Callable[[], float] | None = None, seed: int = 0,
                 known_keys: dict[str, str] | None = None):
        self.cfg = config
        self.clock = clock or time.monotonic
        self.rng = random.Random(seed)
        self.counters = collections.Counter()
        self.queue = ShardQueue(config, self.rng, self.clock, self.counters)  # PENDING / BACKOFF shards
        self.keys: dict[str, str] = dict(known_keys or {})
        self.duplicates: list[dict] = []
        self._outbox: list = []  # actions produced by events, returned by the next step()
        self.last_progress = self.clock()
