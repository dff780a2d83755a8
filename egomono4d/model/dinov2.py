"""DINOv2 Vision Transformer encoder as UniDepth V2 (bebc4b2) configures it.

Parameter names follow the reference (`patch_embed.proj`, `cls_token`, `pos_embed`,
`register_tokens`, `mask_token`, `blocks.{i}.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.fc1,mlp.fc2,ls2.gamma}`,
`norm`), so the official state dicts load strictly.

Flags reproduced from UniDepth's `dinov2_vit{s,b,l}14` factories: patch 14, pretraining
image 518 (pos_embed 37×37 + cls), layer scale (init 1.0), no register tokens (but a
1-token `register_tokens` parameter exists: `max(1, num_register_tokens)`), plain MLP FFN,
LayerNorm eps 1e-6, `interpolate_offset` 0.0, bicubic pos-embed interpolation without
antialias driven by `scale_factor`, and `use_norm`: the final norm is applied to the
output of *every* block. `forward` returns the outputs of all blocks (patch tokens as
(B, h, w, C) and cls tokens as (B, 1, C)); `output_idx` only defines the level slices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass
class ViTConfig:
    """Sizes of a DINOv2 ViT. `output_idx` are 1-based block indices closing each level."""

    name: Literal["dinov2"] = "dinov2"
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    patch_size: int = 14
    img_size: int = 518
    num_register_tokens: int = 0
    interpolate_offset: float = 0.0
    use_norm: bool = True
    output_idx: list[int] = field(default_factory=lambda: [9, 10, 11, 12])


VIT_SIZES = {
    "vits14": dict(embed_dim=384, depth=12, num_heads=6, output_idx=[9, 10, 11, 12]),
    "vitb14": dict(embed_dim=768, depth=12, num_heads=12, output_idx=[9, 10, 11, 12]),
    "vitl14": dict(embed_dim=1024, depth=24, num_heads=16, output_idx=[21, 22, 23, 24]),
}


def vit_config(size: str, **overrides) -> ViTConfig:
    """`ViTConfig` for `vits14`, `vitb14` or `vitl14` (UniDepth V2 output levels)."""
    if size not in VIT_SIZES:
        raise ValueError(f"unknown ViT size {size!r}; expected one of {sorted(VIT_SIZES)}")
    return ViTConfig(**{**VIT_SIZES[size], **overrides})


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(init_values * torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Multi-head self-attention (exact softmax attention via scaled_dot_product_attention)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        x = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT. Input (B, 3, H, W) ImageNet-normalized, H and W multiples of the patch size."""

    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed_dim = cfg.embed_dim
        self.patch_size = cfg.patch_size
        self.depths = list(cfg.output_idx)
        self.embed_dims = [cfg.embed_dim] * cfg.output_idx[-1]
        self.num_register_tokens = cfg.num_register_tokens
        num_patches = (cfg.img_size // cfg.patch_size) ** 2
        self.patch_embed = PatchEmbed(cfg.patch_size, 3, cfg.embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, num_patches + 1, cfg.embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, max(1, cfg.num_register_tokens), cfg.embed_dim))
        self.blocks = nn.ModuleList(
            [Block(cfg.embed_dim, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth)]
        )
        self.norm = nn.LayerNorm(cfg.embed_dim, eps=1e-6)
        self.mask_token = nn.Parameter(torch.zeros(1, cfg.embed_dim))

    def interpolate_pos_encoding(self, num_tokens: int, height: int, width: int) -> Tensor:
        """Positional embedding for a (height, width) pixel input, bicubic via scale factors (as the reference)."""
        n = self.pos_embed.shape[1] - 1
        if num_tokens - 1 == n and height == width:
            return self.pos_embed
        pos_embed = self.pos_embed.float()
        dim = pos_embed.shape[-1]
        side = int(math.sqrt(n))
        h0 = height // self.patch_size + self.cfg.interpolate_offset
        w0 = width // self.patch_size + self.cfg.interpolate_offset
        patch_pos = F.interpolate(
            pos_embed[:, 1:].reshape(1, side, side, dim).permute(0, 3, 1, 2),
            scale_factor=(float(h0) / math.sqrt(n), float(w0) / math.sqrt(n)),
            mode="bicubic",
            antialias=False,
        )
        if patch_pos.shape[-2:] != (int(h0), int(w0)):
            raise RuntimeError(
                f"pos-embed interpolation gave {tuple(patch_pos.shape[-2:])}, expected {(int(h0), int(w0))}"
            )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat((pos_embed[:, :1], patch_pos), dim=1).to(self.pos_embed.dtype)

    def forward(self, x: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """(B,3,H,W) -> (patch features per block [(B,h,w,C)], cls tokens per block [(B,1,C)])."""
        b, _, height, width = x.shape
        if height % self.patch_size or width % self.patch_size:
            raise ValueError(
                f"image size {height}x{width} is not a multiple of the patch size {self.patch_size}"
            )
        shape = (height // self.patch_size, width // self.patch_size)
        tokens = self.patch_embed(x)
        tokens = torch.cat((self.cls_token.expand(b, -1, -1).to(tokens.dtype), tokens), dim=1)
        tokens = tokens + self.interpolate_pos_encoding(tokens.shape[1], height, width).to(tokens.dtype)
        if self.num_register_tokens:
            regs = self.register_tokens.expand(b, -1, -1).to(tokens.dtype)
            tokens = torch.cat((tokens[:, :1], regs, tokens[:, 1:]), dim=1)
        outputs = []
        for block in self.blocks:
            tokens = block(tokens)
            outputs.append(self.norm(tokens) if self.cfg.use_norm else tokens)
        cls_tokens = [out[:, :1] for out in outputs]
        patches = [out[:, self.num_register_tokens + 1 :].reshape(b, *shape, -1) for out in outputs]
        return patches, cls_tokens
