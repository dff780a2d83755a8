"""`fit_clip`: a whole clip fitted window by window (`FitPredictor` over `egomono4d.reconstruction`'s windows)
and stitched into one `FitResult`. The per-window fit itself is `fit.fit_window`."""

from __future__ import annotations

import math
import time
from typing import Any

import torch

from egomono4d.geometry import plan_windows
from egomono4d.reconstruction import make_windows, predict_windows, stitch_windows
from egomono4d.reconstruction.windows import as_tensor

from .config import FitConfig, FitError
from .fit import FitResult, Progress
from .predictor import FitPredictor


def _flows(flows: Any) -> tuple[Any, Any, Any, Any]:
    """(forward, backward, forward_valid | None, backward_valid | None) of a FlowResult or a pair/quad."""
    if hasattr(flows, "forward") and hasattr(flows, "backward") and not isinstance(flows, (tuple, list)):
        return flows.forward, flows.backward, getattr(flows, "forward_valid", None), getattr(flows, "backward_valid", None)
    if isinstance(flows, (tuple, list)) and len(flows) in (2, 4):
        return (*flows, None, None) if len(flows) == 2 else tuple(flows)
    raise TypeError(f"flows must be a FlowResult or (forward, backward[, forward_valid, backward_valid]), got {type(flows).__name__}")


def fit_clip(
    frames: Any,
    flows: Any,
    *,
    config: FitConfig | None = None,
    intrinsics_pixels: Any = None,
    network: torch.nn.Module | None = None,
    tracks: Any = None,
    initial_depth: Any = None,
    progress: Progress | None = None,
    stitch: Any = None,
    key: str = "clip",
) -> FitResult:
    """Fit a clip of T ≥ 2 frames and return its `FitResult` (reconstruction = `ClipReconstruction`).

    frames (T, H, W, 3) uint8 or float in [0, 1]; flows: a `FlowResult` (pixels, with validity) or
    (forward, backward[, forward_valid, backward_valid]); intrinsics_pixels: (3, 3) pixel K held
    fixed (None: FlowMap's focal search); network: the EgoMono4D network of a network fit; tracks: a
    `Tracks2D` (positions (T, N, 2) pixels, visible (T, N)) for the track loss; initial_depth (T, H, W) > 0:
    the explicit depth's start (any scale; e.g. `egomono4d.fitting.bootstrap.prior_depth`), else a constant;
    stitch: `StitchConfig` of the chunked path and the single-window assembly.
    """
    config = config or FitConfig()
    started = time.perf_counter()
    frames_t = as_tensor("frames", frames)
    if frames_t.ndim != 4 or frames_t.shape[-1] != 3:
        raise ValueError(f"frames must have shape (T, H, W, 3), got {tuple(frames_t.shape)}")
    num_frames, _height, _width = frames_t.shape[:3]
    if num_frames < 2:
        raise FitError(f"{key}: a fit needs at least 2 frames, got {num_frames}")
    forward, backward, fvalid, bvalid = _flows(flows)
    extras: dict[str, Any] = {}
    if fvalid is not None:
        extras["forward_valid"] = as_tensor("forward_valid", fvalid).to(torch.float32)
    if bvalid is not None:
        extras["backward_valid"] = as_tensor("backward_valid", bvalid).to(torch.float32)
    if intrinsics_pixels is not None:
        K = as_tensor("intrinsics_pixels", intrinsics_pixels).to(torch.float32)
        extras["intrinsics_pixels"] = K.expand(num_frames, 3, 3) if K.ndim == 2 else K
    if tracks is not None:
        extras["track_xy"] = as_tensor("tracks.positions", tracks.positions).to(torch.float32)
        extras["track_visible"] = as_tensor("tracks.visible", tracks.visible).to(torch.float32)
    if initial_depth is not None:
        extras["initial_depth"] = as_tensor("initial_depth", initial_depth).to(torch.float32)
    predictor = FitPredictor(config, network=network, progress=progress, key=key)
    if num_frames <= config.max_frames:
        plan = [(0, num_frames)]
    else:
        plan = plan_windows(num_frames, config.max_frames, config.chunk_overlap)
    batch = make_windows(frames_t, forward, backward, windows=plan, extras=extras)
    outputs = predict_windows(predictor, batch, windows_per_batch=1)
    kwargs = {} if stitch is None else {"config": stitch}
    reconstruction = stitch_windows(outputs, batch.windows, **kwargs)
    fits = predictor.fits
    frames_per = [stop - start for start, stop in batch.windows]
    residual = sum(f.residual_px * n for f, n in zip(fits, frames_per)) / max(1, sum(frames_per))
    per_pair: list[float] = [math.nan] * (num_frames - 1)
    for f, (start, _stop) in zip(fits, batch.windows):
        for i, r in enumerate(f.residual_per_pair):
            per_pair[start + i] = r if math.isnan(per_pair[start + i]) else per_pair[start + i]
    dynamic = None
    if all(f.dynamic is not None for f in fits):
        dynamic = torch.zeros(num_frames, _height, _width, dtype=torch.bool)
        for f, (start, stop) in zip(fits, batch.windows):
            dynamic[start:stop] |= f.dynamic
    return FitResult(
        reconstruction=reconstruction,
        dynamic=dynamic,
        residual_px=float(residual),
        residual_per_pair=per_pair,
        steps=sum(f.steps for f in fits),
        focal_px=float(reconstruction.intrinsics_pixels[0, 0, 0]),
        focal_source=fits[0].focal_source,
        seconds=time.perf_counter() - started,
        windows=list(batch.windows),
        problems=[
            {"start": s, "stop": e, "residual_px": f.residual_px, "initial_residual_px": f.initial_residual_px,
             "steps": f.steps, "stopped_early": f.stopped_early, "focal_px": f.focal_px, "seconds": f.seconds,
             "gaps": f.gaps, "levels": f.levels, "bundle_steps": f.bundle_steps}
            for f, (s, e) in zip(fits, batch.windows)
        ],
    )
