"""Shared fixtures: the parity folder, the real-data folder, and one local Ray cluster per session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.s3_fixtures import s3_bucket, s3_server  # noqa: F401  (moto S3 server fixtures, shared)

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("EGOMONO4D_SHARED", REPO_ROOT.parent / "shared"))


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
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    # A loaded machine can miss Ray's default raylet start window: wait longer, and try once more.
    os.environ.setdefault("RAY_raylet_start_wait_time_s", "120")
    for attempt in range(2):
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
            if attempt == 1:
                raise
    yield ray
    ray.shutdown()
