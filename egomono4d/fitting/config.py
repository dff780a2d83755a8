"""`FitConfig`: every control of a per-clip fit (`egomono4d.fitting.fit_clip`); also the spec's `depth` fit fields."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["FitConfig", "FitError"]


class FitError(ValueError):
    """A clip cannot be fitted (no texture, no usable flow, a non-finite objective); the message says why."""


@dataclass(frozen=True)
class FitConfig:
    """Controls of a FlowMap-style per-clip fit (experimental).

    Defaults (issue 23, 22 December, fifth session; docs/fitting.md, *The defaults of 22 December*): 150 closed-form
    steps with the 3D track loss (100) and the 2D track loss (3), then 100 bundle-adjustment steps with IRLS — on
    the six reporting clips AbsRel 0.162 (before 0.180), 3D-flow ADE 5.06 % (5.19), ATE 0.05 % (0.22), focal 4.9 %
    (4.5); 58-62 CPU s per clip in three runs (previous defaults 71.4) since the track terms are evaluated over
    visible pairs only (sixth session; 121.3 before that, same session). The previous defaults: `steps` 300,
    `track2d_weight` 1, `bundle_steps` 0, `irls` off.

    steps:               maximum Adam steps per problem (a clip, or a chunk of it) of the closed-form stage (the
                         bundle stage's `bundle_steps` follow)
    init:                "random": the depth parametrization starts from scratch (constant depth for
                         `explicit`, random weights for `network`); "checkpoint": the given network's
                         weights (test-time refinement; needs `parametrization="network"` and a checkpoint)
    parametrization:     "explicit": per-frame log-depth as a sum of bilinearly upsampled grids at
                         `depth_strides` (FlowMap's explicit-depth backbone, coarse-to-fine) plus per-pair
                         correspondence-weight logits; "network": the EgoMono4D network (`network_preset`)
                         whose depth and confidence heads are optimised
    network_preset:      preset of the network parametrization (`tiny` from random weights)
    depth_strides:       strides (pixels) of the explicit log-depth grids, coarse to fine
    learning_rate:       Adam learning rate (explicit: per log-depth unit; network: of the weights)
    focal_candidates:    number of focal-length candidates of the softmin search (FlowMap: 60)
    focal_range:         candidate focal lengths as multiples of sqrt(H·W) (FlowMap: 0.5–2.0)
    focal_pairs:         first frame pairs the candidates are scored on
    focal_search_steps:  steps with the softmin focal; afterwards one regressed focal (initialised with
                         the mean softmin focal of the last `focal_search_steps // 4` steps)
    points_per_pair:     random pixels per pair for the pose fits and the flow loss (None = all); the
                         final poses and residuals use every pixel
    resample_points:     draw new pixels at every step (True) or one fixed set for the whole fit (False,
                         default: a deterministic objective; redrawing made Adam's steps noisy and slowed
                         the depth's convergence — AbsRel 0.24 vs 0.18 on the unit test's clip)
    huber_delta_px:      Huber threshold of the induced-flow loss, pixels
    flow_weight, flow3d_weight, track_weight, shape_weight: loss weights; the 3D flow and track terms use
                         `egomono4d.losses` when installed and need tracks; shape only with a prior. The 3D
                         track term costs ~0.1 s CPU per step (~a third of a step); without it (`bench fit`'s
                         "fit (tried)", "fit (tried + bundle)") a fit is cheaper and its 3D flow worse on the
                         reporting clips: it ties each frame's depth to the others' (docs/fitting.md, issue 23)
    track2d_weight:      weight of the 2D track reprojection loss (FlowMap-style: every track point lifted
                         with its frame's depth, moved by the chained poses into the other frames it is seen
                         in and compared with its tracked position there, Huber in pixels); needs tracks.
                         Around the true depth it is ~10x sharper than the adjacent flow term along the depth
                         compression a fit ends in (docs/fitting.md, *Why the depth is wrong*)
    track_max_gap:       largest frame gap of that loss (None: all pairs of frames)
    patience, min_improvement: early stopping when the flow residual has not improved by
                         `min_improvement` (relative) for `patience` steps
    target_residual_px:  stop as soon as the mean induced-flow residual falls below this (pixels)
    max_frames:          frames fitted as one problem; longer clips are fitted in chunks of `max_frames`
                         overlapping by `chunk_overlap`, stitched by `egomono4d.reconstruction.stitch_windows`
    min_texture_fraction: fraction of pixels that must have an intensity gradient ≥ `texture_gradient`
                         (0–255 units per pixel) for a clip to count as textured
    min_valid_flow_fraction: fraction of forward-backward-consistent flow pixels required
    smooth_weight:       weight of the weight-free depth prior (`egomono4d.fitting.prior.EdgeAwareSmoothness`:
                         edge-aware smoothness of the log-depth on a lattice every `smooth_stride` pixels;
                         0 = off); smooth_order 2: second difference of inverse depth (planes cost 0),
                         1: log-depth gradient; smooth_edge: image step (grey in [0, 1] per lattice step)
                         at which a neighbour's weight falls to 1/e
    coarse_to_fine:      explicit grids: start with the coarsest grid only and add the next finer one each
                         time the flow residual has not improved by `min_improvement` for `level_patience`
                         steps (False: all grids from the start)
    flow_gaps:           candidate frame gaps g > 1 of extra flow pairs (t, t+g) (`egomono4d.fitting.gaps`:
                         DIS flow, forward-backward checked), kept when g × the median adjacent flow
                         (pixels per frame, the measured baseline) is ≤ `gap_max_flow_px`; their induced
                         flow uses the chained adjacent poses; weight `gap_weight` (same Huber, pixels), on
                         the first `gap_points_per_pair` of the sampled pixels (None: all of them)
    irls:                residual-based reweighting (`egomono4d.fitting.robust`): Cauchy weights
                         1 / (1 + (e / (irls_c σ))²), σ the robust scale of each term's residuals, on the
                         flow, gap-flow and 2D track terms and the pose fits, from step `irls_start`
                         (None: with the bundle stage when `bundle_steps` > 0 — from the start it let the focal
                         collapse, docs/fitting.md — else when the focal search ends); pixels above irls_c σ at
                         the end are the window's dynamic mask
    triangulate_at:      restart the explicit depth from the closed-form triangulation of the adjacent flows
                         chained over ≤ `triangulate_gap` frames with the fit's current K and poses
                         (`egomono4d.fitting.triangulate`) at this step (None: never; not during the focal
                         search), again every `triangulate_every` steps (0: once); the triangulated inverse
                         depth is averaged with the current one, which counts `triangulate_prior` × the median
                         information, and smoothed (`triangulate_sigma_px`); afterwards Adam restarts at
                         `refine_learning_rate`, the focal moving only with `triangulate_focal`. Off: with the
                         fit's camera it lowered the flow residual, not the depth error (docs/fitting.md)
    bundle_steps:        steps of a second stage after `steps` (0: none): the camera-to-world poses become free
                         parameters (`egomono4d.fitting.poses.FreePoses`, started at the closed-form chain, the middle
                         frame held as the gauge) optimised jointly with the depth and the focal on the same loss — a
                         bundle adjustment of the 2D tracks and the flow with one consistent camera, instead of poses
                         re-solved pair by pair from the depth (that chain shares the depth's compression,
                         docs/fitting.md); each frame's scale (its grids' mean) is held; the final poses are the free
                         ones. 100 by default (since 22 December); without the 3D track loss (`bench fit`'s "fit
                         (tried + bundle)") its 3D flow failed on one reporting clip (ADE 15 %, docs/fitting.md)
    bundle_depth_levels: explicit depth: how many of the coarsest grids move in the bundle stage (None: all; 1 by
                         default: with all of them the moving bodies' depth ran away); the finer ones keep the
                         first stage's detail
    bundle_learning_rate: Adam rate of that stage's pose corrections (radians, pose units) and log-focal; the depth
                         keeps `learning_rate`
    bundle_track_weight: the 3D track loss's weight in the bundle stage (None: `track_weight`, as in the first stage);
                         it ties each frame's depth to the others' through the tracks while the poses are free
    seed:                seed of the random initialisation
    """

    name: Literal["fit"] = "fit"
    steps: int = 150
    init: Literal["random", "checkpoint"] = "random"
    parametrization: Literal["explicit", "network"] = "explicit"
    network_preset: Literal["tiny", "vits14", "vitl14"] = "tiny"
    depth_strides: tuple[int, ...] = (32, 16, 8, 4)
    learning_rate: float = 0.01
    focal_candidates: int = 60
    focal_range: tuple[float, float] = (0.5, 2.0)
    focal_pairs: int = 2
    focal_search_steps: int = 60
    points_per_pair: int | None = 4096
    resample_points: bool = False
    huber_delta_px: float = 1.0
    flow_weight: float = 1.0
    flow3d_weight: float = 0.0
    track_weight: float = 100.0  # off (bench fit's 'tried' rows): cheaper, 3D flow worse (docs/fitting.md)
    shape_weight: float = 0.0
    track2d_weight: float = 3.0
    track_max_gap: int | None = None
    patience: int = 100
    min_improvement: float = 1e-3
    target_residual_px: float = 0.0
    max_frames: int = 48
    chunk_overlap: int = 4
    min_texture_fraction: float = 0.02
    texture_gradient: float = 2.0
    min_valid_flow_fraction: float = 0.05
    smooth_weight: float = 0.0
    smooth_order: int = 2
    smooth_stride: int = 4
    smooth_edge: float = 0.05
    coarse_to_fine: bool = False
    level_patience: int = 20
    flow_gaps: tuple[int, ...] = ()
    gap_max_flow_px: float = 24.0
    gap_weight: float = 1.0
    gap_points_per_pair: int | None = 1024
    irls: bool = True
    irls_c: float = 3.0
    irls_start: int | None = None
    triangulate_at: int | None = None
    triangulate_gap: int = 8
    triangulate_every: int = 0
    triangulate_focal: bool = False
    triangulate_prior: float = 1.0
    triangulate_sigma_px: float = 2.0
    refine_learning_rate: float = 1e-3
    bundle_steps: int = 100
    bundle_depth_levels: int | None = 1
    bundle_learning_rate: float = 1e-3
    bundle_track_weight: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        def need(ok: bool, field: str, problem: str) -> None:
            if not ok:
                raise ValueError(f"FitConfig.{field}={getattr(self, field)!r}: {problem}")

        need(isinstance(self.steps, int) and self.steps >= 1, "steps", "must be an int >= 1")
        need(self.init in ("random", "checkpoint"), "init", "must be 'random' or 'checkpoint'")
        need(self.parametrization in ("explicit", "network"), "parametrization", "must be 'explicit' or 'network'")
        need(
            not (self.init == "checkpoint" and self.parametrization != "network"),
            "init",
            "'checkpoint' (test-time refinement) needs parametrization='network'",
        )
        need(len(self.depth_strides) >= 1 and all(s >= 1 for s in self.depth_strides), "depth_strides",
             "must be a non-empty tuple of strides >= 1")  # fmt: skip
        need(self.learning_rate > 0, "learning_rate", "must be > 0")
        need(self.focal_candidates >= 2, "focal_candidates", "must be >= 2")
        need(0 < self.focal_range[0] < self.focal_range[1], "focal_range", "must be (low, high) with 0 < low < high")
        need(self.focal_pairs >= 1, "focal_pairs", "must be >= 1")
        need(self.focal_search_steps >= 0, "focal_search_steps", "must be >= 0")
        need(self.points_per_pair is None or self.points_per_pair >= 3, "points_per_pair", "must be >= 3 or None")
        need(self.huber_delta_px > 0, "huber_delta_px", "must be > 0")
        need(self.track_max_gap is None or self.track_max_gap >= 1, "track_max_gap", "must be >= 1 or None")
        for f in ("flow_weight", "flow3d_weight", "track_weight", "shape_weight", "track2d_weight"):
            need(getattr(self, f) >= 0, f, "must be >= 0")
        need(self.patience >= 1, "patience", "must be >= 1")
        need(self.min_improvement >= 0, "min_improvement", "must be >= 0")
        need(self.target_residual_px >= 0, "target_residual_px", "must be >= 0")
        need(self.max_frames >= 2, "max_frames", "must be >= 2")
        need(1 <= self.chunk_overlap < self.max_frames, "chunk_overlap", "must be in [1, max_frames)")
        need(0 <= self.min_texture_fraction <= 1, "min_texture_fraction", "must be in [0, 1]")
        need(0 <= self.min_valid_flow_fraction <= 1, "min_valid_flow_fraction", "must be in [0, 1]")
        need(self.smooth_weight >= 0, "smooth_weight", "must be >= 0")
        need(self.smooth_order in (1, 2), "smooth_order", "must be 1 or 2")
        need(self.smooth_stride >= 1, "smooth_stride", "must be >= 1")
        need(self.smooth_edge > 0, "smooth_edge", "must be > 0")
        need(self.level_patience >= 1, "level_patience", "must be >= 1")
        need(all(isinstance(g, int) and g >= 2 for g in self.flow_gaps), "flow_gaps", "must be ints >= 2")
        need(self.gap_max_flow_px > 0, "gap_max_flow_px", "must be > 0")
        need(self.gap_weight >= 0, "gap_weight", "must be >= 0")
        need(self.gap_points_per_pair is None or self.gap_points_per_pair >= 1, "gap_points_per_pair", "must be >= 1 or None")
        need(self.irls_c > 0, "irls_c", "must be > 0")
        need(self.irls_start is None or self.irls_start >= 0, "irls_start", "must be >= 0 or None")
        need(self.triangulate_at is None or self.triangulate_at >= 0, "triangulate_at", "must be >= 0 or None")
        need(self.triangulate_gap >= 1, "triangulate_gap", "must be >= 1")
        need(self.triangulate_every >= 0, "triangulate_every", "must be >= 0")
        need(self.triangulate_prior >= 0, "triangulate_prior", "must be >= 0")
        need(self.triangulate_sigma_px > 0, "triangulate_sigma_px", "must be > 0")
        need(self.refine_learning_rate > 0, "refine_learning_rate", "must be > 0")
        need(isinstance(self.bundle_steps, int) and self.bundle_steps >= 0, "bundle_steps", "must be an int >= 0")
        need(self.bundle_learning_rate > 0, "bundle_learning_rate", "must be > 0")
        need(self.bundle_track_weight is None or self.bundle_track_weight >= 0, "bundle_track_weight",
             "must be >= 0 or None")  # fmt: skip
        need(self.bundle_depth_levels is None or self.bundle_depth_levels >= 1, "bundle_depth_levels",
             "must be >= 1 or None")  # fmt: skip
