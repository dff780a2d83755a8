"""GMFlow: the optical-flow network inside the released EgoMono4D checkpoint.

Our own implementation of GMFlow (Xu et al., CVPR 2022) in the single configuration the
reference EgoMono4D code uses (`FlowPredictorGMFlow`): 128 feature channels, one scale
(1/8 resolution), convex upsampling ×8, one head, swin (split-window) attention with
``attn_splits = 2``, FFN expansion 4, 6 transformer blocks, global matching
(``corr_radius = -1``) and global flow propagation (``prop_radius = -1``). Parameter names
are exactly the official ones (`backbone.*`, `transformer.layers.*`, `feature_flow_attn.*`,
`upsampler.*`), so the GMFlow `.pth` (``{"model": ...}``) loads as it is, and so would a
``flow_predictor.model.`` part of a Lightning checkpoint (the reference stores GMFlow as
non-persistent buffers, so its checkpoints most likely have none: see
`extract_gmflow_state_dict`).

Conventions
- Input images: float RGB in [0, 1], (B, 3, H, W); ImageNet normalization happens inside
  (the reference multiplies by 255 and GMFlow divides by 255 again; we keep that order).
- Output flow: **pixels**, displacement of pixel centres from image0 to image1.
  `GMFlow.forward` gives (B, 2, H, W) (GMFlow's own layout); `GMFlow.predict_pairs` and
  `GMFlow.compute_clip` give our layout (..., H, W, 2).
- H and W must be multiples of 16 (1/8 resolution split into 2×2 windows).
- float32 always: autocast is disabled inside (bf16 ruins the global matching).

Normalized flow: the reference's wrapper divides GMFlow's pixel flow by ``(W - 1, H - 1)``
while its pixel grid is ``(i + 0.5) / W`` — a small inconsistency (about 0.3 % at 384 px).
Our convention (docs/conventions.md) is pixels / ``(W, H)``; `normalize_flow` does that, and
`reference_normalized_flow` reproduces the reference's numbers when an end-to-end match
with the reference is wanted.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checkpoint_io import read_state_dict, state_dict_mismatches

#: Prefix of GMFlow's parameters inside the released EgoMono4D Lightning checkpoint.
LIGHTNING_PREFIX = "flow_predictor.model."

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class GMFlowConfig:
    """GMFlow sizes and call settings; the defaults are the reference's (`gmflow-scale1`).

    Only the single-scale, global-matching variant is implemented (the one in the checkpoint).
    """

    name: Literal["gmflow"] = "gmflow"
    feature_channels: int = 128
    num_scales: int = 1
    upsample_factor: int = 8
    num_head: int = 1
    attention_type: Literal["swin"] = "swin"
    ffn_dim_expansion: int = 4
    num_transformer_layers: int = 6
    attn_splits: int = 2
    corr_radius: int = -1
    prop_radius: int = -1
    pair_batch_size: int = 8  # image pairs per forward in `compute_clip`

    def __post_init__(self) -> None:
        if self.num_scales != 1 or self.corr_radius != -1 or self.prop_radius != -1:
            raise ValueError(
                "GMFlowConfig: only num_scales=1 with global matching and propagation "
                f"(corr_radius=-1, prop_radius=-1) is implemented, got num_scales={self.num_scales}, "
                f"corr_radius={self.corr_radius}, prop_radius={self.prop_radius}"
            )
        if self.num_head != 1:
            raise ValueError(
                f"GMFlowConfig: only num_head=1 is implemented (as in GMFlow), got {self.num_head}"
            )
        if self.attn_splits < 1 or self.pair_batch_size < 1:
            raise ValueError("GMFlowConfig: attn_splits and pair_batch_size must be >= 1")


# ----------------------------------------------------------------------------- CNN encoder


class _ResidualBlock(nn.Module):
    """Two 3×3 convs with instance norm (no affine) and ReLU, plus a (strided) 1×1 shortcut."""

    def __init__(self, in_planes: int, planes: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.norm1 = nn.InstanceNorm2d(planes)
        self.norm2 = nn.InstanceNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_planes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, 1, stride=stride), nn.InstanceNorm2d(planes)
            )

    def forward(self, x: Tensor) -> Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y)


class _CNNEncoder(nn.Module):
    """(B, 3, H, W) normalized RGB -> (B, C, H/8, W/8) features."""

    def __init__(self, output_dim: int) -> None:
        super().__init__()
        dims = (64, 96, 128)
        self.conv1 = nn.Conv2d(3, dims[0], 7, stride=2, padding=3, bias=False)
        self.norm1 = nn.InstanceNorm2d(dims[0])
        self.layer1 = nn.Sequential(_ResidualBlock(dims[0], dims[0], 1), _ResidualBlock(dims[0], dims[0], 1))
        self.layer2 = nn.Sequential(_ResidualBlock(dims[0], dims[1], 2), _ResidualBlock(dims[1], dims[1], 1))
        self.layer3 = nn.Sequential(_ResidualBlock(dims[1], dims[2], 2), _ResidualBlock(dims[2], dims[2], 1))
        self.conv2 = nn.Conv2d(dims[2], output_dim, 1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(self.norm1(self.conv1(x)))
        return self.conv2(self.layer3(self.layer2(self.layer1(x))))


# ----------------------------------------------------------------------------- transformer


def _attention(query: Tensor, key: Tensor, value: Tensor, mask: Tensor | None = None) -> Tensor:
    """softmax(q kᵀ / sqrt(C) + mask) v with (N, L, C) q, k and (N, L, Cv) v.

    Explicit matmul + softmax in GMFlow's order of operations: on CPU this is faster than
    `scaled_dot_product_attention` and reproduces the reference's flow bit for bit on the
    parity fixture (SDPA's blocked softmax moves it by ~2e-5 × max|flow|).
    """
    scores = torch.matmul(query, key.transpose(1, 2)) / (query.shape[-1] ** 0.5)
    if mask is not None:
        scores = scores + mask
    return torch.matmul(torch.softmax(scores, dim=-1), value)


def _split_windows(x: Tensor, splits: int) -> Tensor:
    """(B, H, W, C) -> (B·K·K, H/K·W/K, C), windows in row-major (ky, kx) order."""
    b, h, w, c = x.shape
    x = x.view(b, splits, h // splits, splits, w // splits, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b * splits * splits, (h // splits) * (w // splits), c)


def _merge_windows(x: Tensor, splits: int, h: int, w: int) -> Tensor:
    """Inverse of `_split_windows`: (B·K·K, H/K·W/K, C) -> (B, H, W, C)."""
    c = x.shape[-1]
    b = x.shape[0] // (splits * splits)
    x = x.view(b, splits, splits, h // splits, w // splits, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h, w, c)


def _shifted_window_mask(h: int, w: int, splits: int, device: torch.device) -> Tensor:
    """Additive mask (K·K, L, L) for shifted windows: -100 between tokens of different regions."""
    wh, ww = h // splits, w // splits
    sh, sw = wh // 2, ww // 2
    labels = torch.zeros(1, h, w, 1, device=device)
    count = 0
    for hs in (slice(0, -wh), slice(-wh, -sh), slice(-sh, None)):
        for ws in (slice(0, -ww), slice(-ww, -sw), slice(-sw, None)):
            labels[:, hs, ws, :] = count
            count += 1
    windows = _split_windows(labels, splits).squeeze(-1)  # (K·K, L)
    diff = windows.unsqueeze(1) - windows.unsqueeze(2)
    return torch.zeros_like(diff).masked_fill(diff != 0, -100.0)


class _TransformerLayer(nn.Module):
    """Single-head (split-window) attention, merge, LayerNorm; optional FFN on [source, message]."""

    def __init__(self, d_model: int, ffn_dim_expansion: int, with_ffn: bool, with_shift: bool) -> None:
        super().__init__()
        self.with_shift = with_shift
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.norm1 = nn.LayerNorm(d_model)
        self.mlp = None
        if with_ffn:
            hidden = 2 * d_model * ffn_dim_expansion
            self.mlp = nn.Sequential(
                nn.Linear(2 * d_model, hidden, bias=False), nn.GELU(), nn.Linear(hidden, d_model, bias=False)
            )
            self.norm2 = nn.LayerNorm(d_model)

    def forward(
        self, source: Tensor, target: Tensor, h: int, w: int, splits: int, shift_mask: Tensor | None
    ) -> Tensor:
        """source, target (B, H·W, C) -> (B, H·W, C)."""
        q, k, v = self.q_proj(source), self.k_proj(target), self.v_proj(target)
        if splits > 1:
            b, _, c = q.shape
            q, k, v = (t.view(b, h, w, c) for t in (q, k, v))
            shift = ((h // splits) // 2, (w // splits) // 2)
            if self.with_shift:
                q, k, v = (torch.roll(t, shifts=(-shift[0], -shift[1]), dims=(1, 2)) for t in (q, k, v))
            q, k, v = (_split_windows(t, splits) for t in (q, k, v))
            mask = shift_mask.repeat(b, 1, 1) if self.with_shift else None
            out = _attention(q, k, v, mask)
            out = _merge_windows(out, splits, h, w)
            if self.with_shift:
                out = torch.roll(out, shifts=shift, dims=(1, 2))
            message = out.reshape(b, h * w, c)
        else:
            message = _attention(q, k, v)
        message = self.norm1(self.merge(message))
        if self.mlp is not None:
            message = self.norm2(self.mlp(torch.cat([source, message], dim=-1)))
        return source + message


class _TransformerBlock(nn.Module):
    """Self-attention (no FFN) then cross-attention with FFN."""

    def __init__(self, d_model: int, ffn_dim_expansion: int, with_shift: bool) -> None:
        super().__init__()
        self.self_attn = _TransformerLayer(d_model, ffn_dim_expansion, with_ffn=False, with_shift=with_shift)
        self.cross_attn_ffn = _TransformerLayer(
            d_model, ffn_dim_expansion, with_ffn=True, with_shift=with_shift
        )

    def forward(
        self, source: Tensor, target: Tensor, h: int, w: int, splits: int, shift_mask: Tensor | None
    ) -> Tensor:
        source = self.self_attn(source, source, h, w, splits, shift_mask)
        return self.cross_attn_ffn(source, target, h, w, splits, shift_mask)


class _FeatureTransformer(nn.Module):
    """Alternating self/cross attention between the two images' features (B, C, h, w)."""

    def __init__(self, num_layers: int, d_model: int, ffn_dim_expansion: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            [_TransformerBlock(d_model, ffn_dim_expansion, with_shift=i % 2 == 1) for i in range(num_layers)]
        )

    def forward(self, feature0: Tensor, feature1: Tensor, splits: int) -> tuple[Tensor, Tensor]:
        b, c, h, w = feature0.shape
        shift_mask = (
            _shifted_window_mask(h, w, splits, feature0.device).to(feature0.dtype) if splits > 1 else None
        )
        f0 = feature0.flatten(-2).transpose(1, 2)
        f1 = feature1.flatten(-2).transpose(1, 2)
        # both directions in one batch: image0 attends to image1 and vice versa
        concat0 = torch.cat((f0, f1), dim=0)
        concat1 = torch.cat((f1, f0), dim=0)
        for layer in self.layers:
            concat0 = layer(concat0, concat1, h, w, splits, shift_mask)
            concat1 = torch.cat(concat0.chunk(2, dim=0)[::-1], dim=0)
        f0, f1 = concat0.chunk(2, dim=0)
        return (
            f0.reshape(b, h, w, c).permute(0, 3, 1, 2).contiguous(),
            f1.reshape(b, h, w, c).permute(0, 3, 1, 2).contiguous(),
        )


class _FeatureFlowAttention(nn.Module):
    """Global flow propagation: self-attention on image0's features with the flow as value.

    Keeps GMFlow's quirk: the key is ``k_proj(q_proj(feature))``, not ``k_proj(feature)``.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.q_proj = nn.Linear(channels, channels)
        self.k_proj = nn.Linear(channels, channels)

    def forward(self, feature0: Tensor, flow: Tensor) -> Tensor:
        """feature0 (B, C, h, w), flow (B, 2, h, w) -> (B, 2, h, w)."""
        b, _, h, w = feature0.shape
        query = self.q_proj(feature0.flatten(-2).transpose(1, 2))
        key = self.k_proj(query)
        value = flow.flatten(-2).transpose(1, 2)
        out = _attention(query, key, value)
        return out.transpose(1, 2).reshape(b, 2, h, w)


def _sine_position(channels: int, h: int, w: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """DETR-style normalized sine embedding (channels, h, w): y half then x half."""
    feats = channels // 2
    scale, eps = 2 * math.pi, 1e-6
    y_embed = torch.arange(1, h + 1, dtype=torch.float32, device=device)
    x_embed = torch.arange(1, w + 1, dtype=torch.float32, device=device)
    y_embed = y_embed / (y_embed[-1:] + eps) * scale
    x_embed = x_embed / (x_embed[-1:] + eps) * scale
    dim_t = torch.arange(feats, dtype=torch.float32, device=device)
    dim_t = 10000 ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / feats)

    def embed(values: Tensor) -> Tensor:  # (n,) -> (n, feats), interleaved sin/cos
        v = values[:, None] / dim_t
        return torch.stack((v[:, 0::2].sin(), v[:, 1::2].cos()), dim=2).flatten(1)

    pos_y = embed(y_embed)[:, None, :].expand(h, w, feats)
    pos_x = embed(x_embed)[None, :, :].expand(h, w, feats)
    return torch.cat((pos_y, pos_x), dim=2).permute(2, 0, 1).to(dtype)


# ----------------------------------------------------------------------------- the network


class GMFlow(nn.Module):
    """GMFlow (scale 1, global matching) with the reference's call settings.

    `forward(image0, image1)` -> (B, 2, H, W) flow in pixels from image0 to image1.
    """

    def __init__(self, config: GMFlowConfig | None = None) -> None:
        super().__init__()
        self.config = config or GMFlowConfig()
        c = self.config.feature_channels
        self.backbone = _CNNEncoder(c)
        self.transformer = _FeatureTransformer(
            self.config.num_transformer_layers, c, self.config.ffn_dim_expansion
        )
        self.feature_flow_attn = _FeatureFlowAttention(c)
        k = self.config.upsample_factor
        self.upsampler = nn.Sequential(
            nn.Conv2d(2 + c, 256, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(256, k * k * 9, 1)
        )
        self.register_buffer("_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    # -- core -------------------------------------------------------------------------------

    def _check_images(self, image0: Tensor, image1: Tensor) -> None:
        if image0.ndim != 4 or image0.shape[1] != 3 or image0.shape != image1.shape:
            raise ValueError(
                f"GMFlow: image0 and image1 must both be (B, 3, H, W), got {tuple(image0.shape)} "
                f"and {tuple(image1.shape)}"
            )
        multiple = self.config.upsample_factor * self.config.attn_splits
        h, w = image0.shape[-2:]
        if h % multiple or w % multiple:
            raise ValueError(f"GMFlow: image height and width must be multiples of {multiple}, got {h}×{w}")
        if not image0.is_floating_point():
            raise ValueError(f"GMFlow: images must be float RGB in [0, 1], got dtype {image0.dtype}")

    def _upsample(self, flow: Tensor, feature: Tensor) -> Tensor:
        """Convex upsampling (B, 2, h, w) -> (B, 2, K·h, K·w), values scaled by K (pixels)."""
        k = self.config.upsample_factor
        b, _, h, w = flow.shape
        mask = self.upsampler(torch.cat((flow, feature), dim=1)).view(b, 1, 9, k, k, h, w).softmax(dim=2)
        neighbours = F.unfold(k * flow, [3, 3], padding=1).view(b, 2, 9, 1, 1, h, w)
        up = (mask * neighbours).sum(dim=2)  # (B, 2, K, K, h, w)
        return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, k * h, k * w)

    def forward(self, image0: Tensor, image1: Tensor) -> Tensor:
        """image0, image1 (B, 3, H, W) RGB in [0, 1] -> flow (B, 2, H, W) in pixels (image0 -> image1).

        Runs in the parameters' dtype with autocast disabled: under bf16 autocast the global
        matching (expected coordinates from a softmax) loses its precision — measured on the
        parity fixture, a mean flow error of 8.7 px instead of 0.
        """
        self._check_images(image0, image1)
        with torch.autocast(image0.device.type, enabled=False):
            dtype = self.upsampler[0].weight.dtype
            return self._forward(image0.to(dtype), image1.to(dtype))

    def _forward(self, image0: Tensor, image1: Tensor) -> Tensor:
        b = image0.shape[0]
        feature0, feature1 = self._encode(torch.cat((image0, image1), dim=0)).split(b, dim=0)
        feature0, feature1 = self._attend(feature0, feature1)
        return self._flow(feature0, feature1)

    def _encode(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) RGB in [0, 1] -> CNN features (N, C, H/8, W/8); per image (instance norm)."""
        images = images * 255.0
        images = (images / 255.0 - self._mean.to(images.dtype)) / self._std.to(images.dtype)
        return self.backbone(images)

    def _attend(self, feature0: Tensor, feature1: Tensor) -> tuple[Tensor, Tensor]:
        """Position embedding + the self/cross transformer; symmetric: swapping inputs swaps outputs."""
        splits = self.config.attn_splits
        _, c, h, w = feature0.shape
        position = _sine_position(c, h // splits, w // splits, feature0.device, feature0.dtype)
        position = position.repeat(1, splits, splits)
        return self.transformer(feature0 + position, feature1 + position, splits)

    def _flow(self, feature0: Tensor, feature1: Tensor) -> Tensor:
        """Global matching of transformer features, flow propagation, convex upsampling -> (B, 2, H, W)."""
        b, _, h, w = feature0.shape
        # softmax over image1's positions, expected coordinate minus own coordinate
        ys, xs = torch.meshgrid(
            torch.arange(h, device=feature0.device, dtype=feature0.dtype),
            torch.arange(w, device=feature0.device, dtype=feature0.dtype),
            indexing="ij",
        )
        grid = torch.stack((xs, ys), dim=-1).reshape(1, h * w, 2).expand(b, -1, -1)
        correspondence = _attention(
            feature0.flatten(-2).transpose(1, 2), feature1.flatten(-2).transpose(1, 2), grid
        )
        flow = (correspondence - grid).transpose(1, 2).reshape(b, 2, h, w)
        flow = self.feature_flow_attn(feature0, flow)
        return self._upsample(flow, feature0)

    # -- our conventions --------------------------------------------------------------------

    @torch.no_grad()
    def predict_pairs(self, image0: Tensor, image1: Tensor) -> Tensor:
        """(N, 3, H, W) in [0, 1] pairs -> (N, H, W, 2) pixel flow image0 -> image1, in chunks."""
        n = self.config.pair_batch_size
        flows = [self(image0[i : i + n], image1[i : i + n]) for i in range(0, image0.shape[0], n)]
        return torch.cat(flows, dim=0).permute(0, 2, 3, 1)

    @torch.no_grad()
    def compute_clip(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        """Forward and backward flow of a clip, in pixels — the reference's numbers, with shared work.

        frames: (T, H, W, 3) uint8 RGB, or (T, 3, H, W) float RGB in [0, 1]; T >= 2.
        Returns (forward, backward), each (T-1, H, W, 2) float32 pixels: ``forward[t]`` moves
        frame t's pixels to frame t+1, ``backward[t]`` moves frame t+1's pixels to frame t.

        The reference runs GMFlow on every pair and again on the reversed video. The CNN
        features are per image and the transformer is symmetric (it already computes both
        images' features of a pair), so here each frame is encoded once and each pair goes
        through the transformer once; only matching, propagation and upsampling run per
        direction. Same computation as two separate passes (tested), about 2× faster.
        """
        videos = _frames_to_float(frames)
        if videos.shape[0] < 2:
            raise ValueError(f"GMFlow.compute_clip: need at least 2 frames, got {videos.shape[0]}")
        self._check_images(videos[:1], videos[:1])
        n = self.config.pair_batch_size
        dtype = self.upsampler[0].weight.dtype
        videos = videos.to(device=self._mean.device, dtype=dtype)
        forward, backward = [], []
        with torch.autocast(videos.device.type, enabled=False):
            for start in range(0, videos.shape[0] - 1, n):
                stop = min(start + n, videos.shape[0] - 1)
                features = self._encode(videos[start : stop + 1])  # frames start..stop, once each
                feature0, feature1 = self._attend(features[:-1], features[1:])
                forward.append(self._flow(feature0, feature1))
                backward.append(self._flow(feature1, feature0))
        forward_flow = torch.cat(forward, dim=0).permute(0, 2, 3, 1)
        backward_flow = torch.cat(backward, dim=0).permute(0, 2, 3, 1)
        return forward_flow.float(), backward_flow.float()

    # -- loading ----------------------------------------------------------------------------

    @classmethod
    def from_state_dict(
        cls, state_dict: Mapping[str, Tensor] | str | Path, config: GMFlowConfig | None = None
    ) -> GMFlow:
        """Build and strictly load from a GMFlow state dict or file (see `load_gmflow_state_dict`)."""
        model = cls(config)
        load_gmflow_state_dict(model, state_dict)
        return model.eval()


def _frames_to_float(frames: Tensor) -> Tensor:
    """(T, H, W, 3) uint8 or (T, 3, H, W) float in [0, 1] -> (T, 3, H, W) float32 in [0, 1]."""
    if not isinstance(frames, Tensor):
        frames = torch.as_tensor(frames)
    if frames.ndim != 4:
        raise ValueError(
            f"GMFlow: frames must be (T, H, W, 3) uint8 or (T, 3, H, W) float, got {tuple(frames.shape)}"
        )
    if frames.dtype == torch.uint8:
        if frames.shape[-1] != 3:
            raise ValueError(f"GMFlow: uint8 frames must be (T, H, W, 3), got {tuple(frames.shape)}")
        return frames.permute(0, 3, 1, 2).float() / 255.0
    if not frames.is_floating_point() or frames.shape[1] != 3:
        raise ValueError(
            f"GMFlow: float frames must be (T, 3, H, W) in [0, 1], got {tuple(frames.shape)} {frames.dtype}"
        )
    return frames.float()


def normalize_flow(flow_pixels: Tensor) -> Tensor:
    """Our normalized flow: (..., H, W, 2) pixels divided by (W, H) (docs/conventions.md)."""
    h, w = flow_pixels.shape[-3:-1]
    return flow_pixels / flow_pixels.new_tensor([w, h])


def reference_normalized_flow(flow_pixels: Tensor) -> Tensor:
    """The reference wrapper's normalization: (..., H, W, 2) pixels divided by (W - 1, H - 1).

    Only for reproducing the reference end to end; everything in this project uses
    `normalize_flow`. (reference = ours · (W, H) / (W - 1, H - 1).)
    """
    h, w = flow_pixels.shape[-3:-1]
    return flow_pixels / flow_pixels.new_tensor([w - 1, h - 1])


# ----------------------------------------------------------------------------- loading


def _read_weights_file(path: str | Path) -> Mapping[str, Tensor]:
    """A local path or an fsspec URL (`s3://...`)."""
    from .checkpoint_io import source_exists

    if not source_exists(path):
        raise FileNotFoundError(f"GMFlow weights: no such file {path}")
    return read_state_dict(path)


def extract_gmflow_state_dict(obj: Mapping[str, object], source: str = "state dict") -> dict[str, Tensor]:
    """GMFlow's own names from a GMFlow `.pth` (``{"model": ...}``), a Lightning checkpoint
    (``state_dict`` with ``flow_predictor.model.*``), a bare Lightning state dict, or a plain one."""
    if not isinstance(obj, Mapping):
        raise ValueError(f"GMFlow weights ({source}): expected a mapping, got {type(obj).__name__}")
    if "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        obj = obj["state_dict"]
    elif "model" in obj and isinstance(obj["model"], Mapping):
        obj = obj["model"]
    if any(k.startswith(LIGHTNING_PREFIX) for k in obj):
        obj = {k[len(LIGHTNING_PREFIX) :]: v for k, v in obj.items() if k.startswith(LIGHTNING_PREFIX)}
    elif any(k.startswith("model.backbone.") for k in obj):
        # the reference's `get_flow_predictor` turns every GMFlow tensor into a non-persistent
        # buffer (`convert_to_buffer(..., persistent=False)`), so its Lightning checkpoints most
        # likely carry no GMFlow weights at all: they come from the separate GMFlow .pth
        raise ValueError(
            f"GMFlow weights ({source}): this EgoMono4D checkpoint has no GMFlow weights "
            f"({LIGHTNING_PREFIX}*); load the GMFlow checkpoint instead "
            "(gmflow-scale1-mixdata-train320x576-4c3a6e9a.pth)"
        )
    return dict(obj)


def load_gmflow_state_dict(model: GMFlow, state_dict: Mapping[str, Tensor] | str | Path) -> None:
    """Strictly load GMFlow weights (in place); a clear error lists missing/unexpected/mis-shaped keys.

    Accepts a path (`.pth`/`.ckpt` read with ``weights_only=True``, or `.safetensors`) or a
    mapping in any of the forms `extract_gmflow_state_dict` understands.
    """
    source = "state dict"
    if isinstance(state_dict, str | Path):
        source = str(state_dict)
        state_dict = _read_weights_file(state_dict)
    weights = extract_gmflow_state_dict(state_dict, source)
    expected = model.state_dict()
    missing, unexpected, misshaped_keys = state_dict_mismatches(expected, weights)
    misshaped = [
        f"{k}: expected {tuple(expected[k].shape)}, got {tuple(getattr(weights[k], 'shape', ()))}"
        for k in misshaped_keys
    ]
    if missing or unexpected or misshaped:

        def show(items: list[str]) -> str:
            return ", ".join(items[:10]) + (f", ... ({len(items)} in all)" if len(items) > 10 else "")

        raise ValueError(
            f"GMFlow weights ({source}) do not match the network: "
            f"missing [{show(missing)}]; unexpected [{show(unexpected)}]; mis-shaped [{show(misshaped)}]"
        )
    model.load_state_dict(weights, strict=True)
