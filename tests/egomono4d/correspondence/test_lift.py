from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d import geometry
from egomono4d.correspondence.lift import lift_tracks_to_3d
from egomono4d.correspondence.masks import flying_pixel_masks
from egomono4d.correspondence.tracks import TrackConfig, Tracks2D, get_track_provider


def _scene_extent(scene) -> float:
    points = scene.world_points.reshape(-1, 3)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def test_exact_tracks_lift_exactly(planar_scene):
    positions, visible, points = planar_scene.tracks(np.array([[30.5, 20.5], [64.0, 48.0], [100.2, 70.7]]), 0)
    tracks = Tracks2D.from_dense(positions, visible, positions[0], np.zeros(3, np.int64))
    lifted = lift_tracks_to_3d(tracks, planar_scene.world_points, planar_scene.extrinsics)
    assert lifted.xyz_world.shape == (12, 3, 3)
    assert np.array_equal(lifted.visible, visible & (lifted.quality > 0))
    error = np.linalg.norm(lifted.xyz_world - points, axis=-1)[lifted.visible]
    assert error.max() < 5e-3 and lifted.visible.mean() > 0.9  # bilinear on a projective map; a half-pixel slip is ~2 cm
    assert np.isnan(lifted.xyz_world[~lifted.visible]).all()


def test_estimated_tracks_3d_ade_is_within_one_percent_of_the_scene(moving_scene):
    scene = moving_scene  # at 96×128 tracks on the patch's border land on the wall behind: ADE ≈ 1.1 %
    tracks = get_track_provider(TrackConfig(grid_size=20)).track(scene.frames)
    lifted = lift_tracks_to_3d(tracks, scene.world_points, scene.extrinsics, scene.depth)
    _, gt_visible, gt_points = scene.tracks(tracks.query_points, 0)
    both = lifted.visible & gt_visible
    ade = np.linalg.norm(lifted.xyz_world - gt_points, axis=-1)[both].mean()
    assert ade <= 0.01 * _scene_extent(scene)  # goal 1 %; measured ≈ 0.5 % here
    assert 0 < lifted.confidence.mean() <= 1


def test_no_sampling_across_depth_edges():
    # two depth layers split at x = 4 (columns 0-3 near, 4-7 far); a query between columns 3 and 4
    t, h, w = 1, 6, 8
    depth = np.where(np.arange(w)[None, None, :] < 4, 1.0, 3.0) * np.ones((t, h, w))
    k = torch.tensor([[8.0, 0, 4], [0, 8.0, 3], [0, 0, 1]], dtype=torch.float64)
    points = geometry.unproject(torch.from_numpy(depth), k, normalized=False).numpy()
    extrinsics = np.eye(4)[None]
    tracks = Tracks2D.from_dense(
        np.array([[[3.9, 2.5], [4.2, 2.5], [1.5, 2.5]]], np.float32), np.ones((1, 3), bool),
        np.zeros((3, 2), np.float32), np.zeros(3, np.int64),
    )
    near = lift_tracks_to_3d(tracks, points, extrinsics)
    assert near.quality[0].tolist() == [0.5, 0.5, 1.0]
    assert near.xyz_world[0, 0, 2] == 1.0 and near.xyz_world[0, 1, 2] == 3.0  # no blend (would be ~2)
    invalid = lift_tracks_to_3d(tracks, points, extrinsics, edge_policy="invalid")
    assert invalid.visible[0].tolist() == [False, False, True]
    flying = flying_pixel_masks(depth, 0.5)
    assert flying.dtype == bool and flying[0, :, 3:5].all() and not flying[0, :, :3].any()
    assert np.array_equal(flying, geometry.flying_pixel_mask(torch.from_numpy(depth), 0.5).numpy())
    with_flying = lift_tracks_to_3d(tracks, points, extrinsics, flying=flying)
    assert with_flying.visible[0].tolist() == [False, False, True]


