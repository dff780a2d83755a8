"""`WindowOutput`: what one forward pass over a window of F frames returns.

Shared by the network (`EgoMono4D.forward_window`), the provided-depth path (RGB-D clips)
and the stitching of windows into clips, so that all three speak one type.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor


@dataclass
class WindowOutput:
    """Per-window predictions, batched over B windows of F frames at H×W.

    depths:      (B, F, H, W)     z-depth, in the window's own (arbitrary) scale
    surfaces:    (B, F, H, W, 3)  camera-space points of each frame (unproject(depths, K))
    intrinsics:  (B, F, 3, 3)     **normalized** intrinsics (fx/W, fy/H, cx/W, cy/H)
    extrinsics:  (B, F, 4, 4)     camera-to-world, frame 0 of the window = identity
    weights:     (B, F-1, H, W)   confidence in (0, 1) of pair (t, t+1), on frame t+1's pixels
    """

    depths: Tensor
    surfaces: Tensor
    intrinsics: Tensor
    extrinsics: Tensor
    weights: Tensor

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> WindowOutput:
        return WindowOutput(**{f.name: getattr(self, f.name).to(device=device, dtype=dtype) for f in fields(self)})

    def select(self, index: int | slice) -> WindowOutput:
        """Windows `index` of the batch (keeps the batch dimension for a slice)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return WindowOutput(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concatenate(outputs: list[WindowOutput]) -> WindowOutput:
        """Concatenate along the batch dimension."""
        return WindowOutput(**{f.name: torch.cat([getattr(o, f.name) for o in outputs]) for f in fields(WindowOutput)})
