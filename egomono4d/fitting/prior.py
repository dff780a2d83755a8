"""`EdgeAwareSmoothness`: the weight-free depth prior of a fit — edge-aware smoothness of the depth maps.

On a lattice of block centres every `stride` pixels (the finest grid's resolution by default) the
fitted log-depth L (F, h, w) of every frame is penalised where the image is smooth and left free
across image edges (weights exp(−|∇I| / edge), ∇I of the block-averaged grey image in [0, 1] units
per lattice step — depth edges mostly sit on intensity edges):

- `order=2` (default): the second difference of the inverse depth d = exp(−L) relative to d,
  |d(x−1) − 2 d(x) + d(x+1)| / d(x) along rows and columns. A plane's inverse depth is affine in the
  pixel coordinates, so every plane (floor, wall, table top, at any slant) costs exactly 0; creases
  (wall meets floor) cost once (L1). Scale-invariant: a global depth scale does not change it.
- `order=1`: |L(x) − L(x+1)| (edge-aware total variation of log-depth, Monodepth-style): favours
  fronto-parallel surfaces.

The loss is the edge-weighted mean over the lattice, dimensionless (relative depth change per lattice
step); `FitConfig.smooth_weight` sets its weight against the pixel-unit flow and track terms.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["EdgeAwareSmoothness"]


class EdgeAwareSmoothness:
    """Edge-aware smoothness of a depth parametrization's log-depth (see the module docstring).

    videos (F, H, W, 3) float RGB in [0, 1]; stride: lattice spacing in pixels (or `lattice` (h, w):
    that many block centres, e.g. an explicit parametrization's finest grid); edge: intensity step (grey
    levels in [0, 1] per lattice step) at which a neighbour's weight falls to 1/e; order 1 or 2."""

    def __init__(self, videos: Tensor, stride: int, edge: float, order: int = 2,
                 lattice: tuple[int, int] | None = None) -> None:  # fmt: skip
        if order not in (1, 2):
            raise ValueError(f"smoothness order must be 1 or 2, got {order}")
        frames, height, width = videos.shape[:3]
        h, w = (max(3, height // stride), max(3, width // stride)) if lattice is None else lattice
        sy, sx = height / h, width / w
        rows, cols = (torch.arange(h) + 0.5) * sy, (torch.arange(w) + 0.5) * sx
        gy, gx = torch.meshgrid(rows, cols, indexing="ij")
        self.xy = torch.stack([gx, gy], -1).reshape(1, -1, 2).expand(frames, -1, -1).contiguous()  # (F, h·w, 2)
        self.frames = torch.arange(frames)
        self.shape = (frames, h, w)
        self.order = order
        grey = videos.to(torch.float32).mean(-1)[:, None]  # (F, 1, H, W)
        blocks = F.adaptive_avg_pool2d(grey, (h, w))[:, 0]  # (F, h, w)
        step_x = (blocks[:, :, 1:] - blocks[:, :, :-1]).abs()  # (F, h, w-1)
        step_y = (blocks[:, 1:, :] - blocks[:, :-1, :]).abs()  # (F, h-1, w)
        if order == 1:
            self.weight_x, self.weight_y = torch.exp(-step_x / edge), torch.exp(-step_y / edge)
        else:  # a second difference spans two steps: the larger edge of the two decides
            self.weight_x = torch.exp(-torch.maximum(step_x[:, :, 1:], step_x[:, :, :-1]) / edge)
            self.weight_y = torch.exp(-torch.maximum(step_y[:, 1:], step_y[:, :-1]) / edge)
        self.mass = float(self.weight_x.sum() + self.weight_y.sum())

    def log_depth(self, param) -> Tensor:
        """(F, h, w) log-depth of the parametrization on the lattice (an explicit parametrization's own
        finest-grid lattice when it has one of this shape: no sampling)."""
        if hasattr(param, "log_depth_lattice"):
            lattice = param.log_depth_lattice()
            if tuple(lattice.shape) == self.shape:
                return lattice
        return torch.log(param.depth_at(self.frames, self.xy).clamp_min(1e-8)).reshape(self.shape)

    def __call__(self, param) -> Tensor:
        """The prior's loss (scalar, dimensionless) for the parametrization's current depth."""
        log_depth = self.log_depth(param)
        if self.order == 1:
            dx = (log_depth[:, :, 1:] - log_depth[:, :, :-1]).abs()
            dy = (log_depth[:, 1:] - log_depth[:, :-1]).abs()
        else:
            inverse = torch.exp(-(log_depth - log_depth.detach().mean()))  # relative inverse depth (well scaled)
            dx = (inverse[:, :, 2:] - 2 * inverse[:, :, 1:-1] + inverse[:, :, :-2]).abs() / inverse[:, :, 1:-1]
            dy = (inverse[:, 2:] - 2 * inverse[:, 1:-1] + inverse[:, :-2]).abs() / inverse[:, 1:-1]
        return ((self.weight_x * dx).sum() + (self.weight_y * dy).sum()) / max(self.mass, 1e-6)
