"""Identity and provenance of files: canonical URLs, shard ids, fingerprints, content hashes.

- `canonical_url(url)`: one string per file whatever the spelling. Local files: the real path
  (symlinks resolved, `file://` dropped, relative made absolute), so `file:///d/x.tar`, `/d/x.tar`,
  `./x.tar` and a symlink to it are one file. Other filesystems: `<protocol>://<stripped path>` with
  fsspec's own protocol and path stripping; aliases folded (`s3a://`, `s3n://` -> `s3://`,
  `gcs://` -> `gs://`).
- `shard_id(url)`: the shard's output name, file stem + 8 hex of SHA-1(canonical URL).
- `shard_fingerprint(url)`: "size=<bytes>;<version>" — size and mtime (local, nanoseconds) or the
  object's ETag/generation (S3, GCS). A manifest records it; resume skips a shard only when it matches.
- `file_sha256(url)`: SHA-256 of a file's contents (weights for the spec hash), computed once per
  file and cached by canonical URL + fingerprint (in the process, and on disk in
  `$EGOMONO4D_CACHE_DIR/sha256.json`, default `~/.cache/egomono4d`).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading

import fsspec

PROTOCOL_ALIASES = {"s3a": "s3", "s3n": "s3", "gcs": "gs", "local": "file"}
_VERSION_KEYS = ("ETag", "etag", "generation", "md5Hash", "VersionId", "LastModified", "mtime", "created")


def _protocol(fs) -> str:
    proto = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
    return PROTOCOL_ALIASES.get(proto, proto)


def _is_local(fs) -> bool:
    return _protocol(fs) == "file"


def canonical_url(url: str) -> str:
    """The one spelling of `url` (module doc). Does not require the file to exist."""
    url = str(url)
    scheme = url.split("://", 1)[0] if "://" in url else ""
    if scheme in PROTOCOL_ALIASES and scheme not in ("local",):
        url = f"{PROTOCOL_ALIASES[scheme]}://{url.split('://', 1)[1]}"
    try:
        fs, path = fsspec.core.url_to_fs(url)
    except ImportError:  # the filesystem's package is not installed here: fold the spelling only
        scheme, rest = url.split("://", 1)
        return f"{PROTOCOL_ALIASES.get(scheme, scheme)}://{rest.lstrip('/')}"
    if _is_local(fs):
        return os.path.realpath(os.path.abspath(path))
    proto = _protocol(fs)
    return f"{proto}://{path if proto == 'memory' else path.lstrip('/')}"


def shard_id(url: str) -> str:
    """Output name of an input shard: its file stem + 8 hex of SHA-1(canonical URL).

    Unique across folders, equal for every spelling of one file. (For absolute local paths and
    `s3://` URLs it equals the ids of earlier versions, which hashed the URL as given.)"""
    canon = canonical_url(url)
    base = os.path.basename(canon.rstrip("/"))
    stem = base[: -len(".tar")] if base.endswith(".tar") else base
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", stem)[:80] or "shard"
    return f"{stem}-{hashlib.sha1(canon.encode()).hexdigest()[:8]}"


def dedupe_shard_urls(urls: list[str]) -> list[str]:
    """Drop later spellings of a file already listed (by canonical URL); order kept."""
    seen: set[str] = set()
    out = []
    for u in urls:
        c = canonical_url(u)
        if c not in seen:
            seen.add(c)
            out.append(u)
    return out


def shard_fingerprint(url: str) -> str:
    """"size=<bytes>;<key>=<version>" of the file now (module doc). Raises FileNotFoundError."""
    fs, path = fsspec.core.url_to_fs(url)
    if _is_local(fs):
        st = os.stat(path)
        return f"size={st.st_size};mtime_ns={st.st_mtime_ns}"
    info = fs.info(path)
    size = int(info.get("size") or 0)
    for key in _VERSION_KEYS:
        if info.get(key) not in (None, ""):
            value = str(info[key]).strip('"')
            return f"size={size};{key.lower()}={value}"
    return f"size={size}"


# ----------------------------------------------------------------------------- content hashes

_HASHES: dict[tuple[str, str], str] = {}
_LOCK = threading.Lock()


def _cache_path() -> str:
    root = os.environ.get("EGOMONO4D_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "egomono4d")
    return os.path.join(root, "sha256.json")


def _disk_cache() -> dict:
    try:
        with open(_cache_path()) as f:
            data = json.load(f)
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _store_disk(entry: str, digest: str) -> None:
    path = _cache_path()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        data = _disk_cache()
        data[entry] = digest
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(data, f)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only home: the in-process cache still holds


def file_sha256(url: str, *, chunk_bytes: int = 8 * 1024 * 1024) -> str:
    """Hex SHA-256 of the file's bytes, read once per (canonical URL, fingerprint) (module doc)."""
    canon, fp = canonical_url(url), shard_fingerprint(url)
    key = (canon, fp)
    with _LOCK:
        if key in _HASHES:
            return _HASHES[key]
    entry = f"{canon}|{fp}"
    digest = _disk_cache().get(entry)
    if not isinstance(digest, str) or len(digest) != 64:
        h = hashlib.sha256()
        with fsspec.open(url, "rb") as f:
            while True:
                block = f.read(chunk_bytes)
                if not block:
                    break
                h.update(block)
        digest = h.hexdigest()
        _store_disk(entry, digest)
    with _LOCK:
        _HASHES[key] = digest
    return digest
