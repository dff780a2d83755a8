"""`losses_on_batch` on the `tiny` network (the contract: keys, scalars, gradients, frozen encoder), on a cheap
stand-in network (other batch sizes / frame counts / resolutions, autocast), and bad batches failing with the
field's name."""

from __future__ import annotations

import pytest
import torch

from egomono4d.geometry import unproject
from egomono4d.losses import BATCH_FIELDS, LOSS_NAMES, LossConfig, batch_from_fields, losses_on_batch
from egomono4d.model import WindowOutput, build_model


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    model = build_model("tiny").train()
    for p in model.backbone.unidepth.pixel_encoder.parameters():
        p.requires_grad_(False)
    return model


def _batch(b=2, f=3, h=32, w=48, n=25, seed=0):
    g = torch.Generator().manual_seed(seed)
    flow = 0.01 * torch.randn(b, f - 1, h, w, 2, generator=g)
    depth = 2 + 0.1 * torch.rand(b, f, h, w, 1, generator=g)
    xy = torch.stack(torch.meshgrid((torch.arange(h) + 0.5) / h, (torch.arange(w) + 0.5) / w, indexing="ij")[::-1], -1)
    points = torch.cat([(xy - 0.5) * depth, depth], -1)
    return {
        "videos": torch.rand(b, f, 3, h, w, generator=g),
        "flows_forward": flow,
        "flows_backward": -flow,
        "flows_forward_mask": torch.rand(b, f - 1, h, w, generator=g),
        "flows_backward_mask": torch.rand(b, f - 1, h, w, generator=g),
        "prior_points": points,
        "non_flying": torch.ones(b, f, h, w),
        "static_masks": (torch.rand(b, f, h, w, generator=g) > 0.1).float(),
        "track_xy": torch.rand(b, f, n, 2, generator=g),
        "track_visibility": torch.rand(b, f, n, generator=g) > 0.2,
    }


def _step(model, batch, chunk):
    model.decoder_checkpoint_frames = chunk
    model.zero_grad(set_to_none=True)
    losses = losses_on_batch(model, batch_from_fields(batch))
    losses["loss_total"].backward()
    return losses, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_contract_gradients_frozen_encoder_and_decoder_checkpointing(tiny):
    batch = _batch(f=2)
    losses, grads = _step(tiny, batch, 2)  # training default: the decoder in checkpointed chunks of 2 frames
    assert set(losses) == {*LOSS_NAMES, "loss_total"}
    for name, value in losses.items():
        assert value.shape == () and value.dtype == torch.float32 and torch.isfinite(value), name
    weights = LossConfig()
    total = sum(weights.weight(n) * losses[n].detach() for n in LOSS_NAMES)
    assert float(losses["loss_total"].detach()) == pytest.approx(float(total), rel=1e-6)
    assert not [n for n in grads if n.startswith("backbone.unidepth.pixel_encoder.")]  # frozen: no gradient
    decoder = [g for n, g in grads.items() if n.startswith("backbone.unidepth.pixel_decoder.")]
    assert decoder and all(torch.isfinite(g).all() for g in decoder)
    assert any(float(g.abs().max()) > 0 for g in decoder)

    # the memory saver changes no number: the same step with every activation kept
    plain, plain_grads = _step(tiny, batch, None)
    tiny.decoder_checkpoint_frames = 2
    for name in plain:  # batch-size-dependent GEMM rounding (~1e-7 of K) shows in loss_cc, a difference of Ks
        assert float(losses[name].detach()) == pytest.approx(float(plain[name].detach()), rel=1e-5, abs=2e-6), name
    assert grads.keys() == plain_grads.keys()
    overall = max(float(g.abs().max()) for g in plain_grads.values())
    for name, g in plain_grads.items():
        if name.endswith("double_conv.0.bias"):
            continue  # a bias feeding train-mode BatchNorm: its gradient is 0 up to rounding noise
        err = float((grads[name] - g).abs().max())
        assert err <= 1e-3 * float(g.abs().max()) + 1e-6 * overall, (name, err)


class _Stub(torch.nn.Module):
    """A cheap stand-in with `forward_window` (a Linear per pixel), so sizes and autocast are tested fast."""

    def __init__(self):
        super().__init__()
        self.pixel = torch.nn.Linear(3, 2)
        self.focal = torch.nn.Parameter(torch.tensor(0.9))

    def forward_window(self, videos, flows_forward, flows_backward):
        b, f = videos.shape[:2]
        out = self.pixel(videos.permute(0, 1, 3, 4, 2))  # bf16 under autocast
        depths = 1.5 + torch.sigmoid(out[..., 0])
        K = torch.eye(3).repeat(b, f, 1, 1)
        K[..., 0, 0] = K[..., 1, 1] = self.focal * (1 + 0.01 * torch.arange(b)[:, None])
        K[..., :2, 2] = 0.5
        surfaces = unproject(depths, K, normalized=True)
        extrinsics = torch.eye(4).repeat(b, f, 1, 1)
        extrinsics[..., 0, 3] = 0.01 * torch.arange(f)
        weights = torch.sigmoid(out[:, 1:, ..., 1])
        return WindowOutput(depths, surfaces, K, extrinsics, weights)


@pytest.mark.parametrize(("b", "f", "h", "w", "n"), [(2, 2, 20, 24, 4), (4, 3, 24, 40, 9), (6, 5, 16, 16, 1)])
def test_other_sizes_frames_resolutions_and_autocast(b, f, h, w, n):
    stub = _Stub()
    batch = _batch(b=b, f=f, h=h, w=w, n=n, seed=b)
    plain = losses_on_batch(stub, batch_from_fields(batch))
    assert all(v.shape == () and torch.isfinite(v) for v in plain.values())
    plain["loss_total"].backward()
    assert torch.isfinite(stub.pixel.weight.grad).all() and float(stub.pixel.weight.grad.abs().sum()) > 0
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = losses_on_batch(stub, batch_from_fields(batch))
    assert all(v.dtype == torch.float32 and torch.isfinite(v) for v in mixed.values())
    assert float(mixed["loss_cc"].detach()) == pytest.approx(float(plain["loss_cc"].detach()), rel=1e-5)  # K is not autocast


def test_bad_batches_name_the_field(tiny):
    batch = _batch()
    with pytest.raises(ValueError, match="pairs"):
        losses_on_batch(tiny, batch_from_fields({k: v[:1] for k, v in batch.items()}))
    missing = {k: v for k, v in batch.items() if k != "static_masks"}
    with pytest.raises(ValueError, match="static_masks"):
        losses_on_batch(tiny, batch_from_fields(missing))
    wrong = dict(batch, flows_backward_mask=batch["flows_backward_mask"][:, :1])
    with pytest.raises(ValueError, match="flows_backward_mask"):
        losses_on_batch(tiny, batch_from_fields(wrong))
    nan = dict(batch, prior_points=batch["prior_points"].clone())
    nan["prior_points"][0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="prior_points"):
        losses_on_batch(tiny, batch_from_fields(nan))
    assert set(BATCH_FIELDS) == set(batch)

