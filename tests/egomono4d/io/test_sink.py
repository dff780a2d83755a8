"""The sink that owns the output root (issue 9, items 7 and 8): single-writer lease, corrupt
manifests reported and redone, fsync before the manifest, uncommitted attempts invisible to
table globs (local disk, an fsspec memory:// store, and S3 served by moto — where attempts stream to
their final keys as uncompleted multipart uploads), job-wide unique clip keys, writability."""

from __future__ import annotations

import os
import time
import uuid

import fsspec
import numpy as np
import pyarrow.parquet as pq
import pytest

from egomono4d.commit import (
    DuplicateClipError,
    LeaseHeldError,
    LeaseLostError,
    OutputNotWritableError,
    ShardOutputWriter,
    ShardStatus,
    SpecChangedError,
    check_writable,
    open_sink,
)
from egomono4d.io import ClipFailure, clip_row, open_output
from tests.egomono4d.io.test_outputs import make_result


@pytest.fixture(params=["local", "memory", "s3"])
def root(request, tmp_path):
    if request.param == "local":
        yield str(tmp_path / "out")
    elif request.param == "s3":
        yield f"s3://{request.getfixturevalue('s3_bucket')}/out"
    else:
        url = f"memory://sink-{uuid.uuid4().hex[:8]}/out"
        yield url
        fs, path = fsspec.core.url_to_fs(url)
        fs.rm(path.rsplit("/", 1)[0], recursive=True)


def glob(root: str, pattern: str) -> list[str]:
    fs, path = fsspec.core.url_to_fs(root)
    fs.invalidate_cache()  # s3fs caches listings: ask the store
    return sorted(os.path.basename(p) for p in fs.glob(f"{path}/{pattern}"))


def write(sink, shard, keys, fingerprint="size=1;mtime_ns=1"):
    w = sink.shard_writer(shard, depth_units="metric", fingerprint=fingerprint, input_url=f"/in/{shard}.tar")
    for k in keys:
        assert w.add_clip(make_result(k), clip_row(k, shard, "ok")) is None
    return w


def test_two_drivers_second_refused_naming_owner_and_stale_lease_taken_over(root):
    first = open_sink(root, spec_hash="h", spec={}, owner="driver-A", lease_timeout_s=2.0, heartbeat=False, job="j1")
    first.heartbeat()
    with pytest.raises(LeaseHeldError) as info:
        open_sink(root, spec_hash="h", spec={}, owner="driver-B")
    msg = str(info.value)
    assert "driver-A" in msg and "job 'j1'" in msg and f"pid {os.getpid()}" in msg
    w = write(first, "s1", ["a"])  # the first driver is mid-attempt ...
    stale_at = first.lease.read()["heartbeat_at"] + 2.0
    time.sleep(max(0.0, stale_at - time.time()) + 0.1)  # ... and misses its heartbeats: the lease goes stale
    second = open_sink(root, spec_hash="h", spec={}, owner="driver-B", heartbeat=False)
    with pytest.raises(LeaseLostError, match="driver-A"):  # fenced: no manifest from the old owner
        w.commit()
    assert second.manifest_state("s1").status is ShardStatus.MISSING
    assert glob(root, "frames/*.parquet") == []
    write(second, "s1", ["a"]).commit()
    first.close()  # not the owner any more: leaves the new lease alone
    assert second.lease.read()["owner"] == "driver-B"
    second.close()
    assert second.lease.read() is None
    open_sink(root, spec_hash="h", spec={}, heartbeat=False).close()  # released: a third may start


def test_heartbeat_keeps_the_lease(tmp_path):
    sink = open_sink(str(tmp_path / "o"), spec_hash="h", spec={}, owner="A", lease_timeout_s=1.0)
    time.sleep(1.6)
    with pytest.raises(LeaseHeldError, match="owner A"):
        open_sink(str(tmp_path / "o"), spec_hash="h", spec={})
    sink.close()


