"""`live_head`: one live local Ray head (token auth, dashboard on 127.0.0.1, metrics export on) shared by
this package's tests; always stopped, by process id, at the end (tests/service/cli/live_head.py)."""

from __future__ import annotations

import pytest

from tests.service.cli.live_head import start_head, stop_head


@pytest.fixture(scope="package")
def live_head():
    head = start_head(num_cpus=1)
    try:
        yield head
    finally:
        stop_head(head)
