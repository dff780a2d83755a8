"""`egomono4d bench fit`'s seed discipline (issue 22 item 2): development and reporting seeds disjoint and fixed,
reporting clips on another camera, and a previous run's rows refused when they come from other seeds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.bench import fit as bench


def test_development_and_reporting_seeds_are_disjoint_and_fixed():
    assert set(bench.DEVELOPMENT_SEEDS) == {0, 1, 2}  # the clips every default was chosen on
    assert len(bench.REPORTING_SEEDS) >= 3 and not set(bench.DEVELOPMENT_SEEDS) & set(bench.REPORTING_SEEDS)


def test_reporting_clips_draw_their_own_field_of_view():
    fovs = [bench.scene_for(s, 4, 16, 24, 10.0).horizontal_fov_deg for s in bench.REPORTING_SEEDS]
    low, high = bench.REPORTING_FOV_DEG
    assert all(low <= f <= high for f in fovs) and len(set(fovs)) == len(fovs) and 70.0 not in fovs
    assert bench.scene_for(bench.DEVELOPMENT_SEEDS[0], 4, 16, 24, 10.0).horizontal_fov_deg == 70.0


def test_previous_rows_from_other_seeds_are_refused(tmp_path):
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({"seeds": [1], "size": [3, 16, 24, 10.0], "steps": 1, "rows": [],
                                   "load_average": [0.0, 0.0]}))  # fmt: skip
    with pytest.raises(SystemExit, match="another run's seeds"):
        # no fit runs (--fits previous comes from the file); only the cheap provided/constant rows, then the check
        bench.main(["--seeds", "5", "--frames", "4", "--height", "16", "--width", "24", "--steps", "1",
                    "--fits", "previous", "--previous-json", str(earlier)])  # fmt: skip


def test_the_fit_rows_run_different_settings():
    """The table's fit rows compare different settings: today's defaults (the bundle stage with the 3D track loss),
    the previous defaults (PREVIOUS_DEFAULTS: what they were before 22 December), the tried variant (its fields as
    TRIED says: no 3D tracks, no bundle stage) and TRIED with the bundle stage (BUNDLE)."""
    from egomono4d.fitting import FitConfig

    configs = bench.fit_configs()
    today = configs["fit"]
    assert today == FitConfig() and today.bundle_steps > 0 and today.track_weight > 0 and today.irls
    previous = configs["fit (previous)"]
    assert previous != today and all(getattr(previous, k) == v for k, v in bench.PREVIOUS_DEFAULTS.items())
    assert previous.bundle_steps == 0 and previous.steps == 300  # the defaults until 22 December
    tried = configs["fit (tried)"]
    assert tried != today and all(getattr(tried, k) == v for k, v in bench.TRIED.items())
    assert tried.bundle_steps == 0 and tried.track_weight == 0
    bundle = configs[bench.BUNDLE_METHOD]  # TRIED followed by the bundle stage: today's defaults less the 3D tracks
    assert all(getattr(bundle, k) == v for k, v in bench.BUNDLE.items()) and bundle.bundle_steps > 0
    assert bundle == FitConfig(track_weight=0.0)
    assert bench.fit_configs(steps=7)["fit (tried)"].steps == 7  # --steps overrides every fit
    twin = configs[bench.ROUNDING_METHOD]  # today's fit up to rounding: only the Huber delta, by 1e-6 relative
    assert twin != today and twin.huber_delta_px == pytest.approx(today.huber_delta_px * (1 + 1e-6), rel=1e-12)
    assert FitConfig(huber_delta_px=today.huber_delta_px * (1 + 1e-6)) == twin
    assert bench.fit_configs(steps=7)[bench.ROUNDING_METHOD].steps == 7


def test_rounding_noise_line_reports_the_twins_differences_per_clip_and_of_the_mean():
    """Hand-made rows: seed 1 fit 0.150 / twin 0.160, seed 2 fit 0.200 / twin 0.196 (AbsRel); ADE 5 % / 4 % and
    4 % / 4.5 %: per clip |d| AbsRel 0.010 and 0.004 (mean 0.007), mean of the clips 0.175 vs 0.178 (0.003); ADE
    1.0 and 0.5 points (mean 0.75, of the mean 0.25). A seed without a twin is left out."""
    def row(seed, method, absrel, ade):
        return {"seed": seed, "method": method, "absrel": absrel, "ade_frac": ade, "ate_frac": 0.001, "focal_err": 0.05}

    rows = [row(1, "fit", 0.150, 0.05), row(1, bench.ROUNDING_METHOD, 0.160, 0.04),
            row(2, "fit", 0.200, 0.04), row(2, bench.ROUNDING_METHOD, 0.196, 0.045),
            row(3, "fit", 0.9, 0.9), row(1, "fit (previous)", 0.5, 0.5)]  # fmt: skip
    (line,) = bench.rounding_noise(rows)
    assert "on 2 clips" in line
    assert "AbsRel 0.007 (largest 0.010; of the mean 0.003)" in line
    assert "ADE 0.75 (largest 1.00; of the mean 0.25) points" in line
    assert "ATE 0.00 (largest 0.00; of the mean 0.00) points" in line
    assert bench.rounding_noise([row(1, "fit", 0.1, 0.1)]) == []


def test_the_prior_trains_on_development_side_clips_only():
    assert bench.BOOTSTRAP_SEEDS and not set(bench.BOOTSTRAP_SEEDS) & set(bench.REPORTING_SEEDS)


def test_the_prior_row_runs_from_the_checkpoint_and_an_earlier_runs_rows_fill_the_rest(tmp_path):
    """With --prior and no other fit, this run fits only `PRIOR_METHOD` (its start is the network's depth, scored
    against the clip's true depth as `start_absrel`); the earlier JSON's rows of the methods not run are added."""
    import torch

    from egomono4d.model import build_model, save_checkpoint

    torch.manual_seed(0)
    checkpoint = tmp_path / "prior"
    save_checkpoint(build_model("tiny"), checkpoint)
    size = ["--frames", "4", "--height", "32", "--width", "48", "--steps", "1"]
    earlier_row = {"seed": 5, "method": "fit (tried)", "ate_frac": 0.5, "absrel": 0.5, "focal_err": 0.5, "ade_frac": 0.5,
                   "cpu_seconds": 1.0, "seconds": 1.0, "steps": 1}  # fmt: skip
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({"seeds": [5], "size": [4, 32, 48, 10.0], "steps": 1, "rows": [earlier_row],
                                   "load_average": [0.0, 0.0]}))  # fmt: skip
    out = tmp_path / "rows.json"
    assert bench.main(["--seeds", "5", *size, "--fits", "--prior", str(checkpoint), "--previous-json", str(earlier),
                       "--json", str(out)]) == 0  # fmt: skip
    rows = json.loads(out.read_text())["rows"]
    by_method = {r["method"]: r for r in rows}
    assert set(by_method) == {bench.PRIOR_METHOD, "fit (tried)", "provided", "constant"}
    assert by_method["fit (tried)"]["from"] == str(earlier) and "from" not in by_method[bench.PRIOR_METHOD]
    prior = by_method[bench.PRIOR_METHOD]
    assert prior["start_absrel"] > 0 and np.isfinite(prior["start_absrel"]) and prior["steps"] == 1


def test_train_prior_fits_the_bootstrap_seeds_and_saves_a_network_the_prior_row_loads(tmp_path, capsys):
    from egomono4d.model import load_checkpoint

    out = tmp_path / "prior"
    assert bench.main(["--train-prior", str(out), "--frames", "4", "--height", "32", "--width", "48", "--steps", "1",
                       "--prior-steps", "1"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert all(f"seed {seed}:" in printed for seed in bench.BOOTSTRAP_SEEDS) and "prior trained: 1 steps" in printed
    assert load_checkpoint(out).cfg.preset == "tiny"
