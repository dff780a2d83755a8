from __future__ import annotations

import numpy as np
import pytest

from egomono4d.correspondence.flow import FlowConfig, get_flow_provider
from egomono4d.correspondence.masks import (
    DynamicMasks,
    epipolar_dynamic_masks,
    flow_residual_dynamic_masks,
    merge_segmenter_masks,
    rigid_flow,
    sampson_error,
)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def moving(moving_scene):
    return moving_scene, get_flow_provider(FlowConfig()).compute(moving_scene.frames)


def test_rigid_flow_matches_exact_static_flow(planar_scene):
    forward, backward, ok_fwd, ok_bwd = rigid_flow(planar_scene.depth, planar_scene.intrinsics, planar_scene.extrinsics)
    static_fwd = ~planar_scene.dynamic_mask[:-1]
    static_bwd = ~planar_scene.dynamic_mask[1:]
    assert ok_fwd.all() and ok_bwd.all()
    assert np.abs(forward - planar_scene.flow_forward)[static_fwd].max() < 1e-3
    assert np.abs(backward - planar_scene.flow_backward)[static_bwd].max() < 1e-3
    # the moving patch does not follow the ego-motion flow
    assert np.median(np.linalg.norm(forward - planar_scene.flow_forward, axis=-1)[~static_fwd]) > 0.5
    with pytest.raises(ValueError, match="extrinsics"):
        rigid_flow(planar_scene.depth, planar_scene.intrinsics, planar_scene.extrinsics[:3])


def test_flow_residual_mask_finds_the_moving_patch(moving):
    scene, flows = moving
    masks = flow_residual_dynamic_masks(flows, scene.depth, scene.intrinsics, scene.extrinsics)
    assert masks.dynamic.shape == scene.dynamic_mask.shape and masks.determined.all()
    assert _iou(masks.dynamic, scene.dynamic_mask) >= 0.8  # measured ≈ 0.93
    assert masks.static.dtype == np.float32 and masks.static.max() == 1.0
    with pytest.raises(ValueError, match="depth"):
        flow_residual_dynamic_masks(flows, scene.depth[:3], scene.intrinsics, scene.extrinsics)


@pytest.mark.parametrize("estimator", ["lmeds", "ransac"])
def test_epipolar_mask_finds_the_moving_patch(moving, estimator):
    scene, flows = moving
    masks = epipolar_dynamic_masks(flows, estimator=estimator, fit_points=2000)
    assert masks.determined.all() and masks.method == "epipolar"
    per_frame = [_iou(masks.dynamic[t], scene.dynamic_mask[t]) for t in range(scene.config.num_frames)]
    # LMedS is unstable on this noise-free two-plane scene (it sometimes fits the patch too):
    # require most frames, not all
    assert np.median(per_frame) >= 0.6, per_frame


def test_sampson_error_is_zero_on_the_epipolar_line():
    # pure x-translation: F = [t]_x with t = (1, 0, 0); correspondences on the same row are exact
    fundamental = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], float)
    x1 = np.array([[0.1, 0.2], [0.3, -0.4]])
    assert np.allclose(sampson_error(x1, x1 + np.array([[0.5, 0.0], [0.1, 0.0]]), fundamental), 0)
    off = sampson_error(x1, x1 + np.array([[0.0, 0.1], [0.0, 0.1]]), fundamental)
    assert np.allclose(off, 0.1**2 / 2)  # |Δy|² / (1 + 1)


def test_epipolar_degenerate_inputs(planar_scene):
    provider = get_flow_provider(FlowConfig())
    still = provider.compute(np.repeat(planar_scene.frames[:1], 3, axis=0))
    masks = epipolar_dynamic_masks(still)
    assert not masks.determined.any() and not masks.dynamic.any()
    assert "no camera motion" in masks.notes[0]
    single = epipolar_dynamic_masks(provider.compute(planar_scene.frames[:1]))
    assert single.dynamic.shape == (1, 96, 128) and "no neighbours" in single.notes[0]


def test_merge_segmenter_masks():
    t, h, w = 3, 8, 8
    estimated = DynamicMasks(np.zeros((t, h, w), bool), np.array([True, False, True]), "epipolar", ("frame 1: undetermined",))
    estimated.dynamic[0, :2] = True
    estimated.dynamic[2, :2] = True
    segmenter = np.zeros((t, h, w), bool)
    segmenter[1:, 5:] = True  # hands found in frames 1 and 2
    preferred = merge_segmenter_masks(estimated, segmenter)
    assert np.array_equal(preferred.dynamic[0], estimated.dynamic[0])  # no hands: the fallback
    assert np.array_equal(preferred.dynamic[1:], segmenter[1:])  # hands: the segmenter alone
    assert preferred.determined.all() and preferred.notes == ()
    union = merge_segmenter_masks(estimated, segmenter, rule="union")
    assert union.dynamic[2, :2].all() and union.dynamic[2, 5:].all()
    assert merge_segmenter_masks(estimated, None) is estimated
    with pytest.raises(ValueError, match="shape"):
        merge_segmenter_masks(estimated, segmenter[:2])
    with pytest.raises(ValueError, match="bool"):
        merge_segmenter_masks(estimated, segmenter.astype(np.uint8))
    with pytest.raises(ValueError, match="merge rule"):
        merge_segmenter_masks(estimated, segmenter, rule="intersection")
