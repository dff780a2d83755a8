"""`fit_clip`: reconstruct one clip by gradient descent on its own optical flow (FlowMap-style, experimental).

One *problem* is a run of F frames (the whole clip when T ≤ `FitConfig.max_frames`): a depth
parametrization (`egomono4d.fitting.depth`) and a focal model (`egomono4d.fitting.focal`) are optimised
with Adam; at every step the poses are solved in closed form (`egomono4d.fitting.poses`) and the loss is
FlowMap's Huber loss on the induced vs observed flow, both directions, on the forward-backward
consistent pixels (plus `egomono4d.losses` 3D flow / track terms when configured and installed).
Early stopping on the mean flow residual. Longer clips are cut into overlapping chunks, each fitted
as a problem by `FitPredictor` and stitched by `egomono4d.reconstruction.reconstruct_clip` (Sim(3)).

Every result carries its residuals in pixels (`FitResult.residual_px`: mean end-point error of the
induced flow over the valid pixels of all pairs, forward and backward) so a good fit can be told from
a bad one. A clip that cannot be fitted raises `FitError` with the reason (no texture, no usable flow,
a non-finite objective) — never NaN outputs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from egomono4d.geometry import (
    chain_relative_poses,
    make_transform,
    normalize_intrinsics,
    relative_pose,
    unproject,
)
from egomono4d.model.output import WindowOutput

from .config import FitConfig, FitError
from .depth import ExplicitDepth, NetworkDepth
from .focal import FocalModel
from .gaps import GapFlows, choose_gaps, gap_flows
from .poses import FreePoses, lift, move_project, pair_poses, sample_pixels
from .prior import EdgeAwareSmoothness
from .robust import cauchy_weights, robust_scale
from .triangulate import smooth_inverse_depth, triangulate_depth

__all__ = ["FitResult", "FittedWindow", "check_fittable", "fit_window"]

Progress = Callable[[int, float], None]
_LOSS_MAP_STRIDE = 4  # resolution divisor of the point maps the egomono4d.losses terms see


@dataclass
class FittedWindow:
    """One fitted problem of F frames: its `WindowOutput` (B = 1) and how the fit went.

    residual_px: final mean induced-flow end-point error (pixels) over valid pixels, both directions;
    residual_per_pair: (F-1) the same per pair; initial_residual_px: at step 0; steps: steps run;
    stopped_early: the residual stopped improving (or reached the target) before `steps`;
    focal_px: final fx (= fy) in pixels; focal_source: "supplied" | "softmin" | "regressed"; seconds: wall time;
    dynamic: (F, H, W) bool pixels the reweighting found no rigid explanation for (None without `irls`);
    gaps: the frame gaps > 1 whose flow pairs were fitted; levels: explicit grids active at the end;
    bundle_steps: steps of the bundle-adjustment stage (poses free; counted in `steps` too).
    """

    output: WindowOutput
    residual_px: float
    residual_per_pair: list[float]
    initial_residual_px: float
    steps: int
    stopped_early: bool
    focal_px: float
    focal_source: str
    seconds: float
    history: list[tuple[int, float]] = field(default_factory=list)
    dynamic: Tensor | None = None
    gaps: list[int] = field(default_factory=list)
    levels: int = 0
    triangulated_at: int | None = None
    bundle_steps: int = 0


@dataclass
class FitResult:
    """A fitted clip: `reconstruction` (egomono4d.reconstruction.ClipReconstruction, up to scale) and the
    fit's figures. residual_px: frame-weighted mean over the problems (chunks); problems: one
    `FittedWindow` summary per chunk (without its output); windows: the chunks' (start, stop);
    dynamic: (T, H, W) bool, the reweighting's dynamic mask (OR over the chunks; None without `irls`)."""

    reconstruction: Any
    residual_px: float
    residual_per_pair: list[float]
    steps: int
    focal_px: float
    focal_source: str
    seconds: float
    windows: list[tuple[int, int]]
    problems: list[dict] = field(default_factory=list)
    dynamic: Tensor | None = None

    def summary(self) -> dict:
        """JSON-ready figures (for logs and the `clips` table)."""
        return {
            "residual_px": round(self.residual_px, 4),
            "steps": self.steps,
            "focal_px": round(self.focal_px, 3),
            "focal_source": self.focal_source,
            "seconds": round(self.seconds, 3),
            "chunks": len(self.windows),
        }


