"""What the finish stage holds (issue 19, memory): derived window surfaces are unprojected where read and never
held for a whole clip, and the scene extent is found without an index of every pixel — with the same results."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.correspondence import FlowResult, TrackConfig, get_track_provider
from egomono4d.geometry import plan_windows, unproject
from egomono4d.model.output import WindowOutput
from egomono4d.reconstruction import RefineConfig, StitchConfig, refine_clip, stitch_windows, stitching
from egomono4d.reconstruction.simulate import simulated_windows


@pytest.fixture(scope="module")
def clip():
    from egomono4d.synthetic import SceneConfig, render_clip

    return render_clip(SceneConfig(num_frames=13, height=48, width=64, num_moving_bodies=1), seed=5)


def _derived(outputs: list[WindowOutput]) -> list[WindowOutput]:
    """The windows as a replica ships them: surfaces derived (not stored), weights float16."""
    return [WindowOutput(o.depths.float(), None, o.intrinsics.float(), o.extrinsics.float(), o.weights.half())
            for o in outputs]


def test_frame_surfaces_are_the_unprojection_and_are_not_kept(clip):
    plan = plan_windows(clip.num_frames, 4, 1)
    (out,) = _derived(simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan[:1])[0])
    one = out.frame_surfaces(2)
    # the unprojection of that frame alone, written out: z · K⁻¹ [u, v, 1] at the pixel centres (normalized K)
    depth, k = out.depths[0, 2].double(), out.intrinsics[0, 2].double()
    h, w = depth.shape
    u = (torch.arange(w, dtype=torch.float64) + 0.5) / w
    v = (torch.arange(h, dtype=torch.float64) + 0.5) / h
    x = (u[None, :] - k[0, 2]) / k[0, 0] * depth
    y = (v[:, None] - k[1, 2]) / k[1, 1] * depth
    assert torch.allclose(one.double(), torch.stack([x, y, depth], -1), atol=1e-5)
    assert out._surfaces is None, "frame_surfaces kept the derived surfaces"
    assert tuple(out.frame_surfaces(slice(1, 3)).shape) == (2, h, w, 3) and out._surfaces is None
    # once the surfaces exist (stored, or derived and read whole), it is their slice
    whole = out.surfaces
    assert out.frame_surfaces(2) is not None and torch.equal(out.frame_surfaces(2), whole[0, 2])


def test_stitching_and_refinement_leave_derived_surfaces_unmade(clip):
    """The refinement (overlap and keyframe edges, frame poses) and the stitching read a few frames at a time:
    afterwards no window holds its derived surfaces (they were 12 bytes per pixel per window frame, for the whole
    finish stage); the result equals stitching the same windows with their surfaces stored."""
    plan = plan_windows(clip.num_frames, 4, 1)
    sim, _ = simulated_windows(clip.depth, clip.intrinsics, clip.extrinsics, plan, scale_jitter=0.05, seed=1)
    derived = _derived(sim)
    stored = [WindowOutput(o.depths, unproject(o.depths, o.intrinsics, normalized=True), o.intrinsics,
                           o.extrinsics, o.weights) for o in derived]
    a, b = stitch_windows(derived, plan), stitch_windows(stored, plan)
    assert all(o._surfaces is None for o in derived)
    for name in ("depths", "world_points", "extrinsics", "confidence", "flying"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name

    ones = np.ones(clip.flow_forward.shape[:3], np.float32)
    flows = FlowResult(clip.flow_forward, clip.flow_backward, clip.flow_forward_valid, clip.flow_backward_valid,
                       ones, ones)
    tracks = get_track_provider(TrackConfig(grid_size=8, seed_every=4)).track(clip.frames, flows=flows)
    kwargs = dict(tracks=tracks, frames=clip.frames, flows=flows, num_frames=clip.num_frames,
                  config=RefineConfig(bundle_adjustment="off"), stitch=StitchConfig())
    refined = refine_clip(derived, plan, **kwargs)
    assert all(o._surfaces is None for o in derived)
    again = refine_clip(stored, plan, **kwargs)
    assert torch.equal(refined.world_points, again.world_points)
    assert torch.equal(refined.extrinsics, again.extrinsics)


def _extent_reference(points: torch.Tensor, mask: torch.Tensor | None) -> float:
    """The definition, by plain torch: finite and masked points in memory order, every ceil(n / max)-th, the
    1 %–99 % per-axis quantile box's diagonal."""
    flat = points.reshape(-1, 3).double()
    keep = torch.isfinite(flat).all(-1)
    if mask is not None:
        keep &= mask.reshape(-1)
    kept = flat[keep]
    if kept.shape[0] == 0:
        return 0.0
    cap = stitching._MAX_QUANTILE_POINTS
    step = -(-kept.shape[0] // cap) if kept.shape[0] > cap else 1
    kept = kept[::step]
    box = torch.quantile(kept, 0.99, dim=0) - torch.quantile(kept, 0.01, dim=0)
    return float(torch.linalg.norm(box))


@pytest.mark.parametrize("case", ["masked", "non-finite", "both", "all", "none kept"])
def test_scene_extent_in_chunks_is_the_definition(monkeypatch, case):
    # small chunks and a small cap: the subsample's stride crosses many chunk boundaries at odd offsets
    monkeypatch.setattr(stitching, "_EXTENT_CHUNK", 997)
    monkeypatch.setattr(stitching, "_MAX_QUANTILE_POINTS", 1000)
    g = torch.Generator().manual_seed(3)
    points = torch.randn(7, 31, 29, 3, generator=g) * torch.tensor([1.0, 2.0, 5.0])
    mask = torch.rand(7, 31, 29, generator=g) > 0.3
    if case in ("non-finite", "both"):
        points[2, 3:9, 4] = float("nan")
        points[5, 0, :7, 1] = float("inf")
    if case == "none kept":
        mask[:] = False
    use = None if case in ("non-finite", "all") else mask
    got = stitching.scene_extent(points, use)
    assert got == pytest.approx(_extent_reference(points, use), rel=1e-12, abs=0.0)
    if case == "none kept":
        assert got == 0.0
    else:
        assert got > 1.0


def test_frame_surfaces_cached_rays_are_the_unprojection_bit_for_bit():
    """The unit-depth rays are cached per camera: a surface is then one product, and it equals unproject's own
    result exactly; another camera (another K, or frames whose K differ) gets its own rays, never a stale one."""
    g = torch.Generator().manual_seed(0)
    depths = torch.rand(1, 3, 12, 16, generator=g) * 4 + 0.5
    k = torch.tensor([[0.9, 0.0, 0.5], [0.0, 1.2, 0.5], [0.0, 0.0, 1.0]])
    other = torch.tensor([[0.7, 0.0, 0.45], [0.0, 0.9, 0.55], [0.0, 0.0, 1.0]])
    same = WindowOutput(depths, None, k.expand(1, 3, 3, 3).clone(), torch.eye(4).expand(1, 3, 4, 4).clone(),
                        torch.ones(1, 2, 12, 16))
    mixed_k = torch.stack([k, other, k])[None]
    mixed = WindowOutput(depths, None, mixed_k, torch.eye(4).expand(1, 3, 4, 4).clone(), torch.ones(1, 2, 12, 16))
    for out, ks in ((same, [k, k, k]), (mixed, [k, other, k])):
        for f in range(3):
            assert torch.equal(out.frame_surfaces(f), unproject(depths[0, f], ks[f], normalized=True))
        assert torch.equal(out.frame_surfaces(slice(0, 3)), unproject(depths[0], torch.stack(ks), normalized=True))
    grid = (slice(None, None, 5), slice(1, None, 3))  # a stride grid: the full map's slice, bit for bit
    for out in (same, mixed):
        assert torch.equal(out.frame_surfaces(1, pixels=grid), out.frame_surfaces(1)[grid[0], grid[1]])
        assert torch.equal(out.frame_surfaces(slice(0, 2), pixels=grid), out.frame_surfaces(slice(0, 2))[:, grid[0], grid[1]])
    assert not torch.equal(same.frame_surfaces(1), mixed.frame_surfaces(1))
    assert same._surfaces is None and mixed._surfaces is None
