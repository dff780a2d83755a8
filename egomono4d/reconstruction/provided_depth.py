"""`ProvidedDepthPredictor`: WindowOutputs from given depth + intrinsics + flow (the RGB-D path, no network).

For a window of F frames: surfaces = unproject(depth, K); for each pair (t, t+1) the points of frame
t+1 are matched to frame t's surface sampled bilinearly at xy + backward flow (pixels), and the
relative pose T_{t,t+1} (camera t+1 → camera t) is the weighted Procrustes fit of those matches —
the same construction as the network's pose head (reference `align_surfaces`), but on all pixels by
default and with explicit validity. The camera-to-world poses chain the relative poses from the
identity (window frame 0).

Weights (B, F-1, H, W) on frame t+1's pixels: 1 where the match is usable, times the optional given
`backward_weights` (e.g. the flow's backward validity, a static mask). A match is unusable (weight 0)
when the sample lands outside the image, either point is non-finite or has depth ≤ 0, or the sample
touches a depth discontinuity of frame t (relative |∇d|/d > `edge_threshold`, where bilinear
sampling would blend foreground and background).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from egomono4d.geometry import (
    chain_relative_poses,
    depth_gradient_magnitude,
    normalize_intrinsics,
    pixel_grid,
    sample_bilinear,
    unproject,
    weighted_procrustes,
)
from egomono4d.model.output import WindowOutput

from .windows import as_tensor, make_windows, predict_windows

__all__ = ["ProvidedDepthConfig", "ProvidedDepthPredictor"]


@dataclass(frozen=True)
class ProvidedDepthConfig:
    """num_points: pixels used per pair (torch.linspace indices like the reference), None = all.
    edge_threshold: relative depth gradient |∇d|/d above which frame-t samples are rejected (None = off).
    dtype: computation dtype of the fits."""

    name: Literal["provided_depth"] = "provided_depth"
    num_points: int | None = None
    edge_threshold: float | None = 0.05
    dtype: torch.dtype = torch.float64

    def __post_init__(self) -> None:
        if self.num_points is not None and not (isinstance(self.num_points, int) and self.num_points >= 3):
            raise ValueError(f"ProvidedDepthConfig.num_points={self.num_points!r}: must be an int >= 3 or None")
        if self.edge_threshold is not None and not self.edge_threshold > 0:
            raise ValueError(f"ProvidedDepthConfig.edge_threshold={self.edge_threshold!r}: must be > 0 or None")
        if self.dtype not in (torch.float32, torch.float64):
            raise ValueError(f"ProvidedDepthConfig.dtype={self.dtype!r}: must be torch.float32 or torch.float64")


class ProvidedDepthPredictor:
    """A `WindowPredictor` that takes depth and pixel K as per-window extras.

    forward_window(videos, flows_forward, flows_backward, *, depths (B, F, H, W) metres,
    intrinsics_pixels (B, F, 3, 3), backward_weights (B, F-1, H, W) optional) -> WindowOutput.
    Build the extras for a whole clip with `clip_extras(depth, K, backward_weights)` and pass them to
    `make_windows(..., extras=...)` / `reconstruct_clip(..., extras=...)`.
    """

    def __init__(self, config: ProvidedDepthConfig | None = None) -> None:
        self.config = config or ProvidedDepthConfig()

    @staticmethod
    def clip_extras(depth: Any, intrinsics_pixels: Any, backward_weights: Any | None = None) -> dict[str, Tensor]:
        """Per-frame/per-pair extras of a clip: depth (T, H, W), K (3, 3) or (T, 3, 3) pixels, weights (T-1, H, W)."""
        depth_t = as_tensor("depth", depth)
        if depth_t.ndim != 3:
            raise ValueError(f"depth must have shape (T, H, W), got {tuple(depth_t.shape)}")
        k = as_tensor("intrinsics_pixels", intrinsics_pixels)
        if k.shape == (3, 3):
            k = k.expand(depth_t.shape[0], 3, 3)
        if tuple(k.shape) != (depth_t.shape[0], 3, 3):
            raise ValueError(f"intrinsics_pixels must have shape (3, 3) or (T, 3, 3) with T={depth_t.shape[0]}, got {tuple(k.shape)}")
        extras = {"depths": depth_t, "intrinsics_pixels": k}
        if backward_weights is not None:
            w = as_tensor("backward_weights", backward_weights)
            expected = (depth_t.shape[0] - 1, *depth_t.shape[1:])
            if tuple(w.shape) != expected:
                raise ValueError(f"backward_weights must have shape (T-1, H, W) = {expected}, got {tuple(w.shape)}")
            extras["backward_weights"] = w
        return extras

    def forward_window(
        self,
        videos: Tensor,
        flows_forward: Tensor,
        flows_backward: Tensor,
        *,
        depths: Tensor,
        intrinsics_pixels: Tensor,
        backward_weights: Tensor | None = None,
    ) -> WindowOutput:
        dtype = self.config.dtype
        if depths.ndim != 4:
            raise ValueError(f"depths must have shape (B, F, H, W), got {tuple(depths.shape)}")
        b, f, h, w = depths.shape
        if tuple(flows_backward.shape) != (b, f - 1, h, w, 2):
            raise ValueError(f"flows_backward must have shape {(b, f - 1, h, w, 2)}, got {tuple(flows_backward.shape)}")
        k = intrinsics_pixels.to(dtype)
        if tuple(k.shape) != (b, f, 3, 3):
            raise ValueError(f"intrinsics_pixels must have shape {(b, f, 3, 3)}, got {tuple(k.shape)}")
        depth = depths.to(dtype)
        surfaces = unproject(depth, k, normalized=False)  # (B, F, H, W, 3)
        if f == 1:
            weights = torch.zeros(b, 0, h, w, dtype=dtype, device=depth.device)
            extrinsics = chain_relative_poses(torch.zeros(b, 0, 4, 4, dtype=dtype, device=depth.device))
        else:
            scale = torch.tensor([float(w), float(h)], dtype=dtype, device=depth.device)
            grid = pixel_grid(h, w, normalized=False, dtype=dtype, device=depth.device)
            xy_earlier = (grid + flows_backward.to(dtype) * scale).reshape(b, f - 1, h * w, 2)
            earlier = surfaces[:, :-1]
            maps = earlier
            if self.config.edge_threshold is not None:
                relative_grad = depth_gradient_magnitude(depth[:, :-1]) / depth[:, :-1]
                edge = ~(relative_grad <= self.config.edge_threshold)  # NaN-safe: non-finite → edge
                maps = torch.cat([earlier, edge.to(dtype)[..., None]], dim=-1)
            sampled, inside = sample_bilinear(maps, xy_earlier)  # (B, F-1, HW, C)
            dst = sampled[..., :3]
            src = surfaces[:, 1:].reshape(b, f - 1, h * w, 3)
            usable = inside & torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1)
            usable &= (src[..., 2] > 0) & (dst[..., 2] > 0)
            if self.config.edge_threshold is not None:
                usable &= sampled[..., 3] == 0
            weight = usable.to(dtype)
            if backward_weights is not None:
                given = backward_weights.to(dtype).reshape(b, f - 1, h * w)
                weight = weight * torch.where(torch.isfinite(given), given.clamp(0, 1), torch.zeros_like(given))
            fit_weight = weight
            if self.config.num_points is not None:
                index = torch.linspace(0, h * w - 1, self.config.num_points, dtype=torch.int64, device=depth.device)
                fit_weight = torch.zeros_like(weight)
                fit_weight[..., index] = weight[..., index]
            relative = weighted_procrustes(src, dst, fit_weight).matrix  # T_{t,t+1}
            extrinsics = chain_relative_poses(relative)
            weights = weight.reshape(b, f - 1, h, w)
        out_dtype = depths.dtype if depths.dtype.is_floating_point else torch.float32
        return WindowOutput(
            depths=depth.to(out_dtype),
            surfaces=surfaces.to(out_dtype),
            intrinsics=normalize_intrinsics(k, h, w).to(out_dtype),
            extrinsics=extrinsics.to(out_dtype),
            weights=weights.to(out_dtype),
            intrinsics_source="supplied",
        )


def rgbd_window_outputs(frames: Any, depth: Any, intrinsics_pixels: Any, flows: Any, *, window: int = 4,
                        overlap: int = 1) -> WindowOutput:
    """The window outputs of an RGB-D clip: `ProvidedDepthPredictor` over `make_windows` of its frames (T, H, W, 3)
    and `flows` (a `FlowResult`), with the provided depth (T, H, W) and pixel K ((3, 3) or (T, 3, 3)), the backward
    flow's validity as the Procrustes weights. Windows of `window` frames overlapping by `overlap`."""
    weights = np.asarray(flows.backward_valid).astype(np.float32)
    extras = ProvidedDepthPredictor.clip_extras(depth, intrinsics_pixels, weights)
    batch = make_windows(frames, flows.forward, flows.backward, window=window, overlap=overlap, extras=extras)
    return predict_windows(ProvidedDepthPredictor(), batch)
