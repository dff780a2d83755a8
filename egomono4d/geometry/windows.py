"""The sliding-window plan: which frames each window of a clip covers."""

from __future__ import annotations

__all__ = ["plan_windows"]


def plan_windows(num_frames: int, window: int = 4, overlap: int = 1) -> list[tuple[int, int]]:
    """Windows (start, stop-exclusive) of `window` frames overlapping by `overlap` (stride window − overlap).

    The last window is snapped to end at the clip's last frame, so it may overlap its predecessor
    by more than `overlap` (reference: N_w = 4, N_o = 1). A clip with num_frames ≤ window is one
    window (0, num_frames) — shorter than `window` when num_frames < window.
    Example: plan_windows(8) == [(0, 4), (3, 7), (4, 8)].
    """
    for name, value in (("num_frames", num_frames), ("window", window), ("overlap", overlap)):
        if not isinstance(value, int) or isinstance(value, bool):
            raise TypeError(f"{name} must be an int, got {value!r}")
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if not 0 <= overlap < window:
        raise ValueError(f"overlap must satisfy 0 <= overlap < window={window}, got {overlap}")
    if num_frames <= window:
        return [(0, num_frames)]
    stride = window - overlap
    plan: list[tuple[int, int]] = []
    start = 0
    while start + window < num_frames:
        plan.append((start, start + window))
        start += stride
    plan.append((num_frames - window, num_frames))
    return plan
