"""Nyström attention (xFormers semantics) and UniDepth geometric helpers."""

from __future__ import annotations

import math

import pytest
import torch

from egomono4d.model.unidepth_layers import (
    _landmarks,
    generate_rays,
    iterative_pinv,
    nystrom_attention,
    spherical_zbuffer_to_euclidean,
)


def _softmax_attention(q, k, v):
    return torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1) @ v


def test_short_sequences_take_the_exact_branch():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 5, 8, 16, generator=g) for _ in range(3))
    torch.testing.assert_close(nystrom_attention(q, k, v, num_landmarks=128), _softmax_attention(q, k, v))


def test_landmarks_are_segment_means_with_longer_tail():
    x = torch.arange(10.0).reshape(1, 10, 1)
    # 10 tokens, 4 landmarks: 2 segments of 2, then 2 segments of 3 (xFormers AvgPool)
    assert _landmarks(x, 4).flatten().tolist() == [0.5, 2.5, 5.0, 8.0]


def test_pinv_inverts_a_well_conditioned_softmax_matrix():
    m = torch.softmax(torch.eye(6) * 4.0, dim=-1).unsqueeze(0)
    torch.testing.assert_close(iterative_pinv(m, 20) @ m, torch.eye(6).unsqueeze(0), atol=1e-4, rtol=0)


def test_long_sequences_approximate_softmax_attention():
    g = torch.Generator().manual_seed(1)
    q = 0.1 * torch.randn(1, 300, 8, generator=g)
    k = 0.1 * torch.randn(1, 300, 8, generator=g)
    v = torch.randn(1, 300, 8, generator=g)
    approx = nystrom_attention(q, k, v, num_landmarks=32)
    assert (approx - _softmax_attention(q, k, v)).abs().max() < 1e-2


def test_rays_and_spherical_roundtrip_to_pinhole():
    K = torch.tensor([[[100.0, 0, 40], [0, 120, 30], [0, 0, 1]]])
    _, angles = generate_rays(K, (60, 80))
    z = torch.full((1, 60 * 80, 1), 2.0)
    pts = spherical_zbuffer_to_euclidean(torch.cat([angles, z], -1))
    u = pts[..., 0] / pts[..., 2] * 100 + 40
    v = pts[..., 1] / pts[..., 2] * 120 + 30
    xs = (torch.arange(80) + 0.5).repeat(60)
    ys = (torch.arange(60) + 0.5).repeat_interleave(80)
    torch.testing.assert_close(u[0], xs, atol=1e-3, rtol=0)
    torch.testing.assert_close(v[0], ys, atol=1e-3, rtol=0)


def test_prior_infer_shapes_and_supplied_intrinsics():
    from egomono4d.model import get_config
    from egomono4d.model.unidepth import UniDepth

    torch.manual_seed(0)
    prior = UniDepth(get_config("tiny").unidepth).eval()
    rgb = torch.randint(0, 256, (2, 3, 48, 64), dtype=torch.uint8)
    out = prior.infer(rgb)
    assert out["depth"].shape == (2, 1, 48, 64) and out["points"].shape == (2, 3, 48, 64)
    assert out["intrinsics"].shape == (2, 3, 3) and out["confidence"].shape == (2, 1, 48, 64)
    K = torch.tensor([[50.0, 0, 32], [0, 55, 24], [0, 0, 1]])
    pts = prior.infer(rgb, intrinsics=K)["points"]
    u = pts[:, 0] / pts[:, 2] * 50 + 32
    torch.testing.assert_close(u[:, 10, 20], torch.full((2,), 20.5), atol=1e-3, rtol=0)


def test_few_query_attention_equals_projecting_every_context_token():
    from egomono4d.model.unidepth_layers import AttentionBlock

    torch.manual_seed(0)
    block = AttentionBlock(32, num_heads=2, expansion=2)
    for p in block.parameters():
        torch.nn.init.normal_(p, std=0.3)
    x, ctx, pos = torch.randn(3, 4, 32), torch.randn(3, 100, 32), torch.randn(3, 4, 32)
    fast = block.attn(x, ctx, pos, None)  # 4 queries, 100 keys: the folded path
    q, k, v = block._qkv(x, ctx, pos, None)
    full = torch.nn.functional.scaled_dot_product_attention(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
    )
    full = block.out(full.transpose(1, 2).reshape(3, 4, 32))
    torch.testing.assert_close(fast, full, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("padding_mode", ["reflect", "zeros"])
def test_single_output_conv_equals_conv2d(padding_mode):
    from egomono4d.model.unidepth_layers import single_output_conv

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(6, 1, 7, padding=3, padding_mode=padding_mode)
    x = torch.randn(2, 6, 20, 30)
    torch.testing.assert_close(single_output_conv(x, conv), conv(x), atol=1e-5, rtol=1e-5)
