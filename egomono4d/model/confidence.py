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
each frame's features at *patch* resolution before upsampling/sampling (its bias rides on
frame t+1's block: the upsampling weights sum to one). The result is the same function
(float32 rounding differs at the ~1e-6 level; window parity: 1.2e-6 × max); the
2050-channel per-pixel tensor (2.7 GB for a 4-frame 288×384 window) is never built, and pairs
are processed one at a time, so the peak is two 512×H×W maps (~0.45 GB at 288×384). The
upsampling runs as two separable matmuls with PyTorch's own interpolation weights, writing
the memory layouts that grid_sample and the per-pixel MLP are fast with on CPU.

Dtype: everything runs in the weighter's dtype (float32) with autocast disabled.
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

    # one dtype throughout (the weighter's), autocast off: the in-place accumulations below need it
    dtype = first.weight.dtype
    with torch.autocast(flows_backward.device.type, enabled=False):
        return _weights(
            weighter,
            depth_features.to(dtype),
            dino_features.to(dtype),
            confidence.to(dtype),
            flows_backward.to(dtype),
        )


def _weights(
    weighter: nn.Sequential,
    depth_features: Tensor,
    dino_features: Tensor,
    confidence: Tensor,
    flows_backward: Tensor,
) -> Tensor:
    b, pairs, height, width, _ = flows_backward.shape
    hidden = depth_features.shape[-1]
    first = weighter[0]
    w_depth_e, w_depth_l, w_dino_e, w_dino_l, w_conf = first.weight.split([hidden] * 4 + [2], dim=1)
    # the first layer's blocks at patch resolution, channels last: (B, F, h, w, out) "as frame t"
    # and "as frame t+1" (the bias rides on the latter: the upsampling weights sum to one)
    low_earlier = depth_features @ w_depth_e.T + dino_features @ w_dino_e.T
    low_later = depth_features @ w_depth_l.T + dino_features @ w_dino_l.T + first.bias
    h, w = depth_features.shape[2:4]
    upsample_y = _interpolation_matrix(h, height, low_earlier)  # (H, h)
    upsample_x = _interpolation_matrix(w, width, low_earlier)  # (W, w)

    xy = pixel_grid(height, width, normalized=True, dtype=flows_backward.dtype, device=flows_backward.device)
    grids = (xy + flows_backward) * 2 - 1  # (B, F-1, H, W, 2)
    weights = flows_backward.new_empty(b, pairs, height, width)
    for i in range(b):
        for t in range(pairs):
            weights[i, t] = _pair_weights(
                weighter, low_earlier[i, t], low_later[i, t + 1], confidence[i, t], confidence[i, t + 1],
                grids[i, t], w_conf, upsample_y, upsample_x,
            )  # fmt: skip
    return weights


def _interpolation_matrix(size_in: int, size_out: int, like: Tensor) -> Tensor:
    """(size_out, size_in) weights of 1-D linear resizing with align_corners=True.

    Taken from `F.interpolate` applied to one-hot rows, so they are PyTorch's own weights.
    """
    one_hot = torch.eye(size_in, dtype=like.dtype, device=like.device)[:, None, None, :]
    weights = F.interpolate(one_hot, size=(1, size_out), mode="bilinear", align_corners=True)
    return weights[:, 0, 0, :].T.contiguous()


def _pair_weights(
    weighter: nn.Sequential,
    low_earlier: Tensor,
    low_later: Tensor,
    conf_earlier: Tensor,
    conf_later: Tensor,
    grid: Tensor,
    w_conf: Tensor,
    upsample_y: Tensor,
    upsample_x: Tensor,
) -> Tensor:
    """One pair -> weights (H, W).

    low_*: first-layer blocks (h, w, out) at patch resolution; conf_*: (H, W, 1); grid (H, W, 2)
    in [-1, 1]; upsample_y (H, h), upsample_x (W, w): bilinear align_corners=True as matrices.
    Layouts chosen for CPU speed: frame t's map is upsampled by two matmuls straight into
    channels-last memory (grid_sample on 512 channels is ~5× faster so), grid_sample returns
    channels-first (out, H, W), where frame t+1's part accumulates in place (baddbmm_) and the
    per-pixel MLP runs as (out, H·W) matmuls. Values are F.interpolate's up to float rounding.
    """
    height, width = grid.shape[:2]
    h, w, out = low_earlier.shape
    earlier = upsample_y @ torch.matmul(upsample_x, low_earlier).reshape(h, width * out)  # (H, W·out)
    pre = F.grid_sample(
        earlier.view(height, width, out).permute(2, 0, 1)[None],  # channels-last (1, out, H, W)
        grid[None], mode="bilinear", padding_mode="zeros", align_corners=False,
    )[0]  # (out, H, W) contiguous  # fmt: skip
    del earlier
    later = (low_later.permute(2, 0, 1).reshape(out * h, w) @ upsample_x.T).view(out, h, width)  # one 2-D mm
    pre.baddbmm_(upsample_y.expand(out, height, h), later)
    conf_sampled = F.grid_sample(
        conf_earlier.permute(2, 0, 1)[None], grid[None], mode="bilinear", padding_mode="zeros", align_corners=False
    )[0]  # (1, H, W)  # fmt: skip
    pre.addcmul_(conf_sampled, w_conf[:, 0, None, None])  # in place: no (out, H, W) temporaries
    pre.addcmul_(conf_later.permute(2, 0, 1), w_conf[:, 1, None, None])
    x = pre.view(out, height * width).relu_()
    for layer in weighter[2:]:  # [1] is the ReLU applied above; Linear layers as W x + b on (C, N)
        x = torch.addmm(layer.bias[:, None], layer.weight, x) if isinstance(layer, nn.Linear) else layer(x)
    return x.sigmoid().clip(min=0).reshape(height, width)
