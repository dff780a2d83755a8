"""`egomono4d bench model` runs end to end on the tiny preset and writes its figures (no timing assertions)."""

from __future__ import annotations

import argparse
import json

from service.bench import model as bench


def test_bench_tiny_writes_figures_and_autocast_errors(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "bench.json"
    args = parser.parse_args(
        ["--preset", "tiny", "--frames", "2", "--height", "96", "--width", "128", "--repeats", "1",
         "--warmup", "0", "--autocast", "bfloat16", "--json", str(out)]
    )  # fmt: skip
    assert bench.run(args) == 0
    rows = json.loads(out.read_text())["results"]
    assert [r["dtype"] for r in rows] == ["float32", "bfloat16"]
    assert rows[0]["frames_per_second"] > 0 and rows[0]["peak_memory_gb"] > 0
    assert set(rows[1]["relative_error_vs_float32"]) == set(bench.OUTPUT_NAMES)
    assert "frames/s" in capsys.readouterr().out


def test_bench_refuses_parity_weights_for_tiny(tmp_path):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert bench.run(parser.parse_args(["--preset", "tiny", "--parity-dir", str(tmp_path)])) == 2
