"""Write one input shard's outputs (three Parquet files) and commit them exactly once.

Protocol (docs/formats.md, "Commit"): every attempt writes under `<root>/_staging/<shard>.<attempt>/`;
`commit()` renames the three files to `<root>/<table>/<shard>.parquet` and then writes
`<root>/manifests/<shard>.json` (temp name + rename) LAST. A shard is committed iff its
manifest exists; readers (`open_output`) only read committed shards, and a rerun overwrites
any files an interrupted attempt renamed before its manifest.
"""

from __future__ import annotations

import json
import time
import uuid

import fsspec
import pyarrow as pa
import pyarrow.parquet as pq

from egomono4d.io.outputs import (
    MANIFEST_DIR,
    SCHEMA_VERSION,
    SCHEMAS,
    TABLES,
    ClipResult,
    clips_batch,
    file_metadata,
    frames_batch,
    tracks_batch,
)


def join_url(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *parts])


def manifest_url(root: str, shard_id: str) -> str:
    return join_url(root, MANIFEST_DIR, f"{shard_id}.json")


def read_manifest(root: str, shard_id: str) -> dict | None:
    fs, path = fsspec.core.url_to_fs(manifest_url(root, shard_id))
    if not fs.exists(path):
        return None
    with fs.open(path, "rb") as f:
        return json.loads(f.read())


def write_json_atomic(url: str, obj: object) -> None:
    """Write JSON to `url` via a temporary name and a rename."""
    fs, path = fsspec.core.url_to_fs(url)
    parent = path.rsplit("/", 1)[0]
    fs.makedirs(parent, exist_ok=True)
    tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
    with fs.open(tmp, "wb") as f:
        f.write(json.dumps(obj, indent=2, sort_keys=True, default=str).encode())
    fs.mv(tmp, path)


class ShardOutputWriter:
    """Accumulate one shard's clips into its three Parquet files (buffered row groups).

    root: output root URL; shard_id: the shard's output name; spec_hash / depth_units go
    into each file's metadata. Call `add_clip` / `add_failure` per clip, then `commit()`
    (or `abort()`).
    """

    def __init__(
        self,
        root: str,
        shard_id: str,
        *,
        spec_hash: str,
        depth_units: str,
        include_points: bool = False,
        row_group_bytes: int = 64 * 1024 * 1024,
        compression: str = "zstd",
        extra_metadata: dict | None = None,
    ):
        self.root = root.rstrip("/")
        self.shard_id = shard_id
        self.spec_hash = spec_hash
        self.include_points = include_points
        self.row_group_bytes = row_group_bytes
        self.attempt = uuid.uuid4().hex[:12]
        self.fs, root_path = fsspec.core.url_to_fs(self.root)
        self._root_path = root_path.rstrip("/")
        self._staging = f"{self._root_path}/_staging/{shard_id}.{self.attempt}"
        self.fs.makedirs(self._staging, exist_ok=True)
        self._writers: dict[str, pq.ParquetWriter] = {}
        self._files = {}
        for table in TABLES:
            schema = SCHEMAS[table].with_metadata(
                file_metadata(table, spec_hash=spec_hash, depth_units=depth_units, extra=extra_metadata)
            )
            f = self.fs.open(f"{self._staging}/{table}.parquet", "wb")
            self._files[table] = f
            self._writers[table] = pq.ParquetWriter(f, schema, compression=compression)
        self._buffers: dict[str, list[pa.RecordBatch]] = {t: [] for t in TABLES}
        self._buffered_bytes: dict[str, int] = dict.fromkeys(TABLES, 0)
        self.rows: dict[str, int] = dict.fromkeys(TABLES, 0)
        self.keys_ok: list[str] = []
        self.keys_failed: list[str] = []
        self.num_frames = 0

    def _append(self, table: str, batch: pa.RecordBatch) -> None:
        if batch.num_rows == 0:
            return
        self._buffers[table].append(batch)
        self._buffered_bytes[table] += batch.nbytes
        self.rows[table] += batch.num_rows
        if self._buffered_bytes[table] >= self.row_group_bytes:
            self._flush(table)

    def _flush(self, table: str) -> None:
        if self._buffers[table]:
            tbl = pa.Table.from_batches(self._buffers[table])
            self._writers[table].write_table(tbl, row_group_size=max(1, tbl.num_rows))
        self._buffers[table] = []
        self._buffered_bytes[table] = 0

    def add_clip(self, result: ClipResult, row: dict) -> None:
        """One reconstructed clip: its frames and tracks rows, and its `clips` row (`clip_row(...)`)."""
        if result.key in self.keys_ok or result.key in self.keys_failed:
            raise ValueError(f"clip {result.key!r} added twice to shard {self.shard_id}")
        self._append("frames", frames_batch(result, include_points=self.include_points))
        self._append("tracks3d", tracks_batch(result))
        self._append("clips", clips_batch([row]))
        self.keys_ok.append(result.key)
        self.num_frames += int(result.depths.shape[0])

    def add_failure(self, row: dict) -> None:
        """A clip that failed validation or reconstruction: only its `clips` row (status failed)."""
        key = row["clip_key"]
        if key in self.keys_ok or key in self.keys_failed:
            raise ValueError(f"clip {key!r} added twice to shard {self.shard_id}")
        self._append("clips", clips_batch([row]))
        self.keys_failed.append(key)

    def _close_files(self) -> None:
        for table in TABLES:
            self._flush(table)
            self._writers[table].close()
            self._files[table].close()

    def commit(self, manifest_extra: dict | None = None) -> dict:
        """Rename the files into place, then write the manifest (last). Returns the manifest."""
        self._close_files()
        sizes = {}
        for table in TABLES:
            final_dir = f"{self._root_path}/{table}"
            self.fs.makedirs(final_dir, exist_ok=True)
            src = f"{self._staging}/{table}.parquet"
            sizes[table] = int(self.fs.size(src))
            self.fs.mv(src, f"{final_dir}/{self.shard_id}.parquet")
        try:
            self.fs.rm(self._staging, recursive=True)
        except FileNotFoundError:
            pass
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "shard_id": self.shard_id,
            "spec_hash": self.spec_hash,
            "attempt": self.attempt,
            "committed_at": time.time(),
            "files": {t: f"{t}/{self.shard_id}.parquet" for t in TABLES},
            "bytes": sizes,
            "rows": dict(self.rows),
            "num_frames": self.num_frames,
            "clips_ok": list(self.keys_ok),
            "clips_failed": list(self.keys_failed),
        }
        manifest.update(manifest_extra or {})
        write_json_atomic(manifest_url(self.root, self.shard_id), manifest)
        return manifest

    def abort(self) -> None:
        """Drop this attempt's staging files."""
        try:
            for table in TABLES:
                self._writers[table].close()
                self._files[table].close()
        except Exception:
            pass
        try:
            self.fs.rm(self._staging, recursive=True)
        except FileNotFoundError:
            pass
