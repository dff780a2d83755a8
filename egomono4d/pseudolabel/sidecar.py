"""Side-car label shards: `<root>/labels/<shard_id>.tar`, committed exactly once (manifest last).

Layout of a pseudo-label output root (the same commit protocol as reconstructions, docs/formats.md):
    <root>/job.json                   the spec and its hash (a changed spec refuses to mix in)
    <root>/_staging/<shard>.<attempt>.tar   an attempt's tar while it is written
    <root>/labels/<shard>.tar         webdataset tar, one sample per input clip, SAME `__key__`:
        {key}.prior_depth.npy         float16 (T, H, W) z-depth of the prior
        {key}.prior_intrinsics.npy    float32 (T, 3, 3) normalized K per frame
        {key}.non_flying.npy          bool (T, H, W) True = not flying
        {key}.static.npy              bool (T, H, W) True = static
        {key}.labels.json             `PseudoLabels.info` (height, width, resize, native size, prior, notes, ...)
    <root>/manifests/<shard>.json     written LAST: {"clips_ok": [...], "clips_failed": {key: reason}, "input_url",
                                      "spec_hash", ...}; the shard is committed iff it exists
`shard_id` is `service.shards.shard_id(input_url)`. Readers only read committed shards.
"""

from __future__ import annotations

import io
import json
import tarfile
import time
import uuid

import fsspec
import numpy as np

from egomono4d.io.output_writer import join_url, manifest_url, read_manifest, write_json_atomic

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
    """Write one shard attempt's label tar under `_staging`, then `commit()` (rename, manifest last)."""

    def __init__(self, root: str, shard_id: str, *, spec_hash: str, input_url: str = ""):
        self.root = root.rstrip("/")
        self.shard_id = shard_id
        self.spec_hash = spec_hash
        self.input_url = input_url
        self.attempt = uuid.uuid4().hex[:12]
        self.fs, path = fsspec.core.url_to_fs(self.root)
        self._root_path = path.rstrip("/")
        self.fs.makedirs(f"{self._root_path}/_staging", exist_ok=True)
        self._staging = f"{self._root_path}/_staging/{shard_id}.{self.attempt}.tar"
        self._file = self.fs.open(self._staging, "wb")
        self._tar = tarfile.open(fileobj=self._file, mode="w")
        self.ok: list[str] = []
        self.failed: dict[str, str] = {}
        self.num_frames = 0

    def add(self, key: str, labels: PseudoLabels) -> None:
        if key in self.ok or key in self.failed:
            raise ValueError(f"clip {key!r} added twice to label shard {self.shard_id}")
        for name, data in label_members(key, labels):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mtime = 0
            self._tar.addfile(info, io.BytesIO(data))
        self.ok.append(key)
        self.num_frames += labels.num_frames

    def add_failure(self, key: str, reason: str) -> None:
        if key in self.ok or key in self.failed:
            raise ValueError(f"clip {key!r} added twice to label shard {self.shard_id}")
        self.failed[key] = reason

    def commit(self, extra: dict | None = None) -> dict:
        self._tar.close()
        self._file.close()
        final_dir = f"{self._root_path}/{LABELS_DIR}"
        self.fs.makedirs(final_dir, exist_ok=True)
        size = int(self.fs.size(self._staging))
        self.fs.mv(self._staging, f"{final_dir}/{self.shard_id}.tar")
        manifest = {
            "kind": "pseudolabel",
            "shard_id": self.shard_id,
            "input_url": self.input_url,
            "spec_hash": self.spec_hash,
            "attempt": self.attempt,
            "committed_at": time.time(),
            "files": {"labels": f"{LABELS_DIR}/{self.shard_id}.tar"},
            "bytes": {"labels": size},
            "num_frames": self.num_frames,
            "clips_ok": list(self.ok),
            "clips_failed": dict(self.failed),
        }
        manifest.update(extra or {})
        write_json_atomic(manifest_url(self.root, self.shard_id), manifest)
        return manifest

    def abort(self) -> None:
        try:
            self._tar.close()
            self._file.close()
        except Exception:
            pass
        try:
            self.fs.rm(self._staging)
        except FileNotFoundError:
            pass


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
        self.root = root.rstrip("/")
        fs, path = fsspec.core.url_to_fs(join_url(self.root, "manifests"))
        self.shard_of: dict[str, str] = {}
        self.failed: dict[str, str] = {}
        self.input_urls: dict[str, str] = {}
        if not fs.isdir(path):
            raise LabelFormatError(f"{root}: no pseudo-label manifests (run a `kind: pseudolabel` job first)")
        for p in sorted(fs.ls(path, detail=False)):
            if not p.endswith(".json"):
                continue
            with fs.open(p, "rb") as f:
                manifest = json.loads(f.read())
            sid = manifest["shard_id"]
            self.input_urls[sid] = manifest.get("input_url", "")
            for key in manifest["clips_ok"]:
                self.shard_of[key] = sid
            self.failed.update(manifest.get("clips_failed", {}))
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
