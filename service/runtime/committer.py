"""Per-shard committers: actors that write one shard attempt's tables as its clips finish, then commit."""

from __future__ import annotations

import os

import ray

from egomono4d.commit import ShardOutputWriter
from service.runtime.errors import describe_exception
from service.runtime.kinds import kind_named
from service.runtime.records import ClipAck, ClipRetry

# Declared to Ray per committer: the writer's own bound (`ShardOutputWriter.memory_bytes()`: its buffers,
# one encoded row group, object-store upload buffers; 192 MB at the default 64 MB row groups) plus a margin
# for the actor's own objects (the finish results it resolves before the writer buffers them: one clip's
# arrays at a time per `add`, a few MB at model resolution) and pyarrow's transient copies.
COMMITTER_MARGIN_BYTES = 64 * 1024 * 1024
COMMITTER_MEMORY = ShardOutputWriter.memory_bytes() + COMMITTER_MARGIN_BYTES


@ray.remote(max_restarts=0)
class ShardCommitter:
    """Writes one shard attempt's Parquet files as its clips finish, then commits (manifest last).
    Reused for the next shard after a commit (`begin`), so shards cost no process start-up.

    `add([finished_ref])` takes the finish task's result *by reference* and resolves it here: an
    upstream failure (a lost replica or worker) comes back as `ClipRetry(reason)` for that clip
    alone, so only an error of this actor itself fails the shard attempt."""

    def __init__(self):
        self.writer = None
        self.url = None
        self.begin_error = None

    def pid(self) -> int:
        return os.getpid()

    def begin(self, sink, shard: str, url: str, fingerprint: str, kind: str, options: dict) -> None:
        """Start an attempt of `shard` through the job's sink (`egomono4d.commit.OutputSink`: staging, commit
        protocol, lease fence, duplicate-key check at commit) with the writer of job kind `kind`
        (`service.runtime.kinds`: Parquet tables, side-car label tars, ...; `options` = its `writer_options`)."""
        if self.writer is not None:
            self.writer.abort()
        self.url = url
        self.writer = None
        self.kind = kind_named(kind)
        try:
            self.writer = self.kind.open_writer(sink, shard, input_url=url, fingerprint=fingerprint, **options)
            self.begin_error = None
        except Exception as exc:  # e.g. an unwritable output: reported by the next add/commit
            self.begin_error = f"cannot open the output files of {shard} under {sink.root}: {type(exc).__name__}: {exc}"
            raise

    def _writer(self):
        if self.writer is None:
            raise RuntimeError(self.begin_error or "committer used before begin()")
        return self.writer

    def add(self, finished) -> ClipAck | ClipRetry:
        """One clip: a finish result (result, row), a failure row (dict), or [ObjectRef] of a finish task."""
        if isinstance(finished, list):  # [ObjectRef] of a finish task: resolve here, isolate its failure
            try:
                finished = ray.get(finished[0])
            except Exception as exc:
                return ClipRetry(describe_exception(exc)["error"])
        if isinstance(finished, dict):  # a failure row
            self._writer().add_failure(finished)
            return ClipAck(ok=False)
        result, row = finished
        refused = self._writer().add_clip(result, row)
        if refused is not None:  # values the table cannot store (e.g. beyond float16): stored as failed
            return ClipAck(ok=False, refused=refused.reason)
        return ClipAck(ok=True, frames=self.kind.num_frames(result))

    def add_many(self, finished: list) -> list[ClipAck | ClipRetry]:
        """`add([ref])` for each finish-task ref of one replica call's clips of this shard, in order:
        one Ray call and one ack list instead of one per clip; each clip's failure stays its own."""
        return [self.add([ref]) for ref in finished]

    def commit(self, extra: dict) -> dict:
        manifest = self._writer().commit(dict(extra))
        self.writer = None
        return manifest

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()
            self.writer = None
