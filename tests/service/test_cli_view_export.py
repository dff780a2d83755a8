"""`egomono4d view` and `egomono4d export` on a committed output root (written with the io writer)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from egomono4d.export import read_colmap_text, read_depth_png, read_ply, read_tum
from egomono4d.io import open_output
from service.cli.main import main
from tests.egomono4d.export.sample_clip import make_clip, write_output_root


@pytest.fixture
def output(tmp_path):
    clip = make_clip()
    return write_output_root(tmp_path / "out", [clip]), clip


def test_view_png(output, tmp_path, capsys):
    root, clip = output
    assert main(["view", root, "--clip", clip.key, "--png", str(tmp_path / "v.png")]) == 0
    assert (tmp_path / "v.png").stat().st_size > 1000
    assert "wrote" in capsys.readouterr().out


def test_view_rrd_without_extra(output, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    root, clip = output
    assert main(["view", root, "--clip", clip.key, "--rrd", str(tmp_path / "v.rrd")]) == 2  # exit codes: docs/operations.md
    assert "egomono4d[viewer]" in capsys.readouterr().err


def test_view_unknown_clip(output, capsys):
    root, _ = output
    assert main(["view", root, "--clip", "nope", "--png", "x.png"]) == 2
    assert "no committed clip 'nope'" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["tum", "depth-png", "ply", "colmap"])
def test_export_reads_back_equal_to_the_outputs(output, tmp_path, fmt):
    root, _ = output
    out = tmp_path / "export"
    assert main(["export", root, "--format", fmt, "--out", str(out)]) == 0
    stored = open_output(root).clip("P01-P01_01-0000000")  # what the Parquet files hold (float16 depth)
    folder = out / "P01-P01_01-0000000"
    if fmt == "tum":
        _, poses = read_tum(out / "P01-P01_01-0000000.tum.txt")
        np.testing.assert_allclose(poses, stored.extrinsics, atol=1e-7)
    elif fmt == "depth-png":
        depth = read_depth_png(folder / "depth" / "00003.png")
        np.testing.assert_allclose(depth, stored.depths[3], atol=5e-4 + 1e-6)
    elif fmt == "ply":
        cloud = read_ply(folder / "ply" / "frame_00001.ply")
        w2c = np.linalg.inv(stored.extrinsics[1])
        cam = cloud["points"] @ w2c[:3, :3].T + w2c[:3, 3]
        valid = ~stored.flying[1]
        np.testing.assert_allclose(np.sort(cam[:, 2]), np.sort(stored.depths[1][valid]), rtol=1e-5)
    else:
        model = read_colmap_text(folder / "colmap" / "sparse" / "0")
        np.testing.assert_allclose(model.camera_to_world, stored.extrinsics, atol=1e-8)
        np.testing.assert_allclose(model.intrinsics[model.image_camera], stored.intrinsics, atol=1e-8)
        assert len(model.points) == 12


def test_export_bad_arguments(output, tmp_path, capsys):
    root, _ = output
    assert main(["export", root, "--format", "ply", "--out", str(tmp_path), "--stride", "0"]) == 1
    assert "stride" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing"), "--format", "tum", "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
