"""Per-shard committers: actors that write one shard attempt's tables as its clips finish, then commit."""

from __future__ import annotations

import os

import ray

from service.stages import describe_exception

COMMITTER_MEMORY = 256 * 1024 * 1024  # declared to Ray: the writer's buffered row groups (flushed by bytes)


@ray.remote(max_restarts=0)
class ShardCommitter:
    """Writes one shard attempt's Parquet files as its clips finish, then commits (manifest last).
    Reused for the next shard after a commit (`begin`), so shards cost no process start-up.

    `add([finished_ref])` takes the finish task's result *by reference* and resolves it here: an
    upstream failure (a lost replica or worker) comes back as `{"retry": reason}` for that clip
    alone, so only an error of this actor itself fails the shard attempt."""

    def __init__(self):
        self.writer = None
        self.url = None
        self.begin_error = None

    def pid(self) -> int:
        return os.getpid()

    def begin(self, sink, shard: str, url: str, fingerprint: str, depth_units: str, include_points: bool) -> None:
        """Start an attempt of `shard` through the job's sink (`egomono4d.io.OutputSink`: staging, commit
        protocol, lease fence, duplicate-key check at commit)."""
        if self.writer is not None:
            self.writer.abort()
        self.url = url
        self.writer = None
        try:
            self.writer = sink.shard_writer(shard, depth_units=depth_units, include_points=include_points,
                                            input_url=url, fingerprint=fingerprint)
            self.begin_error = None
        except Exception as exc:  # e.g. an unwritable output: reported by the next add/commit
            self.begin_error = f"cannot open the output files of {shard} under {sink.root}: {type(exc).__name__}: {exc}"
            raise

    def _writer(self):
        if self.writer is None:
            raise RuntimeError(self.begin_error or "committer used before begin()")
        return self.writer

    def add(self, finished) -> dict:
        if isinstance(finished, list):  # [ObjectRef] of a finish task: resolve here, isolate its failure
            try:
                finished = ray.get(finished[0])
            except Exception as exc:
                return {"retry": describe_exception(exc)["error"]}
        if isinstance(finished, dict):  # a failure row
            self._writer().add_failure(finished)
            return {"ok": False, "frames": 0}
        result, row = finished
        refused = self._writer().add_clip(result, row)
        if refused is not None:  # values the table cannot store (e.g. beyond float16): stored as failed
            return {"ok": False, "frames": 0, "reason": refused.reason}
        return {"ok": True, "frames": int(result.depths.shape[0])}

    def commit(self, extra: dict) -> dict:
        manifest = self._writer().commit(dict(extra))
        self.writer = None
        return manifest

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()
            self.writer = None
