"""A single-writer lease on an output root: `<root>/_lease.json`.

The file holds the owner id (`host:pid:random`), host, pid, job name, `acquired_at`,
`heartbeat_at` (unix seconds) and `timeout_s`. `Lease.acquire()` creates it exclusively (local:
O_EXCL; object stores: a conditional create where the filesystem supports mode "xb", e.g. S3's
If-None-Match) and reads it back; a live lease of another owner raises `LeaseHeldError` naming that
owner; a lease whose heartbeat is older than its `timeout_s` is taken over (the previous owner is
logged); so is, at once, a lease whose owner ran on this host under a pid that no longer exists
(a killed driver). The holder calls `heartbeat()` (or runs `start_heartbeat()`), and every commit calls
`verify()` first, which raises `LeaseLostError` once another driver holds the lease (a fence: a
driver that lost its lease never writes another manifest).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid

import fsspec

from egomono4d.commit.storage import is_local, write_bytes_atomic

LEASE_FILE = "_lease.json"
log = logging.getLogger(__name__)


class LeaseHeldError(RuntimeError):
    """Another live driver holds the output root's lease."""


class LeaseLostError(RuntimeError):
    """This driver's lease was taken over (it missed heartbeats): it must stop committing."""


def _owner_process_dead(rec: dict) -> bool:
    """True when the owner ran on THIS host and its pid no longer exists (a killed driver's lease is
    taken over at once instead of after its timeout). Other hosts: unknown -> False (the timeout decides)."""
    if rec.get("host") != socket.gethostname():
        return False
    try:
        pid = int(rec.get("pid"))
    except (TypeError, ValueError):
        return False
    if pid <= 0 or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OSError):
        return False
    return False


