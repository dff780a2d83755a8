"""Issue 20 item 9: `shards synth`, `inspect`, `ls`, `report` — checked against what was written (a different
reader: the shard's own tar listing, the Parquet `clips` rows through pyarrow) and through each other."""

from __future__ import annotations

import json
import tarfile

import numpy as np
import pyarrow.parquet as pq
import pytest

from service.cli.main import main
from tests.egomono4d.export.sample_clip import make_clip, write_output_root


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synth")
    assert main(["shards", "synth", "-o", str(folder), "--clips", "3", "--frames", "4", "--size", "32x48",
                 "--clips-per-shard", "2"]) == 0
    return folder


def test_shards_synth_writes_rgbd_shards_with_ground_truth(synth):
    from egomono4d.io import read_shard

    shards = sorted(synth.glob("*.tar"))
    assert [p.name for p in shards] == ["synthetic-000000.tar", "synthetic-000001.tar"]
    clips = [c for s in shards for c in read_shard(str(s))]
    assert [c.key for c in clips] == ["synthetic-0000", "synthetic-0001", "synthetic-0002"]
    for c in clips:
        assert c.frames.shape == (4, 32, 48, 3) and c.depth.shape == (4, 32, 48)
        np.testing.assert_array_equal(c.depth, c.ground_truth.depth)  # exact depth unless --degraded-depth
        assert c.ground_truth.extrinsics.shape == (4, 4, 4)
    index = json.loads((synth / "index.json").read_text())
    assert index["num_clips"] == 3 and index["num_frames"] == 12


def test_shards_synth_rerun_keeps_the_shards_a_job_read(synth, capsys):
    """A rerun with the same settings leaves the shards as they are (a job's committed shards stay committed:
    their fingerprint is size + mtime); other settings rewrite them."""
    args = ["shards", "synth", "-o", str(synth), "--clips", "3", "--frames", "4", "--size", "32x48",
            "--clips-per-shard", "2"]
    before = {p.name: p.stat().st_mtime_ns for p in synth.glob("*.tar")}
    assert main(args) == 0
    assert "(0 written, 2 already there)" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in synth.glob("*.tar")} == before
    other = synth.parent / "synth-other"
    assert main(["shards", "synth", "-o", str(other), "--clips", "1", "--frames", "4", "--size", "32x48"]) == 0
    assert main(["shards", "synth", "-o", str(other), "--clips", "1", "--frames", "5", "--size", "32x48"]) == 0
    assert "(1 written, 0 already there)" in capsys.readouterr().out.splitlines()[-1]


def test_inspect_lists_members_with_sizes_and_validates(synth, capsys):
    shard = synth / "synthetic-000000.tar"
    assert main(["inspect", str(shard), "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    with tarfile.open(shard) as tar:  # a different reader: the tar's own member sizes
        sizes = {m.name: m.size for m in tar.getmembers()}
    assert [r["clip"] for r in rows] == ["synthetic-0000", "synthetic-0001"]
    for r in rows:
        assert r["error"] is None and r["frames"] == 4 and (r["height"], r["width"]) == (32, 48) and r["depth"]
        assert {f"{r['clip']}.{m['suffix']}": m["bytes"] for m in r["members"]} == \
            {k: v for k, v in sizes.items() if k.startswith(r["clip"] + ".")}


def test_inspect_with_a_spec_refuses_what_the_run_refuses(synth, tmp_path, capsys):
    import yaml

    spec = tmp_path / "job.yaml"
    spec.write_text(yaml.safe_dump({"inputs": {"shards": ["x.tar"]}, "output": {"url": "o"},
                                    "model": {"name": "stand_in"}, "flow": {"name": "none"},
                                    "tracks": {"enabled": False},
                                    "resolution": {"height": 64, "width": 96, "resize": "none"}}))
    assert main(["inspect", str(synth / "synthetic-000001.tar"), "--spec", str(spec)]) == 3
    assert "INVALID: synthetic-0002: ClipStageError: resolution: resize='none' but the frames are 48x32" in \
        capsys.readouterr().out
    (tmp_path / "v.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 600)
    assert main(["inspect", str(tmp_path / "v.mp4")]) == 1
    assert "egomono4d shards make" in capsys.readouterr().out


def test_ls_lists_every_clip_with_status_and_residual(tmp_path, capsys):
    clips = [make_clip(seed=0), make_clip(seed=1)]
    clips[1].key = "second-clip"
    root = write_output_root(tmp_path / "out", clips)
    assert main(["ls", root, "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    parquet = pq.read_table(next((tmp_path / "out" / "clips").glob("*.parquet"))).to_pylist()  # pyarrow, directly
    assert {r["clip"]: r["status"] for r in rows} == {p["clip_key"]: p["status"] for p in parquet}
    assert all(r["frames"] == 5 for r in rows)
    assert main(["ls", root]) == 0
    text = capsys.readouterr().out
    assert "second-clip" in text and "2 clip(s): 2 ok, 0 failed" in text
    assert main(["ls", str(tmp_path / "nothing")]) == 2


def test_report_writes_markdown_with_pictures_of_each_clip(tmp_path, capsys):
    root = write_output_root(tmp_path / "out", [make_clip()])
    assert main(["report", root, "--out", str(tmp_path / "rep")]) == 0
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "| P01-P01_01-0000000 |" in text and "| ok |" in text
    for name in ("previews", "trajectory", "snapshot"):
        assert f"pictures/P01-P01_01-0000000-{name}.png" in text
        assert (tmp_path / "rep" / "pictures" / f"P01-P01_01-0000000-{name}.png").stat().st_size > 1000
