"""`OutputSink`: the one object that owns a job's output root.

It resolves the root (spec-change policy), holds the single-writer lease, writes `job.json`,
sweeps what an earlier crashed driver left, answers "is this shard committed for this input?"
(manifest + fingerprint), opens shard writers (`ShardOutputWriter`), keeps clip keys unique
across shards, and writes quarantine records and the summary. The runtime builds no paths.

    sink = open_sink(url, spec_hash=h, spec=spec.model_dump(mode="json"), on_spec_change="refuse")
    state = sink.manifest_state(shard_id(url), shard_fingerprint(url))   # MISSING/COMMITTED/CORRUPT/CHANGED
    w = sink.shard_writer(sid, depth_units="metric", input_url=canonical_url(url), fingerprint=fp)
    ... w.add_clip(result, row) ...; w.commit()
    sink.close()

Layout and guarantees per filesystem: docs/formats.md ("Output layout", "Commit protocol").
"""

from __future__ import annotations

import enum
import logging
import os
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import fsspec

from egomono4d import __version__
from egomono4d.commit.attempt import STAGING_DIR, ShardAttempt
from egomono4d.commit.lease import Lease
from egomono4d.commit.output_writer import ShardOutputWriter
from egomono4d.commit.storage import is_local, write_json_atomic
from egomono4d.io.manifests import (
    join_url,
    manifest_url,
    parse_json,
    read_json,
    read_manifests,
    with_protocol,
)
from egomono4d.io.outputs import JOB_FILE, QUARANTINE_DIR, SUMMARY_FILE, TABLES

log = logging.getLogger(__name__)


class JobError(RuntimeError):
    """The job cannot run at all (one line; the CLI's exit code 2), as opposed to a quarantined shard:
    unwritable output, a spec the output refuses, work no node can schedule."""


class SpecChangedError(JobError):
    """THE spec-changed error of every job kind: the output root (reconstruct, pseudo-label) or the run folder
    (train) holds results of a different spec; refusing to mix."""


class OutputNotWritableError(OSError):
    """The output URL cannot be written (under a regular file, no permission, ...)."""


class DuplicateClipError(ValueError):
    """A clip key is already committed (or claimed) by another shard: the second is not committed."""


class ShardStatus(enum.Enum):
    MISSING = "missing"  # no manifest: not committed
    COMMITTED = "committed"  # a valid manifest for this input (fingerprint matches, or none recorded)
    CORRUPT = "corrupt"  # an empty/unreadable manifest: reported, the shard is redone
    CHANGED = "changed"  # committed for another version of the input (fingerprint differs): redone


@dataclass
class ManifestState:
    shard_id: str
    status: ShardStatus
    manifest: dict | None = None
    reason: str = ""

    @property
    def committed(self) -> bool:
        return self.status is ShardStatus.COMMITTED


def check_writable(url: str, *, probe: bool | None = None) -> None:
    """Raise `OutputNotWritableError` (one line naming the URL and the problem) unless `url` can be
    an output root: no regular file at it or above it; local: the nearest existing folder is
    writable; object stores (or `probe=True`): a probe object can be written and removed."""
    try:
        fs, path = fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as exc:
        raise OutputNotWritableError(f"output.url {url!r}: {exc}") from exc
    path = path.rstrip("/") or "/"
    local = is_local(fs)
    p = path
    try:
        while p and not fs.exists(p):
            parent = p.rsplit("/", 1)[0] if "/" in p.strip("/") else ("/" if p.startswith("/") else "")
            if parent == p:
                break
            p = parent
        if p and fs.isfile(p):
            where = "is" if p == path else f"lies under {p!r}, which is"
            raise OutputNotWritableError(f"output.url {url!r} {where} a regular file, not a folder")
    except OutputNotWritableError:
        raise
    except OSError as exc:
        raise OutputNotWritableError(f"output.url {url!r}: cannot inspect it ({exc})") from exc
    if local:
        target = p or "."
        if not os.access(target, os.W_OK | os.X_OK):
            raise OutputNotWritableError(f"output.url {url!r}: folder {target!r} is not writable by this user")
    if probe or (probe is None and not local):
        name = f"{path}/_probe-{uuid.uuid4().hex[:8]}"
        try:
            fs.pipe_file(name, b"probe")
            fs.rm(name)
        except Exception as exc:
            raise OutputNotWritableError(f"output.url {url!r}: cannot write a probe object ({exc})") from exc