def check_fittable(frames: Tensor, valid: Tensor | None, config: FitConfig, what: str = "clip") -> None:
    """Raise `FitError` when `frames` (T, H, W, 3) float in [0, 1] have no texture or `valid`
    (T-1, H, W) flow validity leaves too few correspondences."""
    gray = frames.to(torch.float32).mean(-1) * 255.0
    gx = (gray[:, :, 1:] - gray[:, :, :-1]).abs()[:, :-1]
    gy = (gray[:, 1:, :] - gray[:, :-1, :]).abs()[:, :, :-1]
    textured = float(((gx.square() + gy.square()).sqrt() >= config.texture_gradient).float().mean())
    if textured < config.min_texture_fraction:
        raise FitError(
            f"{what} has no texture to fit: only {100 * textured:.2f} % of pixels have an intensity gradient >= "
            f"{config.texture_gradient:g}/255 per pixel (need {100 * config.min_texture_fraction:.2f} %); optical "
            "flow, and so depth and poses, are undetermined"
        )
    if valid is not None and valid.numel():
        fraction = float(valid.float().mean())
        if fraction < config.min_valid_flow_fraction:
            raise FitError(
                f"{what}: only {100 * fraction:.2f} % of flow pixels are forward-backward consistent (need "
                f"{100 * config.min_valid_flow_fraction:.2f} %): too few correspondences to fit"
            )


def _huber(error: Tensor, delta: float) -> Tensor:
    """Huber of an end-point error (pixels), divided by delta (L1-like slope 1 beyond delta; FlowMap's mapping)."""
    quadratic = 0.5 * error.square() / delta
    return torch.where(error <= delta, quadratic, error - 0.5 * delta)


def _pair_index(flow: Tensor, ix: Tensor, iy: Tensor) -> Tensor:
    """Values of per-pair maps (P, H, W, ...) at integer pixels (iy, ix) (N,) → (P, N, ...)."""
    return flow[:, iy, ix]


