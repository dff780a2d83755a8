"""`WindowOutput`: what one forward pass over a window of F frames returns.

Shared by the network (`EgoMono4D.forward_window`), the provided-depth path (RGB-D clips)
and the stitching of windows into clips, so that all three speak one type.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

INTRINSICS_SOURCES = ("predicted", "supplied")


@dataclass
class WindowOutput:
    """Per-window predictions, batched over B windows of F frames at H×W.

    depths:      (B, F, H, W)     z-depth, in the window's own (arbitrary) scale
    surfaces:    (B, F, H, W, 3)  camera-space points of each frame (unproject(depths, K))
    intrinsics:  (B, F, 3, 3)     **normalized** intrinsics (fx/W, fy/H, cx/W, cy/H)
    extrinsics:  (B, F, 4, 4)     camera-to-world, frame 0 of the window = identity
    weights:     (B, F-1, H, W)   confidence in (0, 1) of pair (t, t+1), on frame t+1's pixels
    intrinsics_source: "predicted" (the network's window-averaged K) or "supplied" (given by the caller)
    """

    depths: Tensor
    surfaces: Tensor
    intrinsics: Tensor
    extrinsics: Tensor
    weights: Tensor
    intrinsics_source: str = "predicted"

    def _tensors(self) -> dict[str, Tensor]:
        return {
            f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), Tensor)
        }

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> WindowOutput:
        moved = {k: v.to(device=device, dtype=dtype) for k, v in self._tensors().items()}
        return WindowOutput(**moved, intrinsics_source=self.intrinsics_source)

    def select(self, index: int | slice) -> WindowOutput:
        """Windows `index` of the batch (keeps the batch dimension for a slice)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return WindowOutput(
            **{k: v[index] for k, v in self._tensors().items()}, intrinsics_source=self.intrinsics_source
        )

    @staticmethod
    def concatenate(outputs: list[WindowOutput]) -> WindowOutput:
        """Concatenate along the batch dimension (all parts must share one intrinsics source)."""
        if not outputs:
            raise ValueError("WindowOutput.concatenate needs at least one output")
        sources = {o.intrinsics_source for o in outputs}
        if len(sources) != 1:
            raise ValueError(
                f"cannot concatenate windows with different intrinsics sources {sorted(sources)}"
            )
        names = outputs[0]._tensors().keys()
        return WindowOutput(
            **{n: torch.cat([getattr(o, n) for o in outputs]) for n in names}, intrinsics_source=sources.pop()
        )
