"""Model-test fixtures: the deterministic parity weights, generated once per session."""

from __future__ import annotations

import importlib.util

import pytest


@pytest.fixture(scope="session")
def deterministic_weights(parity_dir):
    """The `deterministic_weights` module of the parity folder, imported by path."""
    spec = importlib.util.spec_from_file_location(
        "deterministic_weights", parity_dir / "deterministic_weights.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def parity_state_dict(parity_dir, deterministic_weights):
    """Official-name state dict (ViT-S/14 EgoMono4D, 1042 tensors, 0.7 GB) under the weight rule.

    Module-scoped: regenerated (about 3 s) per test module rather than held for the whole session.
    """
    return deterministic_weights.state_dict_from_manifest(str(parity_dir / "state_dict_manifest.json"))