def fit_window(
    videos: Tensor,
    forward: Tensor,
    backward: Tensor,
    *,
    config: FitConfig,
    forward_valid: Tensor | None = None,
    backward_valid: Tensor | None = None,
    intrinsics_pixels: Tensor | None = None,
    network: torch.nn.Module | None = None,
    track_xy: Tensor | None = None,
    track_visible: Tensor | None = None,
    initial_depth: Tensor | None = None,
    progress: Progress | None = None,
    what: str = "clip",
) -> FittedWindow:
    """Fit one problem of F ≥ 2 frames.

    videos (F, H, W, 3) float RGB in [0, 1]; forward / backward (F-1, H, W, 2) **pixel** flows;
    forward_valid / backward_valid (F-1, H, W) weights in [0, 1] (default: all 1); intrinsics_pixels
    (3, 3) pixels held fixed (None: focal search); network: an `EgoMono4D` to optimise when
    `config.parametrization == "network"` (built from `config.network_preset` at random when None).
    track_xy (F, N, 2) pixels / track_visible (F, N): 2D tracks for `egomono4d.losses.tracking_3d_loss`
    (used when `config.track_weight > 0`). initial_depth (F, H, W) > 0, any scale: the explicit depth starts
    there instead of at a constant (e.g. a bootstrapped prior's, `egomono4d.fitting.bootstrap.prior_depth`).
    progress(step, residual_px) is called every 10 steps.
    Each step samples `config.points_per_pair` random pixels (the same for all pairs).
    """
    started = time.perf_counter()
    if videos.ndim != 4 or videos.shape[-1] != 3:
        raise ValueError(f"videos must have shape (F, H, W, 3), got {tuple(videos.shape)}")
    num_frames, height, width = videos.shape[:3]
    if num_frames < 2:
        raise FitError(f"{what}: a fit needs at least 2 frames, got {num_frames}")
    pairs_shape = (num_frames - 1, height, width)
    forward, backward = forward.to(torch.float32), backward.to(torch.float32)
    for name, flow in (("forward", forward), ("backward", backward)):
        if tuple(flow.shape) != (*pairs_shape, 2):
            raise ValueError(f"{name} flow must have shape {(*pairs_shape, 2)}, got {tuple(flow.shape)}")
        if not torch.isfinite(flow).all():
            raise FitError(f"{what}: {name} flow has non-finite values")
    fvalid = torch.ones(pairs_shape) if forward_valid is None else forward_valid.to(torch.float32).clamp(0, 1)
    bvalid = torch.ones(pairs_shape) if backward_valid is None else backward_valid.to(torch.float32).clamp(0, 1)
    check_fittable(videos, torch.cat([fvalid, bvalid]) > 0.5, config, what)

    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    if initial_depth is not None:
        if config.parametrization != "explicit":
            raise ValueError("initial_depth starts the explicit depth; parametrization='network' starts from its weights")
        initial_depth = torch.as_tensor(initial_depth, dtype=torch.float32)
        if tuple(initial_depth.shape) != (num_frames, height, width):
            raise ValueError(f"initial_depth must have shape {(num_frames, height, width)}, got {tuple(initial_depth.shape)}")
        if not (torch.isfinite(initial_depth).all() and (initial_depth > 0).all()):
            raise ValueError(f"{what}: initial_depth must be finite and > 0 everywhere")
    if config.parametrization == "explicit":
        param: torch.nn.Module = ExplicitDepth(num_frames, height, width, config.depth_strides)
        if initial_depth is not None:
            param.set_depth(initial_depth)
    else:
        if network is None:
            from egomono4d.model import build_model

            network = build_model(config.network_preset)
        network.train()
        scale = torch.tensor([float(width), float(height)])
        param = NetworkDepth(
            network, videos.permute(0, 3, 1, 2)[None].contiguous(), (forward / scale)[None], (backward / scale)[None]
        )
    K_fixed = None
    if intrinsics_pixels is not None:
        K_fixed = torch.as_tensor(intrinsics_pixels, dtype=torch.float32)
        if K_fixed.ndim == 3:
            K_fixed = K_fixed[0]
        if tuple(K_fixed.shape) != (3, 3) or not torch.isfinite(K_fixed).all() or K_fixed[0, 0] <= 0 or K_fixed[1, 1] <= 0:
            raise ValueError(f"intrinsics_pixels must be a finite (3, 3) K with positive focals, got {K_fixed}")
    focal = FocalModel(height, width, config, K_fixed)
    parameters = list(param.parameters()) + ([] if K_fixed is not None else [focal.log_focal])
    lr = config.learning_rate if config.parametrization == "explicit" else min(config.learning_rate, 1e-4)
    optimizer = torch.optim.Adam(parameters, lr=lr)
    extra_terms = _extra_terms(config, forward, backward, fvalid, bvalid, track_xy, track_visible, height, width)
    bundle_terms = extra_terms  # the bundle stage's, with its own 3D track weight when one is given
    if config.bundle_steps > 0 and config.bundle_track_weight not in (None, config.track_weight):
        bundle_terms = _extra_terms(replace(config, track_weight=config.bundle_track_weight), forward, backward, fvalid,
                                    bvalid, track_xy, track_visible, height, width)  # fmt: skip
    reprojection = _track_reprojection(config, track_xy, track_visible)
    num_pairs = num_frames - 1
    pair_ids = torch.arange(num_pairs)
    search_pairs = min(config.focal_pairs, num_pairs)
    bounds = torch.tensor([float(width), float(height)])
    chosen = choose_gaps(forward, fvalid, config.flow_gaps, config.gap_max_flow_px, num_frames)
    gaps: GapFlows | None = gap_flows(videos, chosen) if config.gap_weight > 0 else None
    prior = None
    if config.smooth_weight > 0:
        lattice = None
        if isinstance(param, ExplicitDepth) and min(config.depth_strides) == config.smooth_stride:
            lattice = tuple(param.grids[config.depth_strides.index(config.smooth_stride)].shape[-2:])
        prior = EdgeAwareSmoothness(videos, config.smooth_stride, config.smooth_edge, config.smooth_order, lattice)
    irls_start = config.irls_start
    if irls_start is None:  # with the bundle stage when there is one, else when the focal search ends
        irls_start = config.steps if config.bundle_steps > 0 else config.focal_search_steps
    state: dict[str, Tensor] = {}  # the previous step's IRLS weights of the pose fits (fixed sample only)
    gathered: dict[str, Any] = {}  # the flows and validities at the last sample pixels evaluated

    def evaluate(step: int, xy: Tensor, final: bool = False, poses: Tensor | None = None) -> dict[str, Tensor]:
        """The step's loss and residuals at sample pixels xy (N, 2); poses (F, 4, 4) camera-to-world: the bundle
        stage's free poses (None: every pair's pose in closed form from the depth, the first stage)."""
        ix, iy = xy[:, 0].long(), xy[:, 1].long()
        xy_p = xy.expand(num_pairs, -1, -1)
        if gathered.get("xy") is not xy:  # the flows at the sample: once for the fit's fixed sample, not every step
            gathered.update(xy=xy, values=(_pair_index(forward, ix, iy), _pair_index(backward, ix, iy),
                                           _pair_index(fvalid, ix, iy), _pair_index(bvalid, ix, iy)))  # fmt: skip
        fwd_s, bwd_s, fv_s, bv_s = gathered["values"]
        reweight = config.irls and step >= irls_start
        param.refresh()
        z_later = param.depth_at(pair_ids + 1, xy_p)
        xy_partner = xy_p + bwd_s
        inside = ((xy_partner >= 0) & (xy_partner <= bounds)).all(-1).to(torch.float32)
        z_partner = param.depth_at(pair_ids, xy_partner)
        weights = param.weight_at(pair_ids, xy_p) * bv_s * inside
        pose_irls = state.get("pose") if reweight and not final else None
        if pose_irls is not None and pose_irls.shape == weights.shape:
            weights = weights * pose_irls
        scores = None
        if focal.searching:
            k = search_pairs
            scores = (xy_p[:k], z_later[:k], xy_partner[:k], z_partner[:k], weights[:k], bwd_s[:k])
        K = focal(step, scores)
        later = lift(xy_p, z_later, K)
        if poses is None:
            rotation, translation, _ = pair_poses(later, lift(xy_partner, z_partner, K), weights)
        else:  # T_{t,t+1} = P_t⁻¹ P_{t+1}: camera t+1 -> camera t
            between = relative_pose(poses[:-1], poses[1:])
            rotation, translation = between[:, :3, :3], between[:, :3, 3]
        err_b = (move_project(later, rotation, translation, K) - xy_p - bwd_s).norm(dim=-1)
        own = lift(xy_p, param.depth_at(pair_ids, xy_p), K)
        inverse_rotation = rotation.transpose(-1, -2)
        inverse_translation = -(inverse_rotation @ translation[..., None])[..., 0]
        err_f = (move_project(own, inverse_rotation, inverse_translation, K) - xy_p - fwd_s).norm(dim=-1)
        mass = (fv_s.sum() + bv_s.sum()).clamp_min(1.0)
        delta = config.huber_delta_px
        w_f, w_b = torch.ones_like(err_f), torch.ones_like(err_b)
        if reweight:  # one robust scale for both directions of the adjacent pairs
            scale = config.irls_c * robust_scale(torch.cat([err_f, err_b]), torch.cat([fv_s, bv_s]))
            w_f, w_b = cauchy_weights(err_f, scale), cauchy_weights(err_b, scale)
            state["pose"] = w_b
            state["scale"] = scale
        robust_mass = ((fv_s * w_f).sum() + (bv_s * w_b).sum()).clamp_min(1.0)
        loss = ((_huber(err_f, delta) * fv_s * w_f).sum() + (_huber(err_b, delta) * bv_s * w_b).sum()) / robust_mass
        residual = ((err_f * fv_s).sum() + (err_b * bv_s).sum()) / mass
        relative = make_transform(rotation, translation)
        loss = loss * config.flow_weight
        poses_w = chain_relative_poses(relative) if poses is None else poses
        if gaps is not None and config.gap_weight > 0:
            n = xy.shape[0] if final or config.gap_points_per_pair is None else config.gap_points_per_pair
            loss = loss + config.gap_weight * _gap_loss(gaps, param, K, poses_w, xy[:n], ix[:n], iy[:n], delta,
                                                        reweight, config.irls_c)  # fmt: skip
        if reprojection is not None:
            loss = loss + config.track2d_weight * reprojection(param, K, poses_w, reweight)
        if prior is not None:
            loss = loss + config.smooth_weight * prior(param)
        terms = extra_terms if poses is None else bundle_terms
        if terms is not None:
            # the 3D terms shape depth and poses; they would also pull the focal towards a degenerate
            # (very wide) camera, so the focal is learnt from the 2D flow loss only
            loss = loss + terms(param, K.detach(), poses_w)
        per_pair = ((err_f * fv_s).sum(-1) + (err_b * bv_s).sum(-1)) / (fv_s.sum(-1) + bv_s.sum(-1)).clamp_min(1.0)
        out = {"loss": loss, "residual": residual, "K": K, "relative": relative, "per_pair": per_pair}
        if final:
            out.update(err_f=err_f, err_b=err_b, fv=fv_s, bv=bv_s)
        return out

    history: list[tuple[int, float]] = []
    best, since_best, stopped_early, step = math.inf, 0, False, 0
    initial = math.nan
    fixed_points = None if config.resample_points else sample_pixels(height, width, config.points_per_pair, generator)

    def sample_for_step() -> Tensor:
        """The step's sample pixels: the fit's fixed set, or a new draw (`resample_points`)."""
        return fixed_points if fixed_points is not None else sample_pixels(height, width, config.points_per_pair, generator)
    grids = list(param.grids) if isinstance(param, ExplicitDepth) else []
    levels = 1 if (config.coarse_to_fine and grids) else len(grids)
    level_best, level_since = math.inf, 0
    triangulated_at = None
    for step in range(config.steps):
        due = triangulated_at is None or (config.triangulate_every > 0 and step - triangulated_at >= config.triangulate_every
                                          and step + config.triangulate_every <= config.steps)  # fmt: skip
        if (config.triangulate_at is not None and due and step >= config.triangulate_at
                and isinstance(param, ExplicitDepth) and not focal.searching):  # fmt: skip
            with torch.no_grad():
                _restart_from_triangulation(param, evaluate(step, sample_pixels(height, width, None), final=True),
                                            forward, backward, fvalid, bvalid, config)  # fmt: skip
            moving = [p for p in parameters if config.triangulate_focal or p is not focal.log_focal]
            optimizer = torch.optim.Adam(moving, lr=config.refine_learning_rate)
            triangulated_at, best, since_best = step, math.inf, 0
        optimizer.zero_grad(set_to_none=True)
        terms = evaluate(step, sample_for_step())
        loss, value = terms["loss"], float(terms["residual"].detach())
        if not (math.isfinite(float(loss.detach())) and math.isfinite(value)):
            raise FitError(f"{what}: the fit's objective became non-finite at step {step} (degenerate geometry)")
        if step == 0:
            initial = value
        if step % 10 == 0:
            history.append((step, value))
            if progress is not None:
                progress(step, value)
        if value < config.target_residual_px:
            stopped_early = True
            break
        if levels < len(grids):  # coarse to fine: the next finer grid once this level's residual stalls
            if value < level_best * (1 - config.min_improvement):
                level_best, level_since = value, 0
            else:
                level_since += 1
            if level_since >= config.level_patience and not focal.searching:
                levels, level_best, level_since = levels + 1, math.inf, 0
                best, since_best = math.inf, 0
        if value < best * (1 - config.min_improvement):
            best, since_best = value, 0
        else:
            since_best += 1
            if since_best >= config.patience and not focal.searching and levels >= len(grids):
                stopped_early = True
                break
        _descend(optimizer, loss, parameters, frozen=grids[levels:])

    everything = sample_pixels(height, width, None)
    bundle: FreePoses | None = None
    bundle_steps = 0
    if config.bundle_steps > 0:  # second stage: the poses become free parameters (bundle adjustment)
        after_search = max(config.steps, config.focal_search_steps)
        with torch.no_grad():
            start = evaluate(after_search, everything, final=True)
        # the gauge is the middle frame: with frame 0 held, frame 0 was left the worst frame of the clip
        # (development seed 8: AbsRel 0.24 there against 0.12-0.16 elsewhere; 0.145 with the middle frame held)
        bundle = FreePoses(chain_relative_poses(start["relative"].to(torch.float64)).to(torch.float32),
                           anchor=num_frames // 2)  # fmt: skip
        camera = [bundle.correction] + ([] if K_fixed is not None else [focal.log_focal])
        # only the coarsest grids move (the finer ones keep the first stage's detail: no per-pixel drift)
        frozen = {id(g) for g in grids[config.bundle_depth_levels:]} if config.bundle_depth_levels is not None else set()
        moving = [p for p in param.parameters() if id(p) not in frozen]
        optimizer = torch.optim.Adam([{"params": moving, "lr": lr},
                                      {"params": camera, "lr": config.bundle_learning_rate}])  # fmt: skip
        # each frame's scale stays where the closed-form chain put it: the moving grids' per-frame mean is held
        # (small baselines leave it weakly determined once the poses are free: on development seed 1 the first
        # frames' log-scale drifted by 0.2 and the 3D flow aligned on frame 0 went from 5 % to 22 % of the extent)
        scaled = [g for g in grids if id(g) not in frozen]
        frame_means = [g.detach().mean(dim=(1, 2, 3)) for g in scaled]
        for bundle_steps in range(1, config.bundle_steps + 1):
            optimizer.zero_grad(set_to_none=True)
            terms = evaluate(after_search + bundle_steps, sample_for_step(), poses=bundle())
            loss, value = terms["loss"], float(terms["residual"].detach())
            if not (math.isfinite(float(loss.detach())) and math.isfinite(value)):
                raise FitError(f"{what}: the bundle adjustment's objective became non-finite at its step "
                               f"{bundle_steps} (degenerate geometry)")  # fmt: skip
            if bundle_steps % 10 == 0:
                history.append((step + 1 + bundle_steps, value))
                if progress is not None:
                    progress(step + 1 + bundle_steps, value)
            _descend(optimizer, loss, [*moving, *camera])
            with torch.no_grad():
                for g, mean in zip(scaled, frame_means):
                    g.sub_((g.mean(dim=(1, 2, 3)) - mean)[:, None, None, None])

    with torch.no_grad():
        final_poses = None if bundle is None else bundle()
        final = evaluate(config.steps, everything, final=True, poses=final_poses)  # poses and residuals from every pixel
        frame_ids = torch.arange(num_frames)
        depths = param.depth_at(frame_ids, everything.expand(num_frames, -1, -1)).reshape(num_frames, height, width)
        weights = param.weight_at(pair_ids, everything.expand(num_pairs, -1, -1)).reshape(pairs_shape)
        value = float(final["residual"])
        if not math.isfinite(value) or not torch.isfinite(depths).all():
            raise FitError(f"{what}: the fitted depth or residual is non-finite (degenerate geometry)")
        K = final["K"].to(torch.float32)
        if final_poses is None:
            extrinsics = chain_relative_poses(final["relative"].to(torch.float64)).to(torch.float32)
        else:
            extrinsics = relative_pose(final_poses[:1].to(torch.float64), final_poses.to(torch.float64)).to(torch.float32)
        K_norm = normalize_intrinsics(K, height, width).expand(num_frames, 3, 3)
        output = WindowOutput(
            depths=depths[None],
            surfaces=unproject(depths, K, normalized=False)[None],
            intrinsics=K_norm[None].contiguous(),
            extrinsics=extrinsics[None],
            weights=(weights * bvalid).clamp(0, 1)[None],
            intrinsics_source="supplied" if K_fixed is not None else "predicted",
        )
        dynamic = None
        if config.irls:  # pixels the rigid motion leaves unexplained (residual > irls_c σ): frame t+1 from pair t
            scale = config.irls_c * robust_scale(torch.cat([final["err_f"], final["err_b"]]), torch.cat([final["fv"], final["bv"]]))
            later = (final["err_b"] > scale) & (final["bv"] > 0.5)
            first = (final["err_f"][:1] > scale) & (final["fv"][:1] > 0.5)
            dynamic = torch.cat([first, later]).reshape(num_frames, height, width)
    steps_run = (step + 1 if not stopped_early else step) + bundle_steps
    history.append((steps_run, value))
    if progress is not None:
        progress(steps_run, value)
    return FittedWindow(
        output=output,
        residual_px=value,
        residual_per_pair=[float(r) for r in final["per_pair"]],
        initial_residual_px=initial,
        steps=steps_run,
        bundle_steps=bundle_steps,
        stopped_early=stopped_early,
        focal_px=float(K[0, 0]),
        focal_source=focal.source,
        seconds=time.perf_counter() - started,
        history=history,
        dynamic=dynamic,
        gaps=chosen if gaps is not None else [],
        levels=levels,
        triangulated_at=triangulated_at,
    )


def _descend(optimizer: torch.optim.Optimizer, loss: Tensor, parameters: list[Tensor], frozen: Any = ()) -> None:
    """One Adam step on `loss`: gradients of the `frozen` parameters dropped, non-finite gradients zeroed."""
    loss.backward()
    for p in frozen:
        p.grad = None
    for p in parameters:
        if p.grad is not None:
            torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)
    optimizer.step()


