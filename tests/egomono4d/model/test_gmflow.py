"""GMFlow: parity with the reference, official names, loading forms and errors, clip wrapper."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from egomono4d.model.gmflow import (
    LIGHTNING_PREFIX,
    GMFlow,
    GMFlowConfig,
    load_gmflow_state_dict,
    normalize_flow,
    reference_normalized_flow,
)


@pytest.fixture(scope="module")
def small_model() -> GMFlow:
    torch.manual_seed(0)
    return GMFlow().eval()


@pytest.mark.parity
def test_gmflow_matches_reference_fixture(parity_dir, deterministic_weights):
    weights = deterministic_weights.state_dict_from_manifest(
        str(parity_dir / "gmflow_state_dict_manifest.json")
    )
    model = GMFlow.from_state_dict(weights)
    data = np.load(parity_dir / "gmflow_parity.npz")
    with torch.no_grad():
        flow = model(torch.from_numpy(data["image0"])[None], torch.from_numpy(data["image1"])[None])[0]
    reference = torch.from_numpy(data["flow"])
    assert flow.shape == reference.shape == (2, 288, 384)
    error = (flow - reference).abs().max().item()
    assert error <= 1e-4 * reference.abs().max().item(), f"max abs error {error}"


@pytest.mark.parity
def test_gmflow_names_and_shapes_equal_manifest(parity_dir):
    entries = json.loads((parity_dir / "gmflow_state_dict_manifest.json").read_text())["entries"]
    manifest = {e["name"]: tuple(e["shape"]) for e in entries}
    ours = {k: tuple(v.shape) for k, v in GMFlow().state_dict().items()}
    assert ours == manifest


def test_loads_lightning_pth_and_safetensors_forms(small_model, tmp_path):
    from safetensors.torch import save_file

    sd = {k: v.clone() for k, v in small_model.state_dict().items()}
    probe = "transformer.layers.0.self_attn.q_proj.weight"
    lightning = {
        "state_dict": {
            **{LIGHTNING_PREFIX + k: v for k, v in sd.items()},
            "model.other.weight": torch.ones(1),
        }
    }
    torch.save({"model": sd}, tmp_path / "gmflow.pth")
    torch.save(lightning, tmp_path / "run.ckpt")
    save_file(sd, str(tmp_path / "gmflow.safetensors"))
    for source in (
        lightning,
        {"model": sd},
        tmp_path / "gmflow.pth",
        tmp_path / "run.ckpt",
        tmp_path / "gmflow.safetensors",
    ):
        model = GMFlow()
        load_gmflow_state_dict(model, source)
        assert torch.equal(model.state_dict()[probe], sd[probe]), source


def test_loading_errors_name_the_problem(small_model, tmp_path):
    sd = dict(small_model.state_dict())
    missing = {k: v for k, v in sd.items() if k != "upsampler.0.bias"}
    with pytest.raises(ValueError, match=r"missing \[upsampler\.0\.bias\]"):
        load_gmflow_state_dict(GMFlow(), missing)
    with pytest.raises(ValueError, match=r"unexpected \[extra\.weight\]"):
        load_gmflow_state_dict(GMFlow(), {**sd, "extra.weight": torch.zeros(1)})
    wrong = {**sd, "upsampler.0.bias": torch.zeros(3)}
    with pytest.raises(ValueError, match=r"upsampler\.0\.bias: expected \(256,\), got \(3,\)"):
        load_gmflow_state_dict(GMFlow(), wrong)
    torch.save({"model": sd}, tmp_path / "full.pth")
    data = (tmp_path / "full.pth").read_bytes()
    (tmp_path / "truncated.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"truncated\.pth"):
        load_gmflow_state_dict(GMFlow(), tmp_path / "truncated.pth")
    with pytest.raises(ValueError, match="no GMFlow weights"):
        load_gmflow_state_dict(GMFlow(), {"state_dict": {"model.backbone.x": torch.zeros(1)}})
    with pytest.raises(FileNotFoundError, match=r"absent\.pth"):
        load_gmflow_state_dict(GMFlow(), tmp_path / "absent.pth")


def test_rejects_bad_inputs_and_configs(small_model):
    with pytest.raises(ValueError, match="multiples of 16"):
        small_model(torch.rand(1, 3, 40, 48), torch.rand(1, 3, 40, 48))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        small_model(torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 48))
    with pytest.raises(ValueError, match="at least 2 frames"):
        small_model.compute_clip(torch.zeros(1, 32, 32, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        small_model.compute_clip(torch.zeros(3, 32, 32, 4, dtype=torch.uint8))
    with pytest.raises(ValueError, match="num_scales=1"):
        GMFlowConfig(num_scales=2)


def test_compute_clip_equals_separate_passes_per_direction(small_model):
    torch.manual_seed(1)
    frames = (torch.rand(4, 32, 48, 3) * 255).to(torch.uint8)
    forward, backward = small_model.compute_clip(frames)
    assert forward.shape == backward.shape == (3, 32, 48, 2)
    videos = frames.permute(0, 3, 1, 2).float() / 255
    with torch.no_grad():
        # the reference: forward[t] = GMFlow(t, t+1), backward[t] = GMFlow(t+1, t) (reversed video)
        expected_fw = small_model(videos[:-1], videos[1:]).permute(0, 2, 3, 1)
        expected_bw = small_model(videos[1:], videos[:-1]).permute(0, 2, 3, 1)
    torch.testing.assert_close(forward, expected_fw, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(backward, expected_bw, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(forward, -backward, atol=1e-3)  # really two directions
    # chunking the pairs (chunks share their boundary frame) does not change the result
    chunked = GMFlow(GMFlowConfig(pair_batch_size=2)).eval()
    chunked.load_state_dict(small_model.state_dict())
    chunked_fw, chunked_bw = chunked.compute_clip(frames)
    torch.testing.assert_close(chunked_fw, forward, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(chunked_bw, backward, rtol=1e-5, atol=1e-5)


def test_flow_normalizations():
    flow = torch.zeros(1, 4, 8, 2)
    flow[..., 0], flow[..., 1] = 8.0, 4.0
    ours = normalize_flow(flow)
    assert torch.allclose(ours[..., 0], torch.tensor(1.0)) and torch.allclose(ours[..., 1], torch.tensor(1.0))
    ref = reference_normalized_flow(flow)
    assert torch.allclose(ref[..., 0], torch.tensor(8 / 7)) and torch.allclose(
        ref[..., 1], torch.tensor(4 / 3)
    )


def test_autocast_does_not_change_the_flow(small_model):
    torch.manual_seed(2)
    image0, image1 = torch.rand(1, 3, 32, 48), torch.rand(1, 3, 32, 48)
    with torch.no_grad():
        plain = small_model(image0, image1)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            autocast = small_model(image0, image1)
    assert autocast.dtype == torch.float32
    torch.testing.assert_close(autocast, plain)
