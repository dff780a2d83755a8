"""Flow pairs at frame gaps > 1 for a fit: the parallax adjacent frames lack, in the same pixel units.

At 10 fps adjacent frames of head-mounted footage move the camera by millimetres: the flow they
induce barely depends on depth. `choose_gaps` measures the baseline the adjacent flow shows (median
|flow| of the consistent pixels, pixels per frame) and keeps the candidate gaps g whose expected
displacement g · median stays within what the flow can follow (`FitConfig.gap_max_flow_px`).
`gap_flows` computes OpenCV DIS flow (`egomono4d.correspondence`, the service's default provider,
forward-backward checked the same way) for every pair (t, t + g) of the chosen gaps. The fit
compares them with the flow its depth and its *chained* adjacent poses induce (no extra pose solve).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["GapFlows", "choose_gaps", "gap_flows"]


@dataclass
class GapFlows:
    """Flow of G frame pairs (source[i], target[i] = source[i] + gap[i]) of one problem.

    forward (G, H, W, 2) pixels, frame source → target at frame source's pixels; backward (G, H, W, 2)
    target → source at frame target's pixels; forward_valid / backward_valid (G, H, W) float {0, 1}
    forward-backward consistency; source, target, gap (G,) long."""

    source: Tensor
    target: Tensor
    gap: Tensor
    forward: Tensor
    backward: Tensor
    forward_valid: Tensor
    backward_valid: Tensor

    @property
    def num_pairs(self) -> int:
        return int(self.source.shape[0])


def choose_gaps(forward: Tensor, forward_valid: Tensor, candidates: tuple[int, ...], max_flow_px: float,
                num_frames: int) -> list[int]:  # fmt: skip
    """The candidate gaps (> 1, < num_frames) whose expected displacement gap × (median |adjacent flow| over
    the consistent pixels, pixels per frame) is at most `max_flow_px`. forward (P, H, W, 2) pixels,
    forward_valid (P, H, W) weights."""
    magnitude = forward.norm(dim=-1)[forward_valid > 0.5]
    if magnitude.numel() == 0:
        return []
    per_frame = float(magnitude.median())
    return [g for g in sorted(set(candidates)) if 1 < g < num_frames and g * per_frame <= max_flow_px]


def gap_flows(videos: Tensor, gaps: list[int], fb_alpha: float = 0.01, fb_beta: float = 0.5) -> GapFlows | None:
    """DIS flow of every pair (t, t + g), g in `gaps`, of videos (F, H, W, 3) float RGB in [0, 1]; None without gaps."""
    if not gaps:
        return None
    from egomono4d.correspondence import FlowConfig, get_flow_provider

    provider = get_flow_provider(FlowConfig(name="dis", fb_alpha=fb_alpha, fb_beta=fb_beta))
    frames = (videos.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).numpy()
    source, gap_of, fwd, bwd, fv, bv = [], [], [], [], [], []
    num_frames = frames.shape[0]
    for g in gaps:
        for offset in range(min(g, num_frames - g)):
            index = np.arange(offset, num_frames, g)
            if index.size < 2:
                continue
            result = provider.compute(frames[index])  # consecutive pairs of the subsequence: gap g each
            source.extend(int(i) for i in index[:-1])
            gap_of.extend([g] * (index.size - 1))
            fwd.append(result.forward)
            bwd.append(result.backward)
            fv.append(result.forward_valid)
            bv.append(result.backward_valid)
    if not source:
        return None
    src = torch.tensor(source, dtype=torch.long)
    gap = torch.tensor(gap_of, dtype=torch.long)
    return GapFlows(
        source=src,
        target=src + gap,
        gap=gap,
        forward=torch.from_numpy(np.concatenate(fwd)).to(torch.float32),
        backward=torch.from_numpy(np.concatenate(bwd)).to(torch.float32),
        forward_valid=torch.from_numpy(np.concatenate(fv)).to(torch.float32),
        backward_valid=torch.from_numpy(np.concatenate(bv)).to(torch.float32),
    )