class OutputSink:
    """A job's output root (module doc). Build it with `open_sink(...)`; picklable (send it to
    committer actors: the copy neither heartbeats nor releases, but fences every commit on the lease).

    root: the resolved output root; spec_hash: the job's; owner: this driver's lease owner id (None
    for a lease-less sink, e.g. tests or exports)."""

    def __init__(self, root: str, *, spec_hash: str, lease: Lease | None = None, max_workers: int = 32):
        self.root = root.rstrip("/")
        self.spec_hash = spec_hash
        self.lease = lease
        self.max_workers = max_workers
        self._claims: dict[str, str] = {}
        self._index: dict[str, str] | None = None
        self._is_driver = False
        # commit-time key check against every committed manifest (read once per sink copy, in parallel);
        # a driver that claims all keys at listing (`claim_keys`) may turn it off for very large outputs
        self.check_keys_at_commit = True

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_claims"] = {}
        d["_index"] = None
        d["_is_driver"] = False
        return d

    @property
    def owner(self) -> str | None:
        return self.lease.owner if self.lease is not None else None

    def _fs(self):
        return fsspec.core.url_to_fs(self.root)

    def url(self, *parts: str) -> str:
        return join_url(self.root, *parts)

    # -- lease
    def verify_lease(self) -> None:
        if self.lease is not None:
            self.lease.verify()

    def heartbeat(self) -> None:
        if self.lease is not None:
            self.lease.heartbeat()

    def close(self) -> None:
        """Release the lease (driver only)."""
        if self.lease is not None and self._is_driver:
            self.lease.release()

    def __enter__(self) -> OutputSink:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    # -- manifests
    def manifest_state(self, shard_id: str, fingerprint: str | None = None) -> ManifestState:
        """Is `shard_id` committed for the input with this fingerprint? (see `ShardStatus`)."""
        url = manifest_url(self.root, shard_id)
        obj, err = read_json(url)
        return _state(shard_id, fingerprint, url, obj, err)

    def is_committed(self, shard_id: str, fingerprint: str | None = None) -> bool:
        return self.manifest_state(shard_id, fingerprint).committed

    def manifest_states(self, fingerprints: dict[str, str | None]) -> dict[str, ManifestState]:
        """`manifest_state` of many shards, read concurrently ({shard_id: fingerprint})."""
        items = list(fingerprints.items())
        fs, _ = self._fs()
        if getattr(fs, "async_impl", False) and items:  # s3fs/gcsfs: one batched, concurrent request set
            urls = {sid: manifest_url(self.root, sid) for sid, _ in items}
            paths = {sid: fsspec.core.url_to_fs(u)[1] for sid, u in urls.items()}
            raw = fs.cat(list(paths.values()), on_error="return")
            states = [_state(sid, fp, urls[sid], *parse_json(urls[sid], raw.get(paths[sid]))) for sid, fp in items]
        else:
            with ThreadPoolExecutor(max_workers=max(1, min(self.max_workers, len(items) or 1))) as pool:
                states = list(pool.map(lambda kv: self.manifest_state(*kv), items))
        return {st.shard_id: st for st in states}

    def committed_manifests(self) -> dict[str, dict]:
        """Every valid manifest of the root ({shard_id: manifest}), read in parallel; corrupt ones skipped
        (and logged by name). Also (re)builds the clip-key index."""
        manifests, problems = read_manifests(self.root, max_workers=self.max_workers)
        for problem in problems:
            log.warning("output %s: %s", self.root, problem)
        self._index = None
        self._build_index(manifests)
        return manifests

    def committed_keys(self) -> dict[str, str]:
        """{clip key: shard_id} of every committed clip (ok or failed), built once per sink."""
        if self._index is None:
            self.committed_manifests()
        return self._index

    def _build_index(self, manifests: dict[str, dict]) -> None:
        if self._index is None:
            index: dict[str, str] = {}
            for sid, m in sorted(manifests.items(), key=lambda kv: kv[1].get("committed_at", 0)):
                for key in [*m.get("clips_ok", []), *m.get("clips_failed", [])]:
                    index.setdefault(key, sid)
            self._index = index

    def claim_keys(self, shard_id: str, keys: list[str]) -> None:
        """Reserve `keys` for `shard_id` (at listing). Raises `DuplicateClipError` naming each key and
        both shards when another shard committed or claimed it; nothing is reserved then."""
        committed = self.committed_keys()
        clashes = []
        for key in keys:
            other = self._claims.get(key) or committed.get(key)
            if other is not None and other != shard_id:
                clashes.append((key, other))
        if clashes:
            raise DuplicateClipError(_dup_message(shard_id, clashes))
        for key in keys:
            self._claims[key] = shard_id

    def release_keys(self, shard_id: str) -> None:
        """Forget `shard_id`'s claims (its shard was quarantined / dropped)."""
        self._claims = {k: s for k, s in self._claims.items() if s != shard_id}

    def check_unique(self, shard_id: str, keys: list[str]) -> None:
        """At commit: raise `DuplicateClipError` if a key is committed by another shard."""
        if not self.check_keys_at_commit:
            return
        committed = self.committed_keys()
        clashes = [(k, committed[k]) for k in keys if committed.get(k, shard_id) != shard_id]
        if clashes:
            raise DuplicateClipError(_dup_message(shard_id, clashes))

    def committed(self, shard_id: str, manifest: dict) -> None:
        """Record a commit made through this sink (keeps the key index current)."""
        if self._index is not None:
            for key in [*manifest.get("clips_ok", []), *manifest.get("clips_failed", [])]:
                self._index.setdefault(key, shard_id)

    # -- writing
    def shard_writer(self, shard_id: str, *, depth_units: str, include_points: bool = False, input_url: str = "",
                     fingerprint: str = "", extra_metadata: dict | None = None, **kwargs) -> ShardOutputWriter:
        """A writer for one attempt of `shard_id` (see `ShardOutputWriter`); commit fences on the lease."""
        return ShardOutputWriter(self.root, shard_id, spec_hash=self.spec_hash, depth_units=depth_units,
                                 include_points=include_points, extra_metadata=extra_metadata, sink=self,
                                 input_url=input_url, fingerprint=fingerprint, **kwargs)

    def attempt(self, shard_id: str) -> ShardAttempt:
        """A generic attempt (any files: `att.open(relpath)`, then `att.commit(manifest)`) fenced on the
        lease and checked for unique clip keys, for job kinds that write other formats."""
        return ShardAttempt(self.root, shard_id, sink=self)

    def quarantine(self, shard_id: str, record: dict) -> None:
        write_json_atomic(self.url(QUARANTINE_DIR, f"{shard_id}.json"), dict(record, shard_id=shard_id))

    def clear_quarantine(self, shard_id: str) -> None:
        fs, path = fsspec.core.url_to_fs(self.url(QUARANTINE_DIR, f"{shard_id}.json"))
        try:
            fs.rm(path)
        except FileNotFoundError:
            pass

    def quarantined(self) -> dict[str, dict]:
        fs, path = fsspec.core.url_to_fs(self.url(QUARANTINE_DIR))
        out = {}
        try:
            names = fs.ls(path, detail=False)
        except FileNotFoundError:
            return out
        for name in names:
            if name.endswith(".json"):
                obj, _ = read_json(with_protocol(self.root, name))
                if isinstance(obj, dict):
                    out[os.path.basename(name)[: -len(".json")]] = obj
        return out

    def write_summary(self, summary: dict) -> None:
        write_json_atomic(self.url(SUMMARY_FILE), summary)

    def sweep(self) -> dict[str, int]:
        """Remove what a crashed driver left (only while holding the lease): every staging attempt, and
        table files without a valid manifest (a crash between publishing data and the manifest, or a
        corrupt manifest: its shard is redone). Returns counts."""
        fs, root = self._fs()
        removed = {"staging": 0, "orphans": 0}
        staging = f"{root}/{STAGING_DIR}"
        if fs.isdir(staging):
            for p in fs.ls(staging, detail=False):
                fs.rm(p, recursive=True)
                removed["staging"] += 1
        manifests = set(self.committed_manifests())  # valid ones: files of corrupt manifests go too
        for table in TABLES:
            try:
                names = fs.ls(f"{root}/{table}", detail=False)
            except FileNotFoundError:
                continue
            for name in names:
                base = os.path.basename(name)
                if base.endswith(".parquet") and base[: -len(".parquet")] not in manifests:
                    fs.rm(name)
                    removed["orphans"] += 1
        if removed["staging"] or removed["orphans"]:
            log.warning("output %s: removed %d staging attempt(s) and %d uncommitted table file(s) of an earlier "
                        "run", self.root, removed["staging"], removed["orphans"])
        return removed


