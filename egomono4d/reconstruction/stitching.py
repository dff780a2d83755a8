"""Sim(3) stitching of per-window predictions into one clip (the reference demo's sliding-window alignment).

For windows in clip order (as `egomono4d.geometry.plan_windows` plans them), each WindowOutput holds
depths, camera-space surfaces, normalized K, window-relative camera-to-world poses (window frame 0 =
identity) and pair confidences. Window 0 defines the world frame and the scale. For every later window:
  1. its points in its own frame-0 coordinates, `P = T_window(f) · surfaces(f)`, on the frames it shares
     with what was stitched so far (the overlap, ≥ 1 frame) are aligned to the stitched world points of
     those frames by a confidence-weighted Umeyama fit (`weighted_umeyama`): x_world ≈ s R P + t;
  2. its depths are multiplied by s, its new frames' points mapped by (s, R, t), and its poses composed
     with the Sim(3): `[s R, t] · T_window(f)` decomposed into scale · rigid pose (rotation blocks
     re-orthonormalized by SVD);
  3. its flying masks are OR-ed into the overlap frames; its new frames are appended (depth, K, pose,
     confidence, flying mask, world points); the overlap frames keep the earlier window's values.
Finally each frame's camera-to-world pose is re-solved by weighted Procrustes from its camera-space
points (unproject of the scaled depth with its K) to its world points, weighted by 1 − flying (where
that fit is degenerate the composed pose of step 2 is kept; frame 0 keeps window 0's frame-0 pose,
the identity, exactly).

Deliberate differences from the reference (`inference_demo.py` / `inference_video.py`):
  * the scale is applied to the stored depths (inference_video.py multiplies a stale variable, so its
    stored depths miss the scale);
  * the alignment weights are the stitched confidence of the overlap frames (as the reference) times
    1 − flying of both the stitched frame and the new window (the reference keeps flying pixels) and
    0 for non-finite points; if those weights leave the fit degenerate, it is retried with uniform
    weights on the finite points, and the window is flagged;
  * the final pose re-solve is weighted by 1 − flying (inference_demo.py; inference_video.py is
    unweighted) and falls back to the composed pose where degenerate;
  * the 3D noise filter of the demo never runs there (swapped argument); it is not reproduced;
  * frame 0 of the clip gets confidence 1 (the reference keeps T−1 confidences, none for frame 0);
  * every window records its Sim(3) and overlap residual and a drift flag (the reference has none).

Drift rule (per clip, after stitching): with r_k = residual_k / scene_extent for windows k ≥ 1,
window k is flagged when r_k > `drift_max_relative` (absolute bound), or when
r_k > `drift_min_relative` and r_k > median(r) + `drift_mad_k` · 1.4826 · MAD(r) (robust outlier among
the clip's windows; used only with ≥ 3 aligned windows), or when its Umeyama fit was not valid.
scene_extent is the diagonal of the 1%–99% per-axis quantile box of the non-flying world points.

Flying pixels are detected on each window's raw depths (before the scale) with
`flying_pixel_mask(depth, fly_threshold, relative=fly_relative)`: by default the scale-free rule
|∇d| / d > fly_threshold (a window and the same window scaled by 10 get the same mask); with
`fly_relative=False` the reference's absolute |∇depth| threshold (0.03 in the demo).

Metric windows (`fixed_scale=True`, provided depth): every window is placed by a weighted rigid fit
(Procrustes, scale 1 by construction) instead of Umeyama, so the depths are never rescaled.
Given `sims` (world-from-window Sim(3)s, e.g. from the global pose graph of
`egomono4d.reconstruction.refine`), no per-window fit is made: each window is placed by its Sim(3)
and the overlap residual is measured for that placement.
Per-pixel work runs in the window outputs' dtype (float32 or float64); the Sim(3)s and poses are
composed in float64; outputs have the dtype of the window outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egomono4d.geometry import (
    all_finite,
    decompose_sim3,
    denormalize_intrinsics,
    flying_pixel_mask,
    make_transform,
    unproject,
    weighted_procrustes,
    weighted_umeyama,
)
from egomono4d.model.output import WindowOutput

from .types import ClipReconstruction, WindowAlignment

__all__ = ["StitchConfig", "composed_pose", "frame_owners", "scene_extent", "stitch_windows", "validate_windows",
           "window_flying"]

_MAX_QUANTILE_POINTS = 200_000
_EXTENT_CHUNK = 1 << 21  # points per pass of `scene_extent` over a clip's kept points
_RESOLVE_CHUNK_POINTS = 1 << 18  # points per batch of the final per-frame pose fits (cache-sized)


@dataclass(frozen=True)
class StitchConfig:
    """Controls of `stitch_windows` (thresholds documented in the module docstring).

    fly_threshold:       |∇depth| / depth (relative, default) or |∇depth| per pixel (absolute) above
                         which a pixel is flying
    fly_relative:        scale-free relative rule (default) or the reference's absolute rule
    fixed_scale:         the windows are metric: place them by rigid fits (scale 1), never rescale depth
    drift_mad_k:         k of the median + k·MAD outlier rule on relative residuals
    drift_min_relative:  relative residuals below this are never outliers (noise floor)
    drift_max_relative:  relative residuals above this are always flagged
    resolve_poses:       re-solve each frame's pose by Procrustes at the end (reference behaviour)
    """

    fly_threshold: float = 0.03
    fly_relative: bool = True
    fixed_scale: bool = False
    drift_mad_k: float = 5.0
    drift_min_relative: float = 2e-3
    drift_max_relative: float = 2e-2
    resolve_poses: bool = True

    def __post_init__(self) -> None:
        if not self.fly_threshold >= 0:
            raise ValueError(f"StitchConfig.fly_threshold={self.fly_threshold!r}: must be >= 0")
        if not self.drift_mad_k > 0:
            raise ValueError(f"StitchConfig.drift_mad_k={self.drift_mad_k!r}: must be > 0")
        if not 0 <= self.drift_min_relative <= self.drift_max_relative:
            raise ValueError(
                f"StitchConfig: need 0 <= drift_min_relative ({self.drift_min_relative}) <= "
                f"drift_max_relative ({self.drift_max_relative})"
            )


def validate_windows(windows: Sequence[tuple[int, int]], num_frames: int | None = None) -> int:
    """Check a window plan is stitchable and return the clip length T.

    Windows must start at 0, move forward (start and stop strictly increasing), overlap their
    predecessor by at least one frame, and the last must end at T (= num_frames if given).
    """
    if len(windows) == 0:
        raise ValueError("windows is empty: nothing to stitch")
    first = windows[0]
    if first[0] != 0 or first[1] <= 0:
        raise ValueError(f"windows[0] must start at frame 0 and be non-empty, got {tuple(first)}")
    for k in range(1, len(windows)):
        (s0, e0), (s1, e1) = windows[k - 1], windows[k]
        if not (s1 > s0 and e1 > e0 and e1 > s1):
            raise ValueError(f"windows[{k}]={(s1, e1)} must start and end after windows[{k - 1}]={(s0, e0)}")
        if s1 >= e0:
            raise ValueError(
                f"windows[{k}]={(s1, e1)} does not overlap windows[{k - 1}]={(s0, e0)}: stitching needs "
                "at least one shared frame (overlap >= 1)"
            )
    total = int(windows[-1][1])
    if num_frames is not None and total != num_frames:
        raise ValueError(f"the last window ends at frame {total} but the clip has {num_frames} frames")
    return total


def scene_extent(points: Tensor, mask: Tensor | None = None) -> float:
    """Diagonal of the 1%–99% per-axis quantile box of points (..., 3) (finite, mask True); 0 if none.

    Above `_MAX_QUANTILE_POINTS` kept points, every ceil(n / max)-th kept point (in memory order) is used. The
    kept points are found `_EXTENT_CHUNK` points at a time, so a clip's extent needs no index of all its pixels
    (8 bytes per pixel per frame: the stitching's largest transient before).
    """
    flat = points.reshape(-1, 3)
    keep = mask.reshape(-1) if mask is not None else None
    if not all_finite(flat):
        finite = torch.isfinite(flat).all(-1)
        keep = finite if keep is None else keep & finite
    count = flat.shape[0] if keep is None else int(keep.sum())
    if count == 0:
        return 0.0
    step = -(-count // _MAX_QUANTILE_POINTS) if count > _MAX_QUANTILE_POINTS else 1
    if keep is None:
        sample = flat[::step]
    else:
        picks, seen = [], 0  # kept points of global rank 0, step, 2·step, ...
        for a in range(0, flat.shape[0], _EXTENT_CHUNK):
            chunk = keep[a:a + _EXTENT_CHUNK]
            if chunk.device.type == "cpu":  # numpy's flatnonzero: the same indices, several times faster than torch's
                index = torch.from_numpy(np.flatnonzero(chunk.numpy()))
            else:
                index = chunk.nonzero().squeeze(-1)
            picks.append(index[-seen % step::step] + a)  # from the chunk's first rank r with (seen + r) % step == 0
            seen += index.shape[0]
        sample = flat[torch.cat(picks)]
    high, low = _quantiles(sample.to(torch.float64), (0.99, 0.01))
    return float(torch.linalg.norm(high - low))


def _quantiles(values: Tensor, levels: Sequence[float]) -> list[Tensor]:
    """torch.quantile(values, level, dim=0) ('linear' interpolation) of (N, C) values for each level, by one
    selection (`np.partition` at every order statistic needed, per column) instead of a full sort."""
    n = values.shape[0]
    positions = [level * (n - 1) for level in levels]
    ranks = sorted({int(p // 1) for p in positions} | {-int(-p // 1) for p in positions})
    part = np.partition(np.ascontiguousarray(values.detach().cpu().numpy().T), ranks, axis=1)  # (C, N)
    out = []
    for p in positions:
        low, high = int(p // 1), -int(-p // 1)
        v_low, v_high = torch.from_numpy(part[:, low].copy()), torch.from_numpy(part[:, high].copy())
        out.append(torch.lerp(v_low, v_high, p - low).to(values.device))
    return out


def _place(T: Tensor, points: Tensor) -> Tensor:
    """`transform_points(T, points)` for T (F, 4, 4) and points (F, ..., 3), or T (4, 4) and points (..., 3): per
    matrix one (3 × 3)·(3 × N) product on the points' transposed view (a few times faster on CPU than the
    per-point einsum for whole frames; the same products, equal to it within float rounding)."""
    dtype = torch.promote_types(T.dtype, points.dtype)
    T, points = T.to(dtype), points.to(dtype)
    flat = points.reshape(-1, 3) if T.ndim == 2 else points.reshape(T.shape[0], -1, 3)
    out = (T[..., :3, :3] @ flat.transpose(-1, -2) + T[..., :3, 3:]).transpose(-1, -2)
    return out.reshape(points.shape)


def _split(window_outputs: WindowOutput | Sequence[WindowOutput]) -> list[WindowOutput]:
    """One WindowOutput (batch 1) per window, in order."""
    if isinstance(window_outputs, WindowOutput):
        window_outputs = [window_outputs]
    singles: list[WindowOutput] = []
    for out in window_outputs:
        if not isinstance(out, WindowOutput):
            raise TypeError(f"window_outputs must be WindowOutput objects, got {type(out).__name__}")
        if out.depths.ndim != 4:
            raise ValueError(
                f"window_outputs[{len(singles)}]: depths must have shape (B, F, H, W), got {tuple(out.depths.shape)}"
            )
        # a batch of one is kept as it is (its lazily made tensors, e.g. derived surfaces, are made once)
        singles.extend([out] if out.depths.shape[0] == 1 else (out.select(b) for b in range(out.depths.shape[0])))
    return singles


def _check_output(k: int, out: WindowOutput, frames: int, hw: tuple[int, int] | None) -> tuple[int, int]:
    if out.depths.ndim != 4:
        raise ValueError(f"window {k}: depths must have shape (1, F, H, W), got {tuple(out.depths.shape)}")
    h, w = out.depths.shape[-2:]
    expected = {
        "depths": (1, frames, h, w),
        "surfaces": (1, frames, h, w, 3),
        "intrinsics": (1, frames, 3, 3),
        "extrinsics": (1, frames, 4, 4),
        "weights": (1, frames - 1, h, w),
    }
    if out.surfaces_derived:  # derived from depths and K, so of their shape: not made just to be checked
        del expected["surfaces"]
    for name, shape in expected.items():
        got = tuple(getattr(out, name).shape)
        if got != shape:
            raise ValueError(f"window {k}: {name} has shape {got}, expected {shape} (window of {frames} frames)")
    if hw is not None and (h, w) != hw:
        raise ValueError(f"window {k}: image size {(h, w)} differs from window 0's {hw}")
    return h, w


def _drift_flags(relative: list[float], fit_valid: list[bool], config: StitchConfig) -> list[bool]:
    flags = [not valid for valid in fit_valid]
    flags[0] = False
    aligned = relative[1:]
    if not aligned:
        return flags
    values = torch.tensor(aligned, dtype=torch.float64)
    outlier_bound = float("inf")
    if len(aligned) >= 3:
        median = values.median()
        mad = (values - median).abs().median()
        outlier_bound = float(median + config.drift_mad_k * 1.4826 * mad)
    for k, r in enumerate(aligned, start=1):
        if r > config.drift_max_relative or (r > config.drift_min_relative and r > outlier_bound):
            flags[k] = True
    return flags


def window_flying(outputs: Sequence[WindowOutput], config: StitchConfig) -> list[Tensor]:
    """Per window (F, H, W) bool flying masks of its raw depths by `config`'s rule (module docstring), in the
    outputs' dtype; what `stitch_windows` computes when it is not given them."""
    return [flying_pixel_mask(o.depths[0], config.fly_threshold, relative=config.fly_relative) for o in outputs]


