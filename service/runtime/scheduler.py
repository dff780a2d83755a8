"""The job's scheduling decisions as an explicit state machine, with no Ray in it.

The driver (`service.runtime.driver`) turns the scheduler's `Action`s into Ray calls and feeds
what Ray reports back as events (`listed`, `prepared`, `acked`, ...). Everything that decides
*what happens next* lives here and is unit-tested without a cluster (tests/service/test_scheduler.py):

shard:  PENDING -> LISTING -> FEEDING -> DRAINING -> COMMITTING -> COMMITTED   (`service.runtime.lifecycle`)
                     \\__________\\__________\\___________\\-> BACKOFF -> PENDING (attempt + 1)
                                                          \\-> QUARANTINED (attempts exhausted / bad shard)
clip:   WAITING -> PREPARING -> QUEUED -> INFERRING -> DONE
                       \\            \\          \\-> BACKOFF -> (PREPARING | QUEUED) (attempt + 1)
                        \\-> FAILING (a failure row on its way to the committer) -> DONE

* Bounded work: at most `max_shards_in_flight` shards feed clips (4x that many open) and at most
  `max_clips_in_flight` clips are between PREPARING and DONE.
* Windows of several QUEUED clips (any shards) form one replica call of ~`batch_windows` windows;
  a replica takes at most `calls_per_replica` calls at once; only READY replicas get calls.
* Retries back off exponentially with jitter (`backoff_delay`). The clip is the unit of retry for
  transient errors (a lost replica, a crashed worker): only that clip is redone. The shard is
  retried when its own machinery fails (listing, committer, commit); clips DONE in an earlier
  attempt keep their results (`Clip.kept`) and are re-added to the new attempt (`Readd`) instead
  of being recomputed.
* Clip keys are unique across the job: a key listed by a second shard is reported with both
  shards (`duplicates`) and is not committed again.
* `stalled(now)`: work exists but nothing happened for `stall_s` (the driver then names the
  demands no node can offer).
"""

from __future__ import annotations

import collections
import enum
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from service.runtime.lifecycle import (
    ListShard,
    Quarantine,
    ShardBase,
    ShardMachine,
    ShardState,
    backoff_delay,
    claim_keys,
)


class ClipState(enum.Enum):
    WAITING = "waiting"
    PREPARING = "preparing"
    QUEUED = "queued"
    INFERRING = "inferring"
    FAILING = "failing"
    BACKOFF = "backoff"
    DONE = "done"


OPEN_SHARD = (ShardState.LISTING, ShardState.FEEDING, ShardState.DRAINING, ShardState.COMMITTING)
IN_FLIGHT_CLIP = (ClipState.PREPARING, ClipState.QUEUED, ClipState.INFERRING, ClipState.FAILING, ClipState.BACKOFF)


@dataclass(frozen=True)
class SchedulerConfig:
    """max_attempts: shard attempts before quarantine; clip_attempts: attempts of one clip's
    transient failures before the clip fails with its reason; backoff_s / backoff_max_s: the
    first retry's delay and the cap (seconds); jitter in [0, 1]: the share of the delay drawn
    at random (0.5: the delay is in [d/2, d])."""

    max_shards_in_flight: int = 2
    max_clips_in_flight: int = 8
    batch_windows: int = 4
    calls_per_replica: int = 2
    max_attempts: int = 3
    clip_attempts: int = 3
    backoff_s: float = 1.0
    backoff_max_s: float = 60.0
    jitter: float = 0.5
    stall_s: float = 30.0


@dataclass(eq=False, slots=True)
class Clip:
    shard: Shard
    key: str
    index: int
    state: ClipState = ClipState.WAITING
    attempts: int = 0
    windows: int = 0
    not_before: float = 0.0
    retry_from: ClipState = ClipState.PREPARING
    kept: bool = False  # its finished result survives a shard retry (driver holds it)
    ok: bool | None = None
    data: dict = field(default_factory=dict)  # driver's handles (object refs); opaque here


