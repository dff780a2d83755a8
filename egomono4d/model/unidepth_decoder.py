"""The UniDepth V2 decoder of UniDepth commit bebc4b2 (upstream's later "v2old"), for ViT encoders.

Inputs (network resolution H×W, a multiple of 14; token grid h×w = H/14 × W/14):
  features:      4 levels of (B, h, w, C) encoder patch features
  camera_tokens: 4 × (B, 1, C);  global_tokens: 2 × (B, 1, C)
Outputs: depth (B, 1, H, W) (softplus of the scaled, shifted, layer-normalized log-depth),
confidence (B, 1, H, W) in (0, 1), depth_features (B, h·w, hidden) (latents after camera
prompting — EgoMono4D's per-pixel features), K (B, 3, 3) **pixel** intrinsics at H×W.
Parameter names are upstream's (`camera_layer`, `global_layer`, `depth_layer`,
`input_adapter`, `camera_token_adapter`, `global_token_adapter`, `level_embeds`,
`level_embed_layer`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .unidepth_layers import (
    MLP,
    AttentionBlock,
    ConvUpsampleShuffleResidual,
    ListAdapter,
    NystromBlock,
    PositionEmbeddingSine,
    flat_interpolate,
    generate_fourier_features,
    generate_rays,
    single_output_conv,
)

CAMERA_DIM = 96


@dataclass
class DecoderConfig:
    """UniDepth V2 decoder sizes (`model.pixel_decoder` + `model.num_heads/expansion` of the UniDepth JSON)."""

    name: Literal["unidepth_v2_bebc4b2"] = "unidepth_v2_bebc4b2"
    hidden_dim: int = 512
    num_heads: int = 8
    expansion: int = 4
    depths: list[int] = field(default_factory=lambda: [6, 0, 0])


class CameraHead(nn.Module):
    """Camera tokens attend to the features → (B, 3, 3) intrinsics in units of the input (fx, fy ∝ half max side)."""

    def __init__(self, hidden_dim: int, expansion: int) -> None:
        super().__init__()
        self.aggregate1 = AttentionBlock(hidden_dim, num_heads=1, expansion=expansion)
        self.aggregate2 = AttentionBlock(hidden_dim, num_heads=1, expansion=expansion)
        self.latents_pos = nn.Parameter(torch.randn(1, 4, hidden_dim))
        self.in_features = MLP(hidden_dim, expansion=2)
        self.project_cls = MLP(hidden_dim)
        self.out = MLP(hidden_dim, expansion=2, output_dim=1)

    def forward(self, features: Tensor, cls_tokens: Tensor, pos_embed: Tensor) -> Tensor:
        """features (B, L·N, D) levels concatenated, cls_tokens (B, 4, D) → raw (fx, fy, cx, cy) (B, 4)."""
        cls_tokens = self.project_cls(cls_tokens)
        latents_pos = self.latents_pos.expand(cls_tokens.shape[0], -1, -1)
        features = torch.cat((self.in_features(features + pos_embed), cls_tokens), dim=1)
        cls_tokens = self.aggregate1(cls_tokens, context=features, pos_embed=latents_pos)
        cls_tokens = self.aggregate2(cls_tokens, context=features, pos_embed=latents_pos)
        return self.out(cls_tokens).squeeze(-1)


def _embed_rays(rays: Tensor, original: tuple[int, int], shape: tuple[int, int]) -> Tensor:
    """Rays (B, H·W, 3) at the input resolution → Fourier embedding (B, h·w, 99) at `shape`."""
    emb = F.normalize(flat_interpolate(rays, old=original, new=shape), dim=-1)
    return generate_fourier_features(emb, dim=CAMERA_DIM, max_freq=max(shape) // 2)


class GlobalHead(nn.Module):
    """Global tokens attend to ray-conditioned features → per-image depth scale (>0) and shift."""

    def __init__(self, hidden_dim: int, expansion: int) -> None:
        super().__init__()
        self.in_features = nn.Linear(hidden_dim, hidden_dim)
        self.project_rays = nn.Linear(CAMERA_DIM + 3, hidden_dim)
        self.aggregate1 = AttentionBlock(hidden_dim, num_heads=1, expansion=expansion)
        self.aggregate2 = AttentionBlock(hidden_dim, num_heads=1, expansion=expansion)
        self.project_cls = MLP(hidden_dim)
        self.out = MLP(hidden_dim, expansion=2, output_dim=1)

    def forward(
        self,
        features: Tensor,
        num_levels: int,
        cls_tokens: Tensor,
        rays: Tensor,
        original: tuple,
        shape: tuple,
    ) -> tuple[Tensor, Tensor]:
        cls_tokens = self.project_cls(cls_tokens)
        rays_embedding = self.project_rays(_embed_rays(rays, original, shape)).repeat(1, num_levels, 1)
        features = torch.cat((self.in_features(features + rays_embedding), cls_tokens), dim=1)
        cls_tokens = self.aggregate1(cls_tokens, context=features)
        cls_tokens = self.aggregate2(cls_tokens, context=features)
        x = self.out(cls_tokens).squeeze(-1)
        scale, shift = torch.chunk(x, 2, dim=1)
        return scale.exp().reshape(-1, 1, 1, 1), shift.reshape(-1, 1, 1, 1)


class DepthHead(nn.Module):
    """Latents from the features, camera prompting, Nyström blocks and ×2 upsamplings → log-depth, confidence."""

    def __init__(
        self, hidden_dim: int, num_heads: int, expansion: int, depths: list[int], num_resolutions: int
    ) -> None:
        super().__init__()
        self.to_latents = MLP(hidden_dim, expansion=2)
        self.features_channel_cat = nn.Linear(hidden_dim * num_resolutions, hidden_dim)
        self.aggregate_16 = AttentionBlock(
            hidden_dim, num_heads=1, expansion=expansion, context_dim=hidden_dim
        )
        self.prompt_camera = AttentionBlock(
            hidden_dim, num_heads=1, expansion=expansion, context_dim=hidden_dim
        )
        self.rays_layers = nn.ModuleList()
        self.ups = nn.ModuleList()
        self.process_layers = nn.ModuleList()
        self.depth_mlp = nn.ModuleList()
        self.confidence_mlp = nn.ModuleList()
        for i, depth in enumerate(depths):
            dim = hidden_dim // 2**i
            self.process_layers.append(
                nn.ModuleList(
                    [
                        NystromBlock(dim, num_heads=num_heads // 2**i, expansion=expansion)
                        for _ in range(depth)
                    ]
                )
            )
            self.rays_layers.append(nn.Linear(CAMERA_DIM + 3, dim))
            self.ups.append(
                ConvUpsampleShuffleResidual(dim, expansion=expansion, kernel_size=7, num_layers=2)
            )
            self.depth_mlp.append(MLP(dim // 2, expansion=1, output_dim=16))
            self.confidence_mlp.append(MLP(dim // 2, expansion=1, output_dim=16))
        self.to_depth = nn.Conv2d(16 * len(depths), 1, 7, padding=3, padding_mode="reflect")
        self.to_confidence = nn.Conv2d(16 * len(depths), 1, 7, padding=3, padding_mode="reflect")

    def forward(
        self,
        features: list[Tensor],
        rays: Tensor,
        pos_embed: Tensor,
        level_embed: Tensor,
        original: tuple,
        shape: tuple,
    ) -> tuple[Tensor, Tensor, Tensor]:
        rays_embeddings = [
            layer(_embed_rays(rays, original, (shape[0] * 2**i, shape[1] * 2**i)))
            for i, layer in enumerate(self.rays_layers)
        ]
        features_16 = self.features_channel_cat(torch.cat(features, dim=-1))
        latents = features_16 + self.to_latents(features_16)
        latents = self.aggregate_16(
            latents, context=torch.cat(features, dim=1), pos_embed_context=pos_embed + level_embed
        )
        latents = self.prompt_camera(latents, context=rays_embeddings[0])
        depth_features = latents

        out_features = []
        for i, (up, layers, rays_embedding) in enumerate(
            zip(self.ups, self.process_layers, rays_embeddings, strict=True)
        ):
            for layer in layers:
                latents = layer(latents, pos_embed=rays_embedding)
            h, w = shape[0] * 2**i, shape[1] * 2**i
            grid = (latents + rays_embedding).transpose(1, 2).reshape(latents.shape[0], -1, h, w)
            latents = up(grid.contiguous())
            out_features.append(latents.reshape(latents.shape[0], 2 * h, 2 * w, -1))

        def project(mlps: nn.ModuleList, conv: nn.Conv2d) -> Tensor:
            maps = [
                F.interpolate(mlp(feat.float()).permute(0, 3, 1, 2), size=original, mode="bilinear")
                for mlp, feat in zip(mlps[::-1], out_features[::-1], strict=True)
            ]
            return single_output_conv(torch.cat(maps, dim=1), conv)

        # the per-pixel output projections stay float32 under autocast (log-depth is exponentiated)
        with torch.autocast(out_features[0].device.type, enabled=False):
            logdepth = project(self.depth_mlp, self.to_depth)
            confidence = torch.sigmoid(project(self.confidence_mlp, self.to_confidence))
        return logdepth, confidence, depth_features


class UniDepthDecoder(nn.Module):
    """UniDepth V2 (bebc4b2) pixel decoder for a ViT with `num_levels` equal-resolution levels."""

    def __init__(self, cfg: DecoderConfig, embed_dim: int, num_levels: int = 4) -> None:
        super().__init__()
        hidden = cfg.hidden_dim
        self.num_resolutions = num_levels
        self.camera_layer = CameraHead(hidden, cfg.expansion)
        self.global_layer = GlobalHead(hidden, cfg.expansion)
        self.input_adapter = ListAdapter([embed_dim] * num_levels, hidden)
        self.camera_token_adapter = ListAdapter([embed_dim] * 4, hidden)
        self.global_token_adapter = ListAdapter([embed_dim] * 2, hidden)
        self.depth_layer = DepthHead(hidden, cfg.num_heads, cfg.expansion, cfg.depths, num_levels)
        self.pos_embed = PositionEmbeddingSine(hidden // 2)
        self.level_embeds = nn.Parameter(torch.randn(num_levels, hidden))
        self.level_embed_layer = nn.Sequential(
            nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.LayerNorm(hidden)
        )
        #: when training, run the depth head in checkpointed chunks of this many images (memory; None = off)
        self.depth_checkpoint_images: int | None = None

    def forward(
        self,
        features: list[Tensor],
        camera_tokens: list[Tensor],
        global_tokens: list[Tensor],
        image_shape: tuple[int, int],
        K_pixels: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """See module docstring. `K_pixels` (B, 3, 3) at the network input replaces the predicted rays if given."""
        b, h, w, _ = features[0].shape
        shape = (h, w)
        height, width = image_shape
        device = features[0].device
        feats = self.input_adapter([f.reshape(b, h * w, -1) for f in features])
        num_levels = len(feats)
        level_embed = self.level_embed_layer(self.level_embeds)
        level_embed = torch.cat([level_embed[i].expand(b, h * w, -1) for i in range(num_levels)], dim=1)
        pos_embed = self.pos_embed(b, h, w, device).flatten(2).transpose(1, 2).repeat(1, num_levels, 1)
        feats_cat = torch.cat(feats, dim=1)

        cam_tokens = torch.cat(self.camera_token_adapter(camera_tokens), dim=1)
        raw = self.camera_layer(feats_cat, cam_tokens, pos_embed + level_embed)
        K = torch.zeros(b, 3, 3, device=device)
        K[:, 0, 0] = raw[:, 0].exp() * (max(height, width) / 2)
        K[:, 1, 1] = raw[:, 1].exp() * (max(height, width) / 2)
        K[:, 0, 2] = raw[:, 2].sigmoid() * width
        K[:, 1, 2] = raw[:, 3].sigmoid() * height
        K[:, 2, 2] = 1.0
        rays = generate_rays(K if K_pixels is None else K_pixels, (height, width))[0]

        glob_tokens = torch.cat(self.global_token_adapter(global_tokens), dim=1)
        scale, shift = self.global_layer(feats_cat, num_levels, glob_tokens, rays, (height, width), shape)

        logdepth, confidence, depth_features = self._depth(feats, rays, pos_embed, level_embed, (height, width), shape)
        logdepth = logdepth.float()
        depth = F.layer_norm(logdepth, logdepth.shape[-2:]).exp()
        depth = F.softplus((depth + shift) * scale, beta=10.0)
        return {"depth": depth, "confidence": confidence, "depth_features": depth_features, "K": K}

    def _depth(self, feats, rays, pos_embed, level_embed, original, shape):
        """`depth_layer` on the batch; when training with `depth_checkpoint_images` set, in checkpointed chunks.

        The depth head is per image and holds most of the decoder's activations (~1.6 GB per image at
        420×560); chunking it under `torch.utils.checkpoint` keeps one chunk's alive during backward. The
        camera and global heads stay on the whole batch (the intrinsics are computed exactly as without).
        """
        chunk = self.depth_checkpoint_images
        b = rays.shape[0]
        trainable = any(p.requires_grad for p in self.depth_layer.parameters())
        if not chunk or b <= chunk or not torch.is_grad_enabled() or not trainable:
            return self.depth_layer(feats, rays, pos_embed, level_embed, original, shape)
        parts = []
        for start in range(0, b, chunk):
            part = slice(start, start + chunk)
            parts.append(
                checkpoint(
                    self.depth_layer, [f[part] for f in feats], rays[part], pos_embed[part], level_embed[part],
                    original, shape, use_reentrant=False,
                )
            )  # fmt: skip
        return tuple(torch.cat(values) for values in zip(*parts, strict=True))
