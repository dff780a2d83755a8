"""EgoMono4D's video adapters: what makes the per-frame UniDepth encoder see the whole window.

Between UniDepth's DINOv2 encoder and its decoder the reference (`nvds_unidepth` backbone)
inserts, for a window of F frames:
- per encoder level (4): a `UNet3D` over the patch features (B, C, F, h, w) — 3×3×3 Conv3d +
  BatchNorm3d + ReLU blocks at widths [256, 256, 384, 384], AvgPool3d(1, 2, 2) down (space
  only), a 1×1×1 bottleneck, trilinear upsampling (align_corners=True) with additive skips, a
  1×1×1 projection back to C and a residual; its output replaces the encoder features;
- `TemporalTransformer`s over the frame axis (pre-LayerNorm, 2 layers, 4 heads × 64, MLP 256,
  GELU, no final norm): 4 for the per-level tokens, 2 for the global tokens and 4 "camera"
  ones. **Quirk kept**: the camera tokens go through the *token* transformers
  (`token_projector_list[i]`); `camera_token_projector_list` is in the weights but unused.

`VideoAdapters` holds the four module lists under their official names, so its state-dict
keys are exactly the reference's names after ``backbone.`` (`feature_fusion_unet_list.*`,
`token_projector_list.*`, `global_token_projector_list.*`, `camera_token_projector_list.*`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@dataclass(frozen=True)
class VideoAdaptersConfig:
    """Sizes of the adapters; defaults are the released model's (reference config `nvds_unidepth`).

    embed_dim is the encoder width C (384 for ViT-S/14, 1024 for ViT-L/14).
    """

    name: Literal["nvds"] = "nvds"
    embed_dim: int = 1024
    num_levels: int = 4
    unet_num: int = 1
    unet_channels: tuple[int, ...] = field(default=(256, 256, 384, 384))
    unet_kernel_size: int = 3
    unet_groups: int = 1
    transformer_depth: int = 2
    transformer_heads: int = 4
    transformer_dim_head: int = 64
    transformer_mlp_dim: int = 256
    num_global_tokens: int = 2

    def __post_init__(self) -> None:
        if len(self.unet_channels) < 2:
            raise ValueError(
                f"VideoAdaptersConfig.unet_channels needs at least 2 widths, got {self.unet_channels}"
            )
        if self.unet_kernel_size != 3:
            # the reference pads by 1 whatever the kernel, so only 3 keeps the feature size
            raise ValueError(f"VideoAdaptersConfig.unet_kernel_size must be 3, got {self.unet_kernel_size}")


# ----------------------------------------------------------------------------- UNet3D


class _ConvBNReLU(nn.Module):
    """Conv3d (k×k×k, padding 1) + BatchNorm3d + ReLU, named `double_conv.{0,1}` like the reference."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.double_conv = nn.Sequential(
            nn.Conv3d(in_channels, out_channels, kernel_size, padding=1, groups=groups),
            nn.BatchNorm3d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.double_conv(x)


class _Down(nn.Module):
    """AvgPool3d((1, 2, 2)) then conv block (`avgpool_conv.{0,1}`)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.avgpool_conv = nn.Sequential(
            nn.AvgPool3d((1, 2, 2)), _ConvBNReLU(in_channels, out_channels, kernel_size, groups)
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.avgpool_conv(x)


class _Up(nn.Module):
    """Trilinear resize (align_corners=True) to the skip's size, then conv block (`conv`)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.conv = _ConvBNReLU(in_channels, out_channels, kernel_size, groups)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        x = F.interpolate(x, skip.shape[-3:], mode="trilinear", align_corners=True)
        return self.conv(x)


class _OutConv(nn.Module):
    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(in_channels, out_channels, kernel_size=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x)


