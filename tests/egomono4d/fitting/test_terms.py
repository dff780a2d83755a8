"""The fit's issue-23 terms on hand-built inputs: the depth prior, the gap-flow pairs and loss, the IRLS weights.

Every expected value is derived by hand (a plane's inverse depth is affine in the pixel coordinates; a camera
translating along x moves a fronto-parallel plane's pixels by f·b/z), not by the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from egomono4d.fitting import FitConfig
from egomono4d.fitting.gaps import GapFlows, choose_gaps, gap_flows
from egomono4d.fitting.prior import EdgeAwareSmoothness
from egomono4d.fitting.robust import cauchy_weights, robust_scale


class _Depth:
    """A depth parametrization from a closed-form depth z(frame, x, y)."""

    def __init__(self, fn):
        self.fn = fn

    def depth_at(self, frames, xy):
        return self.fn(frames[:, None].float().expand(xy.shape[:-1]), xy[..., 0], xy[..., 1])


def _flat_video(frames=2, height=32, width=48):
    return torch.full((frames, height, width, 3), 0.5)


def test_second_order_prior_is_zero_on_any_plane_and_positive_on_a_curved_surface():
    prior = EdgeAwareSmoothness(_flat_video(), stride=4, edge=0.05, order=2)
    # a slanted plane: inverse depth affine in the pixel coordinates, 1/z = 0.3 + 0.004 x + 0.002 y
    plane = _Depth(lambda f, x, y: 1.0 / (0.3 + 0.004 * x + 0.002 * y))
    assert float(prior(plane)) < 1e-6
    # the same plane at 5x the scale: still 0 (the prior does not fix the free scale)
    assert float(prior(_Depth(lambda f, x, y: 5.0 / (0.3 + 0.004 * x + 0.002 * y)))) < 1e-6
    # a sphere-like bulge: inverse depth quadratic in x: second difference 2·a·s² per lattice step s = 4 px
    bulge = _Depth(lambda f, x, y: 1.0 / (1.0 + 1e-4 * (x - 24.0) ** 2))
    assert float(prior(bulge)) > 1e-4
    # the first-order prior penalises the slanted plane (it favours fronto-parallel surfaces) ...
    first = EdgeAwareSmoothness(_flat_video(), stride=4, edge=0.05, order=1)
    assert float(first(plane)) > 1e-3
    # ... and is 0 on a fronto-parallel one
    assert float(first(_Depth(lambda f, x, y: torch.full_like(x, 2.0)))) < 1e-7


def test_prior_lets_depth_jump_across_an_image_edge_and_not_inside_a_flat_region():
    height, width = 32, 48
    video = _flat_video(1, height, width).clone()
    video[:, :, 24:] = 0.9  # an intensity edge at x = 24
    step_on_edge = _Depth(lambda f, x, y: torch.where(x < 24, 1.0, 2.0))
    step_off_edge = _Depth(lambda f, x, y: torch.where(x < 12, 1.0, 2.0))  # a depth edge where the image is flat
    for order in (1, 2):
        prior = EdgeAwareSmoothness(video, stride=4, edge=0.05, order=order)
        on, off = float(prior(step_on_edge)), float(prior(step_off_edge))
        assert on < 0.01 * off, (order, on, off)  # exp(-0.4 / 0.05) ≈ 3e-4 of the weight at the edge


def test_choose_gaps_keeps_the_gaps_whose_displacement_the_flow_can_follow():
    forward = torch.zeros(5, 8, 8, 2)
    forward[..., 0] = 3.0  # 3 px per frame everywhere
    valid = torch.ones(5, 8, 8)
    assert choose_gaps(forward, valid, (2, 4, 8), max_flow_px=24.0, num_frames=6) == [2, 4]  # 8 ≥ 6 frames
    assert choose_gaps(forward, valid, (2, 4, 8), max_flow_px=24.0, num_frames=20) == [2, 4, 8]
    assert choose_gaps(forward, valid, (2, 4, 8), max_flow_px=10.0, num_frames=20) == [2]
    assert choose_gaps(forward, torch.zeros(5, 8, 8), (2, 4), 24.0, 20) == []  # no consistent pixel: no baseline


def test_gap_flows_measure_the_displacement_over_the_gap():
    # a smooth random texture moving 1.5 px to the right per frame
    rng = np.random.default_rng(0)
    base = rng.uniform(0, 1, (12, 16))
    import cv2

    texture = cv2.resize(base, (256, 192), interpolation=cv2.INTER_CUBIC)
    video = []
    for t in range(7):
        shift = np.float32([[1, 0, 1.5 * t], [0, 1, 0]])
        moved = cv2.warpAffine(texture.astype(np.float32), shift, (256, 192), flags=cv2.INTER_CUBIC)
        video.append(moved[64:128, 64:160])
    video = torch.as_tensor(np.stack(video))[..., None].expand(-1, -1, -1, 3).clamp(0, 1).contiguous()
    flows = gap_flows(video, [2, 4])
    assert isinstance(flows, GapFlows)
    # every (t, t+g) pair once: 5 pairs at gap 2, 3 at gap 4
    pairs = sorted(zip(flows.source.tolist(), flows.target.tolist()))
    assert pairs == sorted([(t, t + 2) for t in range(5)] + [(t, t + 4) for t in range(3)])
    for i in range(flows.num_pairs):
        g = int(flows.gap[i])
        inner = flows.forward[i, 8:-8, 8:-8]
        assert float(inner[..., 0].median()) == pytest.approx(1.5 * g, abs=0.3)
        assert float(flows.backward[i, 8:-8, 8:-8, 0].median()) == pytest.approx(-1.5 * g, abs=0.3)
        assert float(flows.forward_valid[i, 8:-8, 8:-8].mean()) > 0.9
    assert gap_flows(video, []) is None


def test_gap_loss_is_zero_for_the_true_geometry_and_grows_with_a_wrong_depth():
    from egomono4d.fitting.fit import _gap_loss

    # camera moves 0.1 per frame along +x (camera-to-world), a fronto-parallel plane at z = 2, f = 50 px:
    # over a gap g a pixel moves by -f·(0.1 g)/z = -2.5 g px (forward), +2.5 g px back
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    poses = torch.eye(4).repeat(5, 1, 1)
    poses[:, 0, 3] = 0.1 * torch.arange(5.0)
    source = torch.tensor([0, 1, 2, 0])
    gap = torch.tensor([2, 2, 2, 4])
    shape = (4, 48, 64)
    forward = torch.zeros(*shape, 2)
    backward = torch.zeros(*shape, 2)
    forward[..., 0] = -2.5 * gap[:, None, None]
    backward[..., 0] = 2.5 * gap[:, None, None]
    ones = torch.ones(shape)
    flows = GapFlows(source, source + gap, gap, forward, backward, ones, ones)
    xy = torch.stack(torch.meshgrid(torch.arange(64.0) + 0.5, torch.arange(48.0) + 0.5, indexing="xy"), -1).reshape(-1, 2)
    ix, iy = xy[:, 0].long(), xy[:, 1].long()

    def loss(z, reweight=False):
        return float(_gap_loss(flows, _Depth(lambda f, x, y: torch.full_like(x, z)), K, poses, xy, ix, iy, 1.0, reweight, 3.0))

    assert loss(2.0) < 1e-8 and loss(2.0, reweight=True) < 1e-8
    # at z = 4 every induced displacement halves: errors 2.5 (gap 2) and 5 px (gap 4); Huber (delta 1) = e - 0.5
    assert loss(4.0) == pytest.approx(np.mean([2.0] * 3 + [4.5]), rel=1e-4)


def test_cauchy_weights_follow_the_robust_scale():
    error = torch.tensor([0.1, 0.2, 0.3, 0.2, 0.1, 10.0])  # five static residuals and one moving pixel
    valid = torch.ones(6)
    sigma = robust_scale(error, valid)
    assert float(sigma) == pytest.approx(1.4826 * 0.2, rel=1e-6)  # torch's median: the lower middle value
    weights = cauchy_weights(error, 3.0 * sigma)
    assert float(weights[-1]) == pytest.approx(1 / (1 + (10.0 / (3 * 1.4826 * 0.2)) ** 2), rel=1e-6)
    assert float(weights[:5].min()) > 0.85 and float(weights[-1]) < 0.01
    # invalid entries do not move the scale
    assert float(robust_scale(error, torch.tensor([1.0, 1, 1, 1, 1, 0]))) == pytest.approx(1.4826 * 0.2)
    assert not weights.requires_grad


def test_new_config_fields_are_checked():
    for field, value in (("smooth_weight", -1.0), ("smooth_order", 3), ("flow_gaps", (1,)), ("irls_c", 0.0),
                         ("level_patience", 0), ("gap_max_flow_px", 0.0)):  # fmt: skip
        with pytest.raises(ValueError, match=rf"FitConfig\.{field}"):
            FitConfig(**{field: value})
    assert math.isfinite(FitConfig().smooth_edge)


def test_explicit_depth_lattice_is_its_depth_at_the_finest_nodes():
    from egomono4d.fitting.depth import ExplicitDepth

    torch.manual_seed(0)
    depth = ExplicitDepth(3, 40, 56, strides=(16, 4))
    with torch.no_grad():
        depth.grids[1].normal_(0, 0.3)  # only the finest grid: its nodes are where the lattice is read
    h, w = depth.grids[1].shape[-2:]
    xs = 0.5 + torch.arange(w) * (56 - 1) / (w - 1)
    ys = 0.5 + torch.arange(h) * (40 - 1) / (h - 1)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    xy = torch.stack([gx, gy], -1).reshape(1, -1, 2).expand(3, -1, -1)
    sampled = torch.log(depth.depth_at(torch.arange(3), xy)).reshape(3, h, w)
    torch.testing.assert_close(depth.log_depth_lattice().detach(), sampled.detach(), atol=1e-5, rtol=1e-5)
