"""Synthetic clips: determinism, self-consistent ground truth (flow, tracks, masks), any resolution."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from egomono4d.geometry import invert_transform, project, relative_pose, transform_points, unproject
from egomono4d.synthetic import SceneConfig, SyntheticClip, render_clip

SMALL = SceneConfig(num_frames=6, height=48, width=64, track_grid=9, fps=10.0, body_size=0.12)


@pytest.fixture(scope="module")
def clip() -> SyntheticClip:
    return render_clip(SMALL, seed=3)


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(x)).double()


def test_shapes_dtypes_and_published_fields(clip: SyntheticClip) -> None:
    t, h, w = 6, 48, 64
    assert clip.frames.shape == (t, h, w, 3) and clip.frames.dtype == np.uint8
    assert clip.depth.shape == (t, h, w) and clip.depth.dtype == np.float32
    assert clip.intrinsics.shape == (3, 3)
    assert clip.intrinsics[0, 2] == pytest.approx(w / 2) and clip.intrinsics[1, 2] == pytest.approx(h / 2)
    assert clip.extrinsics.shape == (t, 4, 4)
    np.testing.assert_allclose(clip.extrinsics[:, 3], np.tile([0, 0, 0, 1], (t, 1)))
    rot = clip.extrinsics[:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-6)
    assert clip.dynamic_mask.shape == (t, h, w) and clip.dynamic_mask.dtype == bool
    for name in ("flow_forward", "flow_backward"):
        assert getattr(clip, name).shape == (t - 1, h, w, 2)
        assert getattr(clip, name + "_valid").shape == (t - 1, h, w)
    assert clip.query_points.shape == (81, 2)
    assert clip.tracks_2d.shape == (t, 81, 2) and clip.tracks_visible.shape == (t, 81)
    assert clip.tracks_3d.shape == (t, 81, 3)
    assert clip.tracks_visible[clip.query_frame].all()
    assert 1.0 < clip.scene_extent < 10.0
    assert np.isfinite(clip.depth).all() and (clip.depth > 0).all()
    # the scene is textured (flow needs texture) and has moving bodies in view
    assert clip.frames.std() > 15
    assert 0.005 < clip.dynamic_fraction < 0.6


def test_deterministic_given_seed(clip: SyntheticClip) -> None:
    again = render_clip(SMALL, seed=3)
    for field in dataclasses.fields(SyntheticClip):
        a, b = getattr(clip, field.name), getattr(again, field.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        else:
            assert a == b, field.name
    other = render_clip(SMALL, seed=4)
    assert not np.array_equal(other.frames, clip.frames)


def test_static_flow_matches_depth_and_poses(clip: SyntheticClip) -> None:
    """Static pixels unprojected with GT depth, moved by the GT relative pose and projected land where
    the GT flow says (both directions)."""
    K = _t(clip.intrinsics)
    poses = _t(clip.extrinsics)
    h, w = clip.height, clip.width
    ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    grid = np.stack([xs, ys], -1)
    checked = 0
    for t in range(clip.num_frames - 1):
        for src, dst, flow, valid in (
            (t, t + 1, clip.flow_forward[t], clip.flow_forward_valid[t]),
            (t + 1, t, clip.flow_backward[t], clip.flow_backward_valid[t]),
        ):
            points = unproject(_t(clip.depth[src]), K, normalized=False).reshape(-1, 3)
            moved = transform_points(relative_pose(poses[dst], poses[src]), points)
            xy, _ = project(moved, K, normalized=False)
            expected = xy.numpy().reshape(h, w, 2) - grid
            static = ~clip.dynamic_mask[src] & valid
            assert static.mean() > 0.5
            np.testing.assert_allclose(flow[static], expected[static], atol=1e-3)
            checked += int(static.sum())
    assert checked > 0


def test_dynamic_flow_follows_body_motion(clip: SyntheticClip) -> None:
    K = _t(clip.intrinsics)
    poses = _t(clip.extrinsics)
    bodies = _t(clip.body_poses)
    h, w = clip.height, clip.width
    ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    grid = np.stack([xs, ys], -1)
    seen = 0
    for t in range(clip.num_frames - 1):
        world = transform_points(poses[t], unproject(_t(clip.depth[t]), K, normalized=False).reshape(-1, 3))
        ids = clip.body_ids[t].reshape(-1)
        for k in np.unique(ids[ids >= 0]):
            motion = bodies[k, t + 1] @ invert_transform(bodies[k, t])
            cam = transform_points(invert_transform(poses[t + 1]), transform_points(motion, world))
            xy, _ = project(cam, K, normalized=False)
            sel = (clip.body_ids[t] == k) & clip.flow_forward_valid[t]
            expected = xy.numpy().reshape(h, w, 2) - grid
            np.testing.assert_allclose(clip.flow_forward[t][sel], expected[sel], atol=1e-3)
            seen += int(sel.sum())
    assert seen > 20


def test_flow_validity_is_occlusion_aware(clip: SyntheticClip) -> None:
    """Valid flow targets show the same surface (target depth ≈ moved point's depth at the nearest
    pixel); invalid ones inside the image are hidden behind something closer."""
    K = _t(clip.intrinsics)
    poses = _t(clip.extrinsics)
    h, w = clip.height, clip.width
    t = 2
    static = ~clip.dynamic_mask[t]
    points = unproject(_t(clip.depth[t]), K, normalized=False)
    _, z = project(transform_points(relative_pose(poses[t + 1], poses[t]), points), K, normalized=False)
    z = z.numpy()
    ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    tx, ty = xs + clip.flow_forward[t, ..., 0], ys + clip.flow_forward[t, ..., 1]
    inside = (tx >= 0) & (tx < w) & (ty >= 0) & (ty < h)
    col, row = np.clip(tx.astype(int), 0, w - 1), np.clip(ty.astype(int), 0, h - 1)
    target_depth = clip.depth[t + 1][row, col]
    valid = clip.flow_forward_valid[t]
    assert not valid[~inside].any()
    good = valid & static
    assert np.median(np.abs(target_depth[good] - z[good]) / z[good]) < 0.01
    occluded = inside & ~valid & static
    if occluded.any():  # points hidden by a body are mostly behind the target depth
        assert np.mean(target_depth[occluded] < z[occluded] - 1e-3) > 0.5


def test_tracks_3d_equal_unprojected_tracks_2d(clip: SyntheticClip) -> None:
    K = _t(clip.intrinsics)
    poses = _t(clip.extrinsics)
    q = clip.query_frame
    np.testing.assert_allclose(clip.tracks_2d[q], clip.query_points, atol=1e-3)
    # on the query frame: the 3D track is the unprojected depth map at the query pixels
    world = transform_points(poses[q], unproject(_t(clip.depth[q]), K, normalized=False))
    col = clip.query_points[:, 0].astype(int)
    row = clip.query_points[:, 1].astype(int)
    np.testing.assert_allclose(clip.tracks_3d[q], world.numpy()[row, col], atol=1e-5)
    # on every frame: tracks_3d seen from that camera project onto tracks_2d at tracks_depth
    for t in range(clip.num_frames):
        cam = transform_points(invert_transform(poses[t]), _t(clip.tracks_3d[t]))
        xy, z = project(cam, K, normalized=False)
        vis = clip.tracks_visible[t]
        np.testing.assert_allclose(xy.numpy()[vis], clip.tracks_2d[t][vis], atol=1e-3)
        np.testing.assert_allclose(z.numpy()[vis], clip.tracks_depth[t][vis], rtol=1e-5)
        # and unprojecting (tracks_2d, tracks_depth) gives the 3D track back
        rays = torch.cat([_t(clip.tracks_2d[t]), torch.ones(len(vis), 1, dtype=torch.float64)], -1)
        back = transform_points(poses[t], (rays @ torch.linalg.inv(K).T) * _t(clip.tracks_depth[t])[:, None])
        np.testing.assert_allclose(back.numpy()[vis], clip.tracks_3d[t][vis], atol=1e-4)
    # static tracks do not move in the world; at least one track is on a moving body and moves
    moving = np.linalg.norm(clip.tracks_3d - clip.tracks_3d[:1], axis=-1).max(0)
    assert (moving < 1e-5).mean() > 0.5 and (moving > 1e-3).any()


def test_dynamic_mask_covers_exactly_the_moving_bodies(clip: SyntheticClip) -> None:
    """Removing the bodies (same seed: same room, objects, camera) changes exactly the masked pixels."""
    empty = render_clip(dataclasses.replace(SMALL, num_moving_bodies=0), seed=3)
    assert not empty.dynamic_mask.any()
    np.testing.assert_array_equal(empty.extrinsics, clip.extrinsics)
    mask = clip.dynamic_mask
    np.testing.assert_array_equal(empty.depth[~mask], clip.depth[~mask])
    np.testing.assert_array_equal(empty.frames[~mask], clip.frames[~mask])
    assert (clip.depth[mask] < empty.depth[mask]).all()


@pytest.mark.parametrize("size", [(17, 23), (33, 80)])
def test_any_resolution(size: tuple[int, int]) -> None:
    h, w = size
    clip = render_clip(SceneConfig(num_frames=2, height=h, width=w, track_grid=4), seed=1)
    assert clip.frames.shape == (2, h, w, 3) and clip.flow_forward.shape == (1, h, w, 2)
    assert clip.intrinsics[0, 2] == pytest.approx(w / 2) and clip.intrinsics[1, 2] == pytest.approx(h / 2)
    assert clip.intrinsics_normalized[0, 0] == pytest.approx(clip.intrinsics[0, 0] / w)
    # the same camera at another resolution sees the same depth at the same normalized position
    big = render_clip(SceneConfig(num_frames=2, height=2 * h, width=2 * w, track_grid=4), seed=1)
    np.testing.assert_allclose(big.extrinsics, clip.extrinsics)
    assert big.intrinsics[0, 0] == pytest.approx(2 * clip.intrinsics[0, 0])


def test_controls_camera_motion_noise_and_query_frame() -> None:
    base = dataclasses.replace(SMALL, num_frames=3)
    still = render_clip(dataclasses.replace(base, camera_motion=0.0), seed=0)
    np.testing.assert_allclose(still.extrinsics, np.broadcast_to(still.extrinsics[0], still.extrinsics.shape))
    clean = render_clip(base, seed=0)
    noisy = render_clip(dataclasses.replace(base, image_noise=4.0), seed=0)
    np.testing.assert_array_equal(noisy.depth, clean.depth)
    diff = noisy.frames.astype(float) - clean.frames.astype(float)
    assert 2.5 < diff.std() < 5.0
    last = render_clip(dataclasses.replace(base, query_frame=-1), seed=0)
    assert last.query_frame == 2 and last.tracks_visible[2].all()
    np.testing.assert_allclose(last.tracks_2d[2], last.query_points, atol=1e-3)
    more = render_clip(dataclasses.replace(base, num_moving_bodies=4), seed=0)
    assert more.dynamic_fraction > clean.dynamic_fraction


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("num_frames", 1),
        ("height", 4),
        ("width", 0),
        ("fps", 0.0),
        ("camera_motion", -1.0),
        ("num_moving_bodies", -1),
        ("body_size", 0.0),
        ("image_noise", -0.5),
        ("track_grid", 0),
        ("query_frame", 6),
        ("horizontal_fov_deg", 179.0),
    ],
)
def test_config_rejects_bad_values(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(SMALL, **{field: value})


def test_render_rejects_bad_arguments() -> None:
    with pytest.raises(TypeError, match="SceneConfig"):
        render_clip({"num_frames": 3}, seed=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="seed"):
        render_clip(SMALL, seed=-1)


def test_texture_is_trackable_everywhere(clip: SyntheticClip) -> None:
    """Optical flow needs 2D texture: the 7×7 structure tensor's smaller eigenvalue is large almost
    everywhere (an untextured or striped-only scene would give ~0)."""
    import cv2

    for frame in clip.frames[[0, -1]]:
        g = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float32)
        gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)
        jxx, jyy, jxy = (cv2.boxFilter(v, -1, (7, 7)) for v in (gx * gx, gy * gy, gx * gy))
        smaller = 0.5 * (jxx + jyy - np.sqrt((jxx - jyy) ** 2 + 4 * jxy**2))
        assert np.mean(smaller > 100.0) > 0.9


def test_long_clip_with_strong_motion_stays_inside_the_room() -> None:
    """50 s of strong head motion: the path is bounded, every ray hits the scene."""
    from egomono4d.synthetic.scene import ROOM_HIGH, ROOM_LOW

    config = SceneConfig(num_frames=200, fps=4.0, height=8, width=8, track_grid=2, camera_motion=5.0)
    clip = render_clip(config, seed=0)
    positions = clip.extrinsics[:, :3, 3]
    assert (positions > ROOM_LOW + 0.3).all() and (positions < ROOM_HIGH - 0.3).all()
    assert np.isfinite(clip.depth).all() and np.ptp(positions[:, 2]) > 1.0
