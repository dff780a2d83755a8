from __future__ import annotations

import numpy as np
import pytest

from egomono4d.correspondence.flow import FlowConfig, get_flow_provider
from egomono4d.correspondence.flow_result import FlowResult
from egomono4d.correspondence.tracks import TrackConfig, Tracks2D, get_track_provider, query_grid

from .conftest import translated_clip


@pytest.fixture(scope="module")
def scene_flows(planar_scene):
    return get_flow_provider(FlowConfig()).compute(planar_scene.frames)


def _score(tracks: Tracks2D, scene, query_frame: int) -> tuple[float, float]:
    """(fraction of tracks visible at every GT-visible frame, median error where both visible)."""
    gt_positions, gt_visible, _ = scene.tracks(tracks.query_points, query_frame)
    error = np.linalg.norm(tracks.positions - gt_positions, axis=-1)
    survive = (tracks.visible | ~gt_visible).all(axis=0)
    return float(survive.mean()), float(np.median(error[gt_visible & tracks.visible]))


def test_query_grid():
    grid = query_grid(288, 384)
    assert grid.shape == (35 * 35, 2)
    assert np.allclose(grid[0], [384 / 70, 288 / 70]) and np.allclose(grid[-1], [384 - 384 / 70, 288 - 288 / 70])


@pytest.mark.parametrize("query_frame", [0, 6])
def test_flow_chain_tracks_follow_ground_truth(planar_scene, scene_flows, query_frame):
    tracker = get_track_provider(TrackConfig(grid_size=20, query_frame=query_frame))
    tracks = tracker.track(planar_scene.frames, flows=scene_flows)
    assert tracks.positions.shape == (12, 400, 2) and tracks.visible.shape == (12, 400)
    assert (tracks.query_frames == query_frame).all()
    assert np.array_equal(tracks.positions[query_frame], tracks.query_points) and tracks.visible[query_frame].all()
    survive, median_error = _score(tracks, planar_scene, query_frame)
    assert survive >= 0.85  # measured 0.93-0.97
    assert median_error <= 0.4  # measured ~0.2 px


def test_klt_tracks_follow_ground_truth(planar_scene):
    tracks = get_track_provider(TrackConfig(name="klt", grid_size=15)).track(planar_scene.frames)
    survive, median_error = _score(tracks, planar_scene, 0)
    assert survive >= 0.8 and median_error <= 0.3


def test_mixed_query_frames_and_computed_flows(planar_scene):
    queries = np.array([[20.5, 30.5], [100.0, 50.0], [64.0, 48.0]], np.float32)
    tracks = get_track_provider(TrackConfig()).track(planar_scene.frames[:6], queries, np.array([0, 5, 2]))
    assert np.array_equal(tracks.positions[[0, 5, 2], [0, 1, 2]], queries)
    gt = [planar_scene.tracks(queries[i : i + 1], q)[0][:6, 0] for i, q in enumerate([0, 5, 2])]
    err = np.linalg.norm(tracks.positions - np.stack(gt, axis=1), axis=-1)
    assert np.median(err[tracks.visible]) < 0.5


def test_lost_tracks_stay_lost_and_leave_the_image():
    # content moves right by 4 px per frame; a track starting near the right edge leaves the image
    frames = translated_clip((4, 0), frames=6)
    queries = np.array([[10.5, 30.5], [70.5, 30.5]], np.float32)
    tracks = get_track_provider(TrackConfig()).track(frames, queries)
    assert tracks.visible[:, 0].all()
    assert np.allclose(tracks.positions[-1, 0], [30.5, 30.5], atol=0.3)
    assert tracks.visible[:3, 1].all() and not tracks.visible[3:, 1].any()
    # positions freeze once lost
    assert np.array_equal(tracks.positions[3, 1], tracks.positions[5, 1])


def test_forward_backward_failure_loses_a_track_for_good():
    t, h, w = 5, 20, 20
    forward = np.ones((t - 1, h, w, 2), np.float32)
    backward = -np.ones((t - 1, h, w, 2), np.float32)
    backward[1] = 5.0  # pair (1, 2) inconsistent everywhere
    ones = np.ones((t - 1, h, w), bool)
    flows = FlowResult(forward, backward, ones, ones, ones.astype(np.float32), ones.astype(np.float32))
    frames = np.random.default_rng(0).integers(0, 255, (t, h, w, 3), dtype=np.uint8)
    tracker = get_track_provider(TrackConfig(appearance_threshold=None))  # random frames: colour check off
    tracks = tracker.track(frames, np.array([[5.5, 5.5]]), flows=flows)
    assert tracks.visible[:, 0].tolist() == [True, True, False, False, False]
    # a lost track is not re-found even though pairs (2, 3), (3, 4) are consistent again
    assert np.allclose(tracks.positions[1:, 0], [6.5, 6.5])


