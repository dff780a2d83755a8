"""Weights from fsspec URLs (a real S3 protocol server, moto) and the GMFlow of a released checkpoint."""

from __future__ import annotations

import logging

import fsspec
import numpy as np
import pytest
import torch

from egomono4d.model import GMFlow, build_model
from egomono4d.model.loading import (
    CheckpointError,
    load_checkpoint,
    load_gmflow,
    load_released_checkpoint,
    save_checkpoint,
)


@pytest.fixture(scope="module")
def tiny_state():
    torch.manual_seed(1)
    return {k: v.clone() for k, v in build_model("tiny").state_dict().items()}


def _same(state, expected) -> bool:
    return all(torch.equal(state[k], v) for k, v in expected.items())


def _upload(local, url: str) -> str:
    fsspec.filesystem("s3").put(str(local), url.removeprefix("s3://"))
    return url


def test_own_checkpoint_and_released_checkpoint_from_s3(s3_bucket, tmp_path, tiny_state):
    model = build_model("tiny")
    model.load_state_dict(tiny_state)
    weights, config = save_checkpoint(model, tmp_path / "run" / "step-10")
    _upload(weights, f"s3://{s3_bucket}/ckpt/step-10.safetensors")
    _upload(config, f"s3://{s3_bucket}/ckpt/step-10.json")
    back = load_checkpoint(f"s3://{s3_bucket}/ckpt/step-10").state_dict()
    for name, value in tiny_state.items():
        assert torch.equal(back[name], value), name

    flow_state = {k: v + 0.5 for k, v in GMFlow().state_dict().items()}
    ckpt = {"state_dict": {**{f"model.{k}": v for k, v in tiny_state.items()},
                           **{f"flow_predictor.model.{k}": v for k, v in flow_state.items()}}}  # fmt: skip
    torch.save(ckpt, tmp_path / "released.ckpt")
    url = _upload(tmp_path / "released.ckpt", f"s3://{s3_bucket}/released/ptr_all_350k.ckpt")
    net, flow, report = load_released_checkpoint(url, preset="tiny")
    assert report.source == url and report.loaded == len(tiny_state)
    name = "backbone.dino_projector.0.weight"
    assert torch.equal(net.state_dict()[name], tiny_state[name])
    assert _same(flow.state_dict(), flow_state)


def test_flow_weights_from_s3_reach_the_flow_provider(s3_bucket, tmp_path):
    from egomono4d.correspondence import FlowConfig, get_flow_provider

    torch.manual_seed(3)
    state = GMFlow().state_dict()
    torch.save({"model": state}, tmp_path / "gmflow.pth")
    url = _upload(tmp_path / "gmflow.pth", f"s3://{s3_bucket}/weights/gmflow.pth")
    provider = get_flow_provider(FlowConfig(name="gmflow", weights=url))
    assert _same(provider.model.state_dict(), state)


def test_missing_and_malformed_urls_name_the_url(s3_bucket):
    fs = fsspec.filesystem("s3")
    with pytest.raises(CheckpointError, match=rf"s3://{s3_bucket}/nope\.ckpt does not exist"):
        load_released_checkpoint(f"s3://{s3_bucket}/nope.ckpt", preset="tiny")
    with pytest.raises(CheckpointError, match=r"checkpoint config .*absent\.json does not exist"):
        load_checkpoint(f"s3://{s3_bucket}/absent")
    fs.pipe(f"{s3_bucket}/broken.ckpt", b"PK\x03\x04 not really a zip")
    with pytest.raises(CheckpointError, match=rf"s3://{s3_bucket}/broken\.ckpt"):
        load_released_checkpoint(f"s3://{s3_bucket}/broken.ckpt", preset="tiny")
    with pytest.raises(FileNotFoundError, match=r"absent\.pth"):
        GMFlow.from_state_dict(f"s3://{s3_bucket}/absent.pth")


@pytest.mark.parity
def test_released_checkpoint_gmflow_is_used_and_named(parity_dir, deterministic_weights, tiny_state, tmp_path,
                                                      caplog):  # fmt: skip
    """A synthetic released checkpoint whose `flow_predictor.model.*` follow the parity weight rule:
    the GMFlow `load_gmflow` takes from it reproduces the reference's flow on the parity frames."""
    gmflow = deterministic_weights.state_dict_from_manifest(
        str(parity_dir / "gmflow_state_dict_manifest.json")
    )
    ckpt = {"state_dict": {**{f"model.{k}": v for k, v in tiny_state.items()},
                           **{f"flow_predictor.model.{k}": v for k, v in gmflow.items()}}}  # fmt: skip
    torch.save(ckpt, tmp_path / "ptr_all_350k.ckpt")
    with caplog.at_level(logging.INFO, logger="egomono4d.model.loading"):
        model, choice = load_gmflow(None, tmp_path / "ptr_all_350k.ckpt")
    assert choice.origin == "checkpoint" and choice.tensors == len(gmflow)
    assert f"the GMFlow of checkpoint {tmp_path / 'ptr_all_350k.ckpt'}" in caplog.text
    data = np.load(parity_dir / "gmflow_parity.npz")
    with torch.no_grad():
        flow = model(torch.from_numpy(data["image0"])[None], torch.from_numpy(data["image1"])[None])[0]
    reference = torch.from_numpy(data["flow"])
    assert (flow - reference).abs().max().item() <= 1e-4 * reference.abs().max().item()

    # explicit flow weights win, and the choice says the checkpoint was not consulted
    torch.manual_seed(5)
    other = GMFlow().state_dict()
    torch.save({"model": other}, tmp_path / "gmflow.pth")
    model, choice = load_gmflow(tmp_path / "gmflow.pth", tmp_path / "ptr_all_350k.ckpt")
    assert choice.origin == "weights" and "is not consulted" in choice.describe()
    assert _same(model.state_dict(), other)


def test_checkpoint_without_gmflow_or_no_source_says_what_to_set(tmp_path, tiny_state):
    torch.save({"state_dict": {f"model.{k}": v for k, v in tiny_state.items()}}, tmp_path / "net_only.ckpt")
    with pytest.raises(CheckpointError, match=r"holds no GMFlow weights .*flow\.weights"):
        load_gmflow(None, tmp_path / "net_only.ckpt")
    with pytest.raises(CheckpointError, match=r"set flow\.weights, or model\.checkpoint"):
        load_gmflow(None, None)
    bad = {"state_dict": {"flow_predictor.model.backbone.conv1.weight": torch.zeros(2)}}
    torch.save(bad, tmp_path / "bad.ckpt")
    with pytest.raises(CheckpointError, match="do not match GMFlow"):
        load_gmflow(None, tmp_path / "bad.ckpt")
