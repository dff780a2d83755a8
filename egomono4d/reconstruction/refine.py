"""Clip refinement after the windows are predicted: one camera, a global pose graph, per-frame poses.

`refine_clip(window_outputs, windows, tracks=..., frames=..., config=RefineConfig(), stitch=StitchConfig())`:
  1. one camera per clip (`clip_camera`): with predicted intrinsics the windows' K are replaced by
     their robust median and the surfaces re-unprojected (supplied K: nothing changes); the per-window
     spread is recorded;
  2. the pose graph over windows (`pose_graph`): overlap edges from all shared frames of neighbouring
     windows; keyframe edges (`keyframes`): direct DIS flow, guided by the greedy chain, between the
     windows' first frames `keyframe_gaps` windows apart, verified with the windows' depth; optionally
     track edges from static 2D tracks (off by default: flow-chained tracks drift with their age and bias
     these edges, measured in docs/conventions.md (clip refinement)); Huber losses, solved by GTSAM (or scipy); SE(3) with
     scale 1 when the windows are metric (`stitch.fixed_scale`, provided depth). Then loop closure: the
     keyframes most similar by appearance to earlier, non-neighbouring ones are matched (flow guided by
     the solved graph), verified the same way, added as "loop" edges, and the graph is solved again;
  3. the windows are placed by the solved transforms (`stitch_windows(..., sims=...)`); each later
     window's first frame takes the graph's pose and the chained poses in between are corrected smoothly
     towards it; then each frame between keyframes is measured against the nearer keyframe
     (`keyframes.frame_poses`, `frame_poses`);
  4. bundle adjustment over long static tracks (`bundle_adjustment`), when `bundle_adjustment` is
     "on", or "auto" and the clip has at least `ba_min_frames` frames (off by default);
  5. checks: the refinement is rejected, and the clip keeps the unrefined stitching, when its poses are
     not finite, when the solved graph fits its own edges worse than the greedy chain (median edge
     residual), or when its cameras move more than `max_deviation` × the scene extent (RMS) from the
     unrefined ones; `RefineReport.rejected` / `reject_reason` say so.
The `RefineReport` (solver, edges, residuals before/after, ...) is attached to the result.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator

from egomono4d.model.output import WindowOutput

from .clip_camera import clip_intrinsics, with_intrinsics
from .keyframes import frame_poses, keyframe_edges, keyframe_images, loop_candidates, match_level
from .pose_graph import (
    chain_initial,
    edge_residuals,
    overlap_edges,
    resolve_solver,
    robust_cost,
    solve_pose_graph,
    track_edges,
)
from .stitching import (
    StitchConfig,
    _split,
    composed_pose,
    frame_owners,
    stitch_windows,
    validate_windows,
    window_flying,
)
from .types import ClipReconstruction, RefineReport

__all__ = ["RefineConfig", "refine_clip"]


class RefineConfig(BaseModel):
    """Clip refinement after stitching (`egomono4d.reconstruction.refine_clip`). `enabled: false` keeps the
    greedy stitching. `solver`: pose-graph solver, `auto` = GTSAM when installed, else scipy (the one that ran is
    recorded in `clips.refine_json`). `one_camera`: one camera per clip (median of the windows' predicted
    intrinsics). `keyframe_edges`: pose-graph edges from direct, estimate-guided DIS flow between the first
    frames of windows `keyframe_gaps` apart, kept when at least `keyframe_min_inliers` of the pixels match
    within `keyframe_inlier_tolerance` × depth. `loop_closure`: per window, up to `loop_candidates` earlier
    non-neighbouring keyframes whose thumbnails correlate by at least `loop_min_similarity` are matched the
    same way (revisits). `frame_poses`: each frame between keyframes is measured against the nearer
    keyframe. `track_edges`: edges from static 2D tracks between windows up to `max_edge_gap` apart sharing
    at least `min_track_points` tracks (off: flow-chained tracks drift with their age and bias them).
    Where keyframe or track edges tie two neighbours, that pair's overlap edge (which carries the earlier
    window's chained poses) gets its rotation and translation sigmas times `overlap_sigma_factor`.
    `track_poses`: re-solve each frame's pose from tracks anchored at the windows' first frames (off: same
    drift). `huber`: Huber threshold on each edge's whitened error (sigmas); `max_iterations`: solver
    iterations. `max_deviation`, `deviation_per_drift`: a refinement whose cameras move (RMS) more than
    max(`max_deviation`, `deviation_per_drift` × the chain's measured drift) × the scene extent from the
    unrefined ones is rejected (as is one that fits its own edges worse than the greedy chain); the chain's
    drift is what its own keyframe / loop / track edges measure (`RefineReport.chain_drift`), so a long clip
    whose chained cameras are measured to have drifted may be corrected by as much, and no more; the clip
    keeps the unrefined stitching and `clips.refine_json` records why. `bundle_adjustment`: `on`, `off`, or
    `auto` (clips of at least `ba_min_frames` frames) over at most `ba_max_tracks` static tracks seen in at
    least `ba_min_track_frames` frames (off by default: measured not to help, docs/conventions.md (clip refinement)).
    The frames are needed for the keyframe, loop and frame steps (the service passes them).
    `match_level`: the pyramid level (0 = the windows' resolution, each level halves H and W) of the dense
    flow of the keyframe, loop and frame-pose matching, whose matched points are then refined sparsely at
    the windows' resolution (`keyframes`, resolution); "auto" = the coarsest level whose height is still at
    least `match_min_height` pixels (RGB-D ATE on 24-frame clips: 288×384 2.7e-5 of the extent dense at
    level 0, 1.4e-5 at levels 1 and 2; 144×192 1.2e-4 dense, 5.7e-5 at levels 1 and 2; with the minimum at 32
    rows, 96×128 matches at level 1 instead of densely: 24-frame seeds 0-3 2.2e-4 / 4.2e-4 / 1.7e-4 / 1.7e-4
    -> 8.6e-5 / 2.1e-4 / 9.3e-5 / 8.3e-5, the 400-frame clip 4.3e-4 -> 1.0e-4; 144×192 and 288×384 (levels
    2 and 3) unchanged within 1 %). `reuse_flows`: a frame next to its keyframe is matched with the clip's own
    consecutive flows (the correspondence stage's) instead of a new DIS pair. `frame_pose_min_px`: the
    frames of a window are measured only when its chained poses disagree with the graph at the next
    keyframe by at least this many pixels of image motion (rotation angle × focal length plus the centre
    offset × focal length / median depth); 0 measures every window.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Literal["pose_graph"] = "pose_graph"
    enabled: bool = True
    solver: Literal["auto", "gtsam", "scipy"] = "auto"
    one_camera: bool = True
    track_edges: bool = False
    max_edge_gap: int = Field(default=8, ge=1, le=1024)
    min_track_points: int = Field(default=16, ge=3)
    huber: float = Field(default=3.0, gt=0.0)
    overlap_sigma_factor: float = Field(default=10.0, ge=1.0)
    track_poses: bool = False
    keyframe_edges: bool = True
    frame_poses: bool = True
    keyframe_gaps: tuple[int, ...] = (1, 2, 4, 8)
    keyframe_min_inliers: float = Field(default=0.3, gt=0.0, le=1.0)
    keyframe_inlier_tolerance: float = Field(default=0.02, gt=0.0)
    loop_closure: bool = True
    loop_candidates: int = Field(default=2, ge=0, le=64)
    loop_min_similarity: float = Field(default=0.8, ge=-1.0, le=1.0)
    max_deviation: float = Field(default=0.05, gt=0.0)
    deviation_per_drift: float = Field(default=2.0, ge=0.0)
    match_level: int | Literal["auto"] = "auto"
    match_min_height: int = Field(default=32, ge=16)
    reuse_flows: bool = True
    frame_pose_min_px: float = Field(default=0.5, ge=0.0)

    @field_validator("keyframe_gaps")
    @classmethod
    def _gaps(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if not value or min(value) < 1:
            raise ValueError(f"keyframe_gaps={list(value)}: give one or more window gaps >= 1")
        return tuple(sorted(set(value)))
    max_iterations: int = Field(default=50, ge=1, le=10_000)
    bundle_adjustment: Literal["auto", "on", "off"] = "off"
    ba_min_frames: int = Field(default=100, ge=2)
    ba_max_tracks: int = Field(default=300, ge=1)
    ba_min_track_frames: int = Field(default=8, ge=2)


def _flying(outputs: Sequence[WindowOutput], stitch: StitchConfig) -> list[torch.Tensor]:
    return window_flying(outputs, stitch)


def _frame_positions(outputs: Sequence[WindowOutput], windows: Sequence[tuple[int, int]], sims: np.ndarray,
                     total: int) -> np.ndarray:
    """(T, 3) camera centres placed by world-from-window Sim(3)s (each frame by the first window that has it)."""
    centres = np.full((total, 3), np.nan)
    for (start, stop), out, sim in zip(windows, outputs, sims):
        view = centres[start:stop]
        todo = np.isnan(view[:, 0])
        local = out.extrinsics[0, :, :3, 3].to(torch.float64).numpy()
        view[todo] = (local @ sim[:3, :3].T + sim[:3, 3])[todo]
    return centres


def untied_windows(num_windows: int, edges: Sequence[Any]) -> list[int]:
    """The windows no chain of edges (any kind) ties to window 0: the graph has no measurement that places them,
    so its solution keeps their initial value (the identity where their overlap edge is missing)."""
    parent = list(range(num_windows))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for e in edges:
        parent[root(e.i)] = root(e.j)
    return [k for k in range(num_windows) if root(k) != root(0)]


def _rigid(sim: np.ndarray) -> np.ndarray:
    scale = float(np.cbrt(np.linalg.det(sim[:3, :3])))
    u, _, vt = np.linalg.svd(sim[:3, :3] / scale)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = u @ vt, sim[:3, 3]
    return out


def _composed_poses(outputs: Sequence[WindowOutput], windows: Sequence[tuple[int, int]], sims: np.ndarray
                    ) -> np.ndarray:
    """(T, 4, 4) float64 camera-to-world poses of the windows placed by `sims` (each frame by the first window
    that has it: S_k · T_k(f), rigid part), as `stitch_windows(..., sims=sims)` composes them."""
    owners = frame_owners(windows)
    poses = np.empty((len(owners), 4, 4))
    first = 0
    for k, (start, stop) in enumerate(windows):
        if first >= stop:
            continue
        local = slice(first - start, stop - start)
        poses[first:stop] = composed_pose(torch.from_numpy(sims[k]), outputs[k].extrinsics[0, local]).numpy()
        first = stop
    return poses


def _keyframe_poses(outputs: Sequence[WindowOutput], windows: Sequence[tuple[int, int]], sims: np.ndarray,
                    flying: Sequence[torch.Tensor]) -> tuple[np.ndarray, np.ndarray]:
    """(T, 4, 4) float64 frame poses that meet the graph at every keyframe, and per window k < K-1 how far
    its chained poses disagree with the graph at the next keyframe, in pixels of image motion (rotation
    angle × focal length + centre offset × focal length / median depth; the last window: inf).

    Window k's frames carry its chained poses S_k · T_k(f); at the next window's first frame s' that chain
    ends at P = S_k · T_k(s'), where the graph puts the pose G = rigid(S_{k+1}). The correction
    Δ = G · P⁻¹ is spread over window k's frames s ≤ f ≤ s' as a fraction α = (f − s) / (s' − s) of its
    rotation (rotation vector times α, about the camera centre) and of its centre offset, so frame s'
    gets G exactly and no frame jumps (all frames of a window in one batched product). The median depth
    is the stitched (scaled) depth of s' over its pixels that no window seeing s' marks flying."""
    from scipy.spatial.transform import Rotation

    poses = _composed_poses(outputs, windows, sims)
    width = outputs[0].depths.shape[-1]
    owners = frame_owners(windows)
    scales = np.cbrt(np.linalg.det(sims[:, :3, :3]))
    disagreement = np.full(len(windows), np.inf)
    for k in range(len(windows) - 1):
        start, nxt = windows[k][0], windows[k + 1][0]
        target = _rigid(sims[k + 1])
        chained = poses[nxt].copy()
        rotvec = Rotation.from_matrix(target[:3, :3] @ chained[:3, :3].T).as_rotvec()
        offset = target[:3, 3] - chained[:3, 3]
        alpha = (np.arange(start + 1, nxt + 1) - start) / (nxt - start)
        step = Rotation.from_rotvec(alpha[:, None] * rotvec).as_matrix()
        poses[start + 1 : nxt + 1, :3, :3] = step @ poses[start + 1 : nxt + 1, :3, :3]
        poses[start + 1 : nxt + 1, :3, 3] += alpha[:, None] * offset
        poses[nxt] = target
        owner, local = owners[nxt]
        depth = outputs[owner].depths[0, local].to(torch.float64) * float(scales[owner])
        fly = torch.zeros_like(flying[owner][local])
        for m, (s, e) in enumerate(windows):
            if s <= nxt < e:
                fly |= flying[m][nxt - s]
        d = depth[torch.isfinite(depth) & (depth > 0) & ~fly].cpu().numpy()
        z = float(np.partition(d, (d.size - 1) // 2)[(d.size - 1) // 2]) if d.size else 1.0  # torch's lower median
        focal = float(outputs[owner].intrinsics[0, local, 0, 0]) * width
        disagreement[k] = focal * (float(np.linalg.norm(rotvec)) + float(np.linalg.norm(offset)) / z)
    return poses, disagreement


def refine_clip(
    window_outputs: WindowOutput | Sequence[WindowOutput],
    windows: Sequence[tuple[int, int]],
    *,
    tracks: Any = None,
    frames: Any = None,
    config: RefineConfig | None = None,
    stitch: StitchConfig | None = None,
    num_frames: int | None = None,
    flows: Any = None,
) -> ClipReconstruction:
    """Stitch and refine one clip's windows (module docstring); the result carries a `RefineReport`.

    window_outputs / windows: as `stitch_windows`; tracks: a `Tracks2D` (positions (T, N, 2) pixels at the
    windows' resolution, visible (T, N)) or None; frames: the clip's (T, H, W, 3) uint8 RGB frames (any
    size; resized to the windows' resolution) for the keyframe and loop edges, or None (no such edges);
    stitch: the stitching settings (flying rule, fixed_scale); flows: the clip's consecutive `FlowResult`
    at the windows' resolution (forward/backward (T-1, H, W, 2) pixels) or None, reused for the frame poses
    of frames next to a keyframe (`config.reuse_flows`).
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
    positions = visible = None
    dense_tracks = config.enabled and (config.track_edges or config.track_poses)  # the steps that read (T, N) views
    spans = getattr(tracks, "spans", None) if tracks is not None else None
    if tracks is not None and spans is not None and not dense_tracks:
        # a `Tracks2D` no step reads densely: checked on its spans, its (T, N) views (O(T · N), which grows as T²
        # with seeded tracks) never made
        if spans.num_frames != total:
            raise ValueError(f"tracks: positions ({spans.num_frames}, {spans.num_tracks}, 2) / visible "
                             f"({spans.num_frames}, {spans.num_tracks}) do not match a clip of {total} frames")
        report.num_tracks = int(spans.num_tracks)
    elif tracks is not None:
        positions, visible = np.asarray(tracks.positions), np.asarray(tracks.visible, bool)
        if visible.ndim != 2 or visible.shape[0] != total or positions.shape != (*visible.shape, 2):
            raise ValueError(
                f"tracks: positions {positions.shape} / visible {visible.shape} do not match a clip of {total} frames"
            )
        report.num_tracks = int(visible.shape[1])
    if frames is not None and (np.ndim(frames) != 4 or np.shape(frames)[0] != total):
        raise ValueError(f"refine: frames must have shape (T={total}, H, W, 3), got {np.shape(frames)}")
    if flows is not None and (np.shape(flows.forward)[0] != total - 1
                              or np.shape(flows.forward)[1:3] != tuple(outputs[0].depths.shape[-2:])):
        raise ValueError(f"refine: flows must be (T-1={total - 1}, H, W, 2) at the windows' resolution "
                         f"{tuple(outputs[0].depths.shape[-2:])}, got {np.shape(flows.forward)}")
    if not config.enabled:
        return stitch_windows(outputs, windows, config=stitch, num_frames=total)
    solver = resolve_solver(config.solver)

    _, report.intrinsics_spread = clip_intrinsics(outputs)
    if config.one_camera and outputs[0].intrinsics_source == "predicted" and len(outputs) > 1:
        k_clip, _ = clip_intrinsics(outputs)
        outputs = with_intrinsics(outputs, k_clip)
        report.one_camera = True

    # the windows stay in their own precision: every fit converts what it samples to float64
    work = outputs
    flying = _flying(work, stitch)
    edges = [e for e in overlap_edges(work, windows, flying, fixed_scale=stitch.fixed_scale) if e is not None]
    report.num_overlap_edges = len(edges)
    chain = chain_initial(len(windows), edges)
    more: list = []
    images = None
    height, width = work[0].depths.shape[-2:]
    level = match_level(height, width, config.match_level, config.match_min_height)
    views: dict = {}  # the keyframes' matching inputs, made once for the keyframe, loop and frame-pose steps
    if frames is not None and config.keyframe_edges and len(windows) > 1:
        images = keyframe_images(np.asarray(frames), [s for s, _ in windows], height, width)
        found, stats = keyframe_edges(work, windows, flying, images, chain, gaps=config.keyframe_gaps,
                                      loop_closure=False, min_inliers=config.keyframe_min_inliers,
                                      inlier_tolerance=config.keyframe_inlier_tolerance,
                                      fixed_scale=stitch.fixed_scale, level=level, views=views)
        report.num_keyframe_edges, report.keyframe_pairs_tried = len(found), stats.keyframe_tried
        more += found
    if tracks is not None and config.track_edges and len(windows) > 1:
        found = track_edges(
            work, windows, flying, positions, visible, max_gap=config.max_edge_gap,
            min_points=config.min_track_points, fixed_scale=stitch.fixed_scale,
        )
        report.num_track_edges = len(found)
        more += found
    # an overlap edge carries the earlier window's chained pose of its last frames; where keyframe flow or
    # static tracks tie the two windows' first frames directly, its rotation and translation become the
    # weaker measurement (its scale, fitted on all shared pixels, is unaffected by a rigid pose error: kept)
    tied = {(e.i, e.j) for e in more}
    for e in edges:
        if (e.i, e.j) in tied:
            e.sigma = np.concatenate([e.sigma[:6] * config.overlap_sigma_factor, e.sigma[6:]])
    edges += more

    def solve(initial: np.ndarray):
        return solve_pose_graph(
            len(windows), edges, initial=initial, fixed_scale=stitch.fixed_scale, solver=solver,
            huber=config.huber, max_iterations=config.max_iterations,
        )

    result = solve(chain)
    if images is not None and config.loop_closure and config.loop_candidates > 0:
        # revisits: candidates by appearance, flow guided by the solved graph (closer to the truth than the chain)
        gap = max(config.keyframe_gaps)
        pairs = [(i, j) for i, j, _ in loop_candidates(images, gap, config.loop_candidates, config.loop_min_similarity)]
        loops, stats = keyframe_edges(work, windows, flying, images, result.sims, gaps=config.keyframe_gaps,
                                      min_inliers=config.keyframe_min_inliers,
                                      inlier_tolerance=config.keyframe_inlier_tolerance,
                                      fixed_scale=stitch.fixed_scale, pairs=pairs, level=level, views=views)
        report.num_loop_edges, report.loop_pairs_tried = len(loops), stats.loop_tried
        if loops:
            edges += loops
            result = solve(result.sims)
    report.num_edges = len(edges)
    report.solver = result.solver
    report.cost_before = robust_cost(chain, edges, stitch.fixed_scale, config.huber)
    report.cost_after = robust_cost(result.sims, edges, stitch.fixed_scale, config.huber)
    before, after = edge_residuals(chain, edges), edge_residuals(result.sims, edges)

    # placed by the solved graph: each frame's pose is S_k · T_k(f) composed in float64, corrected towards the
    # graph at the keyframes and measured between them; the world points are made once, from those poses (the
    # per-frame Procrustes re-solve from the float32 points, `resolve_poses`, would only add their rounding)
    placed = replace(stitch, resolve_poses=False)
    poses = None
    if len(windows) > 1:
        poses, disagreement = _keyframe_poses(work, windows, result.sims, flying)
        if frames is not None and config.frame_poses:
            todo = [k for k in range(len(windows))
                    if k + 1 >= len(windows) or disagreement[k] >= config.frame_pose_min_px]
            needed = sorted({f for k in todo for f in range(windows[k][0], windows[min(k + 1, len(windows) - 1)][0]
                                                            if k + 1 < len(windows) else windows[k][1])}
                            | {s for s, _ in windows})
            grey = dict(zip(needed, keyframe_images(np.asarray(frames), needed, height, width)))
            poses, report.frame_posed_frames = frame_poses(
                work, windows, flying, [grey.get(f) for f in range(total)],
                result.sims, poses, min_inliers=config.keyframe_min_inliers,
                inlier_tolerance=config.keyframe_inlier_tolerance, fixed_scale=stitch.fixed_scale, level=level,
                flows=flows if config.reuse_flows else None, only_windows=todo, views=views,
            )
        poses = torch.from_numpy(poses)
    recon = stitch_windows(outputs, windows, config=placed, num_frames=total, sims=torch.from_numpy(result.sims),
                           flying=flying, poses=poses)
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
    unrefined = _frame_positions(work, windows, chain, total)
    refined = recon.extrinsics[:, :3, 3].to(torch.float64).numpy()
    report.deviation = float(np.sqrt(np.nanmean(((refined - unrefined) ** 2).sum(-1)))) / extent
    # the chain's drift as its own independent measurements see it: the overlap edges are the chain itself
    independent = [r for e, r in zip(edges, before) if e.kind != "overlap"]
    report.chain_drift = float(max(independent)) / extent if independent else 0.0
    untied = untied_windows(len(windows), edges)
    if untied:
        report.rejected, report.reject_reason = True, (
            f"windows {untied} are tied to no other window (no valid overlap, keyframe, loop or track edge): "
            "the graph cannot place them")
    elif not (np.isfinite(refined).all() and np.isfinite(report.deviation)):
        report.rejected, report.reject_reason = True, "non-finite refined poses"
    elif report.residual_after > report.residual_before * (1 + 1e-6) + 1e-12:
        report.rejected, report.reject_reason = True, (
            f"the refined graph fits its edges worse than the chain (median residual {report.residual_after:.3g} > "
            f"{report.residual_before:.3g} of the extent)")
    elif report.deviation > max(config.max_deviation, config.deviation_per_drift * report.chain_drift):
        report.rejected, report.reject_reason = True, (
            f"the refined cameras move {report.deviation:.3g} of the extent from the unrefined ones (bound: "
            f"max(refine.max_deviation = {config.max_deviation}, refine.deviation_per_drift = "
            f"{config.deviation_per_drift} x the chain's measured drift {report.chain_drift:.3g}))")
    if report.rejected:
        recon = stitch_windows(outputs, windows, config=stitch, num_frames=total, flying=flying)
    report.seconds = time.perf_counter() - t0
    recon.refinement = report
    return recon
