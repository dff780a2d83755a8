"""One camera per clip: the windows' predicted intrinsics aggregated robustly, the windows re-expressed.

`clip_intrinsics(outputs)`: the per-entry median of fx, fy, cx, cy (normalized) over every frame of
every window, and the spread = max over windows of |median_w(f) / median(f) − 1| for f in (fx, fy)
(0 when all windows agree; a quality figure recorded per clip). `with_intrinsics(outputs, K)` gives the
windows with that K: depths kept, surfaces derived from the new K (unprojected where read), poses kept.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from egomono4d.model.output import WindowOutput

__all__ = ["clip_intrinsics", "with_intrinsics"]


def clip_intrinsics(outputs: Sequence[WindowOutput]) -> tuple[Tensor, float]:
    """(normalized K (3, 3) float64, spread) of windows (one WindowOutput per window, batch 1)."""
    if not outputs:
        raise ValueError("clip_intrinsics: no windows")
    stacked = torch.cat([o.intrinsics[0].to(torch.float64) for o in outputs])  # (N·F, 3, 3)
    entries = torch.stack([stacked[:, 0, 0], stacked[:, 1, 1], stacked[:, 0, 2], stacked[:, 1, 2]], -1)
    if not torch.isfinite(entries).all() or not (entries[:, :2] > 0).all():
        raise ValueError("clip_intrinsics: the windows' intrinsics are not finite positive focal lengths")
    fx, fy, cx, cy = entries.median(0).values.tolist()
    k = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    per_window = torch.stack([o.intrinsics[0, :, [0, 1], [0, 1]].to(torch.float64).median(0).values for o in outputs])
    spread = float((per_window / torch.tensor([fx, fy], dtype=torch.float64) - 1).abs().max())
    return k, spread


def with_intrinsics(outputs: Sequence[WindowOutput], k_normalized: Tensor) -> list[WindowOutput]:
    """The windows with every frame's normalized K set to `k_normalized` (3, 3), their surfaces derived from it
    (`WindowOutput.surfaces` / `frame_surfaces`: unprojected where read, not held for the clip)."""
    out = []
    for o in outputs:
        k = k_normalized.to(o.depths.dtype).expand_as(o.intrinsics).contiguous()
        out.append(
            WindowOutput(
                depths=o.depths,
                surfaces=None,
                intrinsics=k,
                extrinsics=o.extrinsics,
                weights=o.weights,
                intrinsics_source=o.intrinsics_source,
            )
        )
    return out
