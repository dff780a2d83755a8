"""refine_clip on rendered clips: scale-free flying masks, scale 1 with metric windows, drift removed in
simulated model mode, one camera per clip, later-seeded tracks lifted onto ground-truth 3D, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.correspondence import FlowResult, TrackConfig, get_track_provider, lift_tracks_to_3d
from egomono4d.geometry import flying_pixel_mask, plan_windows, transform_points, unproject
from egomono4d.model.output import WindowOutput
from egomono4d.reconstruction import RefineConfig, StitchConfig, refine_clip, stitch_windows
from egomono4d.reconstruction.pose_graph import PoseGraphEdge
from egomono4d.reconstruction.simulate import simulated_windows
from tests.tolerances import F64_ATOL

pytest.importorskip("gtsam")


@pytest.fixture(scope="module")
def clip():
    from egomono4d.synthetic import SceneConfig, render_clip

    return render_clip(SceneConfig(num_frames=31, height=96, width=128, num_moving_bodies=1), seed=2)


def _flows(clip) -> FlowResult:
    ones = np.ones(clip.flow_forward.shape[:3], np.float32)
    return FlowResult(clip.flow_forward, clip.flow_backward, clip.flow_forward_valid, clip.flow_backward_valid, ones, ones)


@pytest.fixture(scope="module")
def tracks(clip):
    return get_track_provider(TrackConfig(grid_size=16, seed_every=5)).track(clip.frames, flows=_flows(clip))


def _ate(clip, extrinsics) -> float:
    """RMSE of camera positions after a Sim(3) fit, over the scene extent (egomono4d.metrics)."""
    from egomono4d.metrics import camera_metrics

    gt = torch.from_numpy(clip.extrinsics).double()
    return camera_metrics(gt[:1] @ torch.as_tensor(extrinsics).double(), gt).ate_rmse_mm / 1000.0 / clip.scene_extent


def test_flying_mask_is_the_same_for_a_window_scaled_by_10(clip):
    depth = torch.from_numpy(clip.depth[:4]).double()
    assert flying_pixel_mask(depth, 0.03, relative=True).any()
    assert torch.equal(flying_pixel_mask(depth, 0.03, relative=True), flying_pixel_mask(depth * 10, 0.03, relative=True))
    # the reference's absolute rule is not scale-free (the reason for the deviation)
    assert not torch.equal(flying_pixel_mask(depth, 0.03), flying_pixel_mask(depth * 10, 0.03))
    # through stitching: windows in any scale give the same clip mask
    plan = plan_windows(10, 4, 1)
    one, _ = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.0)
    ten = [WindowOutput(o.depths * 10, o.surfaces * 10, o.intrinsics, o.extrinsics.clone(), o.weights) for o in one]
    for o in ten:
        o.extrinsics[..., :3, 3] *= 10
    a, b = stitch_windows(one, plan), stitch_windows(ten, plan)
    assert a.flying.any() and torch.equal(a.flying, b.flying)


def test_metric_windows_keep_scale_one_and_the_graph_matches_the_truth(clip, tracks):
    plan = plan_windows(clip.num_frames, 4, 1)
    outs, _ = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.0,
                                rotation_noise_deg=0.2, translation_noise=0.002, seed=1)
    stitch = StitchConfig(fixed_scale=True)
    recon = refine_clip(outs, plan, tracks=tracks, frames=clip.frames, config=RefineConfig(solver="gtsam", track_edges=True),
                        stitch=stitch)
    report = recon.refinement
    assert report.solver == "gtsam" and report.fixed_scale and report.num_track_edges > 0
    assert report.num_keyframe_edges == report.keyframe_pairs_tried > 0 and not report.rejected
    assert report.num_edges == (report.num_overlap_edges + report.num_track_edges + report.num_keyframe_edges
                                + report.num_loop_edges)
    assert all(abs(w.scale - 1.0) < F64_ATOL for w in recon.windows)  # SE(3) graph: scale 1 by construction
    np.testing.assert_allclose(recon.depths.numpy(), clip.depth, rtol=1e-6)  # metric depth never rescaled
    greedy = stitch_windows(outs, plan, config=stitch)
    assert _ate(clip, recon.extrinsics) < _ate(clip, greedy.extrinsics)
    assert report.residual_after < report.residual_before


def test_simulated_model_windows_drift_is_removed(clip, tracks):
    """Per-window scales ±20 % and pose noise: the greedy chain drifts. With exact tracks (the renderer's flow)
    the track path (track edges tied at the windows' noise-free first frames + track-anchored frame poses)
    removes nearly all of it; the default path (keyframe edges and frame poses from DIS flow on the images,
    no tracks) removes most of it: 84 % measured at this 96×128 size (the 90 % goal of the issue is met at
    144×192 in `egomono4d bench consistency`: 93.5 %)."""
    plan = plan_windows(clip.num_frames, 4, 1)
    outs, scales = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.2,
                                     rotation_noise_deg=0.5, translation_noise=0.004, seed=3)
    assert np.ptp(scales) > 0.1
    greedy = stitch_windows(outs, plan)
    track_path = RefineConfig(track_edges=True, track_poses=True, keyframe_edges=False, frame_poses=False)
    refined = refine_clip(outs, plan, tracks=tracks, config=track_path)
    before, after = _ate(clip, greedy.extrinsics), _ate(clip, refined.extrinsics)
    assert after < 0.1 * before, (before, after)  # the goal: >= 90 % of the injected drift removed
    # scale drift end-to-start: the last window's scale relative to the first one's, against the truth
    assert abs(np.log(refined.windows[-1].scale * scales[-1] / scales[0])) < 1e-3
    # scale-free flying masks: the refined clip's mask is the one of the unscaled truth
    assert torch.equal(refined.flying, stitch_windows(simulated_windows(
        clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.0)[0], plan).flying)
    default = refine_clip(outs, plan, frames=clip.frames)
    report = default.refinement
    assert report.num_keyframe_edges > 0 and report.frame_posed_frames > 0 and not report.rejected
    assert _ate(clip, default.extrinsics) < 0.2 * before
    assert abs(np.log(default.windows[-1].scale * scales[-1] / scales[0])) < 1e-2


def test_one_camera_per_clip_replaces_disagreeing_focal_lengths(clip):
    plan = plan_windows(13, 4, 1)
    outs, _ = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.0)
    true_fx = float(outs[0].intrinsics[0, 0, 0, 0])
    factors = [1.0, 1.1, 0.95, 1.02]
    for o, f in zip(outs, factors):
        o.intrinsics[..., 0, 0] *= f
        o.intrinsics[..., 1, 1] *= f
        o.surfaces[:] = unproject(o.depths, o.intrinsics, normalized=True)
    recon = refine_clip(outs, plan, config=RefineConfig(track_edges=False))
    fx = recon.intrinsics_normalized[:, 0, 0]
    # torch's median of the 16 frames (4 per factor 0.95, 1, 1.02, 1.1) is the lower middle value: 1.0
    assert torch.allclose(fx, fx[0]) and abs(float(fx[0]) / true_fx - 1.0) < 1e-6
    assert recon.refinement.one_camera and abs(recon.refinement.intrinsics_spread - 0.1) < 1e-6


def test_tracks_seeded_later_are_lifted_onto_ground_truth_3d(clip, tracks):
    seeded = tracks.query_frames > 0
    assert seeded.any() and set(np.unique(tracks.query_frames[seeded])) <= set(range(5, 31, 5))
    gt_world = transform_points(
        torch.from_numpy(clip.extrinsics).double(),
        unproject(torch.from_numpy(clip.depth).double(), torch.from_numpy(clip.intrinsics).double(), normalized=False),
    ).numpy()
    lifted = lift_tracks_to_3d(tracks, gt_world, clip.extrinsics, depth=clip.depth)
    assert np.array_equal(lifted.start_frame[seeded], tracks.query_frames[seeded])
    assert not lifted.visible[: tracks.query_frames[seeded].min(), seeded].any()  # nothing before the seed
    # ground truth of a seeded track: the static surface point under its query pixel stays put in the world
    n = np.flatnonzero(seeded)
    q = tracks.query_frames[n]
    px = np.clip(tracks.query_points[n].astype(int), 0, [clip.width - 1, clip.height - 1])
    static = ~clip.dynamic_mask[q, px[:, 1], px[:, 0]]
    start = gt_world[q, px[:, 1], px[:, 0]]
    err = np.linalg.norm(lifted.xyz_world[:, n] - start[None], axis=-1)
    use = lifted.visible[:, n] & static[None]
    assert use.sum() > 100 and np.median(err[use]) < 0.01 * clip.scene_extent, np.median(err[use])
    # coverage of the last frame: seeding keeps cells covered that one query frame leaves empty
    single = get_track_provider(TrackConfig(grid_size=16)).track(clip.frames, flows=_flows(clip))
    assert tracks.visible[-1].sum() > single.visible[-1].sum()


def test_bad_inputs(clip, tracks):
    plan = plan_windows(10, 4, 1)
    outs, _ = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan)
    with pytest.raises(ValueError, match=r"tracks: positions .* do not match a clip of 10 frames"):
        refine_clip(outs, plan, tracks=tracks)
    with pytest.raises(ValueError, match="sims must be 3 finite 4x4"):
        stitch_windows(outs, plan, sims=np.full((3, 4, 4), np.nan))
    with pytest.raises(ValueError, match="max_edge_gap"):
        RefineConfig(max_edge_gap=0)
    with pytest.raises(ValueError, match="seed_every"):
        TrackConfig(seed_every=0)
    off = refine_clip(outs, plan, config=RefineConfig(enabled=False))
    assert off.refinement is None


def test_an_overlap_whose_weights_are_all_flying_still_ties_the_windows(clip):
    """A window whose confidence / flying weights leave fewer than 3 shared pixels (a random-init network's depth
    flagged flying almost everywhere) is still placed, as stitch_windows places it: by the uniform fit on the
    finite shared pixels. Before, the edge was dropped and the window stayed at the identity, accepted."""
    from egomono4d.reconstruction.pose_graph import overlap_edges

    plan = plan_windows(7, 4, 1)  # (0, 4), (3, 7): one shared frame
    outs, scales = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.2, seed=4)
    flying = [torch.ones_like(o.depths[0], dtype=torch.bool) for o in outs]
    (edge,) = overlap_edges(outs, plan, flying)
    assert edge is not None and edge.kind == "overlap"
    # the truth, hand-composed: window k holds x_k = s_k · E_{start_k}⁻¹ X (simulate.py: depths and translations
    # times s_k), so x_0 = M x_1 with M = [(s_0 / s_1) R_rel, s_0 t_rel], rel = E_0⁻¹ E_3
    e = clip.extrinsics.astype(np.float64)
    rel = np.linalg.inv(e[0]) @ e[3]
    truth = np.eye(4)
    truth[:3, :3] = rel[:3, :3] * scales[0] / scales[1]
    truth[:3, 3] = rel[:3, 3] * scales[0]
    np.testing.assert_allclose(edge.measurement, truth, atol=1e-6)


def test_a_window_no_edge_ties_is_rejected_not_left_at_the_identity(clip):
    """No finite shared pixel and no keyframe images: the graph has nothing that places window 1; the refinement
    is rejected with the reason (the plain stitching's output), never accepted with window 1 at the identity."""
    from egomono4d.reconstruction.refine import untied_windows

    assert untied_windows(3, []) == [1, 2]
    assert untied_windows(3, [PoseGraphEdge(0, 2, np.eye(4), np.ones(7), "loop", 3, np.zeros((0, 3)),
                                            np.zeros((0, 3)))]) == [1]
    plan = plan_windows(7, 4, 1)
    outs, _ = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.2, seed=4)
    outs[1].depths[0, 0] = float("nan")  # window 1's shared frame has no finite point (nor its surfaces)
    outs[1].surfaces[0, 0] = float("nan")
    recon = refine_clip(outs, plan)
    report = recon.refinement
    assert report.num_overlap_edges == 0 and report.rejected
    assert "windows [1] are tied to no other window" in report.reject_reason
    plain = stitch_windows(outs, plan)
    np.testing.assert_allclose(recon.extrinsics.numpy(), plain.extrinsics.numpy(), atol=F64_ATOL)
