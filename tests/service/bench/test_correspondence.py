from __future__ import annotations

import argparse
import json

from service.bench import correspondence as bench


def _args(**overrides) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    argv = ["--scene", "planar", "--frames", "6", "--height", "96", "--width", "128", "--grid", "10", "--timing-pairs", "2"]
    args = parser.parse_args(argv)
    for key, value in overrides.items():
        setattr(args, key, value)
    return args


def test_bench_prints_and_writes_all_figures(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.run(_args(json=str(out), klt=True)) == 0
    printed = capsys.readouterr().out
    figures = json.loads(out.read_text())
    for key in (
        "pair_ms_dis_fb", "pair_cpu_ms_dis_fb", "pair_ms_dis_fb_unloaded_bound", "epe_static_median", "epe_static_mean", "epe_dynamic_median", "epe_static_textured_median",
        "tracks_survive_fraction", "klt_tracks_survive_fraction", "mask_iou_epipolar_lmeds", "mask_iou_flow_residual",
        "flow3d_ade_m", "flow3d_ade_fraction_of_extent",
    ):
        assert key in figures and key in printed
    assert figures["epe_static_textured_median"] < 0.5
    assert figures["flow3d_ade_m_exact_2d_tracks"] < 0.005
    assert set(figures["goals"]) == set(bench.GOALS)
    assert "goal" in printed


def test_bench_rejects_bad_arguments(capsys):
    assert bench.run(_args(frames=1)) == 2
    assert "--frames" in capsys.readouterr().out