def test_first_camera_layouts(planar_scene):
    positions, visible, points = planar_scene.tracks(np.array([[40.5, 30.5], [80.5, 60.5]]), 0)
    tracks = Tracks2D.from_dense(positions, visible, positions[0], np.zeros(2, np.int64))
    poses = planar_scene.extrinsics.copy()
    poses[:, 0, 3] += 5.0  # move the whole world: first-camera coordinates must not change
    shifted = points + np.array([5.0, 0, 0], np.float32)
    lifted = lift_tracks_to_3d(tracks, planar_scene.world_points + np.float32([5, 0, 0]), poses)
    first = lifted.xyz_camera0
    assert np.allclose(first[lifted.visible], points[lifted.visible], atol=1e-3)
    assert np.allclose(lifted.xyz_world[lifted.visible], shifted[lifted.visible], atol=1e-3)
    layout = lifted.general_flow_layout()
    assert layout.shape == (2, 12, 3) and np.allclose(layout[1, 4], first[4, 1], equal_nan=True)
    # in frame 0 the first-camera z of a point is its depth
    assert np.isclose(first[0, 0, 2], planar_scene.depth[0, 30, 40], rtol=1e-3)


def test_bad_inputs(planar_scene):
    tracks = Tracks2D.from_dense(np.zeros((12, 1, 2), np.float32) + 5, np.ones((12, 1), bool), np.zeros((1, 2), np.float32), np.zeros(1, np.int64))
    with pytest.raises(ValueError, match="world_points"):
        lift_tracks_to_3d(tracks, planar_scene.world_points[:4], planar_scene.extrinsics)
    with pytest.raises(ValueError, match="extrinsics"):
        lift_tracks_to_3d(tracks, planar_scene.world_points, planar_scene.extrinsics[0])
    with pytest.raises(ValueError, match="depth"):
        lift_tracks_to_3d(tracks, planar_scene.world_points, planar_scene.extrinsics, planar_scene.depth[:, :5])
    with pytest.raises(ValueError, match="flying"):
        lift_tracks_to_3d(tracks, planar_scene.world_points, planar_scene.extrinsics, flying=np.zeros((12, 96, 128)))
    with pytest.raises(ValueError, match="edge_policy"):
        lift_tracks_to_3d(tracks, planar_scene.world_points, planar_scene.extrinsics, edge_policy="blend")
    bad_depth = planar_scene.depth.copy()
    bad_depth[:, :10, :10] = np.nan
    lifted = lift_tracks_to_3d(tracks, planar_scene.world_points, planar_scene.extrinsics, bad_depth)
    assert not lifted.visible.any() and lifted.confidence[0] == 0


@pytest.mark.parametrize("given_depth", [True, False])
@pytest.mark.parametrize("policy", ["nearest", "invalid"])
def test_lifting_in_passes_of_a_few_positions_equals_one_pass(moving_scene, monkeypatch, given_depth, policy):
    """Positions of several frames are lifted per pass, each from its own frame: one pass over all frames gives
    bitwise the Tracks3D of passes of one frame each (a bound of 37 positions, below a frame's; frames are never
    split), on holes, flying and negative depth."""
    import egomono4d.correspondence.lift as lift

    scene = moving_scene
    tracks = get_track_provider(TrackConfig(grid_size=12)).track(scene.frames)
    depth = np.array(scene.depth, np.float32)
    depth[:, 10:14, 20:30] = np.nan
    depth[:, 30:33, 40:44] = -1.0
    k = torch.tensor(scene.intrinsics, dtype=torch.float64)
    points = geometry.unproject(torch.from_numpy(depth).double(), k, normalized=False)
    world = geometry.transform_points(torch.from_numpy(scene.extrinsics).double(), points).float().numpy()
    flying = flying_pixel_masks(depth, 0.05)
    kwargs = dict(depth=depth if given_depth else None, flying=flying, edge_policy=policy)
    whole = lift_tracks_to_3d(tracks, world, scene.extrinsics, **kwargs)
    monkeypatch.setattr(lift, "_LIFT_CHUNK", 37)
    parts = lift_tracks_to_3d(tracks, world, scene.extrinsics, **kwargs)
    assert np.array_equal(whole.spans.start, parts.spans.start) and np.array_equal(whole.spans.length, parts.spans.length)
    for name in ("span_xyz_world", "span_xyz_camera0", "span_visible", "span_quality", "confidence"):
        assert np.array_equal(getattr(whole, name), getattr(parts, name), equal_nan=name.startswith("span_xyz")), name
    assert (whole.span_quality == 1.0).any() and (whole.span_quality == 0.5).any() == (policy == "nearest")
