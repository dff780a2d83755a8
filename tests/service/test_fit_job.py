"""A `depth: {source: fit}` job end to end on a local Ray cluster: a textured synthetic clip is fitted and
committed (the frames table read back through `egomono4d.io.open_output`), a uniform grey clip in the same
shard fails alone with the fit's reason."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, open_output
from jobs.spec import SpecError, load_spec
from service.runtime import run_job

T, H, W = 8, 64, 80


def _shard(folder) -> tuple[str, object]:
    from egomono4d.synthetic import SceneConfig, render_clip

    syn = render_clip(SceneConfig(num_frames=T, height=H, width=W, fps=10.0, track_grid=4), seed=3)
    url = str(folder / "shard-000000.tar")
    with ClipShardWriter(url, frame_format="png") as w:
        w.write(Clip("textured", syn.frames, ClipMetadata(fps=10.0)))
        w.write(Clip("grey", np.full((T, H, W, 3), 120, np.uint8), ClipMetadata(fps=10.0)))
    return url, syn


def _spec(url: str, out: str, **over) -> dict:
    spec = {
        "inputs": {"shards": [url]},
        "output": {"url": out},
        "depth": {"source": "fit", "fit": {"steps": 15, "focal_search_steps": 5, "bundle_steps": 5}},
        "windows": {"size": 8, "overlap": 2},
        "resolution": {"height": H, "width": W, "resize": "none"},
        "tracks": {"grid_size": 6},
        "resources": {"model_replicas": 1},
    }
    spec.update(over)
    return spec


def test_fit_job_end_to_end(ray_cluster, tmp_path):
    url, _ = _shard(tmp_path)
    out_dir = tmp_path / "out"
    summary = run_job(load_spec(_spec(url, str(out_dir))))
    assert summary.clips_ok == 1 and summary.clips_failed == 1, summary
    out = open_output(str(out_dir))
    rows = {r["clip_key"]: r for r in out.table("clips").to_pylist()}
    assert rows["textured"]["status"] == "ok" and rows["textured"]["depth_source"] == "fit"
    assert rows["grey"]["status"] != "ok" and "no texture" in rows["grey"]["error"]
    fit = json.loads(rows["textured"]["fit_json"])  # residuals in the clips table
    assert np.isfinite(fit["residual_px"]) and fit["steps"] >= 1 and rows["grey"]["fit_json"] is None
    result = out.clip("textured")
    assert result.depths.shape == (T, H, W) and np.isfinite(result.depths).all() and (result.depths > 0).all()
    assert np.isfinite(result.extrinsics).all()
    np.testing.assert_allclose(result.extrinsics[0], np.eye(4), atol=1e-5)
    assert out.metadata()["egomono4d.depth_units"] == "up_to_scale"


def test_fit_spec_errors_name_the_field(tmp_path):
    import pytest

    with pytest.raises(SpecError, match=r"depth\.fit: .*FitConfig\.steps=0"):
        load_spec(_spec("/x.tar", str(tmp_path), depth={"source": "fit", "fit": {"steps": 0}}))
    with pytest.raises(SpecError, match=r"depth\.fit\.bogus: .*unknown field"):
        load_spec(_spec("/x.tar", str(tmp_path), depth={"source": "fit", "fit": {"bogus": 1}}))
    with pytest.raises(SpecError, match=r"needs model\.checkpoint"):
        load_spec(_spec("/x.tar", str(tmp_path),
                        depth={"source": "fit", "fit": {"init": "checkpoint", "parametrization": "network"}}))  # fmt: skip


def test_fit_stages_without_ray(tmp_path):
    """decode → correspond → replica (per clip) → finish, as the runtime chains them: one clip fails alone."""
    from egomono4d.io.shard_codec import list_shard
    from service.reconstruct import stages
    from service.reconstruct.fit_predictor import FitClipPredictor
    from service.reconstruct.predictors import get_predictor

    url, _ = _shard(tmp_path)
    spec = load_spec(_spec(url, str(tmp_path / "out")))
    predictor = get_predictor(spec)
    assert isinstance(predictor, FitClipPredictor) and predictor.per_clip
    prepared = [stages.correspond_stage(spec, stages.decode_stage(spec, "s0", url, ref)) for ref in list_shard(url)]
    assert FitClipPredictor.plan_windows(spec, T) == prepared[0].windows == [(0, T)]
    outputs = dict(zip([p.key for p in prepared], stages.infer_isolated(predictor, prepared, 1)))
    assert "no texture" in outputs["grey"].reason
    fit = json.loads(outputs["textured"].row_extra["fit_json"])
    assert fit["steps"] >= 1 and np.isfinite(fit["residual_px"]) and fit["chunks"] == 1
    textured = next(p for p in prepared if p.key == "textured")
    result, row = stages.finish_stage(spec, "hash", textured, outputs["textured"])
    assert row["status"] == "ok" and row["depth_source"] == "fit" and row["model"] == "fit"
    assert json.loads(row["fit_json"]) == fit  # the fit's figures reach the clips row
    assert np.isfinite(result.depths).all() and (result.depths > 0).all()


def test_fit_dynamic_mask_is_the_clips_when_none_supplied(tmp_path):
    """With `irls` the fit's own dynamic masks travel with the windows and become the stored mask
    (dynamic_source "fit_irls"), placed at the windows' frames — not the flow-residual estimate."""
    import torch

    from egomono4d.io.shard_codec import list_shard
    from egomono4d.model.output import WindowOutput
    from service.reconstruct import stages
    from service.reconstruct.predictors import get_predictor
    from service.reconstruct.records import ClipWindows

    url, _ = _shard(tmp_path)
    spec = load_spec(_spec(url, str(tmp_path / "out"),
                           depth={"source": "fit", "fit": {"steps": 12, "focal_search_steps": 4, "irls": True}}))  # fmt: skip
    ref = next(r for r in list_shard(url) if r.key == "textured")
    prepared = stages.correspond_stage(spec, stages.decode_stage(spec, "s0", url, ref))
    windows = get_predictor(spec).predict_clip(prepared)
    assert windows.dynamic is not None and windows.dynamic.shape == (1, T, H, W) and windows.dynamic.dtype == bool
    result, row = stages.finish_stage(spec, "hash", prepared, windows)
    assert row["dynamic_source"] == "fit_irls"
    np.testing.assert_array_equal(result.dynamic, windows.dynamic[0])
    # two overlapping windows: each frame's mask is the OR of the windows that hold it
    a = np.zeros((2, 3, 2, 2), bool)
    a[0, 2, 0, 0] = True  # frame 2 from window 0
    a[1, 0, 1, 1] = True  # frame 2 from window 1 (starts at 2)
    def output(n):
        return WindowOutput(torch.ones(n, 3, 2, 2), None, torch.zeros(n, 3, 3, 3), torch.zeros(n, 3, 4, 4),
                            torch.zeros(n, 2, 2, 2, dtype=torch.float16))

    placed = stages.windows_dynamic(ClipWindows(output(2), model="fit", checkpoint_hash="none", dynamic=a),
                                    [(0, 3), (2, 5)], 5)  # fmt: skip
    assert placed.shape == (5, 2, 2) and placed[2, 0, 0] and placed[2, 1, 1] and placed.sum() == 2
    with pytest.raises(ValueError, match="dynamic"):
        ClipWindows(output(1), model="fit", checkpoint_hash="none", dynamic=np.zeros((1, 2, 2, 2), bool))
