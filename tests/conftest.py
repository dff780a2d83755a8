"""Shared fixtures: the parity folder, the real-data folder, and one local Ray cluster per session.

Also the skip guard: a test (or module) that skips for a reason not on `ALLOWED_SKIP_REASONS`
fails the run, so a missing optional package (gtsam, pycolmap, s3fs/moto, duckdb…) or a missing
shared fixture cannot turn the suite green by skipping. `EGOMONO4D_ALLOW_SKIPS=1` lets a user
without the extras run the rest (the skips are still listed).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from tests.s3_fixtures import s3_bucket, s3_server  # noqa: F401  (moto S3 server fixtures, shared)

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("EGOMONO4D_SHARED", REPO_ROOT.parent / "shared"))

# The reviewed allow-list: a skip whose reason contains one of these does not fail the run.
# Keep it short; a missing package or fixture never belongs here.
ALLOWED_SKIP_REASONS: tuple[str, ...] = (
    "needs a CUDA device",  # CUDA-only tests on a CPU machine
    # test_sink.py: parametrized cases that are deliberately not run on every filesystem
    "filesystem-independent logic: local and memory:// cover it",
    "one corrupt form is enough on the (slow) S3 server",
)
ALLOW_SKIPS_ENV = "EGOMONO4D_ALLOW_SKIPS"


def skip_reason(report) -> str:
    """The reason text of a skipped test/collection report ("Skipped: " prefix removed)."""
    longrepr = report.longrepr
    reason = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
    return reason.removeprefix("Skipped: ")


def disallowed_skip(report) -> str | None:
    """The reason of a skip that is not on the allow-list, else None (also for xfail and passes)."""
    if not report.skipped or hasattr(report, "wasxfail"):
        return None
    reason = skip_reason(report)
    if any(allowed in reason for allowed in ALLOWED_SKIP_REASONS):
        return None
    return reason


_DISALLOWED_SKIPS: list[tuple[str, str]] = []


@pytest.fixture(scope="session", autouse=True)
def _no_ray_in_the_fast_tier():
    """`make test-fast` (EGOMONO4D_TEST_FAST=1) runs no Ray: a test that starts a cluster fails by name."""
    if os.environ.get("EGOMONO4D_TEST_FAST") != "1":
        yield
        return
    import ray

    original = ray.init

    def refuse(*args, **kwargs):
        raise RuntimeError("make test-fast runs no Ray: mark this test `ray` or `slow` (it stays in make test)")

    ray.init = refuse
    yield
    ray.init = original


# The longest modules, longest first (wall seconds per module with `make test`'s two xdist workers on the 2-core
# machine, 2026-12-22): they are collected first so that the workers (`--dist loadfile`: a module stays on one
# worker, its module fixtures made once) start them early and the short modules fill the tail; collected last,
# the training module alone ran ~4 min after the other worker had gone idle. Order only: nothing is skipped.
LONGEST_MODULES: tuple[str, ...] = (
    "tests/service/test_train.py",
    "tests/egomono4d/losses/test_loss_parity.py",
    "tests/service/test_multinode.py",
    "tests/service/test_faults.py",
    "tests/service/cli/test_live_head.py",
    "tests/service/test_s3.py",
    "tests/service/test_feeders.py",
    "tests/service/test_demo.py",
    "tests/egomono4d/fitting/test_fit.py",
    "tests/service/cli/test_metrics_export.py",
    "tests/golden/test_golden.py",
    "tests/egomono4d/model/test_window_parity.py",
    "tests/service/cli/test_progress.py",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {path: i for i, path in enumerate(LONGEST_MODULES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))  # stable: the rest in order


def _note_skip(report) -> None:
    reason = disallowed_skip(report)
    if reason is not None:
        _DISALLOWED_SKIPS.append((report.nodeid, reason))


def pytest_runtest_logreport(report):
    _note_skip(report)


def pytest_collectreport(report):
    _note_skip(report)


def pytest_sessionfinish(session, exitstatus):
    if _DISALLOWED_SKIPS and os.environ.get(ALLOW_SKIPS_ENV) != "1" and session.exitstatus in (
        pytest.ExitCode.OK,
        pytest.ExitCode.NO_TESTS_COLLECTED,
    ):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not _DISALLOWED_SKIPS:
        return
    allowed = os.environ.get(ALLOW_SKIPS_ENV) == "1"
    terminalreporter.section("skips not on the allow-list (tests/conftest.py ALLOWED_SKIP_REASONS)")
    for nodeid, reason in _DISALLOWED_SKIPS:
        terminalreporter.line(f"{nodeid}: {reason}")
    if allowed:
        terminalreporter.line(f"{ALLOW_SKIPS_ENV}=1: these skips do not fail the run")
    else:
        terminalreporter.line(
            f"FAILED: {len(_DISALLOWED_SKIPS)} skip(s) not on the allow-list. Install the extras "
            f"(`make setup`: .[dev,metrics,test]) and the shared fixtures, or set {ALLOW_SKIPS_ENV}=1 "
            "to run without them knowingly."
        )


@pytest.fixture(scope="session")
def parity_dir() -> Path:
    """`../shared/parity` (reference fixtures); tests that need it skip with a reason if absent."""
    path = SHARED / "parity"
    if not (path / "README.md").exists():
        pytest.skip(f"parity fixtures not found at {path} (set EGOMONO4D_SHARED to the shared folder)")
    return path


@pytest.fixture(scope="session")
def shared_data_dir() -> Path:
    """`../shared/data` (real Epic-Kitchens / HOI4D frames); skip if absent."""
    path = SHARED / "data"
    if not (path / "epic_kitchens_example").is_dir():
        pytest.skip(f"real sample frames not found at {path}")
    return path


@pytest.fixture(scope="session")
def ray_cluster():
    """One local Ray cluster (2 CPUs, token auth on, dashboard off) shared by the whole session.

    Uses address="local" so it never attaches to some other cluster on the machine.
    """
    import ray  # a core dependency: never a skip
    if ray.is_initialized():
        ray.shutdown()
    # A loaded machine can miss Ray's default raylet start window (or the GCS its node-info deadline): wait
    # longer, and try again from scratch (at load ~40 two tries were not always enough).
    os.environ.setdefault("RAY_raylet_start_wait_time_s", "120")
    tries = 4
    for attempt in range(tries):
        try:
            ray.init(
                address="local",
                num_cpus=2,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
                object_store_memory=1_500_000_000,
            )
            break
        except Exception:
            ray.shutdown()
            if attempt == tries - 1:
                raise
            time.sleep(5)
    yield ray
    ray.shutdown()
