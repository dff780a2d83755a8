"""Fixtures of the exporter tests."""

from __future__ import annotations

import pytest

from egomono4d.io import ClipResult
from tests.egomono4d.export.sample_clip import make_clip


@pytest.fixture
def clip() -> ClipResult:
    return make_clip()
