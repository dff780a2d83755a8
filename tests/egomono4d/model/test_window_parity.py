"""The whole EgoMono4D network against one reference window (window_parity.npz), ViT-S/14 weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from egomono4d.model import build_model, load_official_state_dict

OUTPUTS = [
    ("depths", "depths"),
    ("surfaces", "surfaces"),
    ("intrinsics", "intrinsics"),
    ("extrinsics", "extrinsics"),
    ("weights", "backward_correspondence_weights"),
]


@pytest.fixture(scope="module")
def window(parity_dir):
    return dict(np.load(parity_dir / "window_parity.npz"))


@pytest.fixture(scope="module")
def vits14(parity_state_dict):
    model = build_model("vits14", device="meta")  # filled by assignment: no random init
    load_official_state_dict(model, parity_state_dict)
    return model


@pytest.fixture(scope="module")
def output(vits14, window):
    with torch.no_grad():
        return vits14.forward_window(
            torch.from_numpy(window["videos"]),
            torch.from_numpy(window["flows_forward"]),
            torch.from_numpy(window["flows_backward"]),
        )


@pytest.mark.parity  # a full ViT-S/14 window forward (~12 s): make test runs it, make test-fast does not
@pytest.mark.parametrize(("ours", "theirs"), OUTPUTS)
def test_window_matches_reference(output, window, ours, theirs):
    got, want = getattr(output, ours).numpy(), window[theirs]
    assert got.shape == want.shape
    err = np.abs(got - want).max() / np.abs(want).max()
    assert err <= 1e-4, f"{ours}: relative error {err:.2e}"
    assert output.intrinsics_source == "predicted"


def test_vitl14_preset_has_the_released_names_and_shapes(parity_dir):
    manifest = json.loads((parity_dir / "state_dict_manifest_vitl14.json").read_text())["entries"]
    model = build_model("vitl14", device="meta")
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    theirs = {e["name"]: list(e["shape"]) for e in manifest}
    assert sorted(set(ours) - set(theirs)) == []
    assert sorted(set(theirs) - set(ours)) == []
    assert {k for k in ours if ours[k] != theirs[k]} == set()
