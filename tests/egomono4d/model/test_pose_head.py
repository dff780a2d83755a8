"""Pose head: exact recovery of known rigid motions through the backward flow, chaining, reference numerics."""

from __future__ import annotations

import math

import pytest
import torch

from egomono4d.model.pose_head import alignment_indices, procrustes_poses, procrustes_relative_poses
from tests.tolerances import F64_ATOL


def _rotation(axis: tuple[float, float, float], angle: float) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    k = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _transform(axis, angle, t) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = _rotation(axis, angle)
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def _apply(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    return points @ T[:3, :3].T + T[:3, 3]


def _points(h: int, w: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(h, w, 2, generator=g, dtype=torch.float64) - 0.5
    z = 1.0 + torch.rand(h, w, 1, generator=g, dtype=torch.float64)
    return torch.cat([xy * z, z], dim=-1)


def test_recovers_known_motion_through_backward_flow():
    """Frame t's point at pixel x + d equals T_{t,t+1} applied to frame t+1's point at x."""
    h, w, dx, dy = 12, 16, 3, 2
    T01 = _transform((0.2, 1.0, 0.1), 0.3, (0.1, -0.05, 0.2))
    p1 = _points(h, w, 0)
    p0 = torch.zeros_like(p1)
    p0[dy:, dx:] = _apply(T01, p1[: h - dy, : w - dx])
    surfaces = torch.stack([p0, p1])[None]
    flows = torch.zeros(1, 1, h, w, 2, dtype=torch.float64)
    flows[..., 0], flows[..., 1] = dx / w, dy / h
    weights = torch.zeros(1, 1, h, w, dtype=torch.float64)
    weights[0, 0, : h - dy, : w - dx] = 1.0  # pixels whose flow lands inside frame t
    poses = procrustes_poses(surfaces, flows, weights, num_points=None)
    torch.testing.assert_close(poses[0, 0], torch.eye(4, dtype=torch.float64))
    torch.testing.assert_close(poses[0, 1], T01, rtol=0, atol=F64_ATOL)
    # the same with the reference's 1000 linspace pixels (fewer points, still exact)
    torch.testing.assert_close(procrustes_poses(surfaces, flows, weights)[0, 1], T01, rtol=0, atol=F64_ATOL)


@pytest.mark.parametrize(("batch", "frames"), [(1, 2), (2, 4), (1, 5)])
def test_chains_relative_poses_from_identity(batch, frames):
    h, w = 8, 10
    rel = [
        [_transform((1.0, i, b + 1.0), 0.1 * (i + 1), (0.1 * i, 0.02, -0.03 * b)) for i in range(frames - 1)]
        for b in range(batch)
    ]
    surfaces = torch.zeros(batch, frames, h, w, 3, dtype=torch.float64)
    for b in range(batch):
        surfaces[b, -1] = _points(h, w, b)
        for t in reversed(range(frames - 1)):  # points of camera t = T_{t,t+1} · points of camera t+1
            surfaces[b, t] = _apply(rel[b][t], surfaces[b, t + 1])
    flows = torch.zeros(batch, frames - 1, h, w, 2, dtype=torch.float64)
    weights = torch.rand(batch, frames - 1, h, w, dtype=torch.float64) + 0.1
    poses = procrustes_poses(surfaces, flows, weights, num_points=50)
    assert poses.shape == (batch, frames, 4, 4)
    for b in range(batch):
        expected = torch.eye(4, dtype=torch.float64)
        torch.testing.assert_close(poses[b, 0], expected)
        for t in range(frames - 1):
            expected = expected @ rel[b][t]
            torch.testing.assert_close(poses[b, t + 1], expected, rtol=0, atol=F64_ATOL)


def _reference_align_rigid(p, q, weights):
    """The reference's `align_rigid` (weighted Kabsch, unnormalized covariance, det sign fix) written out."""
    wn = weights / (weights.sum(-1, keepdim=True) + 1e-8)
    pc, qc = (wn[..., None] * p).sum(-2), (wn[..., None] * q).sum(-2)
    cov = ((q - qc[..., None, :]) * weights[..., None]).transpose(-1, -2) @ (p - pc[..., None, :])
    u, _, vt = torch.linalg.svd(cov)
    s = torch.eye(3).expand(*p.shape[:-2], 3, 3).clone()
    s[..., 2, 2] = (u.det() * vt.det()).sign()
    r = u @ s @ vt
    T = torch.eye(4).expand(*p.shape[:-2], 4, 4).clone()
    T[..., :3, :3] = r
    T[..., :3, 3] = qc - (r @ pc[..., None])[..., 0]
    return T


def test_matches_reference_numerics_on_noisy_data():
    g = torch.Generator().manual_seed(3)
    b, f, h, w = 2, 4, 24, 32
    surfaces = torch.rand(b, f, h, w, 3, generator=g) + torch.tensor([0.0, 0.0, 1.0])
    flows = 0.05 * torch.randn(b, f - 1, h, w, 2, generator=g)
    weights = torch.rand(b, f - 1, h, w, generator=g)
    ours = procrustes_relative_poses(surfaces, flows, weights)
    idx = torch.linspace(0, h * w - 1, 1000, dtype=torch.int64)
    xs, ys = (torch.arange(w) + 0.5) / w, (torch.arange(h) + 0.5) / h
    xy = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1)
    grid = ((xy + flows).reshape(b, f - 1, -1, 2)[:, :, idx] * 2 - 1).reshape(b * (f - 1), -1, 1, 2)
    earlier = (
        torch.nn.functional.grid_sample(
            surfaces[:, :-1].reshape(-1, h, w, 3).permute(0, 3, 1, 2),
            grid,
            padding_mode="border",
            align_corners=False,
        )[..., 0]
        .transpose(1, 2)
        .reshape(b, f - 1, -1, 3)
    )
    later = surfaces[:, 1:].reshape(b, f - 1, -1, 3)[:, :, idx]
    expected = _reference_align_rigid(later, earlier, weights.reshape(b, f - 1, -1)[:, :, idx])
    torch.testing.assert_close(ours, expected, rtol=1e-4, atol=1e-5)


def test_indices_are_the_reference_linspace():
    idx = alignment_indices(288, 384, 1000)
    assert idx.dtype == torch.int64 and idx.shape == (1000,)
    assert idx[0] == 0 and idx[-1] == 288 * 384 - 1
    assert torch.equal(idx, torch.linspace(0, 288 * 384 - 1, 1000, dtype=torch.int64))


def test_rejects_mismatched_inputs():
    s = torch.zeros(1, 3, 4, 5, 3)
    fl = torch.zeros(1, 2, 4, 5, 2)
    wt = torch.ones(1, 2, 4, 5)
    with pytest.raises(ValueError, match="surfaces"):
        procrustes_poses(s[:, :1], fl[:, :0], wt[:, :0])
    with pytest.raises(ValueError, match="backward_flows"):
        procrustes_poses(s, fl[:, :1], wt)
    with pytest.raises(ValueError, match="weights"):
        procrustes_poses(s, fl, wt[..., :-1])
    with pytest.raises(ValueError, match="num_points"):
        procrustes_poses(s, fl, wt, num_points=2)


def test_runs_in_float32_under_autocast_and_for_half_inputs():
    g = torch.Generator().manual_seed(4)
    surfaces = torch.rand(1, 3, 8, 10, 3, generator=g) + torch.tensor([0.0, 0.0, 1.0])
    flows = 0.02 * torch.randn(1, 2, 8, 10, 2, generator=g)
    weights = torch.rand(1, 2, 8, 10, generator=g)
    plain = procrustes_poses(surfaces, flows, weights)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        autocast = procrustes_poses(surfaces, flows, weights)
    assert autocast.dtype == torch.float32
    torch.testing.assert_close(autocast, plain)
    assert procrustes_poses(surfaces.half(), flows.half(), weights.half()).dtype == torch.float32
