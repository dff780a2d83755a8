"""Input coercion shared by the metrics: numpy / torch → CPU float64 tensors with named shape errors."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def as_float64(
    name: str, x: Tensor | np.ndarray, *, trailing: tuple[int, ...] = (), ndim: int | None = None
) -> Tensor:
    """`x` as a CPU float64 tensor; checks the trailing dims (e.g. (3,) or (4, 4)) and the rank."""
    t = x.detach() if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x))
    t = t.to("cpu", torch.float64)
    if trailing and tuple(t.shape[-len(trailing) :]) != trailing:
        raise ValueError(
            f"{name} must have shape (..., {', '.join(map(str, trailing))}), got {tuple(t.shape)}"
        )
    if ndim is not None and t.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dims, got shape {tuple(t.shape)}")
    return t


def as_mask(name: str, x: Tensor | np.ndarray | None, shape: tuple[int, ...]) -> Tensor:
    """Boolean mask of `shape` (all True if None)."""
    if x is None:
        return torch.ones(shape, dtype=torch.bool)
    t = (x.detach() if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x))).to("cpu")
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")
    return t.bool() if t.dtype == torch.bool else t > 0.5
