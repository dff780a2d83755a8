"""B's output sink on a real S3 protocol server (moto): the manifest is the commit point. An
attempt in progress or aborted leaves nothing a glob reader can see; a commit publishes whole
files, then the manifest; a redo of a shard replaces its files (nothing superseded is visible)."""

from __future__ import annotations

import json

import fsspec
import numpy as np
import pyarrow.parquet as pq

from egomono4d.commit import open_sink
from egomono4d.io import ClipResult, clip_row, open_output


def _result(key: str, value: float) -> ClipResult:
    t, h, w = 3, 8, 8
    return ClipResult(
        key=key,
        depths=np.full((t, h, w), value, np.float32),
        confidence=np.ones((t, h, w), np.float32),
        intrinsics=np.tile(np.eye(3), (t, 1, 1)),
        extrinsics=np.tile(np.eye(4), (t, 1, 1)),
        flying=np.zeros((t, h, w), bool),
    )


def _write(sink, shard: str, key: str, value: float):
    writer = sink.shard_writer(shard, depth_units="metric")
    assert writer.add_clip(_result(key, value), clip_row(key, shard, "ok", num_frames=3)) is None
    return writer


def _glob(fs, root: str, table: str = "frames") -> list[str]:
    fs.invalidate_cache()
    return sorted(fs.glob(f"{root}/{table}/*.parquet"))


def test_s3_commit_point_abort_and_redo(s3_bucket):
    fs = fsspec.filesystem("s3")
    root = f"{s3_bucket}/out"
    sink = open_sink(f"s3://{root}", spec_hash="h1", spec={"name": "t"})
    try:
        first = _write(sink, "s0", "clip-a", 1.0)
        assert _glob(fs, root) == [] and open_output(f"s3://{root}").keys() == []  # in progress: invisible
        first.commit()
        assert _glob(fs, root) == [f"{root}/frames/s0.parquet"]
        manifest = json.loads(fs.cat_file(f"{root}/manifests/s0.json"))
        assert manifest["clips_ok"] == ["clip-a"] and manifest["commit_mode"] == "deferred"

        aborted = _write(sink, "s1", "clip-b", 2.0)
        aborted.abort()
        assert _glob(fs, root) == [f"{root}/frames/s0.parquet"]  # nothing of the aborted attempt
        assert not fs.exists(f"{root}/manifests/s1.json")

        redo = _write(sink, "s0", "clip-a", 3.0)  # the same shard again: replaces, one file per shard
        assert _glob(fs, root) == [f"{root}/frames/s0.parquet"]
        redo.commit()
        with fs.open(f"{root}/frames/s0.parquet", "rb") as handle:  # an independent reader: pyarrow
            depth = pq.read_table(handle, columns=["depth"]).column("depth")[0].as_py()
        assert np.frombuffer(depth, "<f2")[0] == 3.0  # the redo, not the superseded attempt
        assert open_output(f"s3://{root}").keys() == ["clip-a"]

        crashed = _write(sink, "s2", "clip-c", 4.0)  # never committed nor aborted: a crashed attempt
    finally:
        sink.close()
    assert _glob(fs, root) == [f"{root}/frames/s0.parquet"]  # the crashed upload stays invisible
    reopened = open_sink(f"s3://{root}", spec_hash="h1", spec={"name": "t"})  # sweeps leftovers
    try:
        assert _glob(fs, root, "clips") == [f"{root}/clips/s0.parquet"]
        assert reopened.committed_keys() == {"clip-a": "s0"}
    finally:
        reopened.close()
        crashed.abort()  # release the open upload while the test's credentials are still set