class UNet3D(nn.Module):
    """Spatio-temporal UNet over patch features: (B, C, F, h, w) -> (B, C, F, h, w), residual.

    Downsamples space only (frames keep their count); skips are added after each up block.
    """

    def __init__(
        self, input_channels: int, feature_channels: tuple[int, ...], kernel_size: int = 3, groups: int = 1
    ):
        super().__init__()
        ch = tuple(feature_channels)
        self.inc = _ConvBNReLU(input_channels, ch[0], kernel_size, groups)
        self.down_module = nn.ModuleList(
            [_Down(ch[i], ch[i + 1], kernel_size, groups) for i in range(len(ch) - 1)]
        )
        self.fc = nn.Conv3d(ch[-1], ch[-1], kernel_size=1)
        self.up_module = nn.ModuleList(
            [_Up(ch[i], ch[i - 1], kernel_size, groups) for i in reversed(range(1, len(ch)))]
        )
        self.out = _OutConv(ch[0], input_channels)

    def forward(self, x: Tensor) -> Tensor:
        feat = self.inc(x)
        skips = [feat]
        for down in self.down_module:
            feat = down(feat)
            skips.append(feat)
        feat = self.fc(feat)
        for i, up in enumerate(self.up_module):
            skip = skips[-i - 2]
            feat = up(feat, skip) + skip
        return self.out(feat) + x


# ----------------------------------------------------------------------------- temporal transformer


class _Attention(nn.Module):
    """Pre-LN multi-head self-attention (`norm`, `to_qkv` without bias, `to_out.0`)."""

    def __init__(self, dim: int, heads: int, dim_head: int) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.scale = dim_head**-0.5
        self.norm = nn.LayerNorm(dim)
        self.to_qkv = nn.Linear(dim, inner * 3, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(0.0))

    def forward(self, x: Tensor) -> Tensor:
        b, n, _ = x.shape
        qkv = self.to_qkv(self.norm(x)).view(b, n, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, heads, N, d)
        attention = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * self.scale, dim=-1)
        out = torch.matmul(attention, v).transpose(1, 2).reshape(b, n, -1)
        return self.to_out(out)


