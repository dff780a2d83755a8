"""Closed-form poses and induced flow of a fit, on sampled pixel positions.

For each pair (t, t+1) and sample pixels xy of frame t+1: its points P_{t+1} = lift(xy, z_{t+1}(xy)) and
their flow partners in frame t, P_t = lift(xy + backward[t](xy), z_t(xy + backward[t](xy))); the
weighted Procrustes fit P_t ≈ R P_{t+1} + t (`egomono4d.geometry.weighted_procrustes`) is T_{t,t+1}
(camera t+1 → camera t), as the network's pose head and FlowMap do. Camera-to-world poses chain them
from the identity (`egomono4d.geometry.chain_relative_poses`).

Induced flow (pixels; docs/conventions.md directions): backward[t] at xy of frame t+1 is
project(K, T_{t,t+1} · P_{t+1}) − xy; forward[t] at xy of frame t is project(K, T_{t,t+1}⁻¹ · P_t) − xy.
`lift(xy, z, K) = z · K⁻¹ [x, y, 1]` (pixel centres at i + 0.5; square-free K, zero skew).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from egomono4d.geometry import axis_angle_to_rotation, make_transform, weighted_procrustes

__all__ = ["FreePoses", "lift", "move_project", "pair_poses", "sample_pixels"]


def sample_pixels(height: int, width: int, count: int | None, generator: torch.Generator | None = None) -> Tensor:
    """(N, 2) pixel centres (xy): `count` distinct pixels drawn at random (None or ≥ H·W: all, row-major)."""
    total = height * width
    if count is None or count >= total:
        index = torch.arange(total)
    else:
        index = torch.randperm(total, generator=generator)[:count]
    return torch.stack([(index % width).float() + 0.5, (index // width).float() + 0.5], -1)


def _fc(K: Tensor) -> tuple[Tensor, Tensor]:
    """(focal (..., 1, 2), centre (..., 1, 2)) of pixel K (..., 3, 3)."""
    focal = torch.stack([K[..., 0, 0], K[..., 1, 1]], -1)[..., None, :]
    centre = torch.stack([K[..., 0, 2], K[..., 1, 2]], -1)[..., None, :]
    return focal, centre


def lift(xy: Tensor, z: Tensor, K: Tensor) -> Tensor:
    """Camera-space points (..., N, 3) of pixel positions xy (..., N, 2) at z-depth z (..., N); K (..., 3, 3)."""
    focal, centre = _fc(K)
    planar = (xy - centre) / focal * z[..., None]
    return torch.cat([planar, z[..., None].expand(*planar.shape[:-1], 1)], -1)


def move_project(points: Tensor, rotation: Tensor, translation: Tensor, K: Tensor) -> Tensor:
    """Pixel xy (..., N, 2) of points (..., N, 3) moved by R (..., 3, 3), t (..., 3), projected with K (..., 3, 3).

    Points that land behind the camera are projected at z = 1e-6 (finite, far off: robust losses absorb them)."""
    moved = points @ rotation.transpose(-1, -2) + translation[..., None, :]
    focal, centre = _fc(K)
    return moved[..., :2] / moved[..., 2:3].clamp_min(1e-6) * focal + centre


def pair_poses(later: Tensor, earlier: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(R (..., 3, 3), t (..., 3), valid (...)) of the weighted fit earlier ≈ R later + t, points (..., N, 3)."""
    fit = weighted_procrustes(later, earlier, weights)
    return fit.rotation, fit.translation, fit.valid


class FreePoses(nn.Module):
    """Camera-to-world poses (F, 4, 4) as parameters of a bundle adjustment, started at `start` (F, 4, 4).

    P_t = P⁰_t · [R(ω_t) | τ_t] for t ≠ `anchor` (ω_t axis-angle in radians, τ_t in the start's units, both in
    camera t's own frame); the anchor frame stays at P⁰ (the gauge; the scale is the depth's, whose mean log is
    held at 0). `correction` (F-1, 6) holds the frames before the anchor, then those after it."""

    def __init__(self, start: Tensor, anchor: int = 0) -> None:
        super().__init__()
        if start.ndim != 3 or tuple(start.shape[1:]) != (4, 4) or start.shape[0] < 2:
            raise ValueError(f"start poses must have shape (F >= 2, 4, 4), got {tuple(start.shape)}")
        if not 0 <= anchor < start.shape[0]:
            raise ValueError(f"anchor frame {anchor} is outside the {start.shape[0]} frames")
        self.anchor = anchor
        self.register_buffer("start", start.detach().to(torch.float32).clone())
        self.correction = nn.Parameter(torch.zeros(start.shape[0] - 1, 6))

    def forward(self) -> Tensor:
        delta = make_transform(axis_angle_to_rotation(self.correction[:, :3]), self.correction[:, 3:])
        k = self.anchor
        return torch.cat([self.start[:k] @ delta[:k], self.start[k : k + 1], self.start[k + 1 :] @ delta[k:]])
