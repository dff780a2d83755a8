"""Training augmentation: each transform checked against recomputing from the augmented frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.correspondence import (
    FlowConfig,
    TrackConfig,
    get_flow_provider,
    get_track_provider,
    query_grid,
)
from egomono4d.correspondence.consistency import photometric_mask
from egomono4d.geometry import unproject
from egomono4d.training.augment import (
    JitterParams,
    SubClip,
    augment_pair,
    color_jitter,
    flip_horizontal,
    reverse_time,
)
from tests.tolerances import F32_ATOL

H, W = 48, 64


def _texture(rng, h, w):
    base = rng.uniform(0, 255, (h // 4 + 2, w // 4 + 2, 3)).astype(np.float32)
    import cv2

    return cv2.resize(base, (w + 8, h + 8), interpolation=cv2.INTER_CUBIC).clip(0, 255)


def _clip(seed=0, frames=4):
    rng = np.random.default_rng(seed)
    tex = _texture(rng, H, W)
    video = np.stack([tex[2 + t // 2 : 2 + t // 2 + H, 1 + t : 1 + t + W] for t in range(frames)]).astype(np.uint8)
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    depth = np.stack([1.5 + 0.3 * u / W + 0.2 * (v / H) ** 2 + 0.01 * t for t in range(frames)]).astype(np.float32)
    depth[:, 10:20, 40:50] -= 0.5  # a box: flying pixels along its edges
    K = np.tile(np.array([[0.9, 0, 0.47], [0, 1.2, 0.52], [0, 0, 1]], np.float32), (frames, 1, 1))
    K[:, 0, 2] += 0.01 * np.arange(frames)
    grad = np.hypot(*np.gradient(depth, axis=(1, 2)))
    non_flying = (grad <= 0.05).astype(np.float32)
    static = np.ones((frames, H, W), np.float32)
    static[:, 30:40, 5:25] = 0
    return SubClip(video, depth, K, non_flying, static, indices=np.arange(frames))


def _with_flows(clip):
    flows = get_flow_provider(FlowConfig()).compute(clip.frames)
    tracks = get_track_provider(TrackConfig(grid_size=35)).track(
        clip.frames, queries=query_grid(H, W, layout="linspace"), query_frames=0, flows=flows
    )
    return SubClip(clip.frames, clip.prior_depth, clip.prior_intrinsics, clip.non_flying, clip.static, flows, tracks,
                   clip.indices)  # fmt: skip


def _points(depth, K):
    return unproject(torch.from_numpy(depth), torch.from_numpy(K), normalized=True).numpy()


def test_flip_cx_matches_unprojecting_the_mirrored_depth():
    clip = _clip()
    flipped = flip_horizontal(clip)
    np.testing.assert_allclose(flipped.prior_intrinsics[:, 0, 2], 1 - clip.prior_intrinsics[:, 0, 2], rtol=0, atol=F32_ATOL)  # float32 intrinsics: 1 - cx rounds in float32
    # the mirrored scene seen by the mirrored camera: x → −x, pixels mirrored
    expected = _points(clip.prior_depth, clip.prior_intrinsics)[:, :, ::-1] * np.array([-1, 1, 1], np.float32)
    np.testing.assert_allclose(_points(flipped.prior_depth, flipped.prior_intrinsics), expected, rtol=1e-5, atol=1e-6)


def test_flip_masks_match_recomputing_the_rules_on_mirrored_labels():
    clip = _clip()
    flipped = flip_horizontal(clip)
    grad = np.hypot(*np.gradient(flipped.prior_depth, axis=(1, 2)))
    np.testing.assert_array_equal(flipped.non_flying, (grad <= 0.05).astype(np.float32))
    assert flipped.static[0, 35, W - 1 - 10] == 0 and flipped.static[0, 35, 10] == 1


def test_flip_flows_and_masks_match_recomputing_from_mirrored_frames():
    clip = _with_flows(_clip())
    flipped = flip_horizontal(clip)
    again = _with_flows(SubClip(flipped.frames, flipped.prior_depth, flipped.prior_intrinsics,
                                flipped.non_flying, flipped.static))  # fmt: skip
    for name in ("forward", "backward"):
        epe = np.linalg.norm(getattr(flipped.flows, name) - getattr(again.flows, name), axis=-1)
        wrong_sign = np.linalg.norm(getattr(clip.flows, name)[:, :, ::-1] - getattr(again.flows, name), axis=-1)
        assert np.median(epe) < 0.2 < np.median(wrong_sign)  # DIS is not exactly mirror-symmetric
        # the photometric mask of the mirrored flow on the mirrored frames is the mirrored mask
        for t in range(clip.frames.shape[0] - 1):
            src, dst = (t, t + 1) if name == "forward" else (t + 1, t)
            mask = photometric_mask(flipped.frames[src], flipped.frames[dst], getattr(flipped.flows, name)[t])
            np.testing.assert_allclose(getattr(flipped.flows, f"{name}_photometric")[t], mask, atol=2e-3)
        # the validity masks are the mirrored ones
        np.testing.assert_array_equal(getattr(flipped.flows, f"{name}_valid"),
                                      getattr(clip.flows, f"{name}_valid")[:, :, ::-1])  # fmt: skip


def test_flip_tracks_match_tracking_the_mirrored_frames():
    clip = _with_flows(_clip())
    flipped = flip_horizontal(clip)
    positions, visible = flipped.tracks.positions, flipped.tracks.visible
    np.testing.assert_array_equal(positions[..., 0], W - clip.tracks.positions[..., 0])  # dense x -> W - x, y kept
    np.testing.assert_array_equal(positions[..., 1], clip.tracks.positions[..., 1])
    np.testing.assert_array_equal(visible, clip.tracks.visible)
    # the mirrored query grid is the grid (linspace is symmetric): match tracks by their start
    tracker = get_track_provider(TrackConfig(grid_size=35))
    flows = get_flow_provider(FlowConfig()).compute(flipped.frames)
    again = tracker.track(flipped.frames, queries=positions[0], query_frames=0, flows=flows)
    both = visible & again.visible
    assert both[-1].mean() > 0.5
    err = np.linalg.norm(positions - again.positions, axis=-1)[both]
    assert np.median(err) < 0.3
    np.testing.assert_allclose(np.sort(positions[0, :, 0]), np.sort(query_grid(H, W, layout="linspace")[:, 0]), atol=1e-4)


def test_time_reversal_flows_equal_flows_of_the_reversed_frames_exactly():
    clip = _with_flows(_clip())
    reversed_ = reverse_time(clip)
    again = _with_flows(SubClip(reversed_.frames, reversed_.prior_depth, reversed_.prior_intrinsics,
                                reversed_.non_flying, reversed_.static))  # fmt: skip
    for name in ("forward", "backward", "forward_photometric", "backward_photometric", "forward_valid",
                 "backward_valid"):
        np.testing.assert_array_equal(getattr(reversed_.flows, name), getattr(again.flows, name))
    assert reversed_.tracks is None  # frame-0 tracks must be recomputed
    np.testing.assert_array_equal(reversed_.indices, clip.indices[::-1])
    np.testing.assert_array_equal(reversed_.prior_intrinsics, clip.prior_intrinsics[::-1])
    np.testing.assert_array_equal(reversed_.non_flying, clip.non_flying[::-1])


def test_color_jitter_formulas():
    frames = _clip().frames
    np.testing.assert_array_equal(color_jitter(frames, JitterParams()), frames)
    bright = color_jitter(frames, JitterParams(brightness=1.2))
    np.testing.assert_array_equal(bright, np.clip(np.rint(frames * np.float32(1.2)), 0, 255).astype(np.uint8))
    grey = color_jitter(frames, JitterParams(saturation=0.0)).astype(int)
    assert np.abs(grey[..., 0] - grey[..., 1]).max() <= 1 and np.abs(grey[..., 1] - grey[..., 2]).max() <= 1
    flat = color_jitter(frames, JitterParams(contrast=0.0)).reshape(frames.shape[0], -1, 3)
    assert (flat.max(1) - flat.min(1)).max() <= 1  # every frame becomes its mean grey
    half = color_jitter(color_jitter(frames, JitterParams(hue=0.5)), JitterParams(hue=0.5)).astype(int)
    assert np.abs(half - frames).mean() < 1.0  # two half turns of the hue wheel are the identity
    # one draw for the whole sub-clip: identical frames stay identical
    same = color_jitter(np.repeat(frames[:1], 3, 0), JitterParams.draw(np.random.default_rng(0)))
    assert (same == same[0]).all()


def test_jitter_draw_ranges():
    rng = np.random.default_rng(1)
    draws = [JitterParams.draw(rng, 0.25) for _ in range(200)]
    for name in ("brightness", "contrast", "saturation"):
        values = np.array([getattr(d, name) for d in draws])
        assert values.min() >= 0.75 and values.max() <= 1.25 and values.std() > 0.1
    hues = np.array([d.hue for d in draws])
    assert hues.min() >= -0.25 and hues.max() <= 0.25
    assert len({d.order for d in draws}) > 10


def test_augment_pair_flips_both_and_jitters_each():
    a, b = _clip(0), _clip(1)
    jitter = (JitterParams(brightness=0.8), JitterParams(brightness=1.2))
    out_a, out_b = augment_pair((a, b), jitter, reverse=True, flip=True)
    np.testing.assert_array_equal(out_a.frames, color_jitter(a.frames, jitter[0])[::-1, :, ::-1])
    np.testing.assert_array_equal(out_b.frames, color_jitter(b.frames, jitter[1])[::-1, :, ::-1])
    with pytest.raises(ValueError, match="uint8"):
        color_jitter(a.frames.astype(np.float32), jitter[0])