def _restart_from_triangulation(param: ExplicitDepth, current: dict[str, Tensor], forward: Tensor, backward: Tensor,
                                fvalid: Tensor, bvalid: Tensor, config: FitConfig) -> None:  # fmt: skip
    """Re-initialise the explicit depth from the closed-form triangulation (`egomono4d.fitting.triangulate`) of
    the adjacent flows chained over ≤ `triangulate_gap` frames with the fit's current K and poses (`current`:
    `evaluate(..., final=True)` on every pixel): per pixel, the triangulated inverse depth and the current one
    are averaged by their information (the current one counts `triangulate_prior` × the median information;
    triangulations more than 4× off the current inverse depth, or with a large equation error, count less or
    not at all), then smoothed by normalized convolution (`triangulate_sigma_px`)."""
    frames, height, width = forward.shape[0] + 1, forward.shape[1], forward.shape[2]
    everything = sample_pixels(height, width, None)
    depth = param.depth_at(torch.arange(frames), everything.expand(frames, -1, -1)).reshape(frames, height, width)
    extrinsics = chain_relative_poses(current["relative"].to(torch.float64))
    tri = triangulate_depth(forward, backward, fvalid, bvalid, current["K"], extrinsics,
                            max_gap=config.triangulate_gap, robust_px=config.huber_delta_px)  # fmt: skip
    fitted = 1.0 / depth
    plausible = (tri.inverse_depth > fitted / 4) & (tri.inverse_depth < fitted * 4)
    information = tri.information * plausible / (1 + (tri.rms_px / config.huber_delta_px) ** 2)
    observed = information[information > 0]
    if observed.numel() == 0:
        return
    prior = config.triangulate_prior * float(observed.median())
    inverse = (information * tri.inverse_depth + prior * fitted) / (information + prior)
    smoothed, _ = smooth_inverse_depth(inverse, information + prior, config.triangulate_sigma_px)
    param.set_depth(1.0 / smoothed.clamp_min(1e-6))


