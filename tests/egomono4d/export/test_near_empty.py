"""Issue 20 item 8: a near-empty export says so (a COLMAP model of a fitted clip had 3 points from 144 tracks,
written without a word)."""

from __future__ import annotations

import warnings

import pytest

from egomono4d.export import get_exporter, make_export_config
from egomono4d.export.exporters import NearEmptyExportWarning, colmap_points
from tests.egomono4d.export.sample_clip import make_clip


def test_colmap_with_few_points_from_many_tracks_warns_with_both_numbers(tmp_path):
    clip = make_clip()
    cfg = make_export_config("colmap", min_observations=99)  # no track is seen in 99 of the 5 frames
    assert len(colmap_points(cfg, clip)[0]) == 0
    with pytest.warns(NearEmptyExportWarning, match=r"has 0 3D point\(s\) from 13 track\(s\)"):
        get_exporter(cfg)(clip, tmp_path)
    assert (tmp_path / clip.key / "colmap" / "sparse" / "0" / "points3D.txt").exists()  # still written


def test_a_normal_colmap_export_does_not_warn(tmp_path):
    clip = make_clip()
    cfg = make_export_config("colmap")
    assert len(colmap_points(cfg, clip)[0]) >= 8  # the 12 static tracks
    with warnings.catch_warnings():
        warnings.simplefilter("error", NearEmptyExportWarning)
        get_exporter(cfg)(clip, tmp_path)


def test_a_ply_that_keeps_nothing_warns(tmp_path):
    with pytest.warns(NearEmptyExportWarning, match="keeps 0 point"):
        get_exporter(make_export_config("ply", min_confidence=2.0))(make_clip(), tmp_path)
