"""The training step against the reference (loss_parity.npz): ViT-S/14 deterministic weights, train mode.

`losses_on_batch` on the fixture's inputs must give every loss and `loss_total` within 1e-4 relative,
the five stored gradients within 1e-3 relative (max |diff| / max |value|), and no gradient on the frozen
DINOv2 encoder (`backbone.unidepth.pixel_encoder.*`). One forward + backward (~20 s idle on 2 cores, peak
RSS measured in NOTES); skipped with a reason when ../shared/parity/loss_parity.npz is absent.
"""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch

from egomono4d.losses import BATCH_FIELDS, LOSS_NAMES, batch_from_fields, losses_on_batch
from egomono4d.model import build_model, load_official_state_dict

pytestmark = pytest.mark.parity


@pytest.fixture(scope="module")
def fixture(parity_dir):
    path = parity_dir / "loss_parity.npz"
    if not path.exists():
        pytest.skip(f"loss parity fixture not found at {path}")
    return dict(np.load(path))


@pytest.fixture(scope="module")
def step(fixture, parity_dir, deterministic_weights):
    state = deterministic_weights.state_dict_from_manifest(str(parity_dir / "state_dict_manifest.json"))
    model = build_model("vits14", device="meta")  # filled by assignment: no random init
    load_official_state_dict(model, state)
    del state
    gc.collect()
    model.train()  # BatchNorm on batch statistics, as the reference's training step
    for parameter in model.backbone.unidepth.pixel_encoder.parameters():
        parameter.requires_grad_(False)  # the reference freezes the DINOv2 encoder
    batch = batch_from_fields({key: torch.from_numpy(fixture[key]) for key in BATCH_FIELDS})
    losses = losses_on_batch(model, batch)
    losses["loss_total"].backward()
    values = {k: float(v.detach()) for k, v in losses.items()}
    grads = {name: (None if p.grad is None else p.grad.numpy().copy()) for name, p in model.named_parameters()}
    del model, losses
    gc.collect()
    return values, grads


@pytest.mark.parametrize("name", [*LOSS_NAMES, "loss_total"])
def test_loss_matches_reference(step, fixture, name):
    got, want = step[0][name], float(fixture[name])
    assert abs(got - want) <= 1e-4 * abs(want), f"{name}: ours {got:.7g}, reference {want:.7g}"


def test_gradients_match_reference(step, fixture):
    grads = step[1]
    for name in fixture["grad_names"]:
        got, want = grads[str(name)], fixture[f"grad__{name}"]
        assert got is not None, f"{name}: no gradient"
        err = np.abs(got - want).max() / np.abs(want).max()
        assert err <= 1e-3, f"{name}: relative gradient error {err:.2e}"


def test_frozen_encoder_gets_no_gradient(step):
    grads = step[1]
    encoder = [n for n in grads if n.startswith("backbone.unidepth.pixel_encoder.")]
    assert encoder, "no encoder parameters found"
    assert [n for n in encoder if grads[n] is not None] == []
    # and everything else the reference trains does get one (the unused camera-token projector aside)
    trained = [n for n in grads if not n.startswith(("backbone.unidepth.pixel_encoder.", "backbone.camera_token_projector_list."))]
    assert [n for n in trained if grads[n] is None] == []
