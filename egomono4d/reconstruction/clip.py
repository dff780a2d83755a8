"""`reconstruct_clip`: frames + flows → windows → batched window inference → Sim(3) stitching."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from .stitching import StitchConfig, stitch_windows
from .types import ClipReconstruction
from .windows import WindowPredictor, as_tensor, make_windows, predict_windows

__all__ = ["reconstruct_clip", "resolve_flows"]


def resolve_flows(frames: Any, flows: Any = None, flow_provider: Any = None) -> tuple[Any, Any]:
    """(forward, backward) pixel flows (T-1, H, W, 2) from a FlowResult-like object (`.forward`,
    `.backward`), a (forward, backward) pair, or a provider with `compute(frames) -> FlowResult`.

    A single-frame clip needs no flow (empty arrays are returned).
    """
    frames_t = as_tensor("frames", frames)
    if frames_t.ndim != 4:
        raise ValueError(f"frames must have shape (T, H, W, 3), got {tuple(frames_t.shape)}")
    num_frames, height, width = frames_t.shape[:3]
    if flows is not None and flow_provider is not None:
        raise ValueError("give either flows or flow_provider, not both")
    if flows is None and flow_provider is None:
        if num_frames == 1:
            empty = torch.zeros(0, height, width, 2)
            return empty, empty
        raise ValueError(f"a clip of {num_frames} frames needs flows=... or flow_provider=...")
    if flow_provider is not None:
        if not callable(getattr(flow_provider, "compute", None)):
            raise TypeError(f"flow_provider {type(flow_provider).__name__} has no compute(frames) method")
        flows = flow_provider.compute(frames)
    if hasattr(flows, "forward") and hasattr(flows, "backward") and not isinstance(flows, (tuple, list)):
        return flows.forward, flows.backward
    if isinstance(flows, (tuple, list)) and len(flows) == 2:
        return flows[0], flows[1]
    raise TypeError(f"flows must be a FlowResult or a (forward, backward) pair, got {type(flows).__name__}")


def reconstruct_clip(
    frames: Any,
    predictor: WindowPredictor,
    *,
    flows: Any = None,
    flow_provider: Any = None,
    extras: Mapping[str, Any] | None = None,
    window: int = 4,
    overlap: int = 1,
    windows_per_batch: int = 8,
    device: torch.device | str | None = None,
    config: StitchConfig | None = None,
) -> ClipReconstruction:
    """Reconstruct a whole clip in one world frame (frame 0 = identity).

    frames: (T, H, W, 3) uint8 (or float in [0, 1]); flows: pixel flows as a FlowResult or a
    (forward, backward) pair of (T-1, H, W, 2) arrays, or flow_provider to compute them; extras:
    per-frame (T, ...) / per-pair (T-1, ...) arrays the predictor takes (e.g.
    `ProvidedDepthPredictor.clip_extras(depth, K)`). Windows of `window` frames overlapping by
    `overlap` (`plan_windows`), `windows_per_batch` windows per forward call; T ≤ window is a single
    window of T frames (T = 1: identity pose, confidence 1).
    """
    forward, backward = resolve_flows(frames, flows, flow_provider)
    batch = make_windows(frames, forward, backward, window=window, overlap=overlap, extras=extras)
    outputs = predict_windows(predictor, batch, windows_per_batch=windows_per_batch, device=device)
    return stitch_windows(outputs, batch.windows, config=config)
