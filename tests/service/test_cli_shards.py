"""`egomono4d shards make` through the CLI entry point."""

from __future__ import annotations

import json

import cv2
import numpy as np

from service.cli.main import main


def test_shards_make_cli(tmp_path, capsys):
    folder = tmp_path / "frames" / "seq"
    folder.mkdir(parents=True)
    for t in range(6):
        cv2.imwrite(str(folder / f"{t:05d}.jpg"), np.full((20, 30, 3), 20 * t, np.uint8))
    (folder / "00006.jpg").write_bytes(b"broken")
    out = tmp_path / "shards"
    code = main(["shards", "make", str(tmp_path / "frames"), "-o", str(out), "--clip-length", "7",
                 "--keep-native", "--no-ray"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0
    assert "00006.jpg" in captured.err  # reported by name, not fatal
    index = json.loads((out / "index.json").read_text())
    assert index["num_clips"] == 1 and index["num_frames"] == 6
    assert "1 shards (1 written" in captured.out


def test_shards_make_cli_errors(tmp_path, capsys):
    assert main(["shards", "make", str(tmp_path / "nothing"), "-o", str(tmp_path / "o"), "--no-ray"]) == 2
    err = capsys.readouterr().err
    assert "nothing: no such file or folder" in err and "no image folders" in err
    assert main(["shards", "make", str(tmp_path), "-o", str(tmp_path / "o"), "--clip-length", "1", "--no-ray"]) == 2
    assert "clip_length must be >= 2" in capsys.readouterr().err