def test_uncommitted_attempt_invisible_to_table_globs(root):
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    w = write(sink, "s1", ["a", "b"])
    assert glob(root, "*/*.parquet") == [] and glob(root, "manifests/*") == []
    w.commit()
    assert glob(root, "frames/*.parquet") == glob(root, "clips/*.parquet") == ["s1.parquet"]
    fs, path = fsspec.core.url_to_fs(root)
    with fs.open(f"{path}/frames/s1.parquet", "rb") as f:  # a third-party reader of the glob
        assert sorted(set(pq.read_table(f)["clip_key"].to_pylist())) == ["a", "b"]
    aborted = write(sink, "s2", ["c"])
    aborted.abort()
    assert glob(root, "frames/*.parquet") == ["s1.parquet"] and glob(root, "_staging/*") == []
    sink.close()
    assert open_output(root).keys() == ["a", "b"]


def test_duckdb_glob_sees_committed_only(tmp_path):
    duckdb = pytest.importorskip("duckdb")
    root = str(tmp_path / "out")
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    write(sink, "s1", ["a"]).commit()
    pending = write(sink, "s2", ["b"])
    pending._close_files()  # the attempt's data is complete on disk, its commit has not happened
    q = f"SELECT DISTINCT clip_key FROM read_parquet('{root}/frames/*.parquet') ORDER BY 1"
    assert duckdb.sql(q).fetchall() == [("a",)]
    sink.close()


def test_local_commit_fsyncs_data_and_dirs_before_the_manifest(tmp_path, monkeypatch):
    root = str(tmp_path / "out")
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    w = write(sink, "s1", ["a"])
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    w.commit()
    names = [(kind, os.path.relpath(p, root)) for kind, p in events]
    manifest_at = names.index(("replace", "manifests/s1.json"))
    assert manifest_at == len(names) - 2 and names[-1] == ("fsync", "manifests")  # manifest last, its dir synced
    before = names[:manifest_at]
    for table in ("frames", "tracks3d", "clips"):
        staged = f"_staging/s1.{w.attempt}/{table}/s1.parquet"
        synced = [i for i, (k, p) in enumerate(before) if k == "fsync" and p == staged]
        moved = before.index(("replace", f"{table}/s1.parquet"))
        assert synced and synced[0] < moved  # data durable before it is renamed into place
        assert ("fsync", table) in before[moved:]  # the rename itself made durable before the manifest
    assert any(k == "fsync" and p.startswith("manifests/s1.json.tmp") for k, p in before)
    sink.close()


@pytest.mark.parametrize("content", [b"", b"{not json", b'{"shard_id": "other", "clips_ok": []}'])
def test_corrupt_manifest_reported_and_redone(root, content):
    if root.startswith("s3://") and content:
        pytest.skip("one corrupt form is enough on the (slow) S3 server; the logic is filesystem-independent")
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    write(sink, "good", ["g"]).commit()
    write(sink, "s1", ["a"]).commit()
    fs, path = fsspec.core.url_to_fs(root)
    fs.pipe_file(f"{path}/manifests/s1.json", content)  # power cut / disk full / another tool
    state = sink.manifest_state("s1")
    assert state.status is ShardStatus.CORRUPT and "manifests/s1.json" in state.reason
    with pytest.warns(UserWarning, match="corrupt manifest .*s1.json"):
        out = open_output(root)  # old behaviour: crashed every later run and reader
    assert out.keys() == ["g"] and any("s1.json" in p for p in out.problems)
    sink.close()
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)  # the next run: sweeps, redoes s1
    assert glob(root, "frames/*.parquet") == ["good.parquet"]
    write(sink, "s1", ["a"]).commit()
    assert sink.is_committed("s1") and open_output(root).keys() == ["a", "g"]
    sink.close()


