"""Cheap finiteness test for large tensors (one reduction per tensor instead of an elementwise mask)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["all_finite"]


def all_finite(*tensors: Tensor) -> bool:
    """True iff every element of every tensor is finite (no NaN, no ±inf).

    Fast path: the sum of a tensor is finite only if all its elements are (NaN and ±inf propagate;
    +inf − inf gives NaN). A finite sum proves the tensor finite; only when the sum is not finite
    (a non-finite element, or a float overflow of the sum) is the exact elementwise test run.
    Integer and bool tensors are always finite.
    """
    with torch.no_grad():
        for tensor in tensors:
            if not (tensor.is_floating_point() or tensor.is_complex()) or tensor.numel() == 0:
                continue
            if bool(torch.isfinite(tensor.sum())):
                continue
            if not bool(torch.isfinite(tensor).all()):
                return False
    return True
