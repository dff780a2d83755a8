"""Refinement at the resolution it needs: the pyramid level chosen for the dense matching, block-averaged
surfaces at that level, sparse full-resolution refinement of the matches (pose error not worse than dense
matching, against the renderer's poses), frame poses from the clip's own flows next to a keyframe, and
frame poses only for windows whose chained poses disagree with the graph."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.correspondence import DISFlowProvider, FlowConfig
from egomono4d.geometry import plan_windows, unproject
from egomono4d.reconstruction import (
    RefineConfig,
    StitchConfig,
    refine_clip,
    rgbd_window_outputs,
)
from egomono4d.reconstruction.keyframes import level_maps, match_level

pytest.importorskip("gtsam")
STITCH = StitchConfig(fixed_scale=True)


def test_match_level_is_the_coarsest_level_above_the_minimum_height():
    assert match_level(288, 384, "auto", 64) == 2  # 72 rows
    assert match_level(144, 192, "auto", 64) == 1  # 72 rows; level 2 would be 36
    assert match_level(96, 128, "auto", 64) == 0  # 48 rows is below 64
    assert match_level(96, 128, "auto", 32) == 1  # the default minimum (32 rows): 48 rows, level 2 would be 24
    assert match_level(288, 384, "auto", 32) == 3  # 36 rows
    assert match_level(100, 128, 2, 16) == 2  # an explicit level
    assert match_level(98, 128, 2, 16) == 1  # 98 is not a multiple of 4: the level is reduced


def test_level_maps_average_a_plane_exactly_and_flag_edge_blocks():
    h, w = 8, 12
    k = torch.tensor([[0.9, 0.0, 0.5], [0.0, 1.2, 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64)  # normalized
    depth = torch.full((h, w), 2.0, dtype=torch.float64)
    surface = unproject(depth, k, normalized=True)
    coarse, fly = level_maps(surface, torch.zeros(h, w, dtype=torch.bool), 1)
    # a fronto-parallel plane's points are linear in the pixel: the block mean is the point at the block
    # centre, i.e. the coarse pixel centre unprojected with the same normalized K
    expected = unproject(torch.full((h // 2, w // 2), 2.0, dtype=torch.float64), k, normalized=True)
    torch.testing.assert_close(coarse, expected)
    assert not fly.any()
    depth[:, 5:] = 4.0  # a depth step inside the blocks of columns 4-5
    flying = torch.zeros(h, w, dtype=torch.bool)
    flying[0, 0] = True
    _, fly = level_maps(unproject(depth, k, normalized=True), flying, 1)
    assert fly[:, 2].all() and fly[0, 0] and not fly[1:, 0].any() and not fly[:, 3:].any() and not fly[:, 1].any()


@pytest.fixture(scope="module")
def rgbd():
    from egomono4d.synthetic import SceneConfig, render_clip

    clip = render_clip(SceneConfig(num_frames=16, height=96, width=128), seed=3)
    flows = DISFlowProvider(FlowConfig()).compute(clip.frames)
    return clip, flows, rgbd_window_outputs(clip.frames, clip.depth, clip.intrinsics, flows), plan_windows(16, 4, 1)


def _ate(clip, extrinsics) -> float:
    from egomono4d.metrics import camera_metrics

    gt = torch.from_numpy(clip.extrinsics).double()
    return camera_metrics(gt[:1] @ torch.as_tensor(extrinsics).double(), gt).ate_rmse_mm / 1000.0 / clip.scene_extent


def test_coarse_dense_flow_with_sparse_refinement_is_not_worse_than_dense(rgbd):
    clip, _, outs, plan = rgbd
    runs = {}
    for level in (0, 1):
        cfg = RefineConfig(match_level=level, frame_pose_min_px=0.0)
        recon = refine_clip(outs, plan, frames=clip.frames, config=cfg, stitch=STITCH)
        assert not recon.refinement.rejected and recon.refinement.num_keyframe_edges > 0
        runs[level] = _ate(clip, recon.extrinsics)
    assert runs[1] <= 1.5 * runs[0] + 1e-5, runs  # against the renderer's poses
    assert runs[1] < 2e-4, runs


def test_frame_poses_from_the_clips_own_flows(rgbd):
    clip, flows, outs, plan = rgbd
    cfg = RefineConfig(frame_pose_min_px=0.0)
    own = refine_clip(outs, plan, frames=clip.frames, config=cfg, stitch=STITCH, flows=flows)
    new = refine_clip(outs, plan, frames=clip.frames, config=cfg.model_copy(update={"reuse_flows": False}),
                      stitch=STITCH, flows=flows)
    assert own.refinement.frame_posed_frames > 0 and not own.refinement.rejected
    assert not torch.equal(own.extrinsics, new.extrinsics)  # the reused pairs are really used
    assert _ate(clip, own.extrinsics) <= 1.5 * _ate(clip, new.extrinsics) + 1e-5


def test_frame_poses_only_where_the_windows_disagree_with_the_graph(rgbd):
    clip, flows, outs, plan = rgbd
    every = refine_clip(outs, plan, frames=clip.frames, config=RefineConfig(frame_pose_min_px=0.0), stitch=STITCH,
                        flows=flows)
    none = refine_clip(outs, plan, frames=clip.frames, config=RefineConfig(frame_pose_min_px=1e9), stitch=STITCH,
                       flows=flows)
    between = sum(plan[k + 1][0] - plan[k][0] - 1 for k in range(len(plan) - 1)) + plan[-1][1] - plan[-1][0] - 1
    assert every.refinement.frame_posed_frames > plan[-1][1] - plan[-1][0] - 1
    assert every.refinement.frame_posed_frames <= between
    # no window disagrees by 1e9 px: only the last window (no next keyframe to compare with) is measured
    assert 0 < none.refinement.frame_posed_frames <= plan[-1][1] - plan[-1][0] - 1
    # the windows not measured keep the poses interpolated towards the graph at each keyframe
    starts = [s for s, _ in plan]
    torch.testing.assert_close(none.extrinsics[starts], every.extrinsics[starts])


def test_flows_of_the_wrong_shape_are_refused(rgbd):
    clip, flows, outs, plan = rgbd
    from egomono4d.correspondence import FlowResult

    short = FlowResult(*(np.asarray(a)[:-1] for a in (flows.forward, flows.backward, flows.forward_valid,
                                                       flows.backward_valid, flows.forward_photometric,
                                                       flows.backward_photometric)))
    with pytest.raises(ValueError, match="flows must be"):
        refine_clip(outs, plan, frames=clip.frames, stitch=STITCH, flows=short)


def test_keyframe_views_made_once_are_shared_by_the_steps_without_changing_an_edge(rgbd):
    """The keyframe/loop/frame-pose steps share one cache of keyframe views (maps at the level, stride points,
    sampling maps): a second call finds every view made, and the edges are those of calls without the cache."""
    from egomono4d.reconstruction.keyframes import keyframe_edges, keyframe_images
    from egomono4d.reconstruction.stitching import _split, window_flying

    clip, _, outs, plan = rgbd
    outs = _split(outs)
    flying = window_flying(outs, STITCH)
    images = keyframe_images(clip.frames, [s for s, _ in plan], 96, 128)
    chain = np.stack([np.linalg.inv(clip.extrinsics[0]) @ clip.extrinsics[s] for s, _ in plan]).astype(np.float64)
    views: dict = {}
    first, _ = keyframe_edges(outs, plan, flying, images, chain, level=1, fixed_scale=True, views=views)
    made = dict(views)
    assert set(made) == {(k, 1) for k in range(len(plan))}
    again, _ = keyframe_edges(outs, plan, flying, images, chain, level=1, fixed_scale=True, views=views)
    assert all(views[k] is made[k] for k in made) and len(views) == len(made)  # nothing made twice
    alone, _ = keyframe_edges(outs, plan, flying, images, chain, level=1, fixed_scale=True)
    assert len(first) == len(again) == len(alone) > 0
    for a, b, c in zip(first, again, alone):
        assert (a.i, a.j) == (b.i, b.j) == (c.i, c.j)
        assert np.array_equal(a.measurement, c.measurement) and np.array_equal(b.measurement, c.measurement)


def test_each_frame_between_keyframes_is_matched_once_to_its_nearer_keyframe(rgbd, monkeypatch):
    from egomono4d.reconstruction import keyframes

    clip, flows, outs, plan = rgbd
    seen: list[tuple[int, int]] = []
    measure = keyframes._measure_all

    def recording(pending, *args):
        seen.extend((p[6].key, p[0]) for p in pending if p[2] == "frame")  # (frame, keyframe's window)
        return measure(pending, *args)

    monkeypatch.setattr(keyframes, "_measure_all", recording)
    recon = refine_clip(outs, plan, frames=clip.frames, config=RefineConfig(frame_pose_min_px=0.0), stitch=STITCH,
                        flows=flows)
    starts = [s for s, _ in plan]
    between = [f for f in range(16) if f not in starts]
    assert sorted(f for f, _ in seen) == between  # once each
    for f, m in seen:  # by hand: 16 frames, windows of 4 overlapping by 1 start at 0, 3, ..., 12
        k = max(i for i, s in enumerate(starts) if s < f)
        nearer = k + 1 if k + 1 < len(starts) and starts[k + 1] - f < f - starts[k] else k
        assert m == nearer, (f, m)
    assert recon.refinement.frame_posed_frames > 0


def test_span_tracks_are_checked_without_their_dense_views_when_no_step_reads_them(rgbd):
    """Refinement without track edges / track poses checks a `Tracks2D` on its spans: the (T, N) views (O(T·N),
    T² with seeded tracks) are never made; a step that reads them still gets them; a wrong length is refused."""
    from egomono4d.correspondence import TrackConfig, get_track_provider

    clip, flows, outs, plan = rgbd
    tracks = get_track_provider(TrackConfig(grid_size=8)).track(clip.frames, flows=flows)

    class NoDenseViews:
        spans = tracks.spans

        @property
        def positions(self):
            raise AssertionError("dense positions made")

        visible = positions

    recon = refine_clip(outs, plan, tracks=NoDenseViews(), frames=clip.frames, stitch=STITCH, flows=flows)
    assert recon.refinement.num_tracks == tracks.spans.num_tracks > 0
    with pytest.raises(AssertionError, match="dense positions made"):
        refine_clip(outs, plan, tracks=NoDenseViews(), frames=clip.frames, stitch=STITCH,
                    config=RefineConfig(track_edges=True))
    short = get_track_provider(TrackConfig(grid_size=8)).track(clip.frames[:-1], flows=None)
    with pytest.raises(ValueError, match="do not match a clip of 16 frames"):
        refine_clip(outs, plan, tracks=short, frames=clip.frames, stitch=STITCH)