def test_changed_input_is_reported_and_redone(root):
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    write(sink, "s1", ["a"], fingerprint="size=10;mtime_ns=5").commit()
    assert sink.is_committed("s1", "size=10;mtime_ns=5")
    state = sink.manifest_state("s1", "size=12;mtime_ns=9")
    assert state.status is ShardStatus.CHANGED and "size=10;mtime_ns=5 -> size=12;mtime_ns=9" in state.reason
    fs, path = fsspec.core.url_to_fs(root)
    fs.pipe_file(f"{path}/manifests/s3.json", b"")
    states = sink.manifest_states({"s1": "size=10;mtime_ns=5", "s2": None, "s3": None})  # concurrent reads
    assert states["s1"].committed and states["s2"].status is ShardStatus.MISSING
    assert states["s3"].status is ShardStatus.CORRUPT and "s3.json: empty file" in states["s3"].reason
    sink.close()


def test_duplicate_clip_key_refused_naming_both_shards(root):
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    write(sink, "s1", ["a", "b"]).commit()
    with pytest.raises(DuplicateClipError, match=r"shard s2: duplicate clip keys 'b' \(already in shard s1\)"):
        sink.claim_keys("s2", ["b", "c"])
    sink.claim_keys("s3", ["d"])
    with pytest.raises(DuplicateClipError, match=r"'d' .already in shard s3"):
        sink.claim_keys("s4", ["d"])
    w = write(sink, "s2", ["b", "c"])
    with pytest.raises(DuplicateClipError, match="already in shard s1"):  # again at commit
        w.commit()
    assert not sink.is_committed("s2") and glob(root, "frames/*.parquet") == ["s1.parquet"]
    # another driver process (a fresh sink) sees the committed keys too
    sink.close()
    other = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    with pytest.raises(DuplicateClipError):
        write(other, "s5", ["a"]).commit()
    other.close()
    out = open_output(root)
    assert out.keys() == ["a", "b"] and out.problems == []


def test_open_output_sees_a_clip_once_even_in_old_outputs(tmp_path):
    root = str(tmp_path)
    for shard in ("s1", "s2"):  # a lease-less writer, as before keys were checked at commit
        w = ShardOutputWriter(root, shard, spec_hash="h", depth_units="metric")
        w.add_clip(make_result("dup"), clip_row("dup", shard, "ok"))
        w.commit()
    with pytest.warns(UserWarning, match="'dup' appears in shards s1 and s2"):
        out = open_output(root)  # old behaviour: ValueError, the whole output unreadable
    assert out.keys() == ["dup"] and out.clip("dup").depths.shape == (4, 12, 16)
    assert out.dataset("frames").count_rows() == 8  # lazy dataset over the committed files


def test_float16_overflow_fails_the_clip_not_the_shard(root):
    if root.startswith("s3://"):
        pytest.skip("filesystem-independent logic: local and memory:// cover it")
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    w = sink.shard_writer("s1", depth_units="up_to_scale")
    big = make_result("big")
    big.depths[1, 2, 3] = 1.0e5  # would have become inf in float16 without a word
    failure = w.add_clip(big, clip_row("big", "s1", "ok"))
    assert isinstance(failure, ClipFailure) and failure.key == "big"
    assert "big: depth value 100000 is beyond float16 range" in failure.reason
    assert w.add_clip(make_result("fine"), clip_row("fine", "s1", "ok")) is None
    m = w.commit()
    assert m["clips_ok"] == ["fine"] and m["clips_failed"] == ["big"]
    out = open_output(root)
    assert out.failed_keys() == ["big"]
    row = next(r for r in out.table("clips").to_pylist() if r["clip_key"] == "big")
    assert row["status"] == "failed" and "float16" in row["error"]
    assert np.isfinite(out.clip("fine").depths).all()
    sink.close()


