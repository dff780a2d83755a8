"""Depth parametrizations of a per-clip fit: what gradient descent optimises.

Both give, for a clip of T frames at H×W, positive z-depth at any continuous pixel position of any
frame (`depth_at`) — up to one global scale, held fixed by keeping the clip's mean log-depth at 0 —
and correspondence weights in (0, 1) for pair (t, t+1) at positions of frame t+1 (`weight_at`; used by
the pose fits only, as in FlowMap, so they cannot switch the flow loss off). The objective samples a
few thousand positions per pair and step, so a step costs O(points), not O(pixels).

- `ExplicitDepth`: FlowMap's explicit-depth backbone made coarse-to-fine: the log-depth of each frame
  is the sum of bilinear interpolants of grids at the given strides (a 32-pixel grid moves whole
  regions, a 4-pixel grid adds detail); weight logits on a 4-pixel grid. Starts at constant depth.
- `NetworkDepth`: the EgoMono4D network (`egomono4d.model`) run over the clip as one window at every
  step (`refresh`); its depth and confidence maps are sampled. From random weights (`init="random"`)
  or a checkpoint's (`init="checkpoint"`: test-time refinement).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egomono4d.geometry import sample_bilinear

__all__ = ["ExplicitDepth", "NetworkDepth"]


def _grid_size(size: int, stride: int) -> int:
    return max(2, math.ceil(size / stride) + 1)


def _sample_grid(grid: Tensor, index: Tensor, xy: Tensor, height: int, width: int) -> Tensor:
    """Bilinear values (P, N) of node grids (T, 1, h, w) spanning the pixel centres [0.5, W−0.5] × [0.5, H−0.5]
    (align_corners=True, border clamp) at pixel positions xy (P, N, 2) of frames `index` (P,)."""
    scale = xy.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    coords = ((xy - 0.5) * scale - 1.0)[:, :, None, :]  # (P, N, 1, 2)
    out = F.grid_sample(grid[index], coords, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, 0, :, 0]


class ExplicitDepth(nn.Module):
    """Per-frame coarse-to-fine log-depth grids and per-pair weight logits (see the module docstring)."""

    def __init__(self, num_frames: int, height: int, width: int, strides: tuple[int, ...] = (32, 16, 8, 4)) -> None:
        super().__init__()
        self.shape = (num_frames, height, width)
        self.grids = nn.ParameterList(
            [nn.Parameter(torch.zeros(num_frames, 1, _grid_size(height, s), _grid_size(width, s))) for s in strides]
        )
        self.weight_logits = nn.Parameter(torch.zeros(max(num_frames - 1, 1), 1, _grid_size(height, 4), _grid_size(width, 4)))

    def refresh(self) -> None:
        """Nothing to precompute (the grids are the parameters)."""

    def depth_at(self, frames: Tensor, xy: Tensor) -> Tensor:
        """Depth (P, N) at pixel positions xy (P, N, 2) of frames (P,) (long)."""
        _, h, w = self.shape
        offset = sum(g.mean() for g in self.grids)  # mean log-depth of the clip (linear in the grids) -> 0
        return torch.exp(sum(_sample_grid(g, frames, xy, h, w) for g in self.grids) - offset)

    def weight_at(self, pairs: Tensor, xy: Tensor) -> Tensor:
        """Correspondence weights (P, N) in (0, 1) of pairs (P,) at positions xy (P, N, 2) of frame t+1."""
        _, h, w = self.shape
        return torch.sigmoid(_sample_grid(self.weight_logits, pairs, xy, h, w))

    @torch.no_grad()
    def set_depth(self, depth: Tensor) -> None:
        """Restart from a depth map (F, H, W) > 0 (any scale): the finest grid takes its log-depth sampled at
        its nodes (bilinear), the coarser grids are zeroed — the mean log-depth is held at 0 as before."""
        finest = min(range(len(self.grids)), key=lambda i: -self.grids[i].shape[-1] * self.grids[i].shape[-2])
        log_depth = torch.log(depth.to(torch.float32).clamp_min(1e-6))[:, None]
        nodes = F.interpolate(log_depth, size=tuple(self.grids[finest].shape[-2:]), mode="bilinear", align_corners=True)
        for i, grid in enumerate(self.grids):
            grid.copy_(nodes - nodes.mean() if i == finest else torch.zeros_like(grid))

    def log_depth_lattice(self) -> Tensor:
        """(F, h, w) log-depth at the nodes of the finest grid (each coarser grid bilinearly upsampled onto
        them; nodes span the pixel centres like every grid) — what the depth prior sees, without sampling."""
        size = min((g.shape[-2:] for g in self.grids), key=lambda hw: -hw[0] * hw[1])
        total = sum(F.interpolate(g, size=tuple(size), mode="bilinear", align_corners=True) for g in self.grids)
        offset = sum(g.mean() for g in self.grids)
        return (total - offset)[:, 0]


class NetworkDepth(nn.Module):
    """The EgoMono4D network as a depth + confidence parametrization of one clip (one window of T frames).

    videos (1, T, 3, H, W) RGB in [0, 1] and normalized flows (1, T-1, H, W, 2) are fixed inputs.
    """

    def __init__(self, net: nn.Module, videos: Tensor, flows_forward: Tensor, flows_backward: Tensor) -> None:
        super().__init__()
        self.net = net
        self.inputs = (videos, flows_forward, flows_backward)
        self._depth: Tensor | None = None
        self._weights: Tensor | None = None

    def refresh(self) -> None:
        """Run the network once (call at every step, before sampling)."""
        out = self.net.forward_window(*self.inputs)
        log_depth = torch.log(out.depths[0].clamp_min(1e-6))
        self._depth = torch.exp(log_depth - log_depth.mean())[..., None]  # (T, H, W, 1)
        self._weights = out.weights[0][..., None]

    def depth_at(self, frames: Tensor, xy: Tensor) -> Tensor:
        return sample_bilinear(self._depth[frames], xy)[0][..., 0].clamp_min(1e-6)

    def weight_at(self, pairs: Tensor, xy: Tensor) -> Tensor:
        return sample_bilinear(self._weights[pairs], xy)[0][..., 0]
