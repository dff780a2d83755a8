"""Fixtures of the exporter tests."""

from __future__ import annotations

import pytest

from egomono4d.export import ReconstructedClip
from tests.egomono4d.export.sample_clip import make_clip


@pytest.fixture
def clip() -> ReconstructedClip:
    return make_clip()
