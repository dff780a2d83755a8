"""`submit` / `status` / `logs` / `stop` against a LIVE local head (token auth, dashboard on 127.0.0.1):
a job that succeeds, one that fails, one that is stopped, and a client with a wrong token refused. The head: `live_head` (conftest.py)."""

from __future__ import annotations

import time

import yaml


def _spec(tmp_path, shards: list[str], **extra) -> str:
    spec = {
        "inputs": {"shards": shards}, "output": {"url": str(tmp_path / "out")},
        "model": {"name": "stand_in", "stand_in_latency_s": 0.01},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "flow": {"dis_preset": "ultrafast"}, "tracks": {"grid_size": 4},
        "resources": {"cpus_per_replica": 0},
    }  # fmt: skip
    spec.update(extra)
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(spec))
    return str(path)


def _wait_for(head, job: str, states: tuple[str, ...], timeout_s: float = 180) -> str:
    deadline = time.monotonic() + timeout_s
    out = ""
    while time.monotonic() < deadline:
        out = head.cli("status", job, "--address", head.address).stdout
        if any(f": {s}" in out for s in states):
            return out
        time.sleep(2)
    raise AssertionError(f"job {job} never reached {states}: {out}")


def test_submit_status_logs_of_a_job_that_succeeds(live_head, synthetic_shards, tmp_path):
    folder, _clips = synthetic_shards(2, 2)
    spec = _spec(tmp_path, [f"{folder}/*.tar"])
    done = live_head.cli("submit", spec, "--address", live_head.address, "--submission-id", "egm4d-ok")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "egm4d-ok" in done.stdout and "job egm4d-ok: SUCCEEDED" in done.stdout
    # the job really ran on the head: every shard committed into the output the spec names
    assert len(list((tmp_path / "out").glob("manifests/*.json"))) == 2
    status = live_head.cli("status", "egm4d-ok", "--address", live_head.address)
    assert status.returncode == 0 and "egm4d-ok: SUCCEEDED" in status.stdout
    logs = live_head.cli("logs", "egm4d-ok", "--address", live_head.address)
    assert logs.returncode == 0 and logs.stdout.strip()  # the run command's own output, from the cluster
    assert logs.stdout.strip() in done.stdout or logs.stdout.splitlines()[-1] in done.stdout  # submit streamed them


def test_failed_job_status_exits_1_and_logs_say_why(live_head, tmp_path):
    spec = _spec(tmp_path, [str(tmp_path / "missing" / "*.tar")])  # valid spec; no input on the cluster
    submitted = live_head.cli("submit", spec, "--address", live_head.address, "--submission-id", "egm4d-bad",
                              "--no-wait")  # fmt: skip
    assert submitted.returncode == 0 and "egm4d-bad" in submitted.stdout
    status = _wait_for(live_head, "egm4d-bad", ("FAILED", "SUCCEEDED"))
    assert "egm4d-bad: FAILED" in status
    again = live_head.cli("status", "egm4d-bad", "--address", live_head.address)
    assert again.returncode == 1
    logs = live_head.cli("logs", "egm4d-bad", "--address", live_head.address)
    assert logs.returncode == 0 and "matches no file" in logs.stdout


def test_stopped_job_and_unknown_job_and_wrong_token(live_head, synthetic_shards, tmp_path):
    folder, _ = synthetic_shards(2, 2)
    spec = _spec(tmp_path, [f"{folder}/*.tar"], model={"name": "stand_in", "stand_in_latency_s": 30.0})
    submitted = live_head.cli("submit", spec, "--address", live_head.address, "--submission-id", "egm4d-stop",
                              "--no-wait")  # fmt: skip
    assert submitted.returncode == 0
    stop = live_head.cli("stop", "egm4d-stop", "--address", live_head.address)
    assert stop.returncode == 0 and "stop requested" in stop.stdout
    assert "egm4d-stop: STOPPED" in _wait_for(live_head, "egm4d-stop", ("STOPPED", "FAILED", "SUCCEEDED"))
    assert live_head.cli("status", "egm4d-stop", "--address", live_head.address).returncode == 1
    again = live_head.cli("stop", "egm4d-stop", "--address", live_head.address)
    assert again.returncode == 1 and "already ended" in again.stdout
    unknown = live_head.cli("status", "no-such-job", "--address", live_head.address)
    assert unknown.returncode == 2 and "no job 'no-such-job'" in unknown.stderr
    wrong = dict(live_head.env, RAY_AUTH_TOKEN="0" * 64)  # auth is really on: a wrong token is refused
    refused = live_head.cli("status", "egm4d-stop", "--address", live_head.address, env=wrong)
    assert refused.returncode == 2 and "egm4d-stop: " not in refused.stdout
