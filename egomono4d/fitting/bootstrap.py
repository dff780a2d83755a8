"""A bootstrapped depth prior for per-clip fits (issue 23's optional item; experimental).

The fit's objective is nearly flat along a depth compression, and a fit from a constant depth ends
compressed, while one started at the true depth stays there (docs/fitting.md, *Why the depth is wrong*).
So: fit some clips, train a network on those fits with the project's own training losses (the fits are
the shape prior), and start the next clips' fits from that network.

- `fit_labels(key, frames, result)`: a fitted clip as a `egomono4d.training.PseudoLabelledClip` — its
  fitted depth and normalized K are the prior (`prior_depth`, `prior_intrinsics`), every pixel non-flying,
  static unless the fit's IRLS mask (`FitResult.dynamic`) says otherwise.
- `train_prior(clips, config)`: an `EgoMono4D` of `config.network_preset` (random init, every parameter
  trained) fitted to those clips by `egomono4d.losses.losses_on_batch` (shape against the fits, 3D flow, 3D
  tracks, camera consistency, dynamic area; the reference's weights) on `egomono4d.training.TrainingData`
  batches (two augmented sub-clips per sample, online DIS flow and tracks), one `train_step` per batch.
  No Ray; one process.
- `prior_depth(network, frames, flows)`: the network's depth (T, H, W) of a whole clip in one window, the
  start of a fit (`fit_clip(..., initial_depth=...)`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from egomono4d.geometry import normalize_intrinsics

from .fit import FitResult

__all__ = ["BootstrapConfig", "fit_labels", "prior_depth", "train_prior"]


def _default_sampling():
    from egomono4d.training.sampling import SamplingConfig

    return SamplingConfig()


@dataclass(frozen=True)
class BootstrapConfig:
    """Training of the bootstrapped prior.

    network_preset: the network trained (`tiny`: random init, every parameter trained — nothing pretrained
                    to freeze); steps: optimiser steps; batch_size: samples per step (each two sub-clips,
                    `sampling`); learning_rate: Adam's; grad_clip: total L2 norm (reference: 10); seed: of the
                    network's init and of the samples."""

    name: Literal["bootstrap"] = "bootstrap"
    network_preset: Literal["tiny", "vits14", "vitl14"] = "tiny"
    steps: int = 200
    batch_size: int = 1
    learning_rate: float = 1e-3
    grad_clip: float = 10.0
    seed: int = 0
    sampling: Any = field(default_factory=_default_sampling)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"BootstrapConfig.{name}={getattr(self, name)!r}: must be an int >= 1")
        if not self.learning_rate > 0:
            raise ValueError(f"BootstrapConfig.learning_rate={self.learning_rate!r}: must be > 0")
        if not self.grad_clip > 0:
            raise ValueError(f"BootstrapConfig.grad_clip={self.grad_clip!r}: must be > 0")


def fit_labels(key: str, frames: Any, result: FitResult):
    """The `PseudoLabelledClip` of a fitted clip: frames (T, H, W, 3) uint8 and the fit's depth (T, H, W, up to
    scale) and normalized K (T, 3, 3) as the prior; static = not in the fit's dynamic mask (all static without one)."""
    from egomono4d.training.data import PseudoLabelledClip

    rec = result.reconstruction
    depth = rec.depths.detach().to(torch.float32)
    t, h, w = depth.shape
    frames_np = np.asarray(frames)
    if frames_np.shape != (t, h, w, 3) or frames_np.dtype != np.uint8:
        raise ValueError(f"{key}: frames must be ({t}, {h}, {w}, 3) uint8 like the fit, got {frames_np.shape} {frames_np.dtype}")
    K = normalize_intrinsics(rec.intrinsics_pixels.detach().to(torch.float32), h, w)
    static = np.ones((t, h, w), bool) if result.dynamic is None else ~result.dynamic.numpy().astype(bool)
    return PseudoLabelledClip(key=key, frames=frames_np, prior_depth=depth.numpy(), prior_intrinsics=K.numpy(),
                              non_flying=np.ones((t, h, w), bool), static=static).validate()  # fmt: skip


def train_prior(clips: list, config: BootstrapConfig | None = None,
                progress: Callable[[int, dict], None] | None = None,
                network: torch.nn.Module | None = None) -> tuple[torch.nn.Module, list[dict]]:  # fmt: skip
    """Train `config.network_preset` on `clips` (`PseudoLabelledClip`s, e.g. `fit_labels` of fits) with the
    project's training losses; returns the network (eval mode) and one record per step (losses, grad norm,
    applied, CPU seconds). progress(step, record) after every step. network: train this one (trained in
    place; e.g. to continue, or to save it from `progress`) instead of a new random `config.network_preset`."""
    from egomono4d.losses.total import losses_on_batch
    from egomono4d.model import build_model
    from egomono4d.training.data import InMemorySource, TrainDataConfig, TrainingData
    from egomono4d.training.step import train_step

    config = config or BootstrapConfig()
    if not clips:
        raise ValueError("train_prior: no fitted clips to train on")
    torch.manual_seed(config.seed)
    data = TrainingData(TrainDataConfig(sampling=config.sampling, prefetch=0), source=InMemorySource(list(clips)))
    network = (build_model(config.network_preset) if network is None else network).float().train()
    params = [p for p in network.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=config.learning_rate)
    per_epoch = max(1, data.steps_per_epoch(1, config.batch_size))
    history: list[dict] = []
    for step in range(config.steps):
        started = time.process_time()
        batch, skipped = data.batch(config.seed, step // per_epoch, 0, 1, step % per_epoch, config.batch_size)
        outcome = train_step(lambda batch=batch: losses_on_batch(network, batch), optimizer, params, config.grad_clip)
        record = {"step": step, **outcome.losses, "grad_norm": outcome.grad_norm, "applied": outcome.applied,
                  "skipped": skipped, "cpu_s": time.process_time() - started}  # fmt: skip
        history.append(record)
        if progress is not None:
            progress(step, record)
    return network.eval(), history


@torch.no_grad()
def prior_depth(network: torch.nn.Module, frames: Any, flows: Any) -> Float[Tensor, "T H W"]:
    """The network's z-depth (T, H, W) (its own scale) of a clip of frames (T, H, W, 3) uint8 or float in [0, 1],
    run as one window on its flows (a `FlowResult` or (forward, backward) pixel flows (T-1, H, W, 2)), through
    the inference path (`make_windows` + `predict_windows`)."""
    from egomono4d.reconstruction.windows import make_windows, predict_windows

    forward, backward = (flows.forward, flows.backward) if hasattr(flows, "forward") else tuple(flows)[:2]
    num_frames = int(np.shape(frames)[0]) if np.ndim(frames) else 0
    batch = make_windows(frames, forward, backward, windows=[(0, num_frames)])
    was_training = network.training
    network.eval()
    try:
        out = predict_windows(network, batch, windows_per_batch=1)
    finally:
        network.train(was_training)
    depth = out.depths[0].to(torch.float32)
    if not torch.isfinite(depth).all() or (depth <= 0).any():
        raise ValueError("prior_depth: the network's depth is not finite and positive everywhere")
    return depth