def _gap_loss(gaps: GapFlows, param: Any, K: Tensor, poses: Tensor, xy: Tensor, ix: Tensor, iy: Tensor,
              delta: float, reweight: bool, irls_c: float) -> Tensor:  # fmt: skip
    """Huber (pixels) of the flow of the gap pairs against the flow induced by the depth and the chained
    camera-to-world poses (F, 4, 4), both directions, at the sample pixels xy (N, 2) ((iy, ix) integer)."""
    src, dst = gaps.source, gaps.target
    xy_g = xy.expand(gaps.num_pairs, -1, -1)
    fwd, bwd = gaps.forward[:, iy, ix], gaps.backward[:, iy, ix]
    fv, bv = gaps.forward_valid[:, iy, ix], gaps.backward_valid[:, iy, ix]
    relative = torch.linalg.solve(poses[src], poses[dst])  # camera dst -> camera src: P_src⁻¹ P_dst
    rot, trans = relative[:, :3, :3], relative[:, :3, 3]
    inv_rot = rot.transpose(-1, -2)
    inv_trans = -(inv_rot @ trans[..., None])[..., 0]
    later = lift(xy_g, param.depth_at(dst, xy_g), K)
    earlier = lift(xy_g, param.depth_at(src, xy_g), K)
    err_b = (move_project(later, rot, trans, K) - xy_g - bwd).norm(dim=-1)
    err_f = (move_project(earlier, inv_rot, inv_trans, K) - xy_g - fwd).norm(dim=-1)
    w_f, w_b = torch.ones_like(err_f), torch.ones_like(err_b)
    if reweight:
        scale = irls_c * robust_scale(torch.cat([err_f, err_b]), torch.cat([fv, bv]))
        w_f, w_b = cauchy_weights(err_f, scale), cauchy_weights(err_b, scale)
    mass = ((fv * w_f).sum() + (bv * w_b).sum()).clamp_min(1.0)
    return ((_huber(err_f, delta) * fv * w_f).sum() + (_huber(err_b, delta) * bv * w_b).sum()) / mass


