"""The simulated model mode (`simulated_windows`) with network-like errors: the depth's shape is bent (not
only scaled), K is off per window and the surfaces follow that K (hand-unprojected here), confidences
are soft and not the exact dynamic mask; with the knobs at 0 the windows are the truth × scale."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.reconstruction.simulate import simulated_windows
from egomono4d.synthetic import SceneConfig, render_clip

PLAN = [(0, 4), (3, 7)]


@pytest.fixture(scope="module")
def clip():
    return render_clip(SceneConfig(num_frames=7, height=48, width=64, track_grid=2, num_moving_bodies=2,
                                   body_size=0.15), seed=21)


def test_exact_mode_is_truth_times_scale(clip):
    outs, scales = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, PLAN, dynamic=clip.dynamic_mask)
    for (start, stop), out, s in zip(PLAN, outs, scales):
        np.testing.assert_allclose(out.depths[0].numpy(), clip.depth[start:stop] * s, rtol=1e-6)
        np.testing.assert_array_equal(out.weights[0].numpy(), ~clip.dynamic_mask[start + 1 : stop])


def test_network_like_errors(clip):
    outs, scales = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, PLAN, dynamic=clip.dynamic_mask,
                                     depth_shape_noise=0.08, focal_noise=0.1, mask_noise_px=3.0, seed=4)
    h, w = clip.depth.shape[1:]
    for (start, stop), out, s in zip(PLAN, outs, scales):
        ratio = out.depths[0].numpy() / (clip.depth[start:stop] * s)
        # a bend within [1 - a, 1 + a], the same on every frame of the window, far from one scale
        assert ratio.min() >= 1 - 0.08 - 1e-9 and ratio.max() <= 1 + 0.08 + 1e-9
        assert np.log(ratio).std() > 0.01
        np.testing.assert_allclose(ratio[0], ratio[-1], rtol=1e-9)
        # K: the focal is off, the principal point is not; surfaces are unprojected with that K, by hand
        k = out.intrinsics[0, 0].numpy() * np.array([[w], [h], [1.0]])
        fx = k[0, 0]
        assert abs(np.log(fx / clip.intrinsics[0, 0])) > 1e-3 and k[0, 2] == pytest.approx(w / 2)
        z = out.depths[0, 0].numpy()
        u = np.arange(w) + 0.5
        np.testing.assert_allclose(out.surfaces[0, 0, ..., 0].numpy(), (u[None] - k[0, 2]) / fx * z, rtol=1e-6,
                                   atol=1e-9)
        # masks: soft, not the exact mask, and still low on the moving pixels
        conf, dyn = out.weights[0].numpy(), clip.dynamic_mask[start + 1 : stop]
        assert ((conf > 0.05) & (conf < 0.95)).mean() > 0.01
        assert not np.array_equal(conf > 0.5, ~dyn)
        assert conf[dyn].mean() < conf[~dyn].mean() - 0.3, (conf[dyn].mean(), conf[~dyn].mean())


@pytest.mark.parametrize(("kw", "match"), [({"focal_noise": -0.1}, "focal_noise=-0.1 must be >= 0"),
                                           ({"depth_shape_noise": 1.0}, "must be < 1")])
def test_bad_knobs_are_refused(clip, kw, match):
    with pytest.raises(ValueError, match=match):
        simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, PLAN, **kw)