def test_commit_buffers_are_bounded_by_bytes(tmp_path):
    w = ShardOutputWriter(str(tmp_path), "s", spec_hash="h", depth_units="metric", row_group_bytes=1 << 30,
                          max_buffer_bytes=20_000)
    peak = 0
    for i in range(6):
        w.add_clip(make_result(f"k{i}"), clip_row(f"k{i}", "s", "ok"))
        peak = max(peak, w.buffered_bytes)
    assert 0 < peak <= 20_000
    w.commit()
    assert pq.ParquetFile(str(tmp_path / "frames" / "s.parquet")).num_row_groups >= 2
    assert ShardOutputWriter.memory_bytes(64 << 20) >= 128 << 20


def test_check_writable(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputNotWritableError, match=r"lies under .*file'?, which is a regular file"):
        check_writable(str(tmp_path / "file" / "out"))
    with pytest.raises(OutputNotWritableError, match="is a regular file"):
        open_sink(str(tmp_path / "file"), spec_hash="h")
    check_writable(str(tmp_path / "new" / "deeper"))
    assert not (tmp_path / "new").exists()  # a dry run creates nothing
    check_writable("memory://probe-bucket/out")
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(OutputNotWritableError, match="not writable"):
            check_writable(str(ro / "out"))


def test_spec_change_policy_and_job_json(root):
    if root.startswith("s3://"):
        pytest.skip("filesystem-independent logic: local and memory:// cover it")
    sink = open_sink(root, spec_hash="h1", spec={"k": 1}, heartbeat=False, provenance={"weights": "ab" * 32})
    sink.close()
    job = open_output(root).job
    assert job["spec_hash"] == "h1" and job["spec"] == {"k": 1} and job["provenance"]["weights"] == "ab" * 32
    assert "egomono4d_version" in job
    with pytest.raises(SpecChangedError, match="refusing to mix"):
        open_sink(root, spec_hash="h2", spec={})
    v2 = open_sink(root, spec_hash="h2", spec={}, on_spec_change="new_version", heartbeat=False)
    assert v2.root == f"{root}/v-h2"
    v2.close()


def test_generic_attempt_for_other_file_formats(root):
    """Side-car files of other job kinds (e.g. pseudo-label tars) commit with the same protocol."""
    sink = open_sink(root, spec_hash="h", spec={}, heartbeat=False)
    att = sink.attempt("s1")
    with_data = att.open("labels/s1.tar")
    with_data.write(b"tar bytes")
    assert glob(root, "labels/*") == []
    m = att.commit({"clips_ok": ["a"], "clips_failed": ["b"], "failures": {"b": "no prior"}})
    assert glob(root, "labels/*") == ["s1.tar"] and m["files"] == {"labels/s1.tar": "labels/s1.tar"}
    assert m["bytes"] == {"labels/s1.tar": 9} and sink.manifest_state("s1").committed
    dup = sink.attempt("s2")
    dup.open("labels/s2.tar").write(b"x")
    with pytest.raises(DuplicateClipError, match=r"'b' .already in shard s1"):
        dup.commit({"clips_ok": ["b"]})
    assert glob(root, "labels/*") == ["s1.tar"] and glob(root, "_staging/*") == []
    sink.close()


def test_lease_of_a_killed_local_driver_is_taken_over_at_once(tmp_path):
    import json
    import socket
    import subprocess

    root = tmp_path / "out"
    root.mkdir()
    gone = subprocess.Popen(["true"])
    gone.wait()  # its pid no longer exists: a driver killed with SIGKILL leaves such a lease
    for pid, taken in ((gone.pid, True), (os.getppid(), False)):
        record = {"owner": f"old-{pid}", "host": socket.gethostname(), "pid": pid, "job": "", "timeout_s": 120.0,
                  "acquired_at": time.time(), "heartbeat_at": time.time()}
        (root / "_lease.json").write_text(json.dumps(record))
        if taken:
            open_sink(str(root), spec_hash="h", spec={}, owner="new", heartbeat=False).close()
        else:  # a live process on this host keeps its lease
            with pytest.raises(LeaseHeldError, match=f"old-{pid}"):
                open_sink(str(root), spec_hash="h", spec={}, owner="new", heartbeat=False)
