"""refine_clip on a long rendered clip whose head circles a loop (the renderer's `camera_path="loop"`, 200
frames, scene seed 11 — not the benchmark's seed 0): places are revisited, frames never repeat (the head
noise is not periodic; checked below). Provided depth, DIS flow: refinement never makes it worse than the
greedy stitching and meets a bound against the renderer's poses; loop-closure edges found by appearance
on the revisits match the true relative poses (and the chain does not); a refinement that fails its
checks is rejected, recorded, and leaves the unrefined stitching."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.correspondence import DISFlowProvider, FlowConfig
from egomono4d.geometry import plan_windows
from egomono4d.reconstruction import (
    RefineConfig,
    StitchConfig,
    refine_clip,
    rgbd_window_outputs,
    stitch_windows,
)
from egomono4d.reconstruction import pose_graph as pg
from egomono4d.reconstruction import refine as refine_module
from egomono4d.reconstruction.keyframes import keyframe_edges, keyframe_images, loop_candidates
from egomono4d.reconstruction.stitching import _split
from tests.tolerances import F64_ATOL

pytestmark = pytest.mark.slow  # a 200-frame clip refined: in make test, not in make test-fast
FRAMES = 200  # 30 fps, a 4 s loop: 1.7 loops, the second pass revisits the first
SEED = 11
STITCH = StitchConfig(fixed_scale=True)


@pytest.fixture(scope="module")
def loop_clip():
    from egomono4d.synthetic import SceneConfig, render_clip

    clip = render_clip(SceneConfig(num_frames=FRAMES, height=72, width=96, num_moving_bodies=1,
                                   camera_path="loop"), seed=SEED)
    frames, depth, c2w = clip.frames, clip.depth, clip.extrinsics
    flows = DISFlowProvider(FlowConfig()).compute(frames)
    outs = _split(rgbd_window_outputs(frames, depth, clip.intrinsics, flows))
    plan = plan_windows(FRAMES, 4, 1)
    return {"frames": frames, "c2w": c2w, "outs": outs, "plan": plan, "extent": clip.scene_extent}


def _ate(data, extrinsics) -> float:
    from egomono4d.metrics import camera_metrics

    gt = torch.from_numpy(data["c2w"]).double()
    return camera_metrics(gt[:1] @ torch.as_tensor(extrinsics).double(), gt).ate_rmse_mm / 1000.0 / data["extent"]


def _true_window_poses(data) -> np.ndarray:
    c2w = np.linalg.inv(data["c2w"][0]) @ data["c2w"]
    return np.stack([c2w[s] for s, _ in data["plan"]])


def test_the_clip_revisits_places_without_repeating_frames(loop_clip):
    """What makes loop closure non-trivial here: cameras >= 60 frames apart come within 2 cm of each
    other, and no such revisit is pixel-identical (unlike a clip played forward then backward)."""
    p = loop_clip["c2w"][:, :3, 3]
    i, j = np.triu_indices(FRAMES, 60)
    close = np.linalg.norm(p[i] - p[j], axis=-1) < 0.02
    assert close.sum() >= 50
    f = loop_clip["frames"].astype(np.float32)
    diff = np.abs(f[i[close]] - f[j[close]]).mean(axis=(1, 2, 3))
    assert diff.min() > 5.0, diff.min()  # grey levels: every revisit looks different


def test_long_clip_refinement_is_never_worse_and_meets_the_bound(loop_clip):
    greedy = stitch_windows(loop_clip["outs"], loop_clip["plan"], config=STITCH)
    refined = refine_clip(loop_clip["outs"], loop_clip["plan"], frames=loop_clip["frames"], stitch=STITCH)
    report = refined.refinement
    before, after = _ate(loop_clip, greedy.extrinsics), _ate(loop_clip, refined.extrinsics)
    assert not report.rejected and report.num_loop_edges > 0 and report.num_keyframe_edges > 0
    assert after < before, (before, after)
    assert after < 1e-3, (before, after)  # the 400-frame bound (ATE / extent), here on 200 frames
    assert report.residual_after < report.residual_before
    assert all(abs(w.scale - 1.0) < F64_ATOL for w in refined.windows)  # metric windows: scale 1 by construction


def test_a_correction_as_large_as_the_chains_measured_drift_is_kept(loop_clip):
    """The deviation bound follows the drift the chain's own keyframe/loop edges measure: a refinement that moves
    the cameras further than `max_deviation` is kept when that drift admits it (and it is right: closer to the
    renderer's cameras than the chain), and rejected when the drift term is off. Before, the fixed 5 % bound
    alone threw away correct refinements of long clips (1,600 frames, docs/conventions.md: ATE 5.5e-2 kept
    instead of 1.9e-4)."""
    outs, plan, frames = loop_clip["outs"], loop_clip["plan"], loop_clip["frames"]
    free = refine_clip(outs, plan, frames=frames, stitch=STITCH).refinement
    assert free.chain_drift > 0 and free.deviation > 0
    tight = free.deviation / 2  # a fixed bound this refinement exceeds
    kept = refine_clip(outs, plan, frames=frames, stitch=STITCH, config=RefineConfig(
        max_deviation=tight, deviation_per_drift=free.deviation / free.chain_drift * 1.01))
    assert not kept.refinement.rejected
    greedy = stitch_windows(outs, plan, config=STITCH)
    assert _ate(loop_clip, kept.extrinsics) < _ate(loop_clip, greedy.extrinsics)
    fixed = refine_clip(outs, plan, frames=frames, stitch=STITCH,
                        config=RefineConfig(max_deviation=tight, deviation_per_drift=0.0))
    assert fixed.refinement.rejected and "deviation_per_drift" in fixed.refinement.reject_reason
    torch.testing.assert_close(fixed.extrinsics, greedy.extrinsics, rtol=0, atol=0)


def test_loop_edges_on_a_revisit_match_the_true_relative_poses(loop_clip):
    outs, plan = loop_clip["outs"], loop_clip["plan"]
    work = [o.to(dtype=torch.float64) for o in outs]
    flying = refine_module._flying(work, STITCH)
    height, width = work[0].depths.shape[-2:]
    images = keyframe_images(loop_clip["frames"], [s for s, _ in plan], height, width)
    candidates = loop_candidates(images, 8, 2, 0.8)
    truth = _true_window_poses(loop_clip)
    # appearance finds the revisits: windows far apart in time whose true cameras are close
    assert len(candidates) >= 5 and all(j - i > 8 for i, j, _ in candidates)
    assert np.median([np.linalg.norm(truth[i, :3, 3] - truth[j, :3, 3]) for i, j, _ in candidates]) < 0.01 * loop_clip["extent"]
    overlap = [e for e in pg.overlap_edges(work, plan, flying, fixed_scale=True) if e is not None]
    chain = pg.chain_initial(len(plan), overlap)
    edges, stats = keyframe_edges(work, plan, flying, images, chain, pairs=[(i, j) for i, j, _ in candidates],
                                  fixed_scale=True)
    assert stats.loop_tried == len(candidates) and stats.loop_kept == len(edges) >= 0.8 * len(candidates)
    loop_err, chain_err = [], []
    for e in edges:
        true = np.linalg.inv(truth[e.i]) @ truth[e.j]
        loop_err.append(np.linalg.norm((np.linalg.inv(e.measurement) @ true)[:3, 3]))
        chain_err.append(np.linalg.norm((np.linalg.inv(np.linalg.solve(chain[e.i], chain[e.j])) @ true)[:3, 3]))
    figures = (max(loop_err), np.median(loop_err), np.median(chain_err), loop_clip["extent"], len(edges))
    # a real revisit (another frame, another head pose) is measured, not copied: at 72×96 the worst loop
    # edge is off by ~3e-3 of the extent (14.5 mm of 4.9 m when written), the chain by far more
    assert e.kind == "loop" and max(loop_err) < 4e-3 * loop_clip["extent"], figures
    assert np.median(loop_err) < 0.25 * np.median(chain_err), figures
    # geometric verification: a keyframe replaced by noise gives no edge
    i, j, _ = candidates[0]
    noisy = list(images)
    noisy[j] = np.random.default_rng(0).integers(0, 256, images[j].shape, dtype=np.uint8)
    none, stats = keyframe_edges(work, plan, flying, noisy, chain, pairs=[(i, j)], fixed_scale=True)
    assert none == [] and stats.loop_tried == 1 and stats.loop_kept == 0


def test_rejected_refinement_is_recorded_and_not_applied(loop_clip, monkeypatch):
    outs, plan = loop_clip["outs"][:4], plan_windows(13, 4, 1)
    frames = loop_clip["frames"][:13]
    greedy = stitch_windows(outs, plan, config=STITCH)
    tight = refine_clip(outs, plan, frames=frames, config=RefineConfig(max_deviation=1e-12, deviation_per_drift=0.0),
                        stitch=STITCH)
    report = tight.refinement
    assert report.rejected and "max_deviation" in report.reject_reason and report.deviation > 1e-12
    torch.testing.assert_close(tight.extrinsics, greedy.extrinsics, rtol=0, atol=0)
    # a solver result that fits the edges worse than the greedy chain is rejected too
    original = refine_module.solve_pose_graph

    def worse(*args, **kwargs):
        result = original(*args, **kwargs)
        result.sims[1:, :3, 3] += 0.05 * loop_clip["extent"]
        return result

    monkeypatch.setattr(refine_module, "solve_pose_graph", worse)
    bad = refine_clip(outs, plan, frames=frames, stitch=STITCH)
    assert bad.refinement.rejected and "fits its edges worse" in bad.refinement.reject_reason
    torch.testing.assert_close(bad.extrinsics, greedy.extrinsics, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"refine: frames must have shape \(T=13"):
        refine_clip(outs, plan, frames=frames[:5], stitch=STITCH)
    with pytest.raises(ValueError, match="keyframe_gaps"):
        RefineConfig(keyframe_gaps=(0, 2))
