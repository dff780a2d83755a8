"""Write one input shard's outputs (three Parquet files) and commit them exactly once.

The files are those of one `egomono4d.commit.attempt.ShardAttempt` (its module doc gives the commit
protocol per filesystem: local stage + fsync + rename, object stores' invisible uploads completed at
commit, manifest `<root>/manifests/<shard>.json` LAST; docs/formats.md, "Commit protocol").

Rows are buffered per table and flushed as row groups by bytes: at most `max_buffer_bytes` in all
(default `row_group_bytes`) are held at once (`buffered_bytes`; `memory_bytes()` for a committer's
declared memory).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.parquet as pq

from egomono4d.commit.attempt import ShardAttempt
from egomono4d.io.failures import ClipFailure, ClipValidationError
from egomono4d.io.outputs import (
    SCHEMAS,
    TABLES,
    ClipResult,
    clips_batch,
    file_metadata,
    frames_batch,
    tracks_batch,
)

if TYPE_CHECKING:
    from egomono4d.commit.sink import OutputSink

__all__ = ["ShardOutputWriter"]


class ShardOutputWriter:
    """Accumulate one shard's clips into its three Parquet files; `commit()` once (or `abort()`).

    root: output root URL; shard_id: the shard's output name (`egomono4d.io.identity.shard_id`);
    spec_hash / depth_units go into each file's metadata. sink: the `OutputSink` holding the
    output's lease (commit then checks the lease and job-wide clip-key uniqueness); input_url /
    fingerprint: the input shard's canonical URL and `shard_fingerprint` (recorded in the manifest).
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
        max_buffer_bytes: int | None = None,
        compression: str = "zstd",
        extra_metadata: dict | None = None,
        sink: OutputSink | None = None,
        input_url: str = "",
        fingerprint: str = "",
    ):
        self.root = root.rstrip("/")
        self.shard_id = shard_id
        self.spec_hash = spec_hash
        self.include_points = include_points
        self.row_group_bytes = row_group_bytes
        self.max_buffer_bytes = max_buffer_bytes or row_group_bytes
        self.sink = sink
        self.input_url = input_url
        self.fingerprint = fingerprint
        self._attempt = ShardAttempt(self.root, shard_id, sink=sink)
        self.attempt = self._attempt.attempt
        self.mode = self._attempt.mode
        self._writers: dict[str, pq.ParquetWriter] = {}
        for table in TABLES:
            schema = SCHEMAS[table].with_metadata(
                file_metadata(table, spec_hash=spec_hash, depth_units=depth_units, extra=extra_metadata)
            )
            f = self._attempt.open(f"{table}/{shard_id}.parquet", name=table)
            self._writers[table] = pq.ParquetWriter(f, schema, compression=compression)
        self._buffers: dict[str, list[pa.RecordBatch]] = {t: [] for t in TABLES}
        self._buffered: dict[str, int] = dict.fromkeys(TABLES, 0)
        self.rows: dict[str, int] = dict.fromkeys(TABLES, 0)
        self.keys_ok: list[str] = []
        self.keys_failed: list[str] = []
        self._keys: set[str] = set()
        self.num_frames = 0
        self.closed = False

    # -- memory
    @property
    def buffered_bytes(self) -> int:
        """Arrow bytes held in memory now (flushed as row groups beyond `max_buffer_bytes`)."""
        return sum(self._buffered.values())

    @staticmethod
    def memory_bytes(row_group_bytes: int = 64 * 1024 * 1024, max_buffer_bytes: int | None = None) -> int:
        """Peak memory of one writer: its buffers, one encoded row group, and the upload buffers of its
        three files on object stores (16 MB parts each) — what a committer declares to Ray."""
        return int((max_buffer_bytes or row_group_bytes) * 2 + 64 * 1024 * 1024)

    def _append(self, table: str, batch: pa.RecordBatch) -> None:
        if batch.num_rows == 0:
            return
        self._buffers[table].append(batch)
        self._buffered[table] += batch.nbytes
        self.rows[table] += batch.num_rows
        if self._buffered[table] >= self.row_group_bytes:
            self._flush(table)
        while self.buffered_bytes > self.max_buffer_bytes:
            self._flush(max(self._buffered, key=self._buffered.get))

    def _flush(self, table: str) -> None:
        if self._buffers[table]:
            tbl = pa.Table.from_batches(self._buffers[table])
            self._writers[table].write_table(tbl, row_group_size=max(1, tbl.num_rows))
        self._buffers[table] = []
        self._buffered[table] = 0

    def _claim(self, key: str) -> None:
        if key in self._keys:
            raise ValueError(f"clip {key!r} added twice to shard {self.shard_id}")
        self._keys.add(key)

    def add_clip(self, result: ClipResult, row: dict) -> ClipFailure | None:
        """One reconstructed clip: its frames and tracks rows, and its `clips` row (`clip_row(...)`).

        Returns None when stored, or the clip's `ClipFailure` when its values cannot be stored
        (e.g. depth beyond float16 range): then its `clips` row is written as failed instead."""
        try:
            frames = frames_batch(result, include_points=self.include_points)
            tracks = tracks_batch(result)
        except ClipValidationError as exc:
            failure = ClipFailure.from_exception(result.key, exc, stage="commit", shard_id=self.shard_id)
            self.add_failure(dict(row, status="failed", error=failure.reason))
            return failure
        self._claim(result.key)
        self._append("frames", frames)
        self._append("tracks3d", tracks)
        self._append("clips", clips_batch([row]))
        self.keys_ok.append(result.key)
        self.num_frames += int(result.depths.shape[0])
        return None

    def add_failure(self, row: dict) -> None:
        """A clip that failed validation or reconstruction: only its `clips` row (status failed)."""
        self._claim(row["clip_key"])
        self._append("clips", clips_batch([row]))
        self.keys_failed.append(row["clip_key"])

    # -- commit
    def _close_files(self) -> None:
        for table in TABLES:
            self._flush(table)
            self._writers[table].close()
        self._attempt.close_files()
        self.closed = True

    def commit(self, manifest_extra: dict | None = None) -> dict:
        """Publish the three files, then write the manifest (last). Returns the manifest.

        Raises `DuplicateClipError` (a clip key already committed by another shard; nothing is
        committed) or `LeaseLostError` (another driver took the output over)."""
        if self._attempt.state in ("committed", "aborted"):
            raise RuntimeError(f"shard {self.shard_id}: writer already committed or aborted")
        if not self.closed:
            self._close_files()
        manifest = {
            "spec_hash": self.spec_hash,
            "rows": dict(self.rows),
            "num_frames": self.num_frames,
            "clips_ok": list(self.keys_ok),
            "clips_failed": list(self.keys_failed),
            "input_url": self.input_url,
            "fingerprint": self.fingerprint,
        }
        manifest.update(manifest_extra or {})
        return self._attempt.commit(manifest, keys=self.keys_ok + self.keys_failed)

    def abort(self) -> None:
        """Drop this attempt: nothing of it becomes visible."""
        if not self.closed:
            self.closed = True
            for table in TABLES:
                try:
                    self._writers[table].close()
                except Exception:
                    pass
        self._attempt.abort()
