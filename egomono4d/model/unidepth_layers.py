"""Building blocks of the UniDepth V2 (bebc4b2) decoder, parameter names as upstream.

- `MLP`: LayerNorm → Linear → GELU → Linear (names `norm`, `proj1`, `proj2`).
- `AttentionBlock`: pre-norm cross/self attention + MLP with layer scales
  (`norm_attnx`, `norm_attnctx`, `q`, `kv`, `out`, `ls1`, `ls2`, `mlp`); optional additive
  positional embeddings on queries (`pos_embed`) and keys (`pos_embed_context`).
- `NystromBlock`: the same block whose attention is xFormers' `NystromAttention`
  (128 landmarks) called the way UniDepth calls it: with (B, N, heads, d) tensors, so the
  attention runs over the **heads** axis of each token (seq_len = heads ≤ 128 → xFormers
  takes its exact-softmax branch). `nystrom_attention` reproduces xFormers for any
  sequence length (landmark segment means + 6-step Razavi pseudo-inverse).
- `CvnxtBlock`, `ConvUpsampleShuffleResidual`: ConvNeXt blocks + ×2 pixel-shuffle upsampling
  with a bilinear (align_corners=True) 1×1-conv residual.
- `PositionEmbeddingSine`, `generate_fourier_features`, `generate_rays`,
  `spherical_zbuffer_to_euclidean`, `flat_interpolate`: UniDepth's geometric helpers.
  Rays use pixel centres (i + 0.5) and **pixel** intrinsics of the network input.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egomono4d.model.dinov2 import LayerScale


class MLP(nn.Module):
    def __init__(self, input_dim: int, expansion: int = 4, output_dim: int | None = None) -> None:
        super().__init__()
        hidden = int(input_dim * expansion)
        self.norm = nn.LayerNorm(input_dim)
        self.proj1 = nn.Linear(input_dim, hidden)
        self.act = nn.GELU()
        self.proj2 = nn.Linear(hidden, output_dim or input_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj2(self.act(self.proj1(self.norm(x))))


class AttentionBlock(nn.Module):
    """x ← x + ls1(attn(x, context)); x ← x + ls2(mlp(x)). Shapes (B, N, dim), context (B, M, context_dim)."""

    def __init__(
        self, dim: int, num_heads: int = 4, expansion: int = 4, context_dim: int | None = None
    ) -> None:
        super().__init__()
        context_dim = context_dim or dim
        self.num_heads = num_heads
        self.mlp = MLP(dim, expansion=expansion)
        self.kv = nn.Linear(context_dim, dim * 2)
        self.q = nn.Linear(dim, dim)
        self.norm_attnx = nn.LayerNorm(dim)
        self.norm_attnctx = nn.LayerNorm(context_dim)
        self.out = nn.Linear(dim, dim)
        self.ls1 = LayerScale(dim)
        self.ls2 = LayerScale(dim)

    def _qkv(self, x: Tensor, context: Tensor, pos_embed: Tensor | None, pos_embed_context: Tensor | None):
        """q (B, N, h, d), k, v (B, M, h, d) with positional embeddings added."""
        b, n, _ = x.shape
        h = self.num_heads
        x = self.norm_attnx(x)
        context = self.norm_attnctx(context)
        kv = self.kv(context).reshape(b, context.shape[1], 2, h, -1)
        k, v = kv[:, :, 0], kv[:, :, 1]
        q = self.q(x).reshape(b, n, h, -1)
        if pos_embed is not None:
            q = q + pos_embed.reshape(pos_embed.shape[0], n, h, -1)
        if pos_embed_context is not None:
            k = k + pos_embed_context.reshape(pos_embed_context.shape[0], k.shape[1], h, -1)
        return q, k, v

    def attn(
        self, x: Tensor, context: Tensor, pos_embed: Tensor | None, pos_embed_context: Tensor | None
    ) -> Tensor:
        if pos_embed_context is None and 8 * x.shape[1] <= context.shape[1]:
            return self._attn_few_queries(x, context, pos_embed)
        q, k, v = self._qkv(x, context, pos_embed, pos_embed_context)
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        return self.out(out.transpose(1, 2).reshape(x.shape[0], x.shape[1], -1))

    def _attn_few_queries(self, x: Tensor, context: Tensor, pos_embed: Tensor | None) -> Tensor:
        """Same attention for few queries over a long context, without projecting every context token.

        q·(W_k c + b_k) = (W_kᵀ q)·c + q·b_k, and q·b_k is constant over the keys (softmax-invariant);
        Σ softmax · (W_v c + b_v) = W_v (Σ softmax · c) + b_v since the weights sum to one.
        """
        b, n, dim = x.shape
        h = self.num_heads
        d = dim // h
        x = self.norm_attnx(x)
        context = self.norm_attnctx(context)
        q = self.q(x).reshape(b, n, h, d)
        if pos_embed is not None:
            q = q + pos_embed.reshape(pos_embed.shape[0], n, h, d)
        w_k = self.kv.weight[:dim].reshape(h, d, -1)
        w_v = self.kv.weight[dim:].reshape(h, d, -1)
        q_ctx = torch.einsum("bnhd,hdc->bhnc", q, w_k) / math.sqrt(d)
        attention = torch.softmax(q_ctx @ context.unsqueeze(1).transpose(-1, -2), dim=-1)  # (B, h, N, M)
        pooled = attention @ context.unsqueeze(1)  # (B, h, N, C_ctx)
        out = torch.einsum("bhnc,hdc->bnhd", pooled, w_v) + self.kv.bias[dim:].reshape(h, d)
        return self.out(out.reshape(b, n, dim))

    def forward(
        self,
        x: Tensor,
        context: Tensor | None = None,
        pos_embed: Tensor | None = None,
        pos_embed_context: Tensor | None = None,
    ) -> Tensor:
        context = x if context is None else context
        x = self.ls1(self.attn(x, context, pos_embed, pos_embed_context)) + x
        return self.ls2(self.mlp(x)) + x


def _landmarks(x: Tensor, n: int) -> Tensor:
    """xFormers `AvgPool`: means of n consecutive segments along dim -2 (last ones one longer if uneven)."""
    seq_len, dim = x.shape[-2], x.shape[-1]
    lead = x.shape[:-2]
    segments = seq_len // n
    if segments == 0:
        raise ValueError(f"num_landmarks {n} must be smaller than the sequence length {seq_len}")
    if seq_len % n == 0:
        return x.reshape(*lead, n, segments, dim).mean(dim=-2)
    n_round = n - seq_len % n
    head = x[..., : n_round * segments, :].reshape(*lead, n_round, segments, dim).mean(dim=-2)
    tail = x[..., n_round * segments :, :].reshape(*lead, n - n_round, segments + 1, dim).mean(dim=-2)
    return torch.cat((head, tail), dim=-2)


def iterative_pinv(matrix: Tensor, iterations: int = 6) -> Tensor:
    """Razavi et al. iterative Moore-Penrose inverse of a row-softmax matrix (xFormers' default init 1/‖K‖₁)."""
    eye = torch.eye(matrix.shape[-1], device=matrix.device, dtype=matrix.dtype)
    z = matrix.transpose(-1, -2) / matrix.sum(dim=-2).amax(dim=-1)[..., None, None]
    for _ in range(iterations):
        kz = matrix @ z
        z = 0.25 * z @ (13 * eye - kz @ (15 * eye - kz @ (7 * eye - kz)))
    return z


def nystrom_attention(
    q: Tensor, k: Tensor, v: Tensor, num_landmarks: int = 128, iterations: int = 6
) -> Tensor:
    """xFormers `NystromAttention` (no mask, no skip conv) on (..., S, d) tensors, attention along dim -2.

    S ≤ num_landmarks: exact softmax attention (xFormers' branch). Otherwise the Nyström
    approximation softmax(Q L_kᵀ) pinv(softmax(L_q L_kᵀ)) softmax(L_q Kᵀ) V with segment-mean landmarks.
    """
    if num_landmarks >= k.shape[-2]:
        return F.scaled_dot_product_attention(q, k, v)
    scale = 1.0 / math.sqrt(q.shape[-1])
    q_land = _landmarks(q, num_landmarks)
    k_land = _landmarks(k, num_landmarks)
    kernel_1 = torch.softmax((q * scale) @ k_land.transpose(-1, -2), dim=-1)
    kernel_2 = torch.softmax((q_land * scale) @ k_land.transpose(-1, -2), dim=-1)
    kernel_3 = torch.softmax((q_land * scale) @ k.transpose(-1, -2), dim=-1) @ v
    return (kernel_1 @ iterative_pinv(kernel_2, iterations)) @ kernel_3


class NystromBlock(AttentionBlock):
    """AttentionBlock with UniDepth's Nyström attention call: (B, N, heads, d) → attention over heads."""

    num_landmarks = 128

    def attn(
        self, x: Tensor, context: Tensor, pos_embed: Tensor | None, pos_embed_context: Tensor | None
    ) -> Tensor:
        q, k, v = self._qkv(x, context, pos_embed, pos_embed_context)
        out = nystrom_attention(q, k, v, num_landmarks=self.num_landmarks)
        return self.out(out.reshape(x.shape[0], x.shape[1], -1))


def single_output_conv(x: Tensor, conv: nn.Conv2d) -> Tensor:
    """`conv(x)` for a k×k, stride-1, 'same'-padded Conv2d with one output channel, computed as one
    Conv2d with k outputs (one per kernel row, kernel 1×k) whose rows are summed with their shifts.

    Same sum of products (CPU convolutions are slow for a single output channel); differs from
    `conv(x)` only by float32 rounding.
    """
    k = conv.kernel_size[0]
    pad = conv.padding[0]
    if conv.out_channels != 1 or conv.kernel_size != (k, k) or conv.stride != (1, 1) or 2 * pad != k - 1:
        return conv(x)
    mode = conv.padding_mode if conv.padding_mode != "zeros" else "constant"
    padded = F.pad(x, (pad, pad, pad, pad), mode=mode)
    per_row = F.conv2d(padded, conv.weight[0].permute(1, 0, 2).unsqueeze(2))  # (B, k, H + 2p, W)
    height = x.shape[-2]
    out = per_row[:, 0, 0:height]
    for r in range(1, k):
        out = out + per_row[:, r, r : r + height]
    return (out + conv.bias).unsqueeze(1) if conv.bias is not None else out.unsqueeze(1)


class CvnxtBlock(nn.Module):
    """ConvNeXt block on (B, C, H, W): depthwise k×k conv, LayerNorm, MLP, layer scale, residual."""

    def __init__(self, dim: int, kernel_size: int = 7, expansion: int = 4) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, kernel_size=kernel_size, padding=(kernel_size - 1) // 2, groups=dim)
        self.norm = nn.LayerNorm(dim)
        self.pwconv1 = nn.Linear(dim, expansion * dim)
        self.act = nn.GELU()
        self.pwconv2 = nn.Linear(expansion * dim, dim)
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        y = self.dwconv(x).permute(0, 2, 3, 1)
        y = self.pwconv2(self.act(self.pwconv1(self.norm(y)))) * self.gamma
        return x + y.permute(0, 3, 1, 2)


class ConvUpsampleShuffleResidual(nn.Module):
    """(B, C, h, w) → (B, 4hw, C/2): 2 ConvNeXt blocks, pixel-shuffle ×2 branch + bilinear residual."""

    def __init__(
        self, hidden_dim: int, expansion: int = 4, kernel_size: int = 7, num_layers: int = 2
    ) -> None:
        super().__init__()
        self.convs = nn.ModuleList(
            [CvnxtBlock(hidden_dim, kernel_size, expansion) for _ in range(num_layers)]
        )
        quarter, half = hidden_dim // 4, hidden_dim // 2
        self.up = nn.Sequential(
            nn.PixelShuffle(2),
            nn.Conv2d(quarter, quarter, kernel_size=7, padding=3, groups=quarter),
            nn.ReLU(),
            nn.Conv2d(quarter, half, kernel_size=3, padding=1),
        )
        self.residual = nn.Sequential(
            nn.Conv2d(hidden_dim, half, kernel_size=1),
            nn.UpsamplingBilinear2d(scale_factor=2),
        )

    def forward(self, x: Tensor) -> Tensor:
        for conv in self.convs:
            x = conv(x)
        x = self.up(x) + self.residual(x)
        return x.flatten(2).transpose(1, 2)


class PositionEmbeddingSine(nn.Module):
    """DETR sine embedding of a (B, C, H, W) grid → (B, 2·num_pos_feats, H, W), normalized to 2π."""

    def __init__(self, num_pos_feats: int, temperature: float = 10000.0) -> None:
        super().__init__()
        self.num_pos_feats = num_pos_feats
        self.temperature = temperature

    def forward(self, batch: int, height: int, width: int, device: torch.device) -> Tensor:
        ones = torch.ones(batch, height, width, device=device)
        y_embed = ones.cumsum(1, dtype=torch.float32)
        x_embed = ones.cumsum(2, dtype=torch.float32)
        eps, scale = 1e-6, 2 * math.pi
        y_embed = y_embed / (y_embed[:, -1:, :] + eps) * scale
        x_embed = x_embed / (x_embed[:, :, -1:] + eps) * scale
        dim_t = torch.arange(self.num_pos_feats, dtype=torch.float32, device=device)
        dim_t = self.temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / self.num_pos_feats)
        pos_x = x_embed[..., None] / dim_t
        pos_y = y_embed[..., None] / dim_t
        pos_x = torch.stack((pos_x[..., 0::2].sin(), pos_x[..., 1::2].cos()), dim=4).flatten(3)
        pos_y = torch.stack((pos_y[..., 0::2].sin(), pos_y[..., 1::2].cos()), dim=4).flatten(3)
        return torch.cat((pos_y, pos_x), dim=3).permute(0, 3, 1, 2)


