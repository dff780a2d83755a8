"""The top driver's decisions under hierarchical dispatch, with no Ray in it.

With more replicas than `resources.replicas_per_feeder`, one driver loop cannot feed them all (each
clip costs the loop a few Ray calls; `egomono4d bench control-plane`). The job then runs F feeders
(`service.runtime.feeder.Feeder`, actors), each running the ordinary scheduler loop
(`service.runtime.scheduler`) with its own replicas and committers over the shards it is handed.
The top driver only lists shards, hands them out and collects one record per finished shard. This
module decides what the top driver does next; `service.runtime.driver` executes it:

shard:  PENDING -> LISTING -> READY -> ASSIGNED -> COMMITTED | QUARANTINED (by its feeder)   (`service.runtime.lifecycle`)
                      \\-> BACKOFF -> PENDING       \\-> READY (its feeder was lost; attempt + 1)
                      \\-> QUARANTINED (unreadable shard / attempts exhausted)

* Clip keys are unique across the whole job: shards are listed HERE (not in the feeders), every key
  is checked against the keys of every shard listed before (any feeder) and of earlier commits; a
  duplicate is reported with both shards (`duplicates`) and handed to no feeder.
* Bounded work: at most `listing` list calls at once; shards are listed only as far ahead as the
  feeders' backlogs need (a 100k-shard job never holds 100k listings); each feeder holds at most
  `backlog` assigned, unfinished shards (enough to keep its own `max_shards_in_flight` busy).
* A lost feeder (its actor died: node loss, OOM, kill): the driver checks which of its assigned
  shards did commit before it died (manifests; those are COMMITTED, never redone) and reports the rest
  here; they go back to READY with attempt + 1 (listing kept) and are handed to a live feeder.
  A shard that has lost `max_attempts` feeders is quarantined (a shard that kills its feeder is
  not retried forever).
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from service.runtime.lifecycle import ListShard, Quarantine, ShardBase, ShardMachine, ShardState, claim_keys


@dataclass(frozen=True)
class DispatchConfig:
    """backlog: assigned, unfinished shards per feeder; listing: list calls in flight; max_attempts:
    listing attempts, and feeders a shard may lose, before it is quarantined; backoff as in
    `SchedulerConfig`."""

    backlog: int = 4
    listing: int = 4
    max_attempts: int = 3
    backoff_s: float = 1.0
    backoff_max_s: float = 60.0
    jitter: float = 0.5


@dataclass(eq=False)
class TopShard(ShardBase):
    """A shard at the top driver (`ShardBase` + its own keys, its feeder, the feeder's record once
    COMMITTED or QUARANTINED); `data` holds the listing refs."""

    keys: list[str] | None = None  # this shard's own keys (duplicates removed)
    feeder: object = None
    record: dict | None = None


@dataclass(frozen=True, slots=True)
class Assign:
    feeder: object
    shards: tuple[TopShard, ...]


TopAction = ListShard | Assign | Quarantine


@dataclass
class _Feeder:
    handle: object
    assigned: list[TopShard] = field(default_factory=list)
    alive: bool = True
    given: int = 0  # shards ever handed to it (ties go to the feeder that got fewer: round robin)


class Dispatcher(ShardMachine):
    """Decides the top driver's next actions. Feed events, call `step(now)`, execute its actions."""

    def __init__(self, config: DispatchConfig, *, clock: Callable[[], float] | None = None, seed: int = 0,
                 known_keys: dict[str, str] | None = None):
        super().__init__(config, clock=clock, seed=seed, known_keys=known_keys)
        self.shards: dict[str, TopShard] = {}
        self.ready: collections.deque[TopShard] = collections.deque()
        self.listing = 0
        self.feeders: dict[object, _Feeder] = {}

    # -- inputs
    def add_shard(self, shard_id: str, url: str) -> TopShard:
        s = TopShard(shard_id, url)
        self.shards[shard_id] = s
        self.queue.add(s)
        return s

    def add_feeder(self, handle: object) -> None:
        self.feeders[handle] = _Feeder(handle)

    @property
    def live_feeders(self) -> list[object]:
        return [f.handle for f in self.feeders.values() if f.alive]

    def assigned_to(self, handle: object) -> list[TopShard]:
        f = self.feeders.get(handle)
        return list(f.assigned) if f is not None else []

    @property
    def done(self) -> bool:
        return not self._outbox and all(s.state in (ShardState.COMMITTED, ShardState.QUARANTINED) for s in self.shards.values())

    def unfinished(self) -> int:
        return sum(1 for s in self.shards.values() if s.state not in (ShardState.COMMITTED, ShardState.QUARANTINED))

    # -- events
    def listed(self, shard: TopShard, keys: Iterable[str]) -> list[str]:
        """The shard's clip keys in listing order; returns the shard's own keys (duplicates of a key
        another shard listed or committed first are reported in `duplicates`, not handed out)."""
        if shard.state != ShardState.LISTING:
            return shard.keys or []
        self.listing -= 1
        self.last_progress = self.clock()
        own = claim_keys(self.keys, self.duplicates, shard.id, keys)
        shard.keys = own
        shard.state = ShardState.READY
        self.ready.append(shard)
        return own

    def list_failed(self, shard: TopShard, error: str, *, permanent: bool = False) -> None:
        if shard.state != ShardState.LISTING:
            return
        self.listing -= 1
        self.last_progress = self.clock()
        quarantine = self.queue.failed(shard, error, permanent=permanent)
        if quarantine is not None:
            self._outbox.append(quarantine)

    def finished(self, shard_id: str, record: dict) -> TopShard | None:
        """A feeder reports a shard committed or quarantined (its record). Unknown / repeated reports
        (a record of a shard already reassigned and finished elsewhere) are ignored: returns None."""
        s = self.shards.get(shard_id)
        if s is None or s.state != ShardState.ASSIGNED:
            return None
        self.last_progress = self.clock()
        f = self.feeders.get(s.feeder)
        if f is not None and s in f.assigned:
            f.assigned.remove(s)
        s.record = record
        s.state = ShardState.QUARANTINED if record.get("status") == "quarantined" else ShardState.COMMITTED
        self.counters["shards_" + ("quarantined" if s.state == ShardState.QUARANTINED else "committed")] += 1
        return s

    def feeder_lost(self, handle: object, committed: dict[str, dict] | None = None, reason: str = "") -> list[TopShard]:
        """The feeder died. `committed`: {shard_id: record} of its shards whose manifests show they
        committed before it died (COMMITTED now). The rest go back to READY (attempt + 1), or are
        quarantined after `max_attempts` lost feeders. Returns the shards handed back."""
        f = self.feeders.get(handle)
        if f is None or not f.alive:
            return []
        f.alive = False
        self.last_progress = self.clock()
        self.counters["feeders_lost"] += 1
        back = []
        for s in list(f.assigned):
            if committed and s.id in committed:
                self.finished(s.id, committed[s.id])
                continue
            f.assigned.remove(s)
            s.feeder = None
            if s.attempt >= self.cfg.max_attempts:
                self._quarantine(s, f"lost {s.attempt} feeder(s) while processing it"
                                    + (f" (last: {reason})" if reason else ""))
                continue
            s.attempt += 1
            s.state = ShardState.READY
            self.counters["shards_reassigned"] += 1
            back.append(s)
        self.ready.extendleft(reversed(back))
        return back

    def _quarantine(self, shard: TopShard, error: str) -> None:
        self._outbox.append(self.queue.quarantine(shard, error))

    # -- decisions
    def step(self, now: float | None = None) -> list[TopAction]:
        now = self.clock() if now is None else now
        out = self._outbox
        self._outbox = []
        self.queue.wake(now)
        live = [f for f in self.feeders.values() if f.alive]
        # list ahead: enough READY shards to fill every live feeder's backlog once more
        want = sum(max(0, self.cfg.backlog - len(f.assigned)) for f in live) + self.cfg.backlog
        while self.queue.pending and self.listing < self.cfg.listing and len(self.ready) + self.listing < want:
            self.listing += 1
            out.append(self.queue.next())
        # hand out one shard at a time to the feeder with the fewest assigned (then fewest ever given)
        batches: dict[object, list[TopShard]] = {}
        while self.ready and live:
            f = min(live, key=lambda f: (len(f.assigned), f.given))
            if len(f.assigned) >= self.cfg.backlog:
                break
            s = self.ready.popleft()
            s.state = ShardState.ASSIGNED
            s.feeder = f.handle
            f.assigned.append(s)
            f.given += 1
            batches.setdefault(f.handle, []).append(s)
        out.extend(Assign(h, tuple(b)) for h, b in batches.items())
        return out


def feeder_count(replicas: int, replicas_per_feeder: int) -> int:
    """1 (one driver loop) up to `replicas_per_feeder` replicas, else ceil(replicas / replicas_per_feeder)."""
    replicas = max(1, int(replicas))
    return 1 if replicas <= replicas_per_feeder else -(-replicas // replicas_per_feeder)


def split_replicas(replicas: int, feeders: int) -> list[int]:
    """Replicas per feeder, as even as possible (the first ones get the remainder)."""
    base, extra = divmod(max(1, int(replicas)), max(1, feeders))
    return [base + (1 if i < extra else 0) for i in range(feeders)]