def frame_owners(windows: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
    """(window, frame within it) of each clip frame's stitched values: the first window that has the frame."""
    owners: list[tuple[int, int]] = []
    for k, (start, stop) in enumerate(windows):
        owners.extend((k, f - start) for f in range(len(owners), stop))
    return owners


def composed_pose(sim: Tensor, extrinsics: Tensor) -> Tensor:
    """Camera-to-world rigid poses (..., 4, 4) float64 of a window's frames placed by its Sim(3) `sim` (4, 4):
    `sim · T_window(f)` (extrinsics (..., 4, 4)) decomposed into scale · rigid pose (the scale goes to the depths)."""
    _, rotation, translation = decompose_sim3(sim.to(torch.float64) @ extrinsics.to(torch.float64))
    return make_transform(rotation, translation)


def stitch_windows(
    window_outputs: WindowOutput | Sequence[WindowOutput],
    windows: Sequence[tuple[int, int]],
    *,
    config: StitchConfig | None = None,
    num_frames: int | None = None,
    sims: Tensor | Sequence[Tensor] | None = None,
    flying: Sequence[Tensor] | None = None,
    poses: Tensor | None = None,
) -> ClipReconstruction:
    """Stitch per-window outputs (in `windows` order) into one `ClipReconstruction` (see module docstring).

    window_outputs: a WindowOutput batched over the windows (B = len(windows)) or a sequence of
    WindowOutputs whose batches, concatenated, are the windows. windows: (start, stop) per window.
    sims: optional (N, 4, 4) world-from-window Sim(3)s [[s R, t], [0, 1]] (window 0 = identity) that
    place the windows instead of the greedy overlap fits. flying: optional per-window (F, H, W) bool
    masks (`window_flying(outputs, config)`, when the caller has them already). poses: optional (T, 4, 4)
    camera-to-world poses (with `sims` only; e.g. the refinement's frame poses) that replace the composed
    ones: each frame's world points are its scaled surface mapped by that pose (the overlap residuals
    still measure the windows' placement by `sims`), and no per-frame re-solve is made.
    """
    config = config or StitchConfig()
    windows = [(int(s), int(e)) for s, e in windows]
    total = validate_windows(windows, num_frames)
    outputs = _split(window_outputs)
    if len(outputs) != len(windows):
        raise ValueError(f"got {len(outputs)} window outputs for {len(windows)} windows")
    if sims is not None:
        sims = torch.stack([torch.as_tensor(m, dtype=torch.float64) for m in sims])
        if tuple(sims.shape) != (len(windows), 4, 4) or not all_finite(sims):
            raise ValueError(f"sims must be {len(windows)} finite 4x4 Sim(3) matrices, got shape {tuple(sims.shape)}")
    if poses is not None:
        poses = torch.as_tensor(poses, dtype=torch.float64)
        if sims is None or tuple(poses.shape) != (total, 4, 4) or not all_finite(poses):
            raise ValueError(f"poses must be {total} finite 4x4 camera-to-world poses given with sims, "
                             f"got shape {tuple(poses.shape)}{'' if sims is not None else ' without sims'}")
    if flying is not None and len(flying) != len(windows):
        raise ValueError(f"got {len(flying)} flying masks for {len(windows)} windows")
    out_dtype = outputs[0].depths.dtype
    # per-pixel work in the outputs' precision (float64 stays float64), small matrices in float64
    dtype = out_dtype if out_dtype in (torch.float32, torch.float64) else torch.float32
    device = outputs[0].depths.device
    f64 = torch.float64

    hw = _check_output(0, outputs[0], windows[0][1] - windows[0][0], None)
    height, width = hw
    depth_t = torch.empty(total, height, width, dtype=dtype, device=device)  # scaled z-depth
    k_norm = torch.empty(total, 3, 3, dtype=f64, device=device)  # normalized K
    pose_t = torch.empty(total, 4, 4, dtype=f64, device=device)  # composed camera-to-world
    conf_t = torch.empty(total, height, width, dtype=dtype, device=device)
    fly_t = torch.empty(total, height, width, dtype=torch.bool, device=device)
    world_t = torch.empty(total, height, width, 3, dtype=dtype, device=device)
    records: list[dict] = []
    # with `poses`, world_t follows them; the overlap fit / residual needs the frames' points as placed by
    # the windows' Sim(3)s: kept for the frames a later window shares (the overlap frames only)
    shared_later = {f for k in range(1, len(windows)) for f in range(windows[k][0], windows[k - 1][1])}
    placed: dict[int, Tensor] = {}

    for k, ((start, stop), out) in enumerate(zip(windows, outputs)):
        frames = stop - start
        _check_output(k, out, frames, hw)
        o = out.to(device=device, dtype=dtype)  # itself when already there: derived surfaces are not made again
        depth = o.depths[0]
        surfaces = o.frame_surfaces(slice(None))  # this window's only: released with the next window
        if flying is None:
            fly = flying_pixel_mask(depth, config.fly_threshold, relative=config.fly_relative)
        else:
            fly = torch.as_tensor(flying[k], device=device)
            if tuple(fly.shape) != (frames, height, width) or fly.dtype != torch.bool:
                raise ValueError(f"flying[{k}]: expected a ({frames}, {height}, {width}) bool mask, "
                                 f"got {tuple(fly.shape)} {fly.dtype}")
        local_conf = torch.cat([torch.ones_like(depth[:1]), o.weights[0]], dim=0)  # local frame 0: no pair

        if k == 0:
            overlap = 0
            fit_valid, residual = True, 0.0
            sim = torch.eye(4, dtype=f64, device=device)
        else:
            overlap = windows[k - 1][1] - start
            shared = slice(start, start + overlap)
            # window frame-0 coordinates of the overlap frames: T_window(f) · surfaces(f)
            src = _place(o.extrinsics[0, :overlap], surfaces[:overlap]).reshape(-1, 3)
            dst = (world_t[shared] if poses is None else torch.stack([placed[f] for f in range(start, start + overlap)])
                   ).reshape(-1, 3)
            weight = (conf_t[shared] * ~(fly_t[shared] | fly[:overlap])).reshape(-1)
            finite = None  # None: every point is finite (the common case, one reduction per tensor)
            if not all_finite(src, dst):
                finite = torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1)
            if finite is not None or not all_finite(weight):
                usable = torch.isfinite(weight) if finite is None else finite & torch.isfinite(weight)
                weight = torch.where(usable, weight, torch.zeros_like(weight))
            if sims is not None:
                sim, fit_valid = sims[k].to(device), True
            else:
                fitter = weighted_procrustes if config.fixed_scale else weighted_umeyama
                fit = fitter(src, dst, weight)
                fit_valid = bool(fit.valid)  # False also when the uniform retry below succeeds: flagged
                if not fit_valid:
                    weight = torch.ones_like(weight) if finite is None else finite.to(dtype)
                    fit = fitter(src, dst, weight)
                sim = fit.matrix.to(f64)
            err = ((_place(sim.to(dtype), src) - dst) ** 2).sum(-1)
            err = torch.where(weight > 0, err, torch.zeros_like(err))
            residual = float(torch.sqrt((weight * err).sum().double() / weight.sum().double().clamp_min(1e-300)))
            fly_t[shared] |= fly[:overlap]

        scale, rotation, translation = decompose_sim3(sim)
        new = slice(start + overlap, stop)
        depth_t[new] = depth[overlap:] * scale.to(dtype)
        k_norm[new] = o.intrinsics[0, overlap:].to(f64)
        pose_t[new] = composed_pose(sim, o.extrinsics[0, overlap:])
        conf_t[new] = local_conf[overlap:]
        fly_t[new] = fly[overlap:]
        # world points in one pass per frame: the surfaces mapped by the composed matrix (sim · T_window(f))
        placement = sim @ o.extrinsics[0, overlap:].to(f64)
        if poses is None:
            world_t[new] = _place(placement.to(dtype), surfaces[overlap:])
        else:
            scaled = poses[new].clone()
            scaled[:, :3, :3] *= scale.to(f64)
            world_t[new] = _place(scaled.to(dtype), surfaces[overlap:])
            for f in range(start + overlap, stop):
                if f in shared_later:
                    placed[f] = _place(placement[f - start - overlap].to(dtype), surfaces[f - start])
        records.append(
            {
                "start": start,
                "stop": stop,
                "overlap": overlap,
                "scale": float(scale),
                "rotation": rotation.cpu().tolist(),
                "translation": translation.cpu().tolist(),
                "residual": residual,
                "fit_valid": fit_valid,
            }
        )

    if poses is not None:
        pose_t = poses.to(device)
    elif config.resolve_poses:
        # per-frame fits, a few frames at a time so each fit's passes over the points stay in cache
        step = max(1, _RESOLVE_CHUNK_POINTS // (height * width))
        resolved, valid = [], []
        for first in range(0, total, step):
            chunk = slice(first, first + step)
            cam = unproject(depth_t[chunk], k_norm[chunk].to(dtype), normalized=True).flatten(1, 2)
            fit = weighted_procrustes(cam, world_t[chunk].flatten(1, 2), (~fly_t[chunk]).flatten(1).to(dtype))
            resolved.append(fit.matrix.to(f64))
            valid.append(fit.valid)
        keep = ~torch.cat(valid)
        keep[0] = True  # frame 0 defines the world frame: its pose stays the window's (identity)
        pose_t = torch.where(keep[:, None, None], pose_t, torch.cat(resolved))

    extent = scene_extent(world_t, ~fly_t)
    relative = [r["residual"] / extent if extent > 0 else 0.0 for r in records]
    flags = _drift_flags(relative, [r["fit_valid"] for r in records], config)
    alignments = [
        WindowAlignment(**r, relative_residual=rel, drift=flag) for r, rel, flag in zip(records, relative, flags)
    ]
    return ClipReconstruction(
        depths=depth_t.to(out_dtype),
        intrinsics_normalized=k_norm.to(out_dtype),
        intrinsics_pixels=denormalize_intrinsics(k_norm, height, width).to(out_dtype),
        extrinsics=pose_t.to(out_dtype),
        confidence=conf_t.to(out_dtype),
        flying=fly_t,
        world_points=world_t.to(out_dtype),
        windows=alignments,
        scene_extent=extent,
    )
