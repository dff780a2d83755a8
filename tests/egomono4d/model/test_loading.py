"""Loading: strict official state dicts, Lightning checkpoints, UniDepth .bin + .json, our safetensors."""

from __future__ import annotations

import shutil

import pytest
import torch

from egomono4d.model import build_model
from egomono4d.model.loading import (
    CheckpointError,
    load_checkpoint,
    load_official_state_dict,
    load_unidepth,
    save_checkpoint,
)
from egomono4d.model.unidepth import UniDepth, UniDepthConfig


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return build_model("tiny")


@pytest.fixture(scope="module")
def tiny_state(tiny):
    return {k: v.clone() for k, v in tiny.state_dict().items()}


def _perturbed(state):
    return {k: (v + 1 if v.is_floating_point() else v) for k, v in state.items()}


def test_strict_load_of_official_names(tiny, tiny_state):
    fresh = build_model("tiny")
    report = load_official_state_dict(fresh, _perturbed(tiny_state))
    assert report.loaded == len(tiny_state) and report.ignored == []
    name = "backbone.unidepth.pixel_encoder.cls_token"
    torch.testing.assert_close(fresh.state_dict()[name], tiny_state[name] + 1)


def test_lightning_checkpoint_splits_network_gmflow_and_reports_the_rest(tmp_path, tiny_state):
    ckpt = {
        "epoch": 3,
        "state_dict": {
            **{f"model.{k}": v for k, v in tiny_state.items()},
            "flow_predictor.model.backbone.conv1.weight": torch.zeros(2, 3),
            "losses.shape.buffer": torch.zeros(1),
        },
    }
    path = tmp_path / "released.ckpt"
    torch.save(ckpt, path)
    report = load_official_state_dict(build_model("tiny"), path)
    assert report.loaded == len(tiny_state)
    assert "losses.shape.buffer" in report.ignored and "<top-level epoch>" in report.ignored
    assert list(report.gmflow_state_dict) == ["backbone.conv1.weight"]


def test_mis_shaped_missing_and_unexpected_keys_are_listed(tiny_state):
    bad = dict(tiny_state)
    bad["backbone.dino_projector.0.weight"] = torch.zeros(3, 3)
    del bad["backbone.unidepth.pixel_encoder.cls_token"]
    bad["backbone.extra.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError) as info:
        load_official_state_dict(build_model("tiny"), bad)
    text = str(info.value)
    assert "mis-shaped (1)" in text and "backbone.dino_projector.0.weight: checkpoint (3, 3)" in text
    assert "missing (1)" in text and "pixel_encoder.cls_token" in text
    assert "unexpected (1)" in text and "backbone.extra.weight" in text


def test_truncated_file_names_the_file(tmp_path, tiny_state):
    path = tmp_path / "cut.ckpt"
    torch.save({"state_dict": tiny_state}, path)
    path.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match=r"cut\.ckpt"):
        load_official_state_dict(build_model("tiny"), path)


def test_wrong_file_and_missing_file_name_the_file(tmp_path):
    path = tmp_path / "notes.pth"
    path.write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match=r"notes\.pth"):
        load_official_state_dict(build_model("tiny"), path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_official_state_dict(build_model("tiny"), tmp_path / "absent.ckpt")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 16)
    with pytest.raises(CheckpointError, match=r"bad\.safetensors"):
        load_official_state_dict(build_model("tiny"), bad)


class _Payload:
    def __reduce__(self):
        return (print, ("code ran",))


def test_pickled_code_is_refused(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"x": _Payload()}, path)
    with pytest.raises(CheckpointError, match=r"evil\.pth"):
        load_official_state_dict(build_model("tiny"), path)


def test_own_checkpoint_roundtrip(tmp_path, tiny):
    weights, config = save_checkpoint(tiny, tmp_path / "run1")
    assert weights.suffix == ".safetensors" and config.suffix == ".json"
    back = load_checkpoint(tmp_path / "run1.safetensors")
    assert back.cfg == tiny.cfg
    for k, v in tiny.state_dict().items():
        assert torch.equal(back.state_dict()[k], v), k
    config.write_text("{broken")
    with pytest.raises(CheckpointError, match=r"run1\.json"):
        load_checkpoint(tmp_path / "run1")


def test_unidepth_bin_and_json_pair(tmp_path, parity_dir, parity_state_dict):
    prefix = "backbone.unidepth."
    part = {k[len(prefix) :]: v for k, v in parity_state_dict.items() if k.startswith(prefix)}
    torch.save(part, tmp_path / "unidepth-v2-vits14.bin")
    shutil.copy(parity_dir / "unidepth_configs" / "unidepth-v2-vits14.json", tmp_path)
    prior = load_unidepth(tmp_path / "unidepth-v2-vits14.bin")
    name = "pixel_encoder.pos_embed"
    assert torch.equal(prior.state_dict()[name], part[name])
    # the same prior from the EgoMono4D (official-name) state dict
    other = UniDepth(UniDepthConfig.from_unidepth_json(tmp_path / "unidepth-v2-vits14.json"))
    report = load_official_state_dict(other, parity_state_dict)
    assert report.loaded == len(part) and "backbone.dino_projector.0.weight" in report.ignored


def test_released_checkpoint_gives_network_and_gmflow(tmp_path, tiny_state):
    from egomono4d.model import GMFlow, load_released_checkpoint

    flow_state = GMFlow().state_dict()
    ckpt = {
        "state_dict": {
            **{f"model.{k}": v for k, v in tiny_state.items()},
            **{f"flow_predictor.model.{k}": v for k, v in flow_state.items()},
        }
    }
    torch.save(ckpt, tmp_path / "ptr_all_350k.ckpt")
    model, flow, report = load_released_checkpoint(tmp_path / "ptr_all_350k.ckpt", preset="tiny")
    assert isinstance(flow, GMFlow) and report.ignored == [] and report.loaded == len(tiny_state)
    assert torch.equal(
        model.state_dict()["backbone.dino_projector.0.weight"], tiny_state["backbone.dino_projector.0.weight"]
    )
    name = next(iter(flow_state))
    assert torch.equal(flow.state_dict()[name], flow_state[name])
    ckpt["state_dict"]["flow_predictor.model.extra"] = torch.zeros(1)
    torch.save(ckpt, tmp_path / "bad_flow.ckpt")
    with pytest.raises(CheckpointError, match="GMFlow"):
        load_released_checkpoint(tmp_path / "bad_flow.ckpt", preset="tiny")
