"""Optical-flow providers behind one interface, chosen by a typed `FlowConfig`.

Every provider returns a `FlowResult` in pixels (docs/conventions.md): `forward[t]` frame t → t+1,
`backward[t]` frame t+1 → t, with forward-backward validity and the reference's photometric
masks. `get_flow_provider(cfg)` picks the implementation from `cfg.name`:

- "dis":    OpenCV DIS (Kroeger et al. 2016), CPU, no weights; the default.
- "gmflow": `egomono4d.model.GMFlow` (the reference's flow network), needs weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import cv2
import numpy as np
import torch

from .consistency import forward_backward_valid
from .flow_result import FlowResult
from .frames import as_clip_list, as_frames, uniform_frame_notes

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass
class FlowConfig:
    """Which flow provider to use and how.

    name:             "dis" (default, CPU, no weights) or "gmflow" (needs `weights`)
    dis_preset:       DIS preset, "ultrafast" | "fast" | "medium"
    fb_alpha, fb_beta: forward-backward check |f + b|² < alpha (|f|² + |b|²) + beta (beta in px²)
    photometric_power: exponent of the reference's mask (1 - max|ΔRGB|)^power (8 in the reference)
    num_threads:      cv2.setNumThreads value set when the provider is built (None: leave OpenCV's);
                      set 1 inside a worker that is given one CPU
    weights:          GMFlow checkpoint (.pth / .pt loaded with weights_only=True, or .safetensors)
    device:           torch device of GMFlow
    """

    name: Literal["dis", "gmflow"] = "dis"
    dis_preset: Literal["ultrafast", "fast", "medium"] = "medium"
    fb_alpha: float = 0.01
    fb_beta: float = 0.5
    photometric_power: float = 8.0
    num_threads: int | None = None
    weights: str | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.name not in FLOW_PROVIDERS:
            raise ValueError(f"FlowConfig.name: unknown flow provider {self.name!r}; choose from {sorted(FLOW_PROVIDERS)}")
        if self.dis_preset not in DIS_PRESETS:
            raise ValueError(f"FlowConfig.dis_preset: unknown preset {self.dis_preset!r}; choose from {sorted(DIS_PRESETS)}")
        if self.fb_alpha < 0 or self.fb_beta <= 0:
            raise ValueError(f"FlowConfig: fb_alpha must be ≥ 0 and fb_beta > 0, got {self.fb_alpha}, {self.fb_beta}")
        if self.num_threads is not None and self.num_threads < 0:
            raise ValueError(f"FlowConfig.num_threads must be ≥ 0 or None, got {self.num_threads}")


class FlowProvider(Protocol):
    cfg: FlowConfig

    def compute(self, frames) -> FlowResult:
        """frames (T, H, W, 3) uint8 RGB -> FlowResult with T-1 pairs (pixels)."""
        ...

    def compute_batch(self, clips) -> list[FlowResult]:
        """A list of clips or a (B, T, H, W, 3) array -> one FlowResult per clip."""
        ...


class _PairwiseFlowProvider:
    """Shared driver: a provider supplies `_pair_flows(frames) -> (forward, backward)` in pixels."""

    cfg: FlowConfig

    def _pair_flows(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def compute(self, frames) -> FlowResult:
        frames = as_frames(frames, name="frames")
        t, h, w, _ = frames.shape
        if t < 2:
            empty_flow = np.zeros((0, h, w, 2), np.float32)
            empty_mask = np.zeros((0, h, w), bool)
            empty_photo = np.zeros((0, h, w), np.float32)
            return FlowResult(
                empty_flow, empty_flow.copy(), empty_mask, empty_mask.copy(), empty_photo, empty_photo.copy(),
                notes=(f"clip has {t} frame(s): no frame pairs, so no flow",),
            )
        forward, backward = self._pair_flows(frames)
        return finish_flow_result(frames, forward, backward, self.cfg)

    def compute_batch(self, clips) -> list[FlowResult]:
        return [self.compute(clip) for clip in as_clip_list(clips)]


def finish_flow_result(frames: np.ndarray, forward: np.ndarray, backward: np.ndarray, cfg: FlowConfig) -> FlowResult:
    """Add forward-backward validity to raw pixel flows (T-1, H, W, 2); the photometric masks are made from
    `frames` when first read (`FlowResult`)."""
    n = forward.shape[0]
    fwd_valid = np.empty(forward.shape[:3], bool)
    bwd_valid = np.empty(forward.shape[:3], bool)
    forward = forward.astype(np.float32, copy=False)
    backward = backward.astype(np.float32, copy=False)
    for i in range(n):
        fwd_valid[i] = forward_backward_valid(forward[i], backward[i], alpha=cfg.fb_alpha, beta=cfg.fb_beta)
        bwd_valid[i] = forward_backward_valid(backward[i], forward[i], alpha=cfg.fb_alpha, beta=cfg.fb_beta)
    return FlowResult(forward, backward, fwd_valid, bwd_valid, notes=uniform_frame_notes(frames), frames=frames,
                      photometric_power=cfg.photometric_power)


class DISFlowProvider(_PairwiseFlowProvider):
    """OpenCV DIS flow, forward and backward for every consecutive pair (CPU)."""

    def __init__(self, cfg: FlowConfig) -> None:
        self.cfg = cfg
        if cfg.num_threads is not None:
            cv2.setNumThreads(cfg.num_threads)
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[cfg.dis_preset])

    #: OpenCV's DIS crashes the process (segfault) on images under 16 pixels high; refuse them.
    MIN_SIZE = 16

    def _pair_flows(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = frames.shape[1:3]
        if h < self.MIN_SIZE or w < self.MIN_SIZE:
            raise ValueError(f"frames: DIS flow needs images of at least {self.MIN_SIZE}×{self.MIN_SIZE} pixels, got {h}×{w}")
        gray = [cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) for frame in frames]
        forward = np.stack([self._dis.calc(gray[i], gray[i + 1], None) for i in range(len(gray) - 1)])
        backward = np.stack([self._dis.calc(gray[i + 1], gray[i], None) for i in range(len(gray) - 1)])
        return forward, backward


class GMFlowProvider(_PairwiseFlowProvider):
    """GMFlow (`egomono4d.model.gmflow.GMFlow`, imported lazily) run on both directions of every pair.

    Raises ValueError without `cfg.weights` ("weights required"); a `model` may be passed directly
    (e.g. the GMFlow inside a loaded EgoMono4D checkpoint). Output flow is in pixels.
    """

    def __init__(self, cfg: FlowConfig, model: torch.nn.Module | None = None) -> None:
        self.cfg = cfg
        if model is None:
            if not cfg.weights:
                raise ValueError(
                    "GMFlow flow provider: weights required (set FlowConfig.weights to the GMFlow checkpoint, "
                    "e.g. gmflow-scale1-mixdata-train320x576-4c3a6e9a.pth, or the EgoMono4D Lightning "
                    "checkpoint), or use name='dis' for CPU flow without weights"
                )
            try:
                from egomono4d.model.gmflow import GMFlow
            except ImportError as error:  # the network package is optional for CPU-only users
                raise RuntimeError(f"GMFlow flow provider: egomono4d.model.gmflow is not available ({error})") from error
            model = GMFlow.from_state_dict(cfg.weights)  # a path or an fsspec URL
        self.model = model.to(cfg.device).eval()

    def _pair_flows(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        forward, backward = self.model.compute_clip(torch.from_numpy(frames))
        return forward.cpu().numpy(), backward.cpu().numpy()


FLOW_PROVIDERS: dict[str, Callable[[FlowConfig], FlowProvider]] = {
    "dis": DISFlowProvider,
    "gmflow": GMFlowProvider,
}


def get_flow_provider(cfg: FlowConfig | None = None) -> FlowProvider:
    """Build the flow provider named by `cfg.name` (default: DIS, preset medium)."""
    cfg = cfg or FlowConfig()
    return FLOW_PROVIDERS[cfg.name](cfg)
