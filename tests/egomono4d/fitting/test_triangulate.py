"""Closed-form triangulation of a fit's depth from chained flow (`egomono4d.fitting.triangulate`).

References independent of the code under test: the renderer's exact depth, camera poses and optical flow
(`egomono4d.synthetic.render_clip`), and a hand-built translation of a fronto-parallel plane (f·b/z).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.fitting import FitConfig
from egomono4d.fitting.depth import ExplicitDepth
from egomono4d.fitting.triangulate import smooth_inverse_depth, triangulate_depth


def _plane_flows(frames: int, height: int, width: int, focal: float, depth: float, step: float):
    """A camera translating by `step` along x per frame in front of a plane at `depth`: every pixel moves by
    −f·step/z per frame (forward) and back (backward); K and camera-to-world poses of that motion."""
    shift = focal * step / depth
    forward = torch.zeros(frames - 1, height, width, 2)
    forward[..., 0] = -shift
    backward = -forward
    K = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    poses = torch.eye(4).repeat(frames, 1, 1)
    poses[:, 0, 3] = torch.arange(frames) * step
    return forward, backward, K, poses, shift


def test_triangulation_recovers_a_planes_inverse_depth():
    forward, backward, K, poses, _ = _plane_flows(6, 16, 40, 50.0, 2.0, 0.1)
    valid = torch.ones(5, 16, 40)
    tri = triangulate_depth(forward, backward, valid, valid, K, poses, max_gap=4)
    seen = tri.information > 0
    assert float(seen.float().mean()) > 0.8
    np.testing.assert_allclose(tri.inverse_depth[seen], 0.5, rtol=1e-4)  # 1 / 2 m, in the poses' units
    assert float(tri.rms_px[seen].max()) < 1e-3
    # information Σ|u|² grows with the squared baseline: u_x = f·k·step = 5k px per unit inverse depth at gap k,
    # so a pixel of frame 0 seen 1…4 frames ahead has 25·(1+4+9+16) = 750, one of frame 2 (2 back, 3 ahead) 25·19
    np.testing.assert_allclose(float(tri.information[0].max()), 750.0, rtol=1e-4)
    np.testing.assert_allclose(float(tri.information[2].max()), 475.0, rtol=1e-4)


def test_triangulation_of_a_rendered_clip_matches_the_renderers_depth():
    from egomono4d.synthetic import SceneConfig, render_clip

    clip = render_clip(SceneConfig(num_frames=8, height=48, width=64, fps=5.0, track_grid=4), seed=1)
    valid_f = torch.from_numpy(clip.flow_forward_valid & ~clip.dynamic_mask[:-1]).float()
    valid_b = torch.from_numpy(clip.flow_backward_valid & ~clip.dynamic_mask[1:]).float()
    tri = triangulate_depth(torch.from_numpy(clip.flow_forward), torch.from_numpy(clip.flow_backward), valid_f, valid_b,
                            torch.from_numpy(clip.intrinsics), torch.from_numpy(clip.extrinsics), max_gap=6)  # fmt: skip
    gt = torch.from_numpy(clip.depth)
    well = (tri.information > torch.quantile(tri.information, 0.5)) & torch.from_numpy(~clip.dynamic_mask)
    rel = ((1 / tri.inverse_depth[well] - gt[well]).abs() / gt[well])
    assert float(rel.median()) < 0.02, float(rel.median())  # exact flow, exact poses: metric depth comes back


def test_smoothing_fills_unobserved_pixels_from_their_neighbours_and_keeps_a_constant():
    inverse = torch.full((1, 9, 9), 0.25)
    information = torch.ones(1, 9, 9)
    information[0, 4, 4] = 0
    inverse[0, 4, 4] = 7.0  # unobserved: its value must not count
    smoothed, mass = smooth_inverse_depth(inverse, information, 1.5)
    np.testing.assert_allclose(smoothed, 0.25, rtol=1e-5)
    assert float(mass[0, 4, 4]) > 0


def test_explicit_depth_restarts_from_a_depth_map():
    param = ExplicitDepth(2, 33, 49, (32, 16, 8, 4))
    ys, xs = torch.meshgrid(torch.arange(33) + 0.5, torch.arange(49) + 0.5, indexing="ij")
    depth = torch.stack([1.0 + 0.02 * xs, 2.0 + 0.01 * ys])  # smooth: the finest grid represents it
    param.set_depth(depth * 3.0)  # any scale: the mean log-depth is held at 0
    xy = torch.stack([xs, ys], -1).reshape(1, -1, 2).expand(2, -1, -1)
    got = param.depth_at(torch.arange(2), xy).reshape(2, 33, 49).detach()
    ratio = got / depth
    np.testing.assert_allclose(ratio, ratio.mean(), rtol=2e-3)
    np.testing.assert_allclose(float(torch.log(got).mean()), 0.0, atol=1e-3)


@pytest.mark.parametrize("field,value", [("triangulate_at", -1), ("triangulate_gap", 0), ("triangulate_prior", -1.0),
                                         ("triangulate_sigma_px", 0.0), ("refine_learning_rate", 0.0),
                                         ("triangulate_every", -2)])  # fmt: skip
def test_triangulation_config_is_checked(field, value):
    with pytest.raises(ValueError, match=f"FitConfig.{field}"):
        FitConfig(**{field: value})
