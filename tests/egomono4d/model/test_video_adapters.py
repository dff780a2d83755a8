"""Video adapters: official names/shapes, shapes for any B and F, the UNet3D/transformer math, the camera-token quirk."""

from __future__ import annotations

import json

import pytest
import torch

from egomono4d.model.video_adapters import TemporalTransformer, UNet3D, VideoAdapters, VideoAdaptersConfig

ADAPTER_PREFIXES = (
    "backbone.feature_fusion_unet_list.",
    "backbone.token_projector_list.",
    "backbone.global_token_projector_list.",
    "backbone.camera_token_projector_list.",
)


def _manifest_subset(path) -> dict[str, tuple[int, ...]]:
    entries = json.loads(path.read_text())["entries"]
    return {
        e["name"][len("backbone.") :]: tuple(e["shape"])
        for e in entries
        if e["name"].startswith(ADAPTER_PREFIXES)
    }


def _small() -> VideoAdapters:
    torch.manual_seed(0)
    cfg = VideoAdaptersConfig(
        embed_dim=16,
        unet_channels=(8, 8, 12, 12),
        transformer_heads=2,
        transformer_dim_head=4,
        transformer_mlp_dim=8,
    )
    return VideoAdapters(cfg).eval()


@pytest.mark.parity
@pytest.mark.parametrize(
    ("manifest", "embed_dim"), [("state_dict_manifest.json", 384), ("state_dict_manifest_vitl14.json", 1024)]
)
def test_names_and_shapes_equal_manifest(parity_dir, manifest, embed_dim):
    with torch.device("meta"):
        adapters = VideoAdapters(VideoAdaptersConfig(embed_dim=embed_dim))
    ours = {k: tuple(v.shape) for k, v in adapters.state_dict().items()}
    assert ours == _manifest_subset(parity_dir / manifest)


@pytest.mark.parametrize(("batch", "frames"), [(1, 2), (2, 4), (1, 5)])
def test_shapes_for_any_batch_and_frames(batch, frames):
    adapters = _small()
    h, w, c = 8, 10, 16
    feats = [torch.randn(batch * frames, h, w, c) for _ in range(4)]
    toks = [torch.randn(batch * frames, 1, c) for _ in range(4)]
    out = adapters(feats, toks, toks[-2:], toks, batch)
    assert [tuple(x.shape) for x in out.features] == [(batch * frames, h, w, c)] * 4
    assert [tuple(x.shape) for x in out.tokens + out.camera_tokens] == [(batch * frames, 1, c)] * 8
    assert len(out.global_tokens) == 2


def test_windows_are_independent_in_a_batch():
    adapters = _small()
    feats = [torch.randn(6, 8, 9, 16) for _ in range(4)]
    toks = [torch.randn(6, 1, 16) for _ in range(4)]
    both = adapters(feats, toks, toks[:2], toks, batch=2)
    second = adapters(
        [f[3:] for f in feats], [t[3:] for t in toks], [t[3:] for t in toks[:2]], [t[3:] for t in toks], 1
    )
    torch.testing.assert_close(both.features[1][3:], second.features[1], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(both.camera_tokens[3][3:], second.camera_tokens[3], rtol=1e-5, atol=1e-5)


def test_camera_tokens_use_the_token_transformers():
    adapters = _small()
    toks = [torch.randn(3, 1, 16) for _ in range(4)]
    feats = [torch.randn(3, 8, 8, 16) for _ in range(4)]
    out = adapters(feats, toks, toks[:2], toks, batch=1)
    torch.testing.assert_close(out.camera_tokens[2], out.tokens[2])  # same input, same transformer
    expected = adapters.token_projector_list[1](toks[1].reshape(1, 3, 16)).reshape(3, 1, 16)
    torch.testing.assert_close(out.camera_tokens[1], expected)
    unused = adapters.camera_token_projector_list[1](toks[1].reshape(1, 3, 16)).reshape(3, 1, 16)
    assert not torch.allclose(out.camera_tokens[1], unused)


def test_temporal_transformer_matches_explicit_math():
    torch.manual_seed(1)
    tr = TemporalTransformer(dim=6, depth=1, heads=2, dim_head=3, mlp_dim=5).eval()
    x = torch.randn(2, 4, 6)
    attn, ff = tr.layers[0]
    y = attn.norm(x)
    q, k, v = attn.to_qkv(y).chunk(3, dim=-1)
    heads = [
        torch.softmax(q[..., i * 3 : (i + 1) * 3] @ k[..., i * 3 : (i + 1) * 3].transpose(1, 2) / 3**0.5, -1)
        @ v[..., i * 3 : (i + 1) * 3]
        for i in range(2)
    ]
    x1 = attn.to_out[0](torch.cat(heads, -1)) + x
    n = ff.net
    x2 = n[4](torch.nn.functional.gelu(n[1](n[0](x1)))) + x1
    torch.testing.assert_close(tr(x), x2, rtol=1e-5, atol=1e-6)


def test_unet3d_is_residual_and_keeps_frames():
    torch.manual_seed(2)
    unet = UNet3D(5, (4, 6, 6), 3).eval()
    x = torch.randn(2, 5, 3, 9, 11)
    assert unet(x).shape == x.shape
    with torch.no_grad():
        unet.out.conv.weight.zero_()
        unet.out.conv.bias.zero_()
    torch.testing.assert_close(unet(x), x)  # zero projection: the residual alone


def test_rejects_malformed_inputs():
    adapters = _small()
    toks = [torch.randn(4, 1, 16) for _ in range(4)]
    with pytest.raises(ValueError, match="list of 4"):
        adapters.fuse_features([torch.randn(4, 8, 8, 16)] * 3, batch=1)
    with pytest.raises(ValueError, match=r"features\[0\] must be \(B·F, h, w, C\) with C=16"):
        adapters.fuse_features([torch.randn(4, 8, 8, 8)] * 4, batch=1)
    with pytest.raises(ValueError, match="multiple of B=3"):
        adapters(([torch.randn(4, 8, 8, 16)] * 4), toks, toks[:2], toks, batch=3)
    with pytest.raises(ValueError, match="too small"):
        adapters.fuse_features([torch.randn(4, 3, 9, 16)] * 4, batch=1)
    with pytest.raises(ValueError, match="unet_kernel_size"):
        VideoAdaptersConfig(unet_kernel_size=5)
