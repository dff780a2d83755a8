"""`python -m jobs.docgen`: docs/job-spec.md is generated from the pydantic models and kept in sync."""

from __future__ import annotations

from jobs.docgen import DOC, main, render
from jobs.evaluate import EvaluateJob
from jobs.spec import ReconstructJob


def test_job_spec_doc_is_up_to_date():
    assert DOC.read_text() == render(), "docs/job-spec.md is stale: run `python -m jobs.docgen`"


def test_every_field_is_documented():
    text = render()
    for root in (ReconstructJob, EvaluateJob):
        for info in root.model_fields.values():
            section = info.annotation
            if hasattr(section, "model_fields"):
                assert f"### {section.__name__}" in text
                for name in section.model_fields:
                    assert f"| `{name}` |" in text


def test_check_detects_a_stale_file(tmp_path, capsys):
    stale = tmp_path / "job-spec.md"
    stale.write_text("old\n")
    assert main(["--check", "--output", str(stale)]) == 1
    assert "out of date" in capsys.readouterr().err
    assert main(["--output", str(stale)]) == 0 and main(["--check", "--output", str(stale)]) == 0
