"""`egomono4d run --dry-run` and the Ray Jobs commands' argument handling and error paths."""

from __future__ import annotations

import yaml

from service.cli import cmd_jobs
from service.cli.main import main


def write_spec(tmp_path, shards: str, **extra) -> str:
    spec = {"inputs": {"shards": [shards]}, "output": {"url": str(tmp_path / "out")},
            "model": {"allow_random_weights": True},
            "resolution": {"height": 96, "width": 128, "resize": "none"}}
    spec.update(extra)
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(spec))
    return str(path)


def test_dry_run_lists_validates_estimates(tmp_path, synthetic_shards, capsys):
    folder, _clips = synthetic_shards(2, 2)
    spec = write_spec(tmp_path, f"{folder}/*.tar")
    assert main(["run", spec, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "shards           2 (0 already committed, 2 to do)" in out
    assert "~4 clips, ~32 frames" in out
    assert not (tmp_path / "out").exists()  # started nothing, wrote nothing


def test_dry_run_reports_unreadable_shards(tmp_path, capsys):
    (tmp_path / "bad.tar").write_bytes(b"not a tar" * 100)
    spec = write_spec(tmp_path, f"{tmp_path}/*.tar")
    assert main(["run", spec, "--dry-run"]) == 1
    assert "UNREADABLE shard" in capsys.readouterr().out


def test_bad_spec_and_missing_inputs_exit_2(tmp_path, capsys):
    spec = write_spec(tmp_path, f"{tmp_path}/*.tar", model={"preset": "huge"})
    assert main(["run", spec]) == 2
    assert 'model.preset: value "huge"' in capsys.readouterr().err
    spec = write_spec(tmp_path, f"{tmp_path}/none-*.tar")
    assert main(["run", spec, "--dry-run"]) == 2
    assert "matches no file" in capsys.readouterr().err
    assert main(["run", spec, "--set", "novalue"]) == 2


def test_jobs_commands_unreachable_cluster():
    # in a subprocess: the Jobs client sets process-wide auth state that breaks later in-process clusters
    import subprocess
    import sys
    from pathlib import Path

    proc = subprocess.run(
        [sys.executable, "-m", "service.cli.main", "status", "raysubmit_x", "--address", "http://127.0.0.1:9"],
        cwd=Path(__file__).resolve().parents[3], capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2 and "cannot reach the Ray Jobs API" in proc.stderr


def test_submit_entrypoint_is_the_cli():
    cmd = cmd_jobs.entrypoint("jobs/demo.yaml", ["resources.model_replicas=2"])
    assert cmd == "egomono4d run jobs/demo.yaml --address auto --no-progress --set resources.model_replicas=2"
