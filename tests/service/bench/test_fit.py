"""`egomono4d bench fit`'s seed discipline (issue 22 item 2): development and reporting seeds disjoint and fixed,
reporting clips on another camera, and a previous run's rows refused when they come from other seeds."""

from __future__ import annotations

import json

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
    """The table's fit rows compare different settings: today's defaults, the tried variant (its fields as
    TRIED says), and the previous defaults only when they are not today's (else two identical rows)."""
    from egomono4d.fitting import FitConfig

    configs = bench.fit_configs()
    assert configs["fit"] == FitConfig()
    tried = configs["fit (tried)"]
    assert tried != configs["fit"] and all(getattr(tried, k) == v for k, v in bench.TRIED.items())
    assert ("fit (previous)" in configs) == (FitConfig(**bench.PREVIOUS_DEFAULTS) != FitConfig())
    assert bench.fit_configs(steps=7)["fit (tried)"].steps == 7  # --steps overrides every fit