def new_owner_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class Lease:
    """The lease of `root` for `owner`. Picklable (a copy sent to a committer can `verify()`)."""

    def __init__(self, root: str, owner: str | None = None, *, timeout_s: float = 120.0, job: str = ""):
        self.root = root.rstrip("/")
        self.owner = owner or new_owner_id()
        self.timeout_s = float(timeout_s)
        self.job = job
        self.acquired_at = 0.0
        self._thread: threading.Thread | None = None
        self._stop: threading.Event | None = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_thread"] = d["_stop"] = None
        return d

    # -- file access
    @property
    def url(self) -> str:
        return f"{self.root}/{LEASE_FILE}"

    def _fs(self):
        fs, path = fsspec.core.url_to_fs(self.url)
        try:
            fs.invalidate_cache(path)  # object stores cache listings: always ask the store
        except Exception:
            pass
        return fs, path

    def read(self) -> dict | None:
        """The lease record now, None when absent; a corrupt record reads as {"corrupt": reason}."""
        fs, path = self._fs()
        try:
            with fs.open(path, "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            return None
        try:
            rec = json.loads(raw)
            if not isinstance(rec, dict) or "owner" not in rec:
                raise ValueError("no owner field")
            return rec
        except ValueError as exc:
            return {"corrupt": f"{exc}", "heartbeat_at": 0.0, "timeout_s": 0.0, "owner": "?"}

    def _record(self) -> dict:
        now = time.time()
        return {
            "owner": self.owner,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "job": self.job,
            "acquired_at": self.acquired_at or now,
            "heartbeat_at": now,
            "timeout_s": self.timeout_s,
        }

    def _create_exclusive(self) -> bool:
        """Create the lease file if absent; False when it exists already."""
        fs, path = self._fs()
        fs.makedirs(path.rsplit("/", 1)[0], exist_ok=True)
        data = json.dumps(self._record(), sort_keys=True).encode()
        if not is_local(fs) and fs.exists(path):  # stores that ignore If-None-Match still see it here
            return False
        try:
            with fs.open(path, "xb") as f:
                f.write(data)
        except FileExistsError:
            return False
        except (ValueError, NotImplementedError):  # no exclusive mode here: check, then write
            if fs.exists(path):
                return False
            with fs.open(path, "wb") as f:
                f.write(data)
        except OSError as exc:
            if "exist" in str(exc).lower() or "precondition" in str(exc).lower():
                return False
            raise
        return True

    def _write(self) -> None:
        write_bytes_atomic(self.url, json.dumps(self._record(), sort_keys=True).encode())

    # -- protocol
    @staticmethod
    def describe(rec: dict, now: float | None = None) -> str:
        now = time.time() if now is None else now
        age = now - float(rec.get("heartbeat_at", 0.0))
        return (f"owner {rec.get('owner')} (host {rec.get('host')}, pid {rec.get('pid')}, job {rec.get('job')!r}), "
                f"last heartbeat {age:.0f} s ago, lease timeout {float(rec.get('timeout_s', 0)):.0f} s")

    def acquire(self) -> Lease:
        """Take the lease, or raise `LeaseHeldError` naming the live owner (module doc)."""
        for _ in range(3):
            if self._create_exclusive():
                self.acquired_at = time.time()
                break
            rec = self.read()
            if rec is None:
                continue  # released meanwhile: try again
            if rec.get("owner") == self.owner:
                self.acquired_at = float(rec.get("acquired_at", time.time()))
                break
            age = time.time() - float(rec.get("heartbeat_at", 0.0))
            dead = _owner_process_dead(rec)
            if "corrupt" not in rec and not dead and age <= float(rec.get("timeout_s", self.timeout_s)):
                raise LeaseHeldError(
                    f"output {self.root} is being written by another driver: {self.describe(rec)}. Wait for it "
                    f"to finish, or (if that driver is dead) remove {self.url} or wait until the lease times out"
                )
            why = (rec.get("corrupt") and f"corrupt lease file ({rec['corrupt']})") or self.describe(rec)
            log.warning("taking over the %s lease of %s: %s", "dead owner's" if dead else "stale", self.root, why)
            fs, path = self._fs()
            try:
                fs.rm(path)
            except FileNotFoundError:
                pass
        else:
            raise LeaseHeldError(f"output {self.root}: could not take the lease {self.url} (contended)")
        rec = self.read()  # read back: another driver may have raced us
        if rec is None or rec.get("owner") != self.owner:
            raise LeaseHeldError(
                f"output {self.root} is being written by another driver: "
                f"{self.describe(rec) if rec else 'lease vanished while acquiring'}"
            )
        return self

    def verify(self) -> None:
        """Raise `LeaseLostError` unless this owner still holds the lease."""
        rec = self.read()
        if rec is None or rec.get("owner") != self.owner:
            who = self.describe(rec) if rec else "no lease file"
            raise LeaseLostError(f"output {self.root}: this driver ({self.owner}) no longer holds the lease ({who})")

    def heartbeat(self) -> None:
        """Refresh `heartbeat_at` (after checking the lease is still ours)."""
        self.verify()
        self._write()

    def start_heartbeat(self, interval_s: float | None = None) -> None:
        """Heartbeat from a daemon thread every `interval_s` (default timeout/4) until `release()`."""
        if self._thread is not None:
            return
        interval = interval_s or max(0.05, self.timeout_s / 4)
        self._stop = threading.Event()

        def beat(stop=self._stop):
            while not stop.wait(interval):
                try:
                    self.heartbeat()
                except LeaseLostError as exc:
                    log.error("%s", exc)
                    return
                except Exception as exc:  # a transient storage error: try again next beat
                    log.warning("lease heartbeat of %s failed: %s", self.root, exc)

        self._thread = threading.Thread(target=beat, name="egomono4d-lease", daemon=True)
        self._thread.start()

    def release(self) -> None:
        """Stop heartbeating and remove the lease file if it is still ours."""
        if self._stop is not None:
            self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._thread = self._stop = None
        rec = self.read()
        if rec is not None and rec.get("owner") == self.owner:
            fs, path = self._fs()
            try:
                fs.rm(path)
            except FileNotFoundError:
                pass
