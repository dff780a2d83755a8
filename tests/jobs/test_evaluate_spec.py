"""The evaluate spec shares the reconstruct spec's file reader: its errors name the file and the problem."""

from __future__ import annotations

import pytest

from jobs.evaluate import load_evaluate_spec
from jobs.spec import SpecError


def test_missing_file_is_named(tmp_path):
    path = tmp_path / "nope.yaml"
    with pytest.raises(SpecError, match=r"evaluate spec .*nope\.yaml.*file not found"):
        load_evaluate_spec(path)


def test_invalid_yaml_and_non_mapping(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("datasets: [unclosed\n")
    with pytest.raises(SpecError, match=r"bad\.yaml.*not valid YAML"):
        load_evaluate_spec(bad)
    listing = tmp_path / "list.yaml"
    listing.write_text("- a\n- b\n")
    with pytest.raises(SpecError, match=r"top level must be a mapping, got list"):
        load_evaluate_spec(listing)


def test_ready_eval_spec_loads():
    from pathlib import Path

    spec = load_evaluate_spec(Path(__file__).resolve().parents[2] / "jobs" / "eval-demo.yaml")
    assert spec is not None