def _track_reprojection(
    config: FitConfig, track_xy: Tensor | None, track_visible: Tensor | None
) -> Callable[[Any, Tensor, Tensor], Tensor] | None:
    """FlowMap-style 2D track loss as f(param, K, camera-to-world poses (F, 4, 4)), or None.

    Every track point seen in frame a is lifted with frame a's depth, moved by the chained poses into
    every other frame b it is seen in (|a − b| ≤ `track_max_gap`) and projected; the loss is the Huber
    (`huber_delta_px`) of the pixel distance to its tracked position there, averaged over the (a, b, track)
    triples. Long frame gaps carry the parallax that adjacent flow lacks."""
    if config.track2d_weight <= 0 or track_xy is None or track_visible is None:
        return None
    txy = track_xy.to(torch.float32)
    vis = track_visible > 0.5
    frames = txy.shape[0]
    ids = torch.arange(frames)
    gap = (ids[:, None] - ids[None, :]).abs()
    max_gap = frames if config.track_max_gap is None else config.track_max_gap
    pair_ok = (gap > 0) & (gap <= max_gap)  # (b, a)
    # the (b, a, track) triples where the track is seen in both frames, b-major (tracks live over spans: on the
    # bench's clips 43 % of the F x F x N triples), evaluated alone instead of the dense F x F x N block, with
    # x/y/z as planes (3, M) so the per-frame rotations are wide products: 4x cheaper than the dense block
    b_idx, a_idx, n_idx = (vis[:, None, :] & vis[None, :, :] & pair_ok[..., None]).nonzero(as_tuple=True)
    if b_idx.numel() == 0:
        return None
    num_tracks = txy.shape[1]
    target = txy[b_idx, n_idx].T.contiguous()  # (2, M) the tracked position in frame b
    source = a_idx * num_tracks + n_idx  # column of (a, n) in the (3, F·N) world points
    per_b = torch.bincount(b_idx, minlength=frames).tolist()  # the triples of each frame b, contiguous
    pixels = txy.permute(2, 0, 1).reshape(2, -1)  # (2, F·N) x / y planes, frame-major

    def term(param: Any, K: Tensor, poses: Tensor, reweight: bool = False) -> Tensor:
        z = param.depth_at(ids, txy).reshape(-1)  # (F·N,)
        rot, trans = poses[:, :3, :3], poses[:, :3, 3]
        camera = torch.stack([(pixels[0] - K[0, 2]) / K[0, 0] * z, (pixels[1] - K[1, 2]) / K[1, 1] * z, z])
        world = torch.einsum("aij,jan->ian", rot, camera.reshape(3, frames, num_tracks)) + trans.T[:, :, None]
        chunks = world.reshape(3, -1).index_select(1, source).split(per_b, dim=1)  # (3, M) X, grouped by b
        in_b = torch.cat([rot[b].T @ (c - trans[b][:, None]) for b, c in enumerate(chunks) if c.shape[1]], 1)
        depth_b = in_b[2]  # R_b^T (X - t_b): the point in camera b
        clamped = depth_b.clamp_min(1e-6)
        dx = in_b[0] / clamped * K[0, 0] + K[0, 2] - target[0]
        dy = in_b[1] / clamped * K[1, 1] + K[1, 2] - target[1]
        error = torch.sqrt(dx * dx + dy * dy)  # (M,) pixels
        weight = (depth_b > 1e-6).to(torch.float32)
        if reweight:  # IRLS: tracks on moving bodies stop pulling the depth
            weight = weight * cauchy_weights(error, config.irls_c * robust_scale(error, weight))
        return (_huber(error, config.huber_delta_px) * weight).sum() / weight.sum().clamp_min(1.0)

    return term


