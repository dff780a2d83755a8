"""Focal length of a fit: FlowMap's softmin over candidates, then one regressed focal; or a supplied K.

Candidates are `focal_range` multiples of sqrt(H·W) pixels (aspect-ratio invariant, as FlowMap), square
pixels, principal point at the image centre. During the first `focal_search_steps` steps each candidate
is scored on the first `focal_pairs` frame pairs with the current depth: poses by weighted Procrustes
on the flow correspondences, then the weighted mean |induced − observed| backward flow (pixels); the
focal is the softmin-weighted mean of the candidates (differentiable in the depth; temperature 2 % of
the best score). Afterwards a single focal (log-parametrised) is optimised with the rest, starting from
the mean softmin focal of the search's last quarter. A supplied K is held fixed (fx, fy, cx, cy).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .config import FitConfig
from .poses import lift, move_project, pair_poses

__all__ = ["FocalModel", "intrinsics_from_focal"]


def intrinsics_from_focal(focal: Tensor, height: int, width: int) -> Tensor:
    """Pixel K (..., 3, 3) with fx = fy = focal (...) and the principal point at (W/2, H/2)."""
    zero, one = torch.zeros_like(focal), torch.ones_like(focal)
    rows = [
        torch.stack([focal, zero, zero + width / 2], -1),
        torch.stack([zero, focal, zero + height / 2], -1),
        torch.stack([zero, zero, one], -1),
    ]
    return torch.stack(rows, -2)


class FocalModel(nn.Module):
    """K of a fit per step (see the module docstring). `supplied`: pixel K (3, 3) held fixed."""

    def __init__(self, height: int, width: int, config: FitConfig, supplied: Tensor | None = None) -> None:
        super().__init__()
        self.height, self.width, self.config = height, width, config
        self.supplied = None if supplied is None else supplied.to(torch.float32)
        low, high = config.focal_range
        scale = math.sqrt(height * width)
        self.register_buffer("candidates", torch.linspace(low, high, config.focal_candidates) * scale)
        self.log_focal = nn.Parameter(torch.tensor(math.log(math.sqrt(low * high) * scale)))
        self._window: list[float] = []
        self.source = "supplied" if supplied is not None else ("softmin" if config.focal_search_steps > 0 else "regressed")

    @property
    def searching(self) -> bool:
        return self.source == "softmin"

    def forward(self, step: int, scores: tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor] | None) -> Tensor:
        """Pixel K (3, 3) for this step. scores: (xy_later, z_later, xy_earlier, z_earlier, weights, flow)
        of the first pairs ((P, N, ...) each; flow = observed backward flow at xy_later) for the search."""
        if self.supplied is not None:
            return self.supplied
        cfg = self.config
        if self.source == "softmin" and step >= cfg.focal_search_steps:
            if self._window:
                keep = self._window[-max(1, cfg.focal_search_steps // 4):]
                with torch.no_grad():
                    self.log_focal.fill_(math.log(sum(keep) / len(keep)))
            self.source = "regressed"
        if self.source == "regressed" or scores is None:
            return intrinsics_from_focal(self.log_focal.exp(), self.height, self.width)
        focal = self._softmin(*scores)
        self._window.append(float(focal.detach()))
        return intrinsics_from_focal(focal, self.height, self.width)

    def _softmin(self, xy_later: Tensor, z_later: Tensor, xy_earlier: Tensor, z_earlier: Tensor,
                 weights: Tensor, flow: Tensor) -> Tensor:  # fmt: skip
        K = intrinsics_from_focal(self.candidates, self.height, self.width)[:, None]  # (C, 1, 3, 3)
        later, earlier = lift(xy_later, z_later, K), lift(xy_earlier, z_earlier, K)  # (C, P, N, 3)
        rotation, translation, _ = pair_poses(later, earlier, weights)
        induced = move_project(later, rotation, translation, K) - xy_later
        error = ((induced - flow).norm(dim=-1) * weights).sum((-1, -2)) / weights.sum().clamp_min(1e-6)  # (C,)
        best = error.min()
        soft = torch.softmax(-(error - best) / (0.02 * best.detach()).clamp_min(1e-3), dim=0)
        return (soft * self.candidates).sum()
