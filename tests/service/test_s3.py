"""Object storage for real: input shards, outputs, the commit protocol and a resume after a killed
driver, all on `s3://` served by moto's standalone S3 server on localhost (tests/s3_fixtures.py).

Credentials and the endpoint come only from the environment the fixture sets; the job spec names
plain `s3://bucket/...` URLs. Outputs are checked with pyarrow over s3fs (a glob reader that does
not know our manifests) as well as with `open_output`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from egomono4d.io import open_output, read_shard
from egomono4d.io.shards import list_shards
from tests.service.conftest import T

pytestmark = [pytest.mark.ray]
REPO = Path(__file__).resolve().parents[2]


def _upload_shards(fs, folder: Path, bucket: str) -> str:
    for tar in sorted(folder.glob("*.tar")):
        fs.put(str(tar), f"{bucket}/in/{tar.name}")
    return f"s3://{bucket}/in"


def _spec(inputs: str, output: str, latency: float) -> dict:
    return {
        "inputs": {"shards": [inputs]},
        "output": {"url": output},
        "model": {"name": "stand_in", "stand_in_latency_s": latency},
        "flow": {"name": "none"},
        "tracks": {"enabled": False},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "resources": {"cpus_per_replica": 0, "max_clips_in_flight": 2},
        "retries": {"max_attempts": 2},
    }


def _run_cli(spec_path: Path, env: dict, address: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli.main", "run", str(spec_path), "--address", address, "--no-progress"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip


def _glob_reader_rows(fs, root: str, table: str) -> list[dict]:
    """What a reader that globs `<root>/<table>/*.parquet` sees (pyarrow over s3fs; no manifests)."""
    import pyarrow.parquet as pq

    rows = []
    for path in sorted(fs.glob(f"{root}/{table}/*.parquet")):
        with fs.open(path, "rb") as handle:
            rows += pq.read_table(handle, columns=["clip_key"]).to_pylist()
    return rows


def _committed_files(fs, root: str) -> set[str]:
    files = set()
    for path in fs.glob(f"{root}/manifests/*.json"):
        manifest = json.loads(fs.cat_file(path))
        files |= {f"{root}/{name}" for name in manifest["files"].values()}
    return files


def test_shards_are_listed_and_read_from_s3(s3_bucket, synthetic_shards):
    import fsspec

    fs = fsspec.filesystem("s3")
    folder, _ = synthetic_shards(2, 2)
    prefix = _upload_shards(fs, folder, s3_bucket)
    urls = list_shards([f"{prefix}/*.tar"])
    assert urls == [f"{prefix}/shard-000000.tar", f"{prefix}/shard-000001.tar"]
    assert list_shards([f"{prefix}/shard-{{000000..000001}}.tar"]) == urls
    for url, local in zip(urls, sorted(folder.glob("*.tar"))):
        remote, here = list(read_shard(url)), list(read_shard(str(local)))
        assert [c.key for c in remote] == [c.key for c in here] and len(remote) == 2
        for a, b in zip(remote, here):
            np.testing.assert_array_equal(a.frames, b.frames)
            np.testing.assert_array_equal(a.depth, b.depth)
    with pytest.raises(FileNotFoundError, match=rf"s3://{s3_bucket}/in/missing-\*\.tar"):
        list_shards([f"s3://{s3_bucket}/in/missing-*.tar"])


@pytest.mark.slow
def test_job_on_s3_killed_driver_then_rerun_commits_every_clip_once(s3_bucket, synthetic_shards, tmp_path):
    """`egomono4d run` reads s3:// shards and commits to s3:// on a running Ray head (started with
    the fixture's environment, so its workers have the credentials); the driver is SIGKILLed after
    the first manifest lands; `open_output` sees exactly the committed shards; a rerun skips them and
    finishes the rest, and then a plain glob reader sees every clip exactly once, nothing superseded."""
    import fsspec
    import pyarrow.parquet as pq

    from tests.service.cli.live_head import start_head, stop_head

    fs = fsspec.filesystem("s3")
    folder, clips = synthetic_shards(4, 1)
    prefix = _upload_shards(fs, folder, s3_bucket)
    root = f"{s3_bucket}/out"
    spec_path = tmp_path / "job.yaml"
    spec_path.write_text(yaml.safe_dump(_spec(f"{prefix}/*.tar", f"s3://{root}", latency=0.5)))
    assert "AWS_SECRET_ACCESS_KEY" not in spec_path.read_text() and "127.0.0.1" not in spec_path.read_text()

    head = start_head(num_cpus=2)  # copies this process's environment: the AWS_* variables of the fixture
    try:
        proc = _run_cli(spec_path, head.env, head.gcs_address)
        try:
            deadline = time.time() + 420  # a loaded machine can take minutes
            while time.time() < deadline and proc.poll() is None:
                if fs.glob(f"{root}/manifests/*.json"):
                    break
                time.sleep(0.2)
                fs.invalidate_cache()
            assert proc.poll() is None, (
                f"the job ended before it could be killed:\n{proc.stdout.read().decode()[-3000:]}"
            )
            os.killpg(proc.pid, signal.SIGKILL)  # the driver dies mid-job; the cluster stays
            proc.wait(30)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(30)
        fs.invalidate_cache()
        committed = len(fs.glob(f"{root}/manifests/*.json"))
        assert 1 <= committed < 4
        # the manifest is the commit point: open_output shows exactly the committed shards' clips; a table
        # file without a manifest can only be the killed attempt's (docs/formats.md, "Commit protocol"),
        # and no partial object is ever visible: every visible file is a whole Parquet file
        committed_files = _committed_files(fs, root)
        for table in ("frames", "tracks3d", "clips"):
            for path in fs.glob(f"{root}/{table}/*.parquet"):
                with fs.open(path, "rb") as handle:
                    pq.read_metadata(handle)  # a truncated upload would fail here
            orphans = set(fs.glob(f"{root}/{table}/*.parquet")) - committed_files
            assert len(orphans) <= 1, (
                f"{table}: more than the killed attempt's files are uncommitted: {orphans}"
            )
        manifests = [json.loads(fs.cat_file(p)) for p in fs.glob(f"{root}/manifests/*.json")]
        assert open_output(f"s3://{root}").keys() == sorted(k for m in manifests for k in m["clips_ok"])

        # the killed driver's single-writer lease stays until it times out (120 s); the documented way on
        # once the driver is known dead is to remove it (docs/formats.md, "Lease")
        fs.rm(f"{root}/_lease.json")
        rerun = _run_cli(spec_path, head.env, head.gcs_address)
        out, _ = rerun.communicate(timeout=420)
        assert rerun.returncode == 0, out.decode()[-3000:]
    finally:
        stop_head(head)
    fs.invalidate_cache()
    assert len(fs.glob(f"{root}/manifests/*.json")) == 4
    frames = _glob_reader_rows(fs, root, "frames")
    assert sorted({r["clip_key"] for r in frames}) == sorted(clips)
    assert len(frames) == 4 * T  # each clip's T frames exactly once: nothing duplicated by the rerun
    clip_rows = _glob_reader_rows(fs, root, "clips")
    assert sorted(r["clip_key"] for r in clip_rows) == sorted(clips)
    assert set(fs.glob(f"{root}/frames/*.parquet")) <= _committed_files(fs, root)  # nothing superseded
    assert not fs.glob(f"{root}/_staging/**/*.parquet")  # no attempt left behind
    reader = open_output(f"s3://{root}")
    assert reader.keys() == sorted(clips)
    assert reader.clip(sorted(clips)[0]).depths.shape == (T, 96, 128)
