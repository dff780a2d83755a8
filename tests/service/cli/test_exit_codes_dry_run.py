"""Issue 20 items 1-2: exit codes that say what happened, and a dry run that refuses what the run refuses
with the same message and code. The failing job is the issue's: `resize: none` at 192x256 on 96x128 clips."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from service.cli import exit_codes as ec
from service.cli.main import main


def stand_in(inputs: list[str], output: str, **over) -> dict:
    spec = {
        "inputs": {"shards": inputs},
        "output": {"url": output},
        "model": {"name": "stand_in", "stand_in_latency_s": 0.0, "batch_windows": 64},
        "flow": {"name": "none"},
        "tracks": {"enabled": False},
        "resolution": {"height": 96, "width": 128, "resize": "none"},
        "resources": {"cpus_per_replica": 0},
        "retries": {"max_attempts": 2, "backoff_s": 0.05},
    }
    spec.update(over)
    return spec


def write(tmp_path, spec: dict, name: str = "job.yaml") -> str:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(spec))
    return str(path)


MISMATCH = "resize='none' but the frames are 128x96 (WxH), not 256x192"


def test_failed_clips_allowance_parses_and_decides():
    assert ec.FailedClipsAllowance.parse("5%").fraction == pytest.approx(0.05)
    assert ec.FailedClipsAllowance.parse("0.5").allows(1, 2) and not ec.FailedClipsAllowance.parse("0.4").allows(1, 2)
    assert ec.FailedClipsAllowance.parse(None).allows(0, 5) and not ec.FailedClipsAllowance.parse(None).allows(1, 5)
    with pytest.raises(ValueError, match="between 0 and 1"):
        ec.FailedClipsAllowance.parse("150%")
    assert ec.job_exit_code(0, 2, 0) == ec.CLIPS_FAILED == 3
    assert ec.job_exit_code(3, 0, 1) == ec.SHARDS_QUARANTINED  # a quarantined shard outranks failed clips
    assert ec.job_exit_code(2, 0, 0) == ec.OK


def test_dry_run_fails_the_clips_the_run_fails_with_the_same_reason(tmp_path, synthetic_shards, capsys):
    """Before: "sampled clips 2 (0 invalid)", exit 0 — the per-clip checks at model resolution never ran."""
    folder, _ = synthetic_shards(1, 2)
    spec = write(tmp_path, stand_in([f"{folder}/*.tar"], str(tmp_path / "out"),
                                    resolution={"height": 192, "width": 256, "resize": "none"}))
    assert main(["run", spec, "--dry-run", "--num-cpus", "2"]) == ec.CLIPS_FAILED
    captured = capsys.readouterr()
    assert "(2 invalid" in captured.out and MISMATCH in captured.out
    assert f"2 x ClipStageError: resolution: {MISMATCH}" in captured.err  # grouped: the key is not part of it
    assert main(["run", spec, "--dry-run", "--num-cpus", "2", "--allow-failed-clips"]) == ec.OK
    assert not (tmp_path / "out").exists()


def test_every_clip_failed_exits_3_naming_how_many_and_why(tmp_path, synthetic_shards, ray_cluster, capsys):
    """Before: `status: ok`, stderr empty, exit 0."""
    folder, _ = synthetic_shards(1, 2)
    spec = write(tmp_path, stand_in([f"{folder}/*.tar"], str(tmp_path / "out"),
                                    resolution={"height": 192, "width": 256, "resize": "none"}))
    assert main(["run", spec, "--no-progress"]) == ec.CLIPS_FAILED
    captured = capsys.readouterr()
    assert "2 of 2 clip(s) failed" in captured.err and f"2 x ClipStageError: resolution: {MISMATCH}" in captured.err
    assert "FAILED CLIPS — 0 of 2 clips ok, 2 failed" in captured.out
    assert f"output      {tmp_path / 'out'}" in captured.out and "egomono4d ls" in captured.out
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())  # the JSON goes to the output
    assert summary["clips_failed"] == 2 and summary["clips_ok"] == 0
    # a rerun skips the committed shard, yet the output still has failed clips: still 3, unless allowed
    assert main(["run", spec, "--no-progress"]) == ec.CLIPS_FAILED
    capsys.readouterr()
    assert main(["run", spec, "--no-progress", "--allow-failed-clips", "100%", "--json"]) == ec.OK
    printed = json.loads(capsys.readouterr().out)
    assert printed["shards_skipped"] == 1 and printed["output_clips_failed"] == 2


def no_ray(*args, **kwargs):
    raise AssertionError("the refusal must come before Ray starts")


def test_a_changed_spec_on_an_existing_output_is_refused_by_both_before_ray(tmp_path, synthetic_shards, capsys,
                                                                          monkeypatch):
    """Before: the dry run printed "1 already committed, 0 to do" and exited 0; the run exited 2 after Ray."""
    folder, _ = synthetic_shards(1, 2)
    out = tmp_path / "out"
    out.mkdir()
    (out / "job.json").write_text(json.dumps({"spec_hash": "0123456789abcdef", "spec": {}}))
    spec = write(tmp_path, stand_in([f"{folder}/*.tar"], str(out)))
    assert main(["run", spec, "--dry-run"]) == ec.CANNOT_RUN
    dry = capsys.readouterr().err
    assert "holds outputs of spec hash 0123456789abcdef" in dry and "refusing to mix" in dry
    monkeypatch.setattr("service.runtime.cluster.init_ray", no_ray)
    assert main(["run", spec, "--no-progress"]) == ec.CANNOT_RUN  # refused before Ray starts
    assert capsys.readouterr().err == dry


def a_video(folder):
    (folder / "clip.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 64)
    return folder / "clip.mp4"


def a_frame_folder(folder):
    (folder / "frames").mkdir()
    (folder / "frames" / "000.jpg").write_bytes(b"x")
    return folder / "frames"


@pytest.mark.parametrize("make, what", [(a_video, "a video"), (a_frame_folder, "a folder of frames")])
def test_videos_and_frame_folders_as_shards_name_the_command_to_make_shards(tmp_path, capsys, make, what,
                                                                         monkeypatch):
    """Before: the dry run said UNREADABLE then "plan feasible" and exited 1; the run quarantined it."""
    url = make(tmp_path)
    spec = write(tmp_path, stand_in([str(url)], str(tmp_path / "out")))
    assert main(["run", spec, "--dry-run"]) == ec.CANNOT_RUN
    err = capsys.readouterr().err
    assert f"it is {what}, not a clip shard: run `egomono4d shards make {url} -o {tmp_path / 'shards'}` first" in err
    monkeypatch.setattr("service.runtime.cluster.init_ray", no_ray)
    assert main(["run", spec]) == ec.CANNOT_RUN
    assert capsys.readouterr().err == err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_an_unreadable_tar_is_exit_1_in_both(tmp_path, capsys):
    (tmp_path / "bad.tar").write_bytes(b"not a tar" * 100)
    spec = write(tmp_path, stand_in([f"{tmp_path}/*.tar"], str(tmp_path / "out")))
    assert main(["run", spec, "--dry-run"]) == ec.SHARDS_QUARANTINED
    assert "UNREADABLE shard" in capsys.readouterr().out


def test_new_version_outputs_are_not_refused_and_counted_in_their_version_folder(tmp_path, synthetic_shards, capsys):
    from egomono4d.io import shard_id
    from service.runtime.dry_run import output_root

    folder, _ = synthetic_shards(1, 2)
    out = tmp_path / "out"
    out.mkdir()
    (out / "job.json").write_text(json.dumps({"spec_hash": "0123456789abcdef", "spec": {}}))
    spec_dict = stand_in([f"{folder}/*.tar"], str(out))
    spec_dict["output"]["on_spec_change"] = "new_version"
    spec = write(tmp_path, spec_dict)
    from jobs.spec import load_spec
    from service.runtime.kinds import get_kind

    loaded = load_spec(spec)
    h = get_kind(loaded).spec_hash(loaded)
    assert output_root(loaded, h) == f"{out}/v-{h}"
    from egomono4d.io.manifests import manifest_url

    sid = shard_id(str(next(folder.glob("*.tar"))))
    manifest = Path(manifest_url(f"{out}/v-{h}", sid))
    manifest.parent.mkdir(parents=True)
    manifest.write_text(json.dumps({"shard_id": sid, "clips_ok": [], "clips_failed": [], "num_frames": 0}))
    assert main(["run", spec, "--dry-run"]) == ec.OK
    assert "1 (1 already committed, 0 to do)" in capsys.readouterr().out
