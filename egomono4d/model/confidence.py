"""EgoMono4D's confidence-mask decoder: per-pixel weights of the correspondences (t+1 -> t).

For every pair (t, t+1) of a window, on frame t+1's pixels (the reference `nvds_unidepth`
backbone, `compute_correspondence_weights`):
- per-frame features at full resolution H×W: UniDepth's `depth_features` (hidden = 512
  channels at patch resolution h×w, upsampled bilinearly with align_corners=True), the
  projected DINO features (the 4 adapted encoder levels concatenated, Linear 4C→4·hidden →
  ReLU → Linear 4·hidden→hidden at patch resolution — `dino_projector` — then upsampled the
  same way) and UniDepth's 1-channel confidence (already at H×W);
- frame t's features are sampled bilinearly at ``xy + backward[t]`` (normalized pixel
  centres ``((i + 0.5) / W, (j + 0.5) / H)`` plus the normalized backward flow;
  `grid_sample(align_corners=False, padding_mode="zeros")`), frame t+1's are used as they are;
- concatenated as [depth_t, depth_t+1, dino_t, dino_t+1, conf_t, conf_t+1] (2050 channels)
  → `corr_weighter_perpoint` MLP 2050→512→64→1 with ReLU → sigmoid.

Exact reordering (memory and speed): the first MLP layer is linear, and so are the bilinear
upsampling and the bilinear sampling, so the first layer's 512-channel blocks are applied to
each frame's features at *patch* resolution before upsampling/sampling. The result is the
same function (float32 rounding differs at the ~1e-6 level); the 2050-channel per-pixel
tensor (2.7 GB for a 4-frame 288×384 window) is never built, and pairs are processed one at
a time, so the peak is about three 512×H×W maps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry import pixel_grid


def make_dino_projector(in_features: int, hidden_dim: int) -> nn.Sequential:
    """`backbone.dino_projector`: Linear(in_features = levels·C, 4·hidden) → ReLU → Linear(4·hidden, hidden)."""
    return nn.Sequential(
        nn.Linear(in_features, hidden_dim * 4), nn.ReLU(), nn.Linear(hidden_dim * 4, hidden_dim)
    )


def make_correspondence_weighter(hidden_dim: int, dims: tuple[int, ...] = (512, 64)) -> nn.Sequential:
    """`backbone.corr_weighter_perpoint`: MLP 4·hidden+2 → dims... → 1 with ReLU between (Linears at 0, 2, 4, ...)."""
    sizes = [hidden_dim * 4 + 2, *dims, 1]
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers += [nn.Linear(sizes[i], sizes[i + 1]), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def correspondence_weights(
    weighter: nn.Sequential,
    depth_features: Tensor,
    dino_features: Tensor,
    confidence: Tensor,
    flows_backward: Tensor,
) -> Tensor:
    """Confidence weights (B, F-1, H, W) in (0, 1) of the pairs (t, t+1), on frame t+1's pixels.

    weighter:       `make_correspondence_weighter(hidden)` (`backbone.corr_weighter_perpoint`)
    depth_features: (B, F, h, w, hidden) — UniDepth's `depth_features` at **patch** resolution
    dino_features:  (B, F, h, w, hidden) — `dino_projector(cat(adapted levels))`, patch resolution
    confidence:     (B, F, H, W, 1) — UniDepth's confidence at the output resolution
    flows_backward: (B, F-1, H, W, 2) — normalized (pixels / (W, H)); backward[t]: t+1 -> t
    Both patch-resolution maps are upsampled to H×W (bilinear, align_corners=True) — after the
    first layer's blocks are applied (exact reordering, see the module docstring).
    """
    if flows_backward.ndim != 5 or flows_backward.shape[-1] != 2:
        raise ValueError(
            f"correspondence_weights: flows_backward must be (B, F-1, H, W, 2), got {tuple(flows_backward.shape)}"
        )
    b, pairs, height, width, _ = flows_backward.shape
    frames = pairs + 1
    if depth_features.ndim != 5 or depth_features.shape[:2] != (b, frames):
        raise ValueError(
            f"correspondence_weights: depth_features must be (B, F, h, w, hidden) with (B, F) = {(b, frames)}, "
            f"got {tuple(depth_features.shape)}"
        )
    hidden = depth_features.shape[-1]
    first = weighter[0]
    if first.in_features != 4 * hidden + 2:
        raise ValueError(
            f"correspondence_weights: weighter takes {first.in_features} channels, features give 4·{hidden}+2"
        )
    if dino_features.shape != depth_features.shape:
        raise ValueError(
            f"correspondence_weights: dino_features must be {tuple(depth_features.shape)} like depth_features, "
            f"got {tuple(dino_features.shape)}"
        )
    if confidence.shape != (b, frames, height, width, 1):
        raise ValueError(
            f"correspondence_weights: confidence must be (B, F, H, W, 1) = {(b, frames, height, width, 1)}, "
            f"got {tuple(confidence.shape)}"
        )

    w_depth_e, w_depth_l, w_dino_e, w_dino_l, w_conf = first.weight.split([hidden] * 4 + [2], dim=1)
    # the first layer's blocks at patch resolution: (B, F, out, h, w) "as frame t" and "as frame t+1"
    low_earlier = (depth_features @ w_depth_e.T + dino_features @ w_dino_e.T).permute(0, 1, 4, 2, 3)
    low_later = (depth_features @ w_depth_l.T + dino_features @ w_dino_l.T).permute(0, 1, 4, 2, 3)
    confidence = confidence.permute(0, 1, 4, 2, 3)  # (B, F, 1, H, W)

    xy = pixel_grid(height, width, normalized=True, dtype=flows_backward.dtype, device=flows_backward.device)
    grids = (xy + flows_backward) * 2 - 1  # (B, F-1, H, W, 2)
    weights = flows_backward.new_empty(b, pairs, height, width)
    for i in range(b):
        for t in range(pairs):
            weights[i, t] = _pair_weights(
                weighter, low_earlier[i, t], low_later[i, t + 1], confidence[i, t], confidence[i, t + 1],
                grids[i, t], w_conf,
            )  # fmt: skip
    return weights


def _pair_weights(
    weighter: nn.Sequential,
    low_earlier: Tensor,
    low_later: Tensor,
    conf_earlier: Tensor,
    conf_later: Tensor,
    grid: Tensor,
    w_conf: Tensor,
) -> Tensor:
    """One pair: first-layer blocks (out, h, w), confidences (1, H, W), grid (H, W, 2) in [-1, 1] -> (H, W)."""
    height, width = grid.shape[:2]

    # Layouts measured on CPU: the upsampling is fastest channels-first, grid_sample on 512
    # channels ~5× faster channels-last; the per-pixel MLP then reads contiguous (H·W, C) rows.
    def upsample(x: Tensor) -> Tensor:  # (C, h, w) -> (1, C, H, W)
        return F.interpolate(x[None].contiguous(), (height, width), mode="bilinear", align_corners=True)

    def sample(x: Tensor) -> Tensor:  # (1, C, H, W) -> (H, W, C)
        x = x.contiguous(memory_format=torch.channels_last)
        out = F.grid_sample(x, grid[None], mode="bilinear", padding_mode="zeros", align_corners=False)
        return out[0].permute(1, 2, 0)

    pre = sample(upsample(low_earlier)).contiguous()  # (H, W, out)
    pre += upsample(low_later)[0].permute(1, 2, 0)
    pre.addcmul_(sample(conf_earlier[None]), w_conf[:, 0])  # in place: no (H, W, out) temporaries
    pre.addcmul_(conf_later.permute(1, 2, 0), w_conf[:, 1])
    pre += weighter[0].bias
    x = pre.reshape(height * width, -1).relu_()
    x = weighter[2:](x)  # [1] is the ReLU applied above
    return x.sigmoid().clip(min=0).reshape(height, width)