class _FeedForward(nn.Module):
    """Pre-LN MLP (`net.0` LayerNorm, `net.1` Linear, GELU, `net.4` Linear)."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, hidden_dim), nn.GELU(), nn.Dropout(0.0),
            nn.Linear(hidden_dim, dim), nn.Dropout(0.0),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class TemporalTransformer(nn.Module):
    """Transformer over a sequence of per-frame tokens: (B, F, C) -> (B, F, C).

    `layers.{i}.0` attention and `layers.{i}.1` feed-forward, each with a residual; no final norm.
    """

    def __init__(
        self, dim: int, depth: int = 2, heads: int = 4, dim_head: int = 64, mlp_dim: int = 256
    ) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            [
                nn.ModuleList([_Attention(dim, heads, dim_head), _FeedForward(dim, mlp_dim)])
                for _ in range(depth)
            ]
        )

    def forward(self, x: Tensor) -> Tensor:
        for attention, feed_forward in self.layers:
            x = attention(x) + x
            x = feed_forward(x) + x
        return x


# ----------------------------------------------------------------------------- the adapters


@dataclass
class AdaptedEncoderOutput:
    """Decoder inputs after the adapters; B·F frames batch-major (frame index fastest).

    features:       list (num_levels) of (B·F, h, w, C) — the UNet3D outputs
    tokens:         list (num_levels) of (B·F, 1, C)
    global_tokens:  list (2) of (B·F, 1, C)
    camera_tokens:  list (num_levels) of (B·F, 1, C)
    """

    features: list[Tensor]
    tokens: list[Tensor]
    global_tokens: list[Tensor]
    camera_tokens: list[Tensor]


class VideoAdapters(nn.Module):
    """The UNet3D per level and the temporal transformers, with the official attribute names."""

    def __init__(self, config: VideoAdaptersConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or VideoAdaptersConfig()

        def transformer() -> TemporalTransformer:
            return TemporalTransformer(
                cfg.embed_dim, cfg.transformer_depth, cfg.transformer_heads, cfg.transformer_dim_head,
                cfg.transformer_mlp_dim,
            )  # fmt: skip

        self.feature_fusion_unet_list = nn.ModuleList(
            [
                nn.Sequential(
                    *[
                        UNet3D(cfg.embed_dim, cfg.unet_channels, cfg.unet_kernel_size, cfg.unet_groups)
                        for _ in range(cfg.unet_num)
                    ]
                )
                for _ in range(cfg.num_levels)
            ]
        )
        self.token_projector_list = nn.ModuleList([transformer() for _ in range(cfg.num_levels)])
        self.global_token_projector_list = nn.ModuleList(
            [transformer() for _ in range(cfg.num_global_tokens)]
        )
        # present in the released weights, never used in the forward pass (see module docstring)
        self.camera_token_projector_list = nn.ModuleList([transformer() for _ in range(cfg.num_levels)])

    def fuse_features(self, features: list[Tensor], batch: int) -> list[Tensor]:
        """Per level: (B·F, h, w, C) patch features -> UNet3D over (B, C, F, h, w) -> (B·F, h, w, C)."""
        self._check_levels("features", features, self.config.num_levels)
        fused = []
        for level, feature in enumerate(features):
            bf, h, w, c = self._check_frames("features", level, feature, batch, 4)
            smallest = 2 ** (len(self.config.unet_channels) - 1)
            if h < smallest or w < smallest:
                raise ValueError(
                    f"VideoAdapters: features[{level}] patch grid {h}×{w} is too small for the UNet3D "
                    f"({len(self.config.unet_channels) - 1} halvings need at least {smallest}×{smallest})"
                )
            x = feature.reshape(batch, bf // batch, h, w, c).permute(0, 4, 1, 2, 3)
            x = self.feature_fusion_unet_list[level](x)
            fused.append(x.permute(0, 2, 3, 4, 1).reshape(bf, h, w, c))
        return fused

    def _fuse_tokens(
        self, name: str, tokens: list[Tensor], projectors: nn.ModuleList, batch: int
    ) -> list[Tensor]:
        """(B·F, 1, C) tokens -> transformer over F -> (B·F, 1, C)."""
        self._check_levels(name, tokens, len(projectors))
        out = []
        for i, token in enumerate(tokens):
            bf, _, c = self._check_frames(name, i, token, batch, 3)
            out.append(projectors[i](token.reshape(batch, bf // batch, c)).reshape(bf, 1, c))
        return out

    def forward(
        self,
        features: list[Tensor],
        tokens: list[Tensor],
        global_tokens: list[Tensor],
        camera_tokens: list[Tensor],
        batch: int,
    ) -> AdaptedEncoderOutput:
        """Adapt one batch of B windows (B·F frames, batch-major) as the reference does.

        features (B·F, h, w, C) per level; tokens (B·F, 1, C) per level; global_tokens the cls
        tokens of the last two encoder levels; camera_tokens the cls tokens of the last three
        levels plus the stacked token of level -2 (the reference's choice, made by the caller).
        """
        return AdaptedEncoderOutput(
            features=self.fuse_features(features, batch),
            tokens=self._fuse_tokens("tokens", tokens, self.token_projector_list, batch),
            global_tokens=self._fuse_tokens(
                "global_tokens", global_tokens, self.global_token_projector_list, batch
            ),
            # the quirk: camera tokens through the *token* transformers
            camera_tokens=self._fuse_tokens("camera_tokens", camera_tokens, self.token_projector_list, batch),
        )

    @staticmethod
    def _check_levels(name: str, values: list[Tensor], expected: int) -> None:
        if len(values) != expected:
            raise ValueError(f"VideoAdapters: {name} must be a list of {expected} tensors, got {len(values)}")

    def _check_frames(self, name: str, index: int, value: Tensor, batch: int, ndim: int) -> torch.Size:
        c = self.config.embed_dim
        if (
            value.ndim != ndim
            or value.shape[-1] != c
            or value.shape[0] % batch
            or value.shape[0] // batch < 1
        ):
            layout = "(B·F, h, w, C)" if ndim == 4 else "(B·F, 1, C)"
            raise ValueError(
                f"VideoAdapters: {name}[{index}] must be {layout} with C={c} and B·F a multiple of "
                f"B={batch}, got {tuple(value.shape)}"
            )
        return value.shape
