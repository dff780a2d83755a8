"""Confidence decoder: official names, equality with the reference's order of operations, backward-flow sampling."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from egomono4d.model.confidence import (
    correspondence_weights,
    make_correspondence_weighter,
    make_dino_projector,
)

HIDDEN = 6


def _weighter() -> nn.Sequential:
    torch.manual_seed(0)
    return make_correspondence_weighter(HIDDEN, (10, 4)).eval()


def _inputs(
    batch: int, frames: int, h: int = 4, w: int = 5, height: int = 12, width: int = 16, seed: int = 1
):
    """(depth, dino) at patch resolution (B, F, h, w, hidden), confidence (B, F, H, W, 1), flows."""
    g = torch.Generator().manual_seed(seed)
    depth = torch.randn(batch, frames, h, w, HIDDEN, generator=g)
    dino = torch.randn(batch, frames, h, w, HIDDEN, generator=g)
    conf = torch.rand(batch, frames, height, width, 1, generator=g)
    flows = 0.2 * torch.randn(batch, frames - 1, height, width, 2, generator=g)
    return depth, dino, conf, flows


def _reference_order(weighter, depth, dino, conf, flows) -> torch.Tensor:
    """The reference's computation written out: full-resolution features, concat 4·hidden+2 → MLP."""
    b, p, height, width, _ = flows.shape
    f = p + 1

    def up(x):  # (B, F, h, w, c) -> (B, F, H, W, c)
        x = x.flatten(0, 1).permute(0, 3, 1, 2)
        x = F.interpolate(x, (height, width), mode="bilinear", align_corners=True)
        return x.permute(0, 2, 3, 1).reshape(b, f, height, width, -1)

    dpt, dn = up(depth), up(dino)
    xs = (torch.arange(width) + 0.5) / width
    ys = (torch.arange(height) + 0.5) / height
    xy = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)

    def sample(x):
        s = F.grid_sample(
            x[:, :-1].reshape(b * p, height, width, -1).permute(0, 3, 1, 2),
            ((xy + flows) * 2 - 1).reshape(b * p, height, width, 2),
            mode="bilinear", padding_mode="zeros", align_corners=False,
        )  # fmt: skip
        return s.permute(0, 2, 3, 1).reshape(b, p, height, width, -1)

    cat = torch.cat((sample(dpt), dpt[:, 1:], sample(dn), dn[:, 1:], sample(conf), conf[:, 1:]), -1)
    return weighter(cat).sigmoid().clip(min=0)[..., 0]


@pytest.mark.parity
@pytest.mark.parametrize(
    ("manifest", "embed_dim"), [("state_dict_manifest.json", 384), ("state_dict_manifest_vitl14.json", 1024)]
)
def test_names_and_shapes_equal_manifest(parity_dir, manifest, embed_dim):
    entries = json.loads((parity_dir / manifest).read_text())["entries"]
    expected = {e["name"]: tuple(e["shape"]) for e in entries}
    parts = {
        "dino_projector": make_dino_projector(4 * embed_dim, 512),
        "corr_weighter_perpoint": make_correspondence_weighter(512),
    }
    for name, module in parts.items():
        ours = {f"backbone.{name}.{k}": tuple(v.shape) for k, v in module.state_dict().items()}
        assert ours == {k: v for k, v in expected.items() if k.startswith(f"backbone.{name}.")}


@pytest.mark.parametrize(("batch", "frames"), [(1, 2), (2, 4), (1, 5)])
def test_equals_reference_order_for_any_batch_and_frames(batch, frames):
    weighter = _weighter()
    inputs = _inputs(batch, frames)
    with torch.no_grad():
        ours = correspondence_weights(weighter, *inputs)
        expected = _reference_order(weighter, *inputs)
    assert ours.shape == (batch, frames - 1, 12, 16)
    assert ((ours > 0) & (ours < 1)).all()
    torch.testing.assert_close(ours, expected, rtol=1e-5, atol=1e-6)


def test_frame_t_is_sampled_at_xy_plus_backward_flow():
    """Pure translation: shifting frame t's confidence by d pixels ≡ a backward flow of d pixels."""
    weighter = _weighter()
    with torch.no_grad():  # only the two confidence channels reach the MLP
        weighter[0].weight[:, :-2] = 0
    depth, dino, conf, _ = _inputs(1, 2)
    dx, dy = 3, 2  # pixels
    height, width = conf.shape[2:4]
    flows = torch.zeros(1, 1, height, width, 2)
    flows[..., 0], flows[..., 1] = dx / width, dy / height
    shifted = torch.zeros_like(conf)
    shifted[0, 0, : height - dy, : width - dx] = conf[0, 0, dy:, dx:]  # frame t moved by (-dx, -dy)
    shifted[0, 1] = conf[0, 1]
    with torch.no_grad():
        moved = correspondence_weights(weighter, depth, dino, conf, flows)
        still = correspondence_weights(weighter, depth, dino, shifted, torch.zeros_like(flows))
        # a flow normalized by (W - 1, H - 1) would sample between pixels and differ
        flows_ref = flows.clone()
        flows_ref[..., 0], flows_ref[..., 1] = dx / (width - 1), dy / (height - 1)
        off = correspondence_weights(weighter, depth, dino, conf, flows_ref)
    torch.testing.assert_close(moved, still, rtol=1e-5, atol=1e-6)
    assert (off - still).abs().max() > 1e-4


def test_rejects_mismatched_inputs():
    weighter = _weighter()
    depth, dino, conf, flows = _inputs(1, 3)
    with pytest.raises(ValueError, match="flows_backward"):
        correspondence_weights(weighter, depth, dino, conf, flows[..., :1])
    with pytest.raises(ValueError, match="depth_features"):
        correspondence_weights(weighter, depth, dino, conf, flows[:, :1])
    with pytest.raises(ValueError, match="dino_features"):
        correspondence_weights(weighter, depth, dino[..., :-1], conf, flows)
    with pytest.raises(ValueError, match="confidence"):
        correspondence_weights(weighter, depth, dino, conf[:, :, :-1], flows)
    with pytest.raises(ValueError, match="weighter takes"):
        correspondence_weights(make_correspondence_weighter(HIDDEN + 1), depth, dino, conf, flows)


def test_runs_under_autocast_in_the_weighter_dtype():
    weighter = _weighter()
    inputs = _inputs(1, 3)
    with torch.no_grad():
        plain = correspondence_weights(weighter, *inputs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            autocast = correspondence_weights(weighter, *inputs)
        half_inputs = correspondence_weights(weighter, *(x.to(torch.bfloat16) for x in inputs))
    assert autocast.dtype == torch.float32
    torch.testing.assert_close(autocast, plain)
    assert half_inputs.dtype == torch.float32 and (half_inputs - plain).abs().max() < 0.05
