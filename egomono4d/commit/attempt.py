"""`ShardAttempt`: one attempt at a shard's output files, committed exactly once (any file format).

The Parquet writer (`ShardOutputWriter`) and other job kinds' side-car files use it. The manifest
`<root>/manifests/<shard>.json` is the single commit point, written LAST. Per filesystem:

- local disk: files are written under `<root>/_staging/<shard>.<attempt>/`; `commit()` fsyncs
  each, `os.replace`s it to its final name, fsyncs the final folders, then writes the manifest
  (temporary file, fsync, rename, fsync `manifests/`).
- object stores (`s3`, `gs`, `abfs`, ...): files stream straight to their final names with fsspec's
  `autocommit=False` (an uncompleted multipart/resumable upload: invisible, nothing copied);
  `commit()` completes the uploads and then PUTs the manifest; `abort()` discards them.
- other filesystems (e.g. `memory://`): staging files moved into place at commit.

Before publishing, `commit()` checks (through the sink) that its clip keys are not committed by
another shard (`DuplicateClipError`) and that this driver still holds the lease (`LeaseLostError`);
either way nothing of the attempt becomes visible.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from typing import IO, TYPE_CHECKING

import fsspec

from egomono4d import __version__
from egomono4d.commit.storage import fsync_dir, is_local, write_json_atomic
from egomono4d.io.outputs import MANIFEST_DIR, SCHEMA_VERSION

if TYPE_CHECKING:
    from egomono4d.commit.sink import OutputSink

DEFERRED_PROTOCOLS = ("s3", "s3a", "gs", "gcs", "abfs", "az", "adl", "oci", "r2")
STAGING_DIR = "_staging"
UPLOAD_BLOCK_BYTES = 16 * 1024 * 1024


def commit_mode(fs) -> str:
    """`local` (stage + fsync + rename) | `deferred` (invisible upload completed at commit) | `staged`."""
    if is_local(fs):
        return "local"
    proto = fs.protocol if isinstance(fs.protocol, str) else fs.protocol[0]
    return "deferred" if proto in DEFERRED_PROTOCOLS else "staged"


class ShardAttempt:
    """The files of one attempt of `shard_id` under `root` (module doc). `open(relpath)` each file,
    write it, then `commit(manifest)` once, or `abort()`."""

    def __init__(self, root: str, shard_id: str, *, sink: OutputSink | None = None):
        self.root = root.rstrip("/")
        self.shard_id = shard_id
        self.sink = sink
        self.attempt = uuid.uuid4().hex[:12]
        self.fs, root_path = fsspec.core.url_to_fs(self.root)
        self._root_path = root_path.rstrip("/")
        self.mode = commit_mode(self.fs)
        self.staging = f"{self._root_path}/{STAGING_DIR}/{shard_id}.{self.attempt}"
        self._open: dict[str, tuple[str, IO[bytes], str, str]] = {}  # name -> (relpath, handle, final, staged)
        self.state = "open"  # open -> closed -> committed | aborted

    def open(self, relpath: str, *, name: str | None = None) -> IO[bytes]:
        """A writable binary file that will become `<root>/<relpath>` at commit. `name` keys it in the
        manifest's `files`/`bytes` (default: relpath)."""
        if self.state != "open":
            raise RuntimeError(f"shard {self.shard_id}: attempt already {self.state}")
        name = name or relpath
        final = f"{self._root_path}/{relpath}"
        staged = f"{self.staging}/{relpath}"
        if self.mode == "local":
            os.makedirs(os.path.dirname(staged), exist_ok=True)
            handle = open(staged, "wb")
        elif self.mode == "deferred":
            self.fs.makedirs(final.rsplit("/", 1)[0], exist_ok=True)
            # 16 MB parts: bounded upload buffers (3 files = 48 MB), up to 160 GB per file (10,000 parts)
            handle = self.fs.open(final, "wb", autocommit=False, block_size=UPLOAD_BLOCK_BYTES)
        else:
            self.fs.makedirs(staged.rsplit("/", 1)[0], exist_ok=True)
            handle = self.fs.open(staged, "wb")
        self._open[name] = (relpath, handle, final, staged)
        return handle

    def close_files(self) -> None:
        """Finish writing (local: fsync each file); nothing becomes visible yet."""
        if self.state != "open":
            return
        for _rel, handle, _final, _staged in self._open.values():
            if self.mode == "local":
                handle.flush()
                os.fsync(handle.fileno())  # data durable before it is renamed into place
            handle.close()  # deferred: uploads the last part, the object stays invisible
        self.state = "closed"

    def _publish(self) -> dict[str, int]:
        sizes = {}
        if self.mode == "local":
            folders = []
            for name, (_rel, _h, final, staged) in self._open.items():
                sizes[name] = os.path.getsize(staged)
                os.makedirs(os.path.dirname(final), exist_ok=True)
                os.replace(staged, final)
                folders.append(os.path.dirname(final))
            for folder in dict.fromkeys(folders):
                fsync_dir(folder)
            shutil.rmtree(self.staging, ignore_errors=True)
        elif self.mode == "deferred":
            for _rel, handle, _final, _staged in self._open.values():
                handle.commit()  # completes the upload: the object appears whole
            for name, (_rel, _h, final, _staged) in self._open.items():
                sizes[name] = int(self.fs.size(final))
        else:
            for name, (_rel, _h, final, staged) in self._open.items():
                sizes[name] = int(self.fs.size(staged))
                self.fs.makedirs(final.rsplit("/", 1)[0], exist_ok=True)
                self.fs.mv(staged, final)
            try:
                self.fs.rm(self.staging, recursive=True)
            except FileNotFoundError:
                pass
        return sizes

    def commit(self, manifest: dict, *, keys: list[str] | None = None) -> dict:
        """Publish the files, then write the manifest LAST; returns it. `manifest` must hold
        "clips_ok" / "clips_failed" key lists; this adds shard_id, attempt, files, bytes, committed_at,
        commit_mode, writer, schema and package versions. `keys` (default: ok + failed) are checked
        for job-wide uniqueness first."""
        if self.state in ("committed", "aborted"):
            raise RuntimeError(f"shard {self.shard_id}: attempt already {self.state}")
        self.close_files()
        if keys is None:
            keys = [*manifest.get("clips_ok", []), *manifest.get("clips_failed", [])]
        try:
            if self.sink is not None:
                self.sink.check_unique(self.shard_id, list(keys))
                self.sink.verify_lease()
        except BaseException:
            self.abort()
            raise
        sizes = self._publish()
        out = {"schema_version": SCHEMA_VERSION, **manifest}
        out.update(
            shard_id=self.shard_id,
            attempt=self.attempt,
            committed_at=time.time(),
            files={name: rel for name, (rel, _h, _f, _s) in self._open.items()},
            bytes=sizes,
            commit_mode=self.mode,
            writer=self.sink.owner if self.sink is not None else "",
            egomono4d_version=__version__,
        )
        out.setdefault("clips_ok", [])
        out.setdefault("clips_failed", [])
        write_json_atomic(f"{self.root}/{MANIFEST_DIR}/{self.shard_id}.json", out)
        self.state = "committed"
        if self.sink is not None:
            self.sink.committed(self.shard_id, out)
        return out

    def abort(self) -> None:
        """Drop this attempt: nothing of it becomes visible."""
        if self.state in ("committed", "aborted"):
            return
        for _rel, handle, _final, _staged in self._open.values():
            if self.mode == "deferred":
                try:
                    handle.discard()  # aborts the multipart upload
                except Exception:
                    pass
                try:
                    handle.closed = True  # discarded: closing it (e.g. at garbage collection) must not upload
                except Exception:
                    pass
            else:
                try:
                    handle.close()
                except Exception:
                    pass
        if self.mode == "local":
            shutil.rmtree(self.staging, ignore_errors=True)
        elif self.mode == "staged":
            try:
                self.fs.rm(self.staging, recursive=True)
            except FileNotFoundError:
                pass
        self.state = "aborted"
