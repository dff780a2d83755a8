"""`FitPredictor`: a `WindowPredictor` (egomono4d.reconstruction) whose forward pass is a per-window fit.

Each window of the batch is fitted as its own problem (`fit_window`) — so `reconstruct_clip` /
`stitch_windows` (and the service's replicas) turn a clip's overlapping windows into chunks of one
Sim(3)-stitched fit. Extras it takes (per window): `forward_valid` / `backward_valid` (F-1, H, W)
flow weights, `track_xy` (F, N, 2) pixels / `track_visible` (F, N) 2D tracks, `initial_depth` (F, H, W) the
explicit depth's start (a prior's depth), and the clip's supplied camera as `intrinsics_pixels` (F, 3, 3) pixels
(held fixed). The `FittedWindow` of every window is appended to `fits`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from egomono4d.model.output import WindowOutput

from .config import FitConfig
from .fit import FittedWindow, Progress, fit_window

__all__ = ["FitPredictor"]


class FitPredictor:
    """Fits every window it is given (see the module docstring); `fits` records how each went."""

    name = "fit"

    def __init__(
        self,
        config: FitConfig | None = None,
        *,
        network: torch.nn.Module | None = None,
        progress: Progress | None = None,
        key: str = "clip",
    ) -> None:
        self.config = config or FitConfig()
        self.network = network
        self.progress = progress
        self.key = key
        self.fits: list[FittedWindow] = []
        self.checkpoint_hash = "none"

    def forward_window(
        self,
        videos: Tensor,
        flows_forward: Tensor,
        flows_backward: Tensor,
        *,
        forward_valid: Tensor | None = None,
        backward_valid: Tensor | None = None,
        intrinsics_pixels: Tensor | None = None,
        track_xy: Tensor | None = None,
        track_visible: Tensor | None = None,
        initial_depth: Tensor | None = None,
        **_ignored: Tensor,
    ) -> WindowOutput:
        """videos (B, F, 3, H, W) in [0, 1]; flows (B, F-1, H, W, 2) normalized → fitted `WindowOutput` (B)."""
        b, _f, _, h, w = videos.shape
        scale = torch.tensor([float(w), float(h)], device=videos.device)
        outputs = []
        for i in range(b):
            K = None if intrinsics_pixels is None else intrinsics_pixels[i, 0]
            network = None
            if self.config.parametrization == "network" and self.network is not None:
                import copy

                network = copy.deepcopy(self.network)  # every window starts from the same weights
            with torch.enable_grad():
                fitted = fit_window(
                    videos[i].permute(0, 2, 3, 1).to(torch.float32),
                    flows_forward[i].to(torch.float32) * scale,
                    flows_backward[i].to(torch.float32) * scale,
                    config=self.config,
                    forward_valid=None if forward_valid is None else forward_valid[i],
                    backward_valid=None if backward_valid is None else backward_valid[i],
                    intrinsics_pixels=K,
                    network=network,
                    track_xy=None if track_xy is None else track_xy[i],
                    track_visible=None if track_visible is None else track_visible[i],
                    initial_depth=None if initial_depth is None else initial_depth[i],
                    progress=self.progress,
                    what=self.key if b == 1 else f"{self.key} window {len(self.fits)}",
                )
            self.fits.append(fitted)
            outputs.append(fitted.output)
        return WindowOutput.concatenate(outputs)
