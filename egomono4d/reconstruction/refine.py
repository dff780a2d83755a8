"""Clip refinement after the windows are predicted: one camera, a global pose graph, optional bundle adjustment.

`refine_clip(window_outputs, windows, tracks=..., config=RefineConfig(), stitch=StitchConfig())`:
  1. one camera per clip (`clip_camera`): with predicted intrinsics the windows' K are replaced by
     their robust median and the surfaces re-unprojected (supplied K: nothing changes); the per-window
     spread is recorded;
  2. the pose graph over windows (`pose_graph`): overlap edges from all shared frames of neighbouring
     windows, track edges from static tracks between windows up to `max_edge_gap` apart, Huber
     losses, solved by GTSAM (or scipy); SE(3) with scale 1 when the windows are metric
     (`stitch.fixed_scale`, provided depth);
  3. the windows are placed by the solved transforms (`stitch_windows(..., sims=...)`), then every
     frame's pose is re-solved as in plain stitching;
  4. bundle adjustment over long static tracks (`bundle_adjustment`), when `bundle_adjustment` is
     "on", or "auto" and the clip has at least `ba_min_frames` frames.
The `RefineReport` (solver, edges, residuals before/after, ...) is attached to the result.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from egomono4d.geometry import flying_pixel_mask
from egomono4d.model.output import WindowOutput

from .clip_camera import clip_intrinsics, with_intrinsics
from .pose_graph import edge_residuals, overlap_edges, resolve_solver, solve_pose_graph, track_edges
from .stitching import StitchConfig, _split, stitch_windows, validate_windows
from .types import ClipReconstruction, RefineReport

__all__ = ["RefineConfig", "refine_clip"]


class RefineConfig(BaseModel):
    """Clip refinement after stitching (`egomono4d.reconstruction.refine_clip`). `enabled: false` keeps the
    greedy stitching. `solver`: pose-graph solver, `auto` = GTSAM when installed, else scipy (the one that ran is
    recorded in `clips.refine_json`). `one_camera`: one camera per clip (median of the windows' predicted
    intrinsics). `track_edges`: pose-graph edges from static 2D tracks between windows up to `max_edge_gap`
    windows apart that share at least `min_track_points` tracks; where they tie two neighbours, that pair's
    overlap edge (which carries the earlier window's predicted poses) gets its rotation and translation
    sigmas times `overlap_sigma_factor`. `track_poses`: after the graph, re-solve each frame's pose from the static
    tracks anchored at the windows' first frames (`track_poses.py`). `huber`: Huber threshold on each edge's
    whitened error (sigmas); `max_iterations`: solver iterations. `bundle_adjustment`: `on`, `off`, or `auto`
    (clips of at least `ba_min_frames` frames) over at most `ba_max_tracks` static tracks seen in at least
    `ba_min_track_frames` frames (off by default: it did not improve the synthetic benchmark).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Literal["pose_graph"] = "pose_graph"
    enabled: bool = True
    solver: Literal["auto", "gtsam", "scipy"] = "auto"
    one_camera: bool = True
    track_edges: bool = True
    max_edge_gap: int = Field(default=8, ge=1, le=1024)
    min_track_points: int = Field(default=16, ge=3)
    huber: float = Field(default=3.0, gt=0.0)
    overlap_sigma_factor: float = Field(default=10.0, ge=1.0)
    track_poses: bool = True
    max_iterations: int = Field(default=50, ge=1, le=10_000)
    bundle_adjustment: Literal["auto", "on", "off"] = "off"
    ba_min_frames: int = Field(default=100, ge=2)
    ba_max_tracks: int = Field(default=300, ge=1)
    ba_min_track_frames: int = Field(default=8, ge=2)


def _flying(outputs: Sequence[WindowOutput], stitch: StitchConfig) -> list[torch.Tensor]:
    return [flying_pixel_mask(o.depths[0], stitch.fly_threshold, relative=stitch.fly_relative) for o in outputs]


def refine_clip(
    window_outputs: WindowOutput | Sequence[WindowOutput],
    windows: Sequence[tuple[int, int]],
    *,
    tracks: Any = None,
    config: RefineConfig | None = None,
    stitch: StitchConfig | None = None,
    num_frames: int | None = None,
) -> ClipReconstruction:
    """Stitch and refine one clip's windows (module docstring); the result carries a `RefineReport`.

    window_outputs / windows: as `stitch_windows`; tracks: a `Tracks2D` (positions (T, N, 2) pixels at the
    windows' resolution, visible (T, N)) or None; stitch: the stitching settings (flying rule, fixed_scale).
    """
    config = config or RefineConfig()
    stitch = stitch or StitchConfig()
    t0 = time.perf_counter()
    windows = [(int(s), int(e)) for s, e in windows]
    total = validate_windows(windows, num_frames)
    outputs = _split(window_outputs)
    if len(outputs) != len(windows):
        raise ValueError(f"got {len(outputs)} window outputs for {len(windows)} windows")
    report = RefineReport(fixed_scale=stitch.fixed_scale)
    if tracks is not None:
        positions, visible = np.asarray(tracks.positions), np.asarray(tracks.visible, bool)
        if visible.ndim != 2 or visible.shape[0] != total or positions.shape != (*visible.shape, 2):
            raise ValueError(
                f"tracks: positions {positions.shape} / visible {visible.shape} do not match a clip of {total} frames"
            )
        report.num_tracks = int(visible.shape[1])
    if not config.enabled:
        return stitch_windows(outputs, windows, config=stitch, num_frames=total)
    solver = resolve_solver(config.solver)

    _, report.intrinsics_spread = clip_intrinsics(outputs)
    if config.one_camera and outputs[0].intrinsics_source == "predicted" and len(outputs) > 1:
        k_clip, _ = clip_intrinsics(outputs)
        outputs = with_intrinsics(outputs, k_clip)
        report.one_camera = True

    work = [o.to(dtype=torch.float64) for o in outputs]
    flying = _flying(work, stitch)
    edges = [e for e in overlap_edges(work, windows, flying, fixed_scale=stitch.fixed_scale) if e is not None]
    report.num_overlap_edges = len(edges)
    if tracks is not None and config.track_edges and len(windows) > 1:
        more = track_edges(
            work, windows, flying, positions, visible, max_gap=config.max_edge_gap,
            min_points=config.min_track_points, fixed_scale=stitch.fixed_scale,
        )
        report.num_track_edges = len(more)
        # an overlap edge carries the earlier window's predicted pose of its last frames; where static
        # tracks tie the two windows' first frames directly, its rotation and translation become the weaker
        # measurement (its scale, fitted on all shared pixels, is unaffected by a rigid pose error: kept)
        tied = {(e.i, e.j) for e in more}
        for e in edges:
            if (e.i, e.j) in tied:
                e.sigma = np.concatenate([e.sigma[:6] * config.overlap_sigma_factor, e.sigma[6:]])
        edges += more
    report.num_edges = len(edges)
    result = solve_pose_graph(
        len(windows), edges, fixed_scale=stitch.fixed_scale, solver=solver, huber=config.huber,
        max_iterations=config.max_iterations,
    )
    from .pose_graph import chain_initial

    initial = chain_initial(len(windows), [e for e in edges if e.kind == "overlap"])
    before = edge_residuals(initial, edges)
    after = edge_residuals(result.sims, edges)
    report.solver = result.solver
    report.cost_before, report.cost_after = result.cost_before, result.cost_after

    recon = stitch_windows(outputs, windows, config=stitch, num_frames=total, sims=torch.from_numpy(result.sims))
    if tracks is not None and config.track_poses and len(windows) > 1:
        from .track_poses import track_anchored_poses

        recon, report.track_posed_frames = track_anchored_poses(
            recon, windows, positions, visible, min_points=config.min_track_points
        )
    ba_on = config.bundle_adjustment == "on" or (config.bundle_adjustment == "auto" and total >= config.ba_min_frames)
    if ba_on and tracks is not None:
        from .bundle_adjustment import bundle_adjust

        recon = bundle_adjust(recon, tracks, config=config, report=report, estimate_focal=report.one_camera)
    extent = recon.scene_extent if recon.scene_extent > 0 else 1.0
    report.residual_before = float(np.median(before)) / extent if len(before) else 0.0
    report.residual_after = float(np.median(after)) / extent if len(after) else 0.0
    report.seconds = time.perf_counter() - t0
    recon.refinement = report
    return recon