def _state(shard_id: str, fingerprint: str | None, url: str, obj, err: str | None) -> ManifestState:
    if err is not None:
        return ManifestState(shard_id, ShardStatus.CORRUPT, None, f"corrupt manifest {err}; the shard is redone")
    if obj is None:
        return ManifestState(shard_id, ShardStatus.MISSING)
    if not isinstance(obj, dict) or obj.get("shard_id") != shard_id or not isinstance(obj.get("clips_ok"), list):
        return ManifestState(shard_id, ShardStatus.CORRUPT, None,
                             f"corrupt manifest {url}: not a manifest of {shard_id}; the shard is redone")
    recorded = obj.get("fingerprint") or ""
    if fingerprint and recorded and recorded != fingerprint:
        return ManifestState(shard_id, ShardStatus.CHANGED, obj,
                             f"input of {shard_id} changed since its commit ({recorded} -> {fingerprint}); "
                             "the shard is redone")
    return ManifestState(shard_id, ShardStatus.COMMITTED, obj)


def _dup_message(shard_id: str, clashes: list[tuple[str, str]]) -> str:
    shown = ", ".join(f"{k!r} (already in shard {o})" for k, o in clashes[:5])
    more = f" and {len(clashes) - 5} more" if len(clashes) > 5 else ""
    return f"shard {shard_id}: duplicate clip keys {shown}{more}; clip keys must be unique across the job"