@dataclass(eq=False)
class Shard(ShardBase):
    """A shard in the job loop (`ShardBase` + its clips, the next one to feed, how many are done)."""

    clips: list[Clip] | None = None
    next_clip: int = 0
    done: int = 0

    @property
    def listed(self) -> bool:
        return self.clips is not None


# ----------------------------------------------------------------------------- actions


@dataclass(frozen=True, slots=True)
class Prepare:
    clip: Clip


@dataclass(frozen=True, slots=True)
class Infer:
    replica: object
    clips: tuple[Clip, ...]


@dataclass(frozen=True, slots=True)
class AddFailure:
    clip: Clip
    reason: str


@dataclass(frozen=True, slots=True)
class Readd:
    clip: Clip


@dataclass(frozen=True, slots=True)
class Commit:
    shard: Shard


@dataclass(frozen=True, slots=True)
class DropAttempt:
    """Forget a failed attempt's machinery (its committer); clips keep their kept results."""

    shard: Shard


Action = ListShard | Prepare | Infer | AddFailure | Readd | Commit | Quarantine | DropAttempt


@dataclass
class _Replica:
    handle: object
    ready: bool = False
    inflight: int = 0
    draining: bool = False


class Scheduler(ShardMachine):
    """Decides the next actions of a job. Feed events, call `step(now)`, execute its actions."""

    def __init__(self, config: SchedulerConfig, *, clock: Callable[[], float] | None = None, seed: int = 0,
                 known_keys: dict[str, str] | None = None):
        super().__init__(config, clock=clock, seed=seed, known_keys=known_keys)
        self.open: list[Shard] = []
        self.finished: list[Shard] = []
        self.queued: collections.deque[Clip] = collections.deque()
        self.backoff_clips: list[Clip] = []
        self.replicas: dict[object, _Replica] = {}
        self.clips_in_flight = 0
        self._outbox_direct: list = []  # actions produced while waking clips

    # -- inputs
    def add_shard(self, shard_id: str, url: str) -> Shard:
        s = Shard(shard_id, url)
        self.queue.add(s)
        return s

    def add_replica(self, handle: object, *, ready: bool = False) -> None:
        self.replicas[handle] = _Replica(handle, ready=ready)

    def replica_ready(self, handle: object) -> None:
        if handle in self.replicas:
            self.replicas[handle].ready = True
            self._progress()

    def replica_lost(self, handle: object) -> None:
        """A call to the replica failed (it died): no new calls until it reports ready again."""
        if handle in self.replicas:
            self.replicas[handle].ready = False

    def remove_replica(self, handle: object) -> None:
        self.replicas.pop(handle, None)

    def drain_replica(self, handle: object) -> None:
        if handle in self.replicas:
            self.replicas[handle].draining = True

    def drained_replicas(self) -> list[object]:
        return [r.handle for r in self.replicas.values() if r.draining and r.inflight == 0]

    @property
    def done(self) -> bool:
        return not (self.queue or self.open or self._outbox)

    def _progress(self) -> None:
        self.last_progress = self.clock()

    def stalled(self, now: float | None = None) -> bool:
        now = self.clock() if now is None else now
        return not self.done and now - self.last_progress > self.cfg.stall_s

    def describe(self) -> list[str]:
        """What the open shards wait for (for stall reports)."""
        out = []
        for s in self.open:
            states = collections.Counter(c.state.value for c in (s.clips or []) if c.state != ClipState.DONE)
            out.append(f"{s.id} ({s.state.value}, attempt {s.attempt}): {dict(states)}")
        if self.queued and not any(r.ready for r in self.replicas.values()):
            out.append(f"{len(self.queued)} clip(s) wait for a replica; none of {len(self.replicas)} is running")
        return out

    # -- events from the driver
    def listed(self, shard: Shard, keys: Iterable[str]) -> None:
        """The shard's clip keys (listing order). Keys seen in another shard are reported, not run."""
        self._progress()
        kept = {c.key: c for c in shard.clips or [] if c.kept}
        clips = []
        for key in claim_keys(self.keys, self.duplicates, shard.id, keys):
            old = kept.get(key)
            if old is not None:
                old.index = len(clips)
                old.state = ClipState.WAITING  # re-added by `_feed` (Readd), not recomputed
                clips.append(old)
            else:
                clips.append(Clip(shard, key, len(clips)))
        shard.clips = clips
        shard.next_clip = 0
        shard.done = 0
        shard.state = ShardState.FEEDING

    def shard_failed(self, shard: Shard, error: str, *, permanent: bool = False) -> None:
        """The shard's own machinery failed (listing, committer, commit): retry it with backoff or
        quarantine it (`permanent`: not a readable shard; attempts exhausted)."""
        self._progress()
        if shard.state not in OPEN_SHARD:
            return
        self._close_attempt(shard)
        quarantine = self.queue.failed(shard, error, permanent=permanent)
        if quarantine is not None:
            self.finished.append(shard)
            self._outbox.append(quarantine)

    def _close_attempt(self, shard: Shard) -> None:
        self.open.remove(shard)
        self._outbox.append(DropAttempt(shard))
        for c in shard.clips or []:
            if c.state in IN_FLIGHT_CLIP:
                self.clips_in_flight -= 1
            if c.state == ClipState.DONE and c.kept:
                continue
            c.kept = False
            c.state = ClipState.WAITING
            c.data.clear()
        self.queued = collections.deque(c for c in self.queued if c.shard is not shard)
        self.backoff_clips = [c for c in self.backoff_clips if c.shard is not shard]

    def prepared(self, clip: Clip, windows: int) -> None:
        """The clip is decoded (and its correspondence computed): queue it for a replica."""
        if clip.state != ClipState.PREPARING:
            return
        self._progress()
        clip.windows = max(1, int(windows))
        clip.state = ClipState.QUEUED
        self.queued.append(clip)

    def clip_invalid(self, clip: Clip, reason: str) -> None:
        """A deterministic clip failure (bad input): a failure row, no retry."""
        if clip.state not in (ClipState.PREPARING, ClipState.INFERRING, ClipState.BACKOFF):
            return
        self._progress()
        clip.state = ClipState.FAILING
        self._outbox.append(AddFailure(clip, reason))

    def clip_error(self, clip: Clip, error: str, *, attempt: int | None = None) -> None:
        """A transient failure of this clip's work (a lost replica or worker, a lost object):
        retry the clip after a backoff; after `clip_attempts` it fails with the reason. `attempt`: as in
        `acked` (a committer's answer from an earlier, dropped attempt is ignored)."""
        if attempt is not None and attempt != clip.shard.attempt:
            return
        if clip.state not in (ClipState.PREPARING, ClipState.INFERRING):
            return
        self._progress()
        clip.attempts += 1
        self.counters["clip_retries"] += 1
        if clip.attempts >= self.cfg.clip_attempts:
            clip.state = ClipState.FAILING
            self._outbox.append(AddFailure(clip, f"{error} (after {clip.attempts} attempts)"))
            return
        clip.retry_from = ClipState.QUEUED if clip.state == ClipState.INFERRING and clip.windows else ClipState.PREPARING
        clip.state = ClipState.BACKOFF
        clip.not_before = self.clock() + backoff_delay(clip.attempts, self.cfg.backoff_s, self.cfg.backoff_max_s,
                                                        self.cfg.jitter, self.rng)
        self.backoff_clips.append(clip)

    def acked(self, clip: Clip, ok: bool, *, keep: bool = True, attempt: int | None = None) -> None:
        """The committer holds the clip's row (ok or failed). `attempt`: the shard attempt whose committer
        answered; an ack of an earlier attempt (dropped with it: its committer is gone) is ignored."""
        if attempt is not None and attempt != clip.shard.attempt:
            return
        if clip.state not in (ClipState.INFERRING, ClipState.FAILING):
            return
        self._progress()
        clip.state = ClipState.DONE
        clip.ok = ok
        clip.kept = keep
        self.clips_in_flight -= 1
        clip.shard.done += 1
        self.counters["clips_ok" if ok else "clips_failed"] += 1

    def call_done(self, replica: object) -> None:
        """A replica call returned (or failed): its slot is free."""
        r = self.replicas.get(replica)
        if r is not None:
            r.inflight = max(0, r.inflight - 1)
        self._progress()

    def committed(self, shard: Shard) -> None:
        if shard.state != ShardState.COMMITTING:
            return
        self._progress()
        self.open.remove(shard)
        shard.state = ShardState.COMMITTED
        self.finished.append(shard)
        self.counters["shards_committed"] += 1
        for c in shard.clips or []:
            c.data.clear()

    # -- decisions
    def step(self, now: float | None = None) -> list[Action]:
        now = self.clock() if now is None else now
        out = self._outbox
        self._outbox = []
        self._wake(now)
        self._open_shards(out)
        self._feed(out)
        self._batch(out)
        self._commit(out)
        return out

    def _wake(self, now: float) -> None:
        self.queue.wake(now)
        if self.backoff_clips:
            still = []
            for c in self.backoff_clips:
                if c.not_before <= now:
                    if c.retry_from == ClipState.QUEUED:
                        c.state = ClipState.QUEUED
                        self.queued.appendleft(c)
                    else:
                        c.state = ClipState.PREPARING
                        self._outbox_direct.append(Prepare(c))
                else:
                    still.append(c)
            self.backoff_clips = still

    def _open_shards(self, out: list) -> None:
        out.extend(self._outbox_direct)
        self._outbox_direct.clear()
        limit = self.cfg.max_shards_in_flight
        while self.queue.pending:
            feeding = sum(1 for s in self.open if s.state in (ShardState.LISTING, ShardState.FEEDING))
            if feeding >= limit or len(self.open) >= 4 * limit:
                return
            action = self.queue.next()
            action.shard.error = None
            self.open.append(action.shard)
            out.append(action)

    def _feed(self, out: list) -> None:
        limit = self.cfg.max_clips_in_flight
        for s in self.open:
            if s.state != ShardState.FEEDING:
                continue
            clips = s.clips
            while s.next_clip < len(clips):
                c = clips[s.next_clip]
                if c.kept and c.state == ClipState.WAITING:  # finished in an earlier attempt: re-add its result
                    s.next_clip += 1
                    c.state = ClipState.INFERRING  # in the committer's pipeline until acked
                    c.windows = 0  # if the kept result is lost, the clip is redone from decode
                    self.clips_in_flight += 1
                    self.counters["clips_readded"] += 1
                    out.append(Readd(c))
                    continue
                if self.clips_in_flight >= limit:
                    break
                s.next_clip += 1
                c.state = ClipState.PREPARING
                self.clips_in_flight += 1
                out.append(Prepare(c))
            if s.next_clip >= len(clips):
                s.state = ShardState.DRAINING

    def _batch(self, out: list) -> None:
        while self.queued:
            best = None
            for r in self.replicas.values():
                if r.ready and not r.draining and r.inflight < self.cfg.calls_per_replica:
                    if best is None or r.inflight < best.inflight:
                        best = r
            if best is None:
                return
            group = []
            windows = 0
            while self.queued and (not group or windows < self.cfg.batch_windows):
                c = self.queued.popleft()
                c.state = ClipState.INFERRING
                group.append(c)
                windows += c.windows
            best.inflight += 1
            out.append(Infer(best.handle, tuple(group)))

    def _commit(self, out: list) -> None:
        for s in self.open:
            if s.state == ShardState.DRAINING and s.done == len(s.clips):
                s.state = ShardState.COMMITTING
                out.append(Commit(s))