def _extra_terms(
    config: FitConfig,
    forward: Tensor,
    backward: Tensor,
    fvalid: Tensor,
    bvalid: Tensor,
    track_xy: Tensor | None,
    track_visible: Tensor | None,
    height: int,
    width: int,
) -> Callable[[Any, Tensor, Tensor], Tensor] | None:
    """The `egomono4d.losses` terms (3D flow, 3D tracks) as f(param, K, extrinsics), or None.

    They take camera-space point maps; these are built at 1/`_LOSS_MAP_STRIDE` resolution (pixel
    centres of the coarse map in full-resolution pixels), the flows subsampled at those centres
    (normalized flow is resolution-free) — the losses sample the maps in normalized coordinates."""
    use_flow = config.flow3d_weight > 0
    use_tracks = config.track_weight > 0 and track_xy is not None and track_visible is not None
    if not (use_flow or use_tracks):
        return None
    from egomono4d.losses import flow_3d_loss, tracking_3d_loss

    stride = _LOSS_MAP_STRIDE
    h, w = max(2, height // stride), max(2, width // stride)
    sx, sy = width / w, height / h
    cols, rows = (torch.arange(w) + 0.5) * sx, (torch.arange(h) + 0.5) * sy
    grid_y, grid_x = torch.meshgrid(rows, cols, indexing="ij")
    xy_map = torch.stack([grid_x, grid_y], -1).reshape(-1, 2)
    frames = forward.shape[0] + 1
    scale = torch.tensor([float(width), float(height)])
    iy, ix = grid_y.long().reshape(-1), grid_x.long().reshape(-1)
    fwd_n = (forward[:, iy, ix] / scale).reshape(1, frames - 1, h, w, 2)
    bwd_n = (backward[:, iy, ix] / scale).reshape(1, frames - 1, h, w, 2)
    fv = fvalid[:, iy, ix].reshape(1, frames - 1, h, w)
    bv = bvalid[:, iy, ix].reshape(1, frames - 1, h, w)
    masks = torch.ones(1, frames, h, w)
    if use_tracks:
        xy_n = (track_xy.to(torch.float32) / scale)[None]
        vis = (track_visible > 0.5)[None]

    def terms(param: Any, K: Tensor, extrinsics: Tensor) -> Tensor:
        ids = torch.arange(frames)
        z = param.depth_at(ids, xy_map.expand(frames, -1, -1))
        surfaces = lift(xy_map.expand(frames, -1, -1), z, K).reshape(1, frames, h, w, 3)
        total = surfaces.new_zeros(())
        if use_flow:
            total = total + config.flow3d_weight * flow_3d_loss(surfaces, extrinsics[None], masks, fwd_n, bwd_n, fv, bv)
        if use_tracks:
            total = total + config.track_weight * tracking_3d_loss(surfaces, extrinsics[None], masks, xy_n, vis)
        return total

    return terms
