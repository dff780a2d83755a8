"""Side-car label shards: `<root>/labels/<shard_id>.tar`, committed exactly once (manifest last).

Layout of a pseudo-label output root (the same sink and commit protocol as reconstructions,
`egomono4d.commit.OutputSink` / `ShardAttempt`, docs/formats.md):
    <root>/job.json, _lease.json, summary.json, quarantine/   as for reconstructions
    <root>/_staging/<shard>.<attempt>/labels/<shard>.tar      an attempt's tar while it is written (local disk)
    <root>/labels/<shard>.tar         webdataset tar, one sample per input clip, SAME `__key__`:
        {key}.prior_depth.npy         float16 (T, H, W) z-depth of the prior
        {key}.prior_intrinsics.npy    float32 (T, 3, 3) normalized K per frame
        {key}.non_flying.npy          bool (T, H, W) True = not flying
        {key}.static.npy              bool (T, H, W) True = static
        {key}.labels.json             `PseudoLabels.info` (height, width, resize, native size, prior, notes, ...)
    <root>/manifests/<shard>.json     written LAST: {"kind": "pseudolabel", "clips_ok": [...], "clips_failed":
                                      {key: reason}, "input_url", "fingerprint", "spec_hash", "files", "bytes",
                                      "provenance", ...}; the shard is committed iff it exists and is valid
`shard_id` is `egomono4d.io.shard_id(input_url)`. Readers only read committed shards.
"""

from __future__ import annotations

import io
import json
import tarfile

import fsspec
import numpy as np

from egomono4d.io.manifests import join_url, manifest_url, read_manifest

from .labels import PseudoLabels

LABELS_DIR = "labels"
MEMBERS = ("prior_depth.npy", "prior_intrinsics.npy", "non_flying.npy", "static.npy", "labels.json")


class LabelFormatError(ValueError):
    """A side-car label shard or sample is malformed; the message names the file/member."""


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def label_members(key: str, labels: PseudoLabels) -> list[tuple[str, bytes]]:
    return [
        (f"{key}.prior_depth.npy", _npy(labels.prior_depth.astype(np.float16))),
        (f"{key}.prior_intrinsics.npy", _npy(labels.prior_intrinsics.astype(np.float32))),
        (f"{key}.non_flying.npy", _npy(labels.non_flying.astype(bool))),
        (f"{key}.static.npy", _npy(labels.static.astype(bool))),
        (f"{key}.labels.json", json.dumps(labels.info, sort_keys=True).encode()),
    ]


class LabelShardWriter:
    """One shard attempt's label tar, committed exactly once through `egomono4d.io.ShardAttempt` (the
    reconstructions' protocol: staged + fsynced + renamed on local disk, an invisible upload completed at
    commit on object stores, manifest LAST; with a `sink`, commit fences on its lease and checks that clip
    keys are unique across the job). `add`/`add_failure` per clip, then `commit()` or `abort()`.

    The runtime's committer uses `add_clip(labels, row)` / `add_failure(row)` (rows of
    `service.runtime.kinds`), the same calls as the Parquet writer's."""

    def __init__(self, root: str, shard_id: str, *, spec_hash: str, input_url: str = "", fingerprint: str = "",
                 sink=None):
        from egomono4d.commit.attempt import ShardAttempt

        self.root = root.rstrip("/")
        self.shard_id = shard_id
        self.spec_hash = spec_hash
        self.input_url = input_url
        self.fingerprint = fingerprint
        self._attempt = ShardAttempt(self.root, shard_id, sink=sink)
        self.attempt = self._attempt.attempt
        self._file = self._attempt.open(f"{LABELS_DIR}/{shard_id}.tar", name="labels")
        self._tar = tarfile.open(fileobj=self._file, mode="w")
        self.ok: list[str] = []
        self.failed: dict[str, str] = {}
        self.num_frames = 0

    def _check_new(self, key: str) -> None:
        if key in self.ok or key in self.failed:
            raise ValueError(f"clip {key!r} added twice to label shard {self.shard_id}")

    def add(self, key: str, labels: PseudoLabels) -> None:
        self._check_new(key)
        for name, data in label_members(key, labels):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mtime = 0
            self._tar.addfile(info, io.BytesIO(data))
        self.ok.append(key)
        self.num_frames += labels.num_frames

    def add_clip(self, labels: PseudoLabels, row: dict) -> None:
        """The committer's call: `row` = {"key", "status": "ok", ...}; never refuses (returns None)."""
        self.add(row["key"], labels)
        return None

    def add_failure(self, key: str | dict, reason: str | None = None) -> None:
        """`add_failure(key, reason)`, or a failure row {"key", "error"} (the committer's call)."""
        if isinstance(key, dict):
            key, reason = key["key"], key.get("error") or "failed"
        self._check_new(key)
        self.failed[key] = str(reason)

    @property
    def buffered_bytes(self) -> int:
        return 0  # members stream into the tar as they come

    def commit(self, extra: dict | None = None) -> dict:
        self._tar.close()
        manifest = {
            "kind": "pseudolabel",
            "input_url": self.input_url,
            "fingerprint": self.fingerprint,
            "spec_hash": self.spec_hash,
            "num_frames": self.num_frames,
            "clips_ok": list(self.ok),
            "clips_failed": dict(self.failed),
            **(extra or {}),
        }
        return self._attempt.commit(manifest, keys=[*self.ok, *self.failed])

    def abort(self) -> None:
        try:
            self._tar.close()
        except Exception:
            pass
        self._attempt.abort()