def generate_fourier_features(x: Tensor, dim: int, max_freq: int) -> Tensor:
    """UniDepth's log-spaced sine features (use_log, no cos, original appended): (..., c) → (..., dim + c)."""
    num_bands = dim // x.shape[-1]
    scales = 2.0 ** torch.linspace(0.0, math.log2(max_freq), steps=num_bands, device=x.device, dtype=x.dtype)
    feats = (x.unsqueeze(-1) * scales * math.pi).sin().flatten(-2)
    return torch.cat((feats, x), dim=-1)


def flat_interpolate(
    flat: Tensor, old: tuple[int, int], new: tuple[int, int], antialias: bool = True
) -> Tensor:
    """Bilinear resize of (B, h·w, C) token maps from `old` (h, w) to `new`."""
    if tuple(old) == tuple(new):
        return flat
    grid = flat.reshape(flat.shape[0], old[0], old[1], -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=tuple(new), mode="bilinear", align_corners=False, antialias=antialias)
    return grid.reshape(flat.shape[0], -1, new[0] * new[1]).permute(0, 2, 1).contiguous()


def generate_rays(K_pixels: Tensor, shape: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Unit ray directions (B, H·W, 3) and angles (B, H·W, 2) = (atan2(x, z), acos(y)) at pixel centres."""
    with torch.autocast(K_pixels.device.type, enabled=False):
        return _generate_rays(K_pixels.float(), shape)


def _generate_rays(K_pixels: Tensor, shape: tuple[int, int]) -> tuple[Tensor, Tensor]:
    height, width = shape
    device, dtype = K_pixels.device, K_pixels.dtype
    xs = torch.linspace(0, width - 1, width, device=device, dtype=dtype) + 0.5
    ys = torch.linspace(0, height - 1, height, device=device, dtype=dtype) + 0.5
    coords = torch.stack(
        [
            xs.repeat(height, 1),
            ys.repeat(width, 1).t(),
            torch.ones(height, width, device=device, dtype=dtype),
        ],
        2,
    )
    k_inv = torch.eye(3, device=device).unsqueeze(0).repeat(K_pixels.shape[0], 1, 1)
    k_inv[:, 0, 0] = 1.0 / K_pixels[:, 0, 0]
    k_inv[:, 1, 1] = 1.0 / K_pixels[:, 1, 1]
    k_inv[:, 0, 2] = -K_pixels[:, 0, 2] / K_pixels[:, 0, 0]
    k_inv[:, 1, 2] = -K_pixels[:, 1, 2] / K_pixels[:, 1, 1]
    rays = k_inv @ coords.permute(2, 0, 1).flatten(1)  # (B, 3, H·W)
    norm = (rays[:, 0] ** 2 + rays[:, 1] ** 2 + rays[:, 2] ** 2).sqrt().clamp_min(1e-12)
    rays = (rays / norm[:, None]).permute(0, 2, 1)  # F.normalize(dim=1), without the slow strided norm
    angles = torch.stack([torch.atan2(rays[..., 0], rays[..., -1]), torch.acos(rays[..., 1])], dim=-1)
    return rays, angles


def spherical_zbuffer_to_euclidean(spherical: Tensor) -> Tensor:
    """(..., 3) = (theta, phi, z-depth) → camera-space (x, y, z)."""
    theta, phi, z = spherical[..., 0], spherical[..., 1], spherical[..., 2]
    return torch.stack((z * torch.tan(theta), z / torch.tan(phi) / torch.cos(theta), z), dim=-1)


class ListAdapter(nn.Module):
    """Per-chunk LayerNorm → Linear → GELU on a channel-concatenated tensor (names `input_adapters.{i}.{0,1}`)."""

    def __init__(self, input_dims: list[int], hidden_dim: int) -> None:
        super().__init__()
        self.input_dims = list(input_dims)
        self.input_adapters = nn.ModuleList(
            [nn.Sequential(nn.LayerNorm(d), nn.Linear(d, hidden_dim), nn.GELU()) for d in input_dims]
        )

    def forward(self, xs: list[Tensor]) -> list[Tensor]:
        return [adapter(x) for x, adapter in zip(xs, self.input_adapters, strict=True)]
