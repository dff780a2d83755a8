"""Loss-test fixtures: the parity folder's `deterministic_weights` module, imported by path."""

from __future__ import annotations

import importlib.util

import pytest


@pytest.fixture(scope="session")
def deterministic_weights(parity_dir):
    spec = importlib.util.spec_from_file_location("deterministic_weights", parity_dir / "deterministic_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