def _load_npy(data: bytes, member: str) -> np.ndarray:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise LabelFormatError(f"{member}: not a valid .npy ({err})") from err


def _decode(key: str, members: dict[str, bytes], source: str) -> PseudoLabels:
    missing = [m for m in MEMBERS if m not in members]
    if missing:
        raise LabelFormatError(f"{source}: sample {key!r} lacks {missing}")
    try:
        info = json.loads(members["labels.json"])
    except json.JSONDecodeError as err:
        raise LabelFormatError(f"{source}: {key}.labels.json is not JSON ({err})") from err
    labels = PseudoLabels(
        prior_depth=_load_npy(members["prior_depth.npy"], f"{key}.prior_depth.npy"),
        prior_intrinsics=_load_npy(members["prior_intrinsics.npy"], f"{key}.prior_intrinsics.npy"),
        non_flying=_load_npy(members["non_flying.npy"], f"{key}.non_flying.npy").astype(bool),
        static=_load_npy(members["static.npy"], f"{key}.static.npy").astype(bool),
        info=info,
    )
    try:
        return labels.validate(key)
    except ValueError as err:
        raise LabelFormatError(f"{source}: {err}") from err


def read_label_shard(url: str) -> dict[str, PseudoLabels]:
    """All samples of one label tar (local path or fsspec URL) → {key: PseudoLabels}."""
    groups: dict[str, dict[str, bytes]] = {}
    try:
        with fsspec.open(url, "rb") as f, tarfile.open(fileobj=f, mode="r") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                base = member.name.rsplit("/", 1)[-1]
                key, _, suffix = base.partition(".")
                groups.setdefault(key, {})[suffix] = tar.extractfile(member).read()
    except (tarfile.TarError, EOFError) as err:
        raise LabelFormatError(f"{url}: not a readable label tar ({err})") from err
    return {key: _decode(key, members, url) for key, members in groups.items()}


def read_labels(root: str, shard_id: str) -> dict[str, PseudoLabels]:
    """The labels of a committed shard; `LabelFormatError` when it is not committed."""
    manifest = read_manifest(root, shard_id)
    if manifest is None:
        raise LabelFormatError(f"pseudo-labels of shard {shard_id} are not committed under {root}")
    return read_label_shard(join_url(root, manifest["files"]["labels"]))


class LabelStore:
    """Every committed label shard under a root, looked up by clip key (keys are unique across shards).

    `failed` maps the keys the pseudo-label job could not label to the reason. Shards are read lazily
    and the last `cache_shards` kept in memory."""

    def __init__(self, root: str, cache_shards: int = 2):
        from egomono4d.io.manifests import read_manifests

        self.root = root.rstrip("/")
        fs, path = fsspec.core.url_to_fs(join_url(self.root, "manifests"))
        self.shard_of: dict[str, str] = {}
        self.failed: dict[str, str] = {}
        self.input_urls: dict[str, str] = {}
        if not fs.isdir(path):
            raise LabelFormatError(f"{root}: no pseudo-label manifests (run a `kind: pseudolabel` job first)")
        manifests, self.problems = read_manifests(self.root)  # corrupt manifests: named, their shards unseen
        for sid, manifest in sorted(manifests.items()):
            self.input_urls[sid] = manifest.get("input_url", "")
            for key in manifest["clips_ok"]:
                self.shard_of[key] = sid
            failed = manifest.get("clips_failed") or {}
            self.failed.update(failed if isinstance(failed, dict) else dict.fromkeys(failed, "failed"))
        self._cache: dict[str, dict[str, PseudoLabels]] = {}
        self._cache_shards = cache_shards

    def __contains__(self, key: str) -> bool:
        return key in self.shard_of

    def get(self, key: str) -> PseudoLabels:
        if key not in self.shard_of:
            reason = self.failed.get(key)
            raise KeyError(f"clip {key!r} has no pseudo-labels under {self.root}"
                           + (f" (labelling failed: {reason})" if reason else ""))  # fmt: skip
        sid = self.shard_of[key]
        if sid not in self._cache:
            if len(self._cache) >= self._cache_shards:
                self._cache.pop(next(iter(self._cache)))
            self._cache[sid] = read_labels(self.root, sid)
        return self._cache[sid][key]


def is_committed(root: str, shard_id: str) -> bool:
    return read_manifest(root, shard_id) is not None


__all__ = [
    "LabelFormatError",
    "LabelShardWriter",
    "LabelStore",
    "is_committed",
    "label_members",
    "manifest_url",
    "read_label_shard",
    "read_labels",
]
