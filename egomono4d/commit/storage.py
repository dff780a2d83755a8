"""Durable small writes on any fsspec filesystem (local disk vs object stores).

Local: write a temporary file in the same folder, fsync it, `os.replace` it into place, fsync the
folder (the rename survives a power cut). Object stores: one PUT of the whole object (atomic per
object: a reader sees the old or the new object, never a part; no temporary object, since a
rename there is a copy + delete).
"""

from __future__ import annotations

import json
import os
import uuid

import fsspec

from egomono4d.io.identity import PROTOCOL_ALIASES


def is_local(fs) -> bool:
    proto = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
    return PROTOCOL_ALIASES.get(proto, proto) == "file"


def fsync_dir(path: str) -> None:
    """fsync a local directory (its entries: renames and new files) — no-op where unsupported."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: str) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def write_bytes_atomic(url: str, data: bytes) -> None:
    """Replace the file at `url` by `data` atomically and durably (module doc)."""
    fs, path = fsspec.core.url_to_fs(url)
    parent = path.rsplit("/", 1)[0] if "/" in path else ""
    if is_local(fs):
        if parent:
            os.makedirs(parent, exist_ok=True)
        tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(parent or ".")
        return
    if parent:
        fs.makedirs(parent, exist_ok=True)
    fs.pipe_file(path, data)


def write_json_atomic(url: str, obj: object) -> None:
    """`write_bytes_atomic` of indented, key-sorted JSON."""
    write_bytes_atomic(url, json.dumps(obj, indent=2, sort_keys=True, default=str).encode())