def test_appearance_check_loses_tracks_that_slide_onto_an_occluder():
    # consistent flow everywhere (FB check passes), but from frame 2 a white block covers the track
    t, h, w = 4, 24, 24
    frames = np.full((t, h, w, 3), 60, np.uint8)
    frames[2:, 4:16, 4:16] = 255
    forward = np.ones((t - 1, h, w, 2), np.float32)
    ones = np.ones((t - 1, h, w), bool)
    flows = FlowResult(forward, -forward, ones, ones, ones.astype(np.float32), ones.astype(np.float32))
    queries = np.array([[6.5, 6.5], [18.5, 20.5]], np.float32)
    checked = get_track_provider(TrackConfig()).track(frames, queries, flows=flows)
    assert checked.visible[:, 0].tolist() == [True, True, False, False]
    assert checked.visible[:, 1].all()  # stays on the uniform background: same colour
    unchecked = get_track_provider(TrackConfig(appearance_threshold=None)).track(frames, queries, flows=flows)
    assert unchecked.visible.all()


def test_appearance_reference_previous_follows_slow_changes():
    t, h, w = 4, 24, 24
    frames = np.stack([np.full((h, w, 3), 60 + 20 * i, np.uint8) for i in range(t)])  # +20 grey levels per frame
    zero = np.zeros((t - 1, h, w, 2), np.float32)
    ones = np.ones((t - 1, h, w), bool)
    flows = FlowResult(zero, zero, ones, ones, ones.astype(np.float32), ones.astype(np.float32))
    queries = np.array([[10.5, 10.5]], np.float32)
    previous = get_track_provider(TrackConfig()).track(frames, queries, flows=flows)
    assert previous.visible.all()
    query = get_track_provider(TrackConfig(appearance_reference="query")).track(frames, queries, flows=flows)
    assert query.visible[:, 0].tolist() == [True, True, False, False]  # 40 > 30 from the query's colour


def test_degenerate_inputs(planar_scene, scene_flows):
    tracker = get_track_provider(TrackConfig(grid_size=4))
    one = tracker.track(planar_scene.frames[:1])
    assert one.positions.shape == (1, 16, 2) and one.visible.all()
    with pytest.raises(ValueError, match="outside"):
        tracker.track(planar_scene.frames, np.array([[500.0, 10.0]]))
    with pytest.raises(ValueError, match="query_frames"):
        tracker.track(planar_scene.frames, np.array([[5.0, 10.0]]), 12)
    with pytest.raises(ValueError, match="does not match"):
        tracker.track(planar_scene.frames[:5], flows=scene_flows)
    with pytest.raises(ValueError, match="uint8"):
        tracker.track(planar_scene.frames.astype(np.float64))
    uniform = tracker.track(np.full((3, 32, 32, 3), 7, np.uint8))
    assert any("uniform" in note for note in uniform.notes)
    empty = tracker.track(planar_scene.frames[:3], np.zeros((0, 2)))
    assert empty.positions.shape == (3, 0, 2)


def test_config_errors_and_cotracker_slot():
    with pytest.raises(ValueError, match="unknown tracker"):
        TrackConfig(name="pips")
    with pytest.raises(ValueError, match="appearance_threshold"):
        TrackConfig(appearance_threshold=0)
    with pytest.raises(ValueError, match="appearance_reference"):
        TrackConfig(appearance_reference="first")
    with pytest.raises(ValueError, match="weights required"):
        get_track_provider(TrackConfig(name="cotracker"))
    with pytest.raises(NotImplementedError, match="not part of this build"):
        get_track_provider(TrackConfig(name="cotracker", weights="cotracker2.pth"))


@pytest.mark.parametrize("name", ["flow_chain", "klt"])
def test_batches_of_clips(name):
    clips = np.stack([translated_clip((2, 0), frames=4, seed=1), translated_clip((0, -2), frames=4, seed=2)])
    queries = np.array([[40.5, 30.5]], np.float32)
    batch = get_track_provider(TrackConfig(name=name)).track_batch(clips, queries)
    assert len(batch) == 2
    assert np.allclose(batch[0].positions[-1, 0], [46.5, 30.5], atol=0.3)
    assert np.allclose(batch[1].positions[-1, 0], [40.5, 24.5], atol=0.3)
