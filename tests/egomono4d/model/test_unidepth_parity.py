"""UniDepth V2 (bebc4b2) prior against the reference outputs in unidepth_parity.npz."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.model.unidepth import UniDepth, UniDepthConfig, network_shape

PREFIX = "backbone.unidepth."


@pytest.fixture(scope="module")
def unidepth(parity_dir, parity_state_dict):
    cfg = UniDepthConfig.from_unidepth_json(parity_dir / "unidepth_configs" / "unidepth-v2-vits14.json")
    model = UniDepth(cfg).eval()
    sd = {k[len(PREFIX) :]: v for k, v in parity_state_dict.items() if k.startswith(PREFIX)}
    model.load_state_dict(sd, strict=True)
    return model


def test_token_budget_gives_30x40_patches():
    assert network_shape(288, 384, 14, (900, 1200)) == ((420, 560), 30 / 288 * 14)


@pytest.mark.parity  # a full ViT-S/14 UniDepth forward (~3.5 s): make test runs it, make test-fast does not
def test_unidepth_infer_matches_reference(unidepth, parity_dir):
    ref = np.load(parity_dir / "unidepth_parity.npz")
    out = unidepth.infer(torch.from_numpy(ref["rgb"]))
    for ours, theirs in [
        ("depth", "unidepth_depth"),
        ("points", "unidepth_points"),
        ("intrinsics", "unidepth_intrinsics"),
        ("confidence", "unidepth_confidence"),
    ]:
        got, want = out[ours].numpy(), ref[theirs]
        assert got.shape == want.shape, ours
        err = np.abs(got - want).max() / np.abs(want).max()
        assert err <= 1e-4, f"{ours}: relative error {err:.2e}"


def test_infer_rejects_bad_shape(unidepth):
    with pytest.raises(ValueError, match="rgb must be"):
        unidepth.infer(torch.zeros(4, 288, 384, dtype=torch.uint8))


def test_config_from_json_reports_missing_field(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"model": {"pixel_encoder": {}}}')
    with pytest.raises(ValueError, match=r"bad\.json"):
        UniDepthConfig.from_unidepth_json(path)


def test_config_from_json_rejects_other_models(parity_dir):
    import json

    raw = json.loads((parity_dir / "unidepth_configs" / "unidepth-v2-vitl14.json").read_text())
    cfg = UniDepthConfig.from_unidepth_json(raw)
    assert cfg.encoder.embed_dim == 1024 and cfg.encoder.output_idx == [21, 22, 23, 24]
    raw["model"]["name"] = "UniDepthV1"
    with pytest.raises(ValueError, match="not UniDepth V2"):
        UniDepthConfig.from_unidepth_json(raw)