def check_spec_owner(url: str, spec_hash: str, on_spec_change: str = "refuse") -> dict | None:
    """Read-only: the root's job.json (None: a new root) when a job of `spec_hash` may write into `url`; raises
    `SpecChangedError` when it holds another spec's outputs and `on_spec_change` is `refuse` (the message the
    run and `--dry-run` both print). With `new_version` another hash is returned: write under `v-<hash>`."""
    if on_spec_change not in ("refuse", "new_version"):
        raise ValueError(f"on_spec_change {on_spec_change!r}: expected 'refuse' or 'new_version'")
    root = url.rstrip("/")
    existing, err = read_json(join_url(root, JOB_FILE))
    if err is not None:
        raise SpecChangedError(f"output.url {root!r}: unreadable {JOB_FILE} ({err}); refusing to write into it")
    if isinstance(existing, dict) and existing.get("spec_hash") != spec_hash and on_spec_change == "refuse":
        raise SpecChangedError(
            f"output.url {root!r} holds outputs of spec hash {existing.get('spec_hash')} but this spec hashes to "
            f"{spec_hash}: refusing to mix (use a new output.url, or output.on_spec_change: new_version)"
        )
    return existing if isinstance(existing, dict) else None


def open_sink(
    url: str,
    *,
    spec_hash: str,
    spec: dict | None = None,
    on_spec_change: str = "refuse",
    owner: str | None = None,
    lease_timeout_s: float = 120.0,
    heartbeat: bool = True,
    job: str = "",
    provenance: dict | None = None,
    sweep: bool = True,
) -> OutputSink:
    """Open `url` for writing a job (spec-change policy, lease, job.json, sweep): module doc.

    on_spec_change: `refuse` (raise `SpecChangedError` when the root holds another spec hash) or
    `new_version` (write under `<url>/v-<spec_hash>`). Raises `OutputNotWritableError`,
    `SpecChangedError`, `LeaseHeldError` (another live driver: its owner, host, pid, heartbeat age)."""
    check_writable(url)
    root = url.rstrip("/")
    existing = check_spec_owner(root, spec_hash, on_spec_change)
    if existing is not None and existing.get("spec_hash") != spec_hash:  # on_spec_change: new_version
        return open_sink(f"{root}/v-{spec_hash}", spec_hash=spec_hash, spec=spec, on_spec_change="refuse",
                         owner=owner, lease_timeout_s=lease_timeout_s, heartbeat=heartbeat, job=job,
                         provenance=provenance, sweep=sweep)
    lease = Lease(root, owner, timeout_s=lease_timeout_s, job=job).acquire()
    sink = OutputSink(root, spec_hash=spec_hash, lease=lease)
    sink._is_driver = True
    try:
        if existing is None:
            write_json_atomic(join_url(root, JOB_FILE), {
                "spec_hash": spec_hash, "spec": spec or {}, "egomono4d_version": __version__,
                "provenance": provenance or {}, "created_at": time.time(),
            })
        if sweep:
            sink.sweep()
        if heartbeat:
            lease.start_heartbeat()
    except BaseException:
        lease.release()
        raise
    return sink
