"""Reading a job output's committed JSON: `job.json`, manifests (`<root>/_manifests/<shard>.json`).

A manifest is the commit record of one shard (written last by `egomono4d.commit`); readers
(`egomono4d.io.open_output`, the label reader, a dry run) trust only shards that have one. An unreadable
manifest (empty, corrupt JSON, not a manifest of its shard) means "not committed".
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor

import fsspec

from egomono4d.io.outputs import MANIFEST_DIR

__all__ = ["join_url", "manifest_url", "parse_json", "read_json", "read_manifest", "read_manifests", "with_protocol"]


def join_url(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *parts])


def manifest_url(root: str, shard_id: str) -> str:
    return join_url(root, MANIFEST_DIR, f"{shard_id}.json")


def read_manifest(root: str, shard_id: str) -> dict | None:
    """The committed manifest of a shard, or None when absent OR unreadable (empty, corrupt JSON):
    an unreadable manifest means "not committed" (`OutputSink.manifest_state` gives the reason)."""
    obj, _err = read_json(manifest_url(root, shard_id))
    return obj if isinstance(obj, dict) and "shard_id" in obj else None


def read_json(url: str) -> tuple[object | None, str | None]:
    """(object, None), (None, None) when absent, or (None, reason) when the file is empty/corrupt."""
    fs, path = fsspec.core.url_to_fs(url)
    try:
        with fs.open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        return None, None
    return parse_json(url, raw)


def with_protocol(root: str, path: str) -> str:
    return f"{root.split('://')[0]}://{path}" if "://" in root else path


def parse_json(url: str, raw) -> tuple[object | None, str | None]:
    """`read_json`'s answer for bytes already fetched (or the exception fetching them raised)."""
    if isinstance(raw, FileNotFoundError) or raw is None:
        return None, None
    if isinstance(raw, BaseException):
        return None, f"{url}: unreadable ({type(raw).__name__}: {raw})"
    if not raw.strip():
        return None, f"{url}: empty file ({len(raw)} bytes)"
    try:
        return json.loads(raw), None
    except (ValueError, UnicodeDecodeError) as exc:
        return None, f"{url}: not valid JSON ({exc})"


def read_manifests(root: str, *, max_workers: int = 32) -> tuple[dict[str, dict], list[str]]:
    """({shard_id: manifest} of every valid manifest under root, [problem per corrupt one]), in parallel."""
    fs, path = fsspec.core.url_to_fs(root.rstrip("/"))
    mdir = f"{path.rstrip('/')}/{MANIFEST_DIR}"
    try:
        names = [n for n in fs.ls(mdir, detail=False) if n.endswith(".json")]
    except FileNotFoundError:
        return {}, []
    names.sort()

    def load(name: str):
        return name, read_json(with_protocol(root, name))

    if getattr(fs, "async_impl", False) and names:  # s3fs/gcsfs: one batched, concurrent request set
        raw = fs.cat(names, on_error="return")
        loaded = [(name, parse_json(with_protocol(root, name), raw.get(name))) for name in names]
    else:
        with ThreadPoolExecutor(max_workers=max(1, min(max_workers, len(names) or 1))) as pool:
            loaded = list(pool.map(load, names))
    manifests, problems = {}, []
    for name, (obj, err) in loaded:
        sid = os.path.basename(name)[: -len(".json")]
        if err is not None:
            problems.append(f"corrupt manifest {err}")
        elif not isinstance(obj, dict) or obj.get("shard_id") != sid or not isinstance(obj.get("clips_ok"), list):
            problems.append(f"corrupt manifest {name}: not a manifest of {sid}")
        else:
            manifests[sid] = obj
    return manifests, problems
