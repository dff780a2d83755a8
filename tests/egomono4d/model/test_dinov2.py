"""DINOv2 encoder: shapes, register tokens, positional-embedding interpolation, bad sizes."""

from __future__ import annotations

import pytest
import torch

from egomono4d.model.dinov2 import DinoVisionTransformer, ViTConfig, vit_config


def _small(**kw) -> DinoVisionTransformer:
    torch.manual_seed(0)
    return DinoVisionTransformer(ViTConfig(embed_dim=32, depth=3, num_heads=2, output_idx=[1, 2, 3], **kw)).eval()


def test_outputs_per_block_and_registers_are_dropped():
    vit = _small(num_register_tokens=4)
    assert vit.register_tokens.shape == (1, 4, 32)
    patches, cls = vit(torch.randn(2, 3, 28, 42))
    assert len(patches) == len(cls) == 3
    assert patches[0].shape == (2, 2, 3, 32) and cls[0].shape == (2, 1, 32)


def test_one_register_parameter_exists_without_registers():
    assert _small().register_tokens.shape == (1, 1, 32)  # the reference's max(1, n)


def test_pos_embed_interpolates_to_the_token_grid():
    vit = _small()
    pos = vit.interpolate_pos_encoding(1 + 30 * 40, 420, 560)
    assert pos.shape == (1, 1 + 1200, 32)
    torch.testing.assert_close(pos[:, :1], vit.pos_embed[:, :1])
    assert vit.interpolate_pos_encoding(1 + 37 * 37, 518, 518) is vit.pos_embed


def test_use_norm_applies_the_final_norm_to_every_block():
    with torch.no_grad():
        normed = _small(use_norm=True)(torch.randn(1, 3, 28, 28))[0][0]
    assert normed.mean(-1).abs().max() < 1e-4  # LayerNorm output (weight 1, bias 0 at init)


def test_bad_image_size_and_unknown_size_name():
    with pytest.raises(ValueError, match="multiple of the patch size"):
        _small()(torch.randn(1, 3, 30, 28))
    with pytest.raises(ValueError, match="unknown ViT size"):
        vit_config("vitg14")
    assert vit_config("vitl14").output_idx == [21, 22, 23, 24]
