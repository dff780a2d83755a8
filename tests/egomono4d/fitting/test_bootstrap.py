"""The bootstrapped prior's pieces: a fit started from a given depth, fitted clips as training labels, the
prior's training with the project's losses, the network's depth as a fit's start.

Expected values are independent of the code under test: a log-linear depth is exactly what bilinear grids
represent, so a fit that starts there and takes no step returns it (up to the free scale); the labels are
compared with the fit's own arrays; training is checked by its losses and weights moving, not by itself.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.fitting import FitConfig, fit_window
from egomono4d.fitting.bootstrap import BootstrapConfig, fit_labels, prior_depth, train_prior
from egomono4d.fitting.fit import FitResult
from egomono4d.training.sampling import SamplingConfig


def _textured(frames: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.uniform(0, 1, (frames, height, width, 3)).astype(np.float32))


def test_fit_starts_from_the_given_depth():
    frames, height, width = 3, 24, 32
    y, x = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    # log-linear in the pixel coordinates: every bilinear grid represents it exactly
    depth = torch.exp(0.02 * x + 0.01 * y)[None].repeat(frames, 1, 1) * torch.tensor([1.0, 1.1, 1.2])[:, None, None]
    zeros = torch.zeros(frames - 1, height, width, 2)
    config = FitConfig(steps=1, focal_search_steps=0, points_per_pair=64, learning_rate=1e-9, track2d_weight=0,
                       track_weight=0, bundle_steps=0)  # fmt: skip
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    fitted = fit_window(_textured(frames, height, width), zeros, zeros, config=config, intrinsics_pixels=K,
                        initial_depth=depth).output.depths[0]  # fmt: skip
    ratio = fitted / depth  # the scale is free (mean log-depth 0): one constant ratio
    assert torch.allclose(ratio, ratio.mean().expand_as(ratio), rtol=1e-4)
    constant = fit_window(_textured(frames, height, width), zeros, zeros, config=config, intrinsics_pixels=K).output.depths[0]
    assert float(constant.std()) < 1e-4  # without it, the usual constant start


def test_initial_depth_is_checked():
    zeros = torch.zeros(1, 8, 8, 2)
    config = FitConfig(steps=1, focal_search_steps=0, track2d_weight=0, track_weight=0, bundle_steps=0)
    video = _textured(2, 8, 8)
    with pytest.raises(ValueError, match="initial_depth must have shape"):
        fit_window(video, zeros, zeros, config=config, initial_depth=torch.ones(2, 8, 9))
    with pytest.raises(ValueError, match="finite and > 0"):
        fit_window(video, zeros, zeros, config=config, initial_depth=torch.zeros(2, 8, 8))
    with pytest.raises(ValueError, match="parametrization='network'"):
        fit_window(video, zeros, zeros, config=FitConfig(steps=1, parametrization="network"),
                   initial_depth=torch.ones(2, 8, 8))  # fmt: skip


def test_fit_labels_carry_the_fits_depth_k_and_dynamic_mask():
    frames, height, width = 4, 16, 24
    video = (_textured(frames, height, width).numpy() * 255).astype(np.uint8)
    depth = torch.linspace(1.0, 2.0, frames)[:, None, None].expand(frames, height, width).contiguous()
    K = torch.tensor([[40.0, 0, 12.0], [0, 40.0, 8.0], [0, 0, 1]]).expand(frames, 3, 3).contiguous()

    class _Rec:
        depths, intrinsics_pixels = depth, K

    dynamic = torch.zeros(frames, height, width, dtype=torch.bool)
    dynamic[1, 2:5, 3:7] = True
    result = FitResult(reconstruction=_Rec(), residual_px=0.1, residual_per_pair=[0.1] * 3, steps=1, focal_px=40.0,
                       focal_source="regressed", seconds=0.0, windows=[(0, frames)], dynamic=dynamic)  # fmt: skip
    labels = fit_labels("k", video, result)
    np.testing.assert_array_equal(labels.prior_depth, depth.numpy())
    # normalized K by hand: fx / W, fy / H, cx / W, cy / H
    np.testing.assert_allclose(labels.prior_intrinsics[0], [[40 / 24, 0, 0.5], [0, 40 / 16, 0.5], [0, 0, 1]], rtol=1e-6)
    assert labels.static.sum() == frames * height * width - 12 and not labels.static[1, 3, 4]
    assert labels.non_flying.all()
    with pytest.raises(ValueError, match="uint8 like the fit"):
        fit_labels("k", video[:, :8], result)


def test_train_prior_moves_the_network_with_finite_losses_and_its_depth_starts_a_fit():
    frames, height, width = 6, 32, 48
    video = (_textured(frames, height, width).numpy() * 255).astype(np.uint8)
    depth = torch.linspace(1.0, 2.0, width)[None, None].expand(frames, height, width).contiguous()
    K = torch.tensor([[40.0, 0, 24.0], [0, 40.0, 16.0], [0, 0, 1]]).expand(frames, 3, 3).contiguous()

    class _Rec:
        depths, intrinsics_pixels = depth, K

    result = FitResult(reconstruction=_Rec(), residual_px=0.1, residual_per_pair=[0.1] * 5, steps=1, focal_px=40.0,
                       focal_source="regressed", seconds=0.0, windows=[(0, frames)])  # fmt: skip
    labels = fit_labels("clip", video, result)
    config = BootstrapConfig(steps=2, learning_rate=1e-3, sampling=SamplingConfig(frames=3, max_interval=1, span=None))
    torch.manual_seed(config.seed)
    from egomono4d.model import build_model

    untrained = build_model("tiny").state_dict()
    network, history = train_prior([labels], config)
    assert len(history) == 2 and all(np.isfinite(r["loss_total"]) and r["applied"] for r in history)
    assert all(r["loss_shape"] > 0 for r in history)
    moved = [k for k, v in network.state_dict().items() if v.dtype.is_floating_point and not torch.equal(v, untrained[k])]
    assert moved  # the same seed's init, changed by the two steps
    flows = (np.zeros((frames - 1, height, width, 2), np.float32),) * 2
    start = prior_depth(network, video, flows)
    assert start.shape == (frames, height, width) and bool((start > 0).all())
    with pytest.raises(ValueError, match="frames must have shape"):
        prior_depth(network, video[..., 0], flows)
    with pytest.raises(ValueError, match="an int >= 1"):
        BootstrapConfig(steps=0)
