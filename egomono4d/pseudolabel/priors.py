"""Per-frame depth + intrinsics priors for the pseudo-labels.

Every prior maps a clip at the label resolution to (depth (T, H, W) float32 z-depth, intrinsics
(T, 3, 3) **normalized** K). `provided` uses the clip's own depth (metres) and its pixel K;
`unidepth` runs UniDepth V2 per frame (`egomono4d.model.UniDepth.infer`, batched).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

# torch (and egomono4d.geometry, which is torch) are imported where a prior runs: this module is imported with
# `PriorConfig` by the pseudo-label spec and job kind, which a committer process loads without torch


class PriorConfig(BaseModel):
    """Where the per-frame depth/intrinsics prior comes from (`get_prior(cfg)`; the pseudo-label spec's `prior`).

    source: `unidepth` (a UniDepth V2 `weights` `.bin`/`.safetensors` + its `config` `.json`, default: beside
    the weights) or `provided` (each clip's own `{key}.depth.npy` and JSON intrinsics — RGB-D rigs,
    synthetic clips; a clip without them fails alone). device: where UniDepth runs (`auto`: cuda if the
    replica has a GPU); batch_frames: frames per UniDepth forward (frames of several clips together).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    source: Literal["unidepth", "provided"] = "unidepth"
    weights: str | None = None
    config: str | None = None
    device: Literal["auto", "cpu", "cuda"] = "auto"
    batch_frames: int = Field(default=8, ge=1, le=1024)

    @model_validator(mode="after")
    def _check(self) -> PriorConfig:
        if self.source == "unidepth" and not self.weights:
            raise ValueError("prior.weights: the unidepth prior needs a UniDepth V2 .bin (prior.source='unidepth')")
        return self


class PriorError(ValueError):
    """A clip cannot be labelled by this prior (e.g. `provided` without depth): the clip fails alone."""


class ProvidedPrior:
    """The clip's own depth (RGB-D rigs, synthetic clips) and pixel intrinsics."""

    name = "provided"

    def predict(self, frames: np.ndarray, depth: np.ndarray | None, K_pixels: np.ndarray | None, key: str = "clip"):
        from egomono4d.geometry import normalize_intrinsics

        t, h, w = frames.shape[:3]
        if depth is None:
            raise PriorError(f"{key}: prior.source='provided' but the clip has no {key}.depth.npy")
        if K_pixels is None:
            raise PriorError(f"{key}: prior.source='provided' but {key}.json has no intrinsics")
        depth = np.asarray(depth, np.float32)
        if depth.shape != (t, h, w):
            raise PriorError(f"{key}: depth {depth.shape} does not match the frames {(t, h, w)}")
        K = np.broadcast_to(np.asarray(K_pixels, np.float64), (t, 3, 3))
        return depth, normalize_intrinsics(K, h, w).astype(np.float32)


class UniDepthPrior:
    """UniDepth V2 from a `.bin` (or `.safetensors`) + `.json`, `batch_frames` frames per forward."""

    name = "unidepth"

    def __init__(self, weights: str, config: str | None = None, device: str = "auto", batch_frames: int = 8):
        import torch

        from egomono4d.model.loading import load_unidepth

        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = device
        self.batch_frames = int(batch_frames)
        self.model = load_unidepth(weights, config).to(device).eval()

    def predict(self, frames: np.ndarray, depth=None, K_pixels=None, key: str = "clip"):
        import torch

        from egomono4d.geometry import normalize_intrinsics

        t, h, w = frames.shape[:3]
        depths, Ks = [], []
        with torch.inference_mode():
            for start in range(0, t, self.batch_frames):
                chunk = torch.from_numpy(np.ascontiguousarray(frames[start : start + self.batch_frames]))
                out = self.model.infer(chunk.permute(0, 3, 1, 2).to(self.device))
                depths.append(out["depth"][:, 0].float().cpu().numpy())
                Ks.append(out["intrinsics"].double().cpu().numpy())
        depth_all = np.concatenate(depths).astype(np.float32)
        if not np.isfinite(depth_all).all():
            raise PriorError(f"{key}: UniDepth gave non-finite depth")
        return depth_all, normalize_intrinsics(np.concatenate(Ks), h, w).astype(np.float32)


def get_prior(source: str | PriorConfig, weights: str | None = None, config: str | None = None, device: str = "auto",
              batch_frames: int = 8):
    """The prior of a `PriorConfig` (or named `source`: `provided` | `unidepth`, with its fields)."""
    if isinstance(source, PriorConfig):
        source, weights, config, device, batch_frames = (source.source, source.weights, source.config, source.device,
                                                          source.batch_frames)
    if source == "provided":
        return ProvidedPrior()
    if source == "unidepth":
        if not weights:
            raise ValueError("the unidepth prior needs a UniDepth V2 weights file")
        return UniDepthPrior(weights, config, device, batch_frames)
    raise ValueError(f"unknown prior source {source!r}; expected 'unidepth' or 'provided'")


def degrade_depth(depth: np.ndarray, seed: int, scale_sigma: float = 0.15, distortion: float = 0.12,
                  ripple: float = 0.0) -> np.ndarray:
    """Exact z-depth (T, H, W) → a monocular-prior-like depth, deterministically from `seed`.

    Per frame t: d'(t) = s_t · d(t) · (1 + g_t(x, y)) where
    - s_t = exp(ε_t), ε_t ~ N(0, scale_sigma²) i.i.d. per frame (the per-frame scale error of a
      monocular prior: its depth is only consistent up to a scale that drifts frame to frame);
    - g_t(x, y) = distortion · Σ_{k=1..3} a_k cos(π (f_k,x · x + f_k,y · y) + φ_k + ω_k t) / 3 with x, y ∈ [0, 1] the
      normalized pixel coordinates, a_k ~ U(0.5, 1), spatial frequencies f ~ U(0.3, 1.2) cycles per half
      image (smooth, low-frequency), phases φ_k ~ U(0, 2π), slow temporal drift ω_k ~ U(-0.2, 0.2) rad/frame;
      |g| ≤ distortion, so the warped depth stays positive for distortion < 1;
    - `ripple` adds a per-pixel multiplicative Gaussian noise of that std (0 = none).
    """
    depth = np.asarray(depth, np.float32)
    t, h, w = depth.shape
    rng = np.random.default_rng(seed)
    scales = np.exp(rng.normal(0.0, scale_sigma, size=t))
    y, x = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    amps = rng.uniform(0.5, 1.0, 3)
    fx, fy = rng.uniform(0.3, 1.2, 3), rng.uniform(0.3, 1.2, 3)
    phases = rng.uniform(0, 2 * np.pi, 3)
    drift = rng.uniform(-0.2, 0.2, 3)
    out = np.empty_like(depth)
    for i in range(t):
        g = sum(amps[k] * np.cos(np.pi * (fx[k] * x + fy[k] * y) + phases[k] + drift[k] * i) for k in range(3)) / 3
        d = scales[i] * depth[i] * (1.0 + distortion * g)
        if ripple > 0:
            d = d * (1.0 + ripple * rng.standard_normal((h, w)))
        out[i] = d
    return out.astype(np.float32)
