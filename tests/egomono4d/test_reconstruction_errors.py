"""Every input error of egomono4d.reconstruction names the input and the problem."""

import numpy as np
import pytest
import torch

from egomono4d.geometry import normalize_intrinsics, unproject
from egomono4d.model.output import WindowOutput
from egomono4d.reconstruction import (
    ProvidedDepthPredictor,
    StitchConfig,
    make_windows,
    reconstruct_clip,
    resolve_flows,
    stitch_windows,
)
from tests.tolerances import F64_ATOL, F64_SHORT

H, W = 6, 8
K = torch.tensor([[8.0, 0, 4], [0, 8.0, 3], [0, 0, 1]], dtype=torch.float64)


def _window(frames: int, h: int = H, w: int = W) -> WindowOutput:
    depth = torch.full((1, frames, h, w), 2.0, dtype=torch.float64)
    k = K.expand(1, frames, 3, 3)
    return WindowOutput(
        depth, unproject(depth, k, normalized=False), normalize_intrinsics(k, h, w),
        torch.eye(4, dtype=torch.float64).expand(1, frames, 4, 4), torch.ones(1, frames - 1, h, w, dtype=torch.float64),
    )


def test_stitch_config_errors():
    with pytest.raises(ValueError, match="drift_mad_k"):
        StitchConfig(drift_mad_k=0)
    with pytest.raises(ValueError, match="drift_min_relative"):
        StitchConfig(drift_min_relative=0.5, drift_max_relative=0.1)


def test_stitch_output_shape_errors():
    bad = _window(4)
    bad = WindowOutput(bad.depths[0], bad.surfaces, bad.intrinsics, bad.extrinsics, bad.weights)
    with pytest.raises(ValueError, match=r"depths must have shape \(B, F, H, W\)"):
        stitch_windows([bad], [(0, 4)])
    with pytest.raises(ValueError, match="image size"):
        stitch_windows([_window(4), _window(4, h=H + 2)], [(0, 4), (3, 7)])
    wrong_weights = _window(4)
    wrong_weights.weights = wrong_weights.weights[:, :2]
    with pytest.raises(ValueError, match="weights has shape"):
        stitch_windows([wrong_weights], [(0, 4)])


def test_make_windows_unequal_window_sizes():
    frames = np.zeros((6, H, W, 3), np.uint8)
    flows = np.zeros((5, H, W, 2), np.float32)
    with pytest.raises(ValueError, match="same number of frames"):
        make_windows(frames, flows, flows, windows=[(0, 4), (3, 6)])


def test_provided_depth_forward_window_shape_errors():
    p = ProvidedDepthPredictor()
    videos = torch.zeros(1, 3, 3, H, W)
    flows = torch.zeros(1, 2, H, W, 2)
    depths = torch.ones(1, 3, H, W)
    k = K.expand(1, 3, 3, 3)
    with pytest.raises(ValueError, match="depths must have shape"):
        p.forward_window(videos, flows, flows, depths=depths[0], intrinsics_pixels=k)
    with pytest.raises(ValueError, match="flows_backward must have shape"):
        p.forward_window(videos, flows, flows[:, :1], depths=depths, intrinsics_pixels=k)
    with pytest.raises(ValueError, match="intrinsics_pixels must have shape"):
        p.forward_window(videos, flows, flows, depths=depths, intrinsics_pixels=K)


def test_provided_depth_config_errors():
    from egomono4d.reconstruction import ProvidedDepthConfig

    with pytest.raises(ValueError, match="num_points"):
        ProvidedDepthConfig(num_points=2)
    with pytest.raises(ValueError, match="edge_threshold"):
        ProvidedDepthConfig(edge_threshold=0.0)
    with pytest.raises(ValueError, match="dtype"):
        ProvidedDepthConfig(dtype=torch.float16)


def test_resolve_flows_errors():
    frames = np.zeros((3, H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="frames must have shape"):
        resolve_flows(frames[0])
    with pytest.raises(TypeError, match="no compute"):
        resolve_flows(frames, flow_provider=object())
    fwd, bwd = resolve_flows(frames[:1])
    assert fwd.shape == (0, H, W, 2) and bwd.shape == (0, H, W, 2)


def test_reconstruct_clip_rejects_non_overlapping_plan():
    frames = np.zeros((8, H, W, 3), np.uint8)
    flows = np.zeros((7, H, W, 2), np.float32)
    extras = ProvidedDepthPredictor.clip_extras(np.full((8, H, W), 2.0), K.numpy())
    with pytest.raises(ValueError, match="does not overlap"):
        reconstruct_clip(frames, ProvidedDepthPredictor(), flows=(flows, flows), extras=extras, window=4, overlap=0)


def test_scene_extent_skips_non_finite_and_masked_points():
    from egomono4d.reconstruction.stitching import scene_extent

    grid = torch.stack(torch.meshgrid(*[torch.linspace(0, 1, 21)] * 3, indexing="ij"), -1).reshape(-1, 3)
    clean = scene_extent(grid)
    q = torch.quantile(grid.double(), torch.tensor([0.01, 0.99], dtype=torch.float64), dim=0)
    assert abs(clean - float(torch.linalg.norm(q[1] - q[0]))) < F64_ATOL and clean > 1.5
    dirty = torch.cat([grid, torch.tensor([[float("nan"), 0, 0], [float("inf"), 5, 5], [1e9, 1e9, 1e9]])])
    mask = torch.ones(dirty.shape[0], dtype=torch.bool)
    mask[-1] = False  # masked out; the two non-finite rows are dropped by the finiteness test
    assert abs(scene_extent(dirty, mask) - clean) < 1e-6
    assert scene_extent(torch.full((4, 3), float("nan"))) == 0.0
    cloud = torch.randn(5001, 3, dtype=torch.float64) * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    q = torch.quantile(cloud, torch.tensor([0.01, 0.99], dtype=torch.float64), dim=0)  # selection == full sort
    assert abs(scene_extent(cloud) - float(torch.linalg.norm(q[1] - q[0]))) < F64_SHORT
