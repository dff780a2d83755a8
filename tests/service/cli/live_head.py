"""A live local Ray head (`ray start --head --block`, token auth, dashboard on 127.0.0.1) for CLI tests.

Started in its own temp dir on free ports with its environment (RAY_AUTH_MODE=token, a fresh
RAY_AUTH_TOKEN) given only to the head and to the subprocesses a test runs — this process's
environment and Ray state stay untouched, so in-process clusters of other tests
(`ray.init(address="local")`) are unaffected, and the head's "current cluster" file lives in its own
temp dir. Stopped by process id: the `ray start` process group and every process that carries the
head's unique token in its environment (workers, job drivers) — never `ray stop`, which would stop
every Ray on the machine.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
VENV_BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class LiveHead:
    """A running head: `address` is the dashboard / Jobs API URL; `env` is what a client needs."""

    address: str
    metrics_url: str
    gcs_address: str
    temp_dir: Path
    token: str
    env: dict = field(default_factory=dict)
    process: subprocess.Popen | None = None

    def cli(self, *argv: str, env: dict | None = None, timeout: float = 240) -> subprocess.CompletedProcess:
        """Run `egomono4d ARGV…` in a subprocess with the head's client environment."""
        return subprocess.run([sys.executable, "-m", "service.cli.main", *argv], cwd=REPO, env=env or self.env,
                              capture_output=True, text=True, timeout=timeout)  # fmt: skip


def _http_up(url: str) -> bool:
    try:
        urllib.request.urlopen(url, timeout=3).close()
        return True
    except urllib.error.HTTPError:  # 401 without a token: up, and auth is on
        return True
    except OSError:
        return False


def start_head(num_cpus: int = 1, timeout_s: float = 240.0, tries: int = 2) -> LiveHead:
    """Start a head; a `ray start` that dies while starting (its raylet must register within 30 s,
    which an overloaded machine can miss) is retried once with fresh ports."""
    for attempt in range(tries):
        try:
            return _start_head(num_cpus, timeout_s)
        except RuntimeError:
            if attempt == tries - 1:
                raise
    raise AssertionError("unreachable")


def _start_head(num_cpus: int, timeout_s: float) -> LiveHead:
    temp_dir = Path(tempfile.mkdtemp(prefix="egm4d-head-", dir="/tmp"))  # short: Ray's socket paths
    token = secrets.token_hex(32)
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token, PATH=f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}",
               RAY_USAGE_STATS_ENABLED="0", PYTHONPATH=str(REPO),
               RAY_metrics_report_interval_ms="1000",  # processes push their metrics every 1 s (Ray's floor)
               RAY_raylet_start_wait_time_s="120")  # a loaded machine: the GCS-side wait for the raylet
    dashboard, metrics, gcs = free_port(), free_port(), free_port()
    argv = [
        str(VENV_BIN / "ray"), "start", "--head", "--block", f"--temp-dir={temp_dir}", f"--port={gcs}",
        "--node-ip-address=127.0.0.1",
        "--dashboard-host=127.0.0.1", f"--dashboard-port={dashboard}", f"--num-cpus={num_cpus}", "--num-gpus=0",
        f"--metrics-export-port={metrics}", f"--dashboard-agent-listen-port={free_port()}",
        f"--dashboard-agent-grpc-port={free_port()}", f"--runtime-env-agent-port={free_port()}",
        f"--ray-client-server-port={free_port()}", "--object-store-memory=200000000", "--disable-usage-stats",
        "--include-dashboard=true",
    ]  # fmt: skip
    log = open(temp_dir / "ray-start.log", "w")
    process = subprocess.Popen(argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    head = LiveHead(f"http://127.0.0.1:{dashboard}", f"http://127.0.0.1:{metrics}/metrics", f"127.0.0.1:{gcs}",
                    temp_dir, token, env, process)  # fmt: skip
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            break
        started = "Ray runtime started" in (temp_dir / "ray-start.log").read_text()
        if started and _http_up(head.address + "/api/version") and _http_up(head.metrics_url):
            return head
        time.sleep(1.0)
    output = (temp_dir / "ray-start.log").read_text()[-3000:]
    stop_head(head)
    raise RuntimeError(f"ray start --head did not come up in {timeout_s:.0f} s:\n{output}")


def _own_pids(head: LiveHead) -> list[int]:
    """Every process started from this head's environment (its unique RAY_AUTH_TOKEN is in their
    /proc/PID/environ): the head's processes, Ray workers, job drivers — whatever group they are in."""
    marker = f"RAY_AUTH_TOKEN={head.token}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if marker in (entry / "environ").read_bytes().split(b"\0"):
                pids.append(int(entry.name))
        except OSError:
            continue
    return pids


def _signal(pids: list[int], sig: int) -> None:
    for pid in pids:
        try:
            os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


def stop_head(head: LiveHead, grace_s: float = 2.0) -> None:
    """SIGTERM this head's processes (by id: its process group and every process carrying its token),
    SIGKILL what is left after `grace_s`, then remove the temp dir. (Measured with Ray 2.60: `ray start
    --block`, gcs_server, raylet and the autoscaler are all still up 30 s after SIGTERM, so a long grace only
    waited — 20 s per head — before the SIGKILL that stops them.)"""
    group = head.process.pid if head.process is not None else None
    if group is not None:
        try:
            os.killpg(group, signal.SIGTERM)
        except ProcessLookupError:
            pass
    _signal(_own_pids(head), signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and (_own_pids(head) or (head.process and head.process.poll() is None)):
        time.sleep(0.5)
    if group is not None:
        try:
            os.killpg(group, signal.SIGKILL)
        except ProcessLookupError:
            pass
    _signal(_own_pids(head), signal.SIGKILL)
    if head.process is not None:
        try:
            head.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
    shutil.rmtree(head.temp_dir, ignore_errors=True)
