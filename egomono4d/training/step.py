"""One optimisation step: losses → backward → (DDP all-reduce) → clip → Adam, with the non-finite guard.

A step whose total loss or gradient norm is not finite on ANY rank is skipped on every rank (the
decision is all-reduced, so ranks stay in lockstep): no parameter or optimizer update, counted by the
caller. Gradient clipping is by total L2 norm (reference: 10).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn

from .optim import clip_gradients


@dataclass
class StepOutcome:
    """losses: every loss (floats, this rank); grad_norm: total norm before clipping (all-reduced grads);
    applied: False when the step was skipped for a non-finite loss/gradient."""

    losses: dict[str, float]
    grad_norm: float
    applied: bool


class NonFiniteLossError(RuntimeError):
    """Too many consecutive steps had a non-finite loss or gradient."""


def _any_rank(flag: bool) -> bool:
    if dist.is_available() and dist.is_initialized():
        t = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(t)
        return bool(t.item() > 0)
    return flag


def train_step(
    loss_fn: Callable[[], dict[str, Tensor]],
    optimizer: torch.optim.Optimizer,
    params: list[nn.Parameter],
    grad_clip: float,
    autocast_dtype: torch.dtype | None = None,
    device_type: str = "cpu",
) -> StepOutcome:
    """`loss_fn()` returns the losses dict (with `loss_total`); backward, clip, step unless non-finite."""
    optimizer.zero_grad(set_to_none=False)
    ctx = torch.autocast(device_type, dtype=autocast_dtype) if autocast_dtype is not None else nullcontext()
    with ctx:
        losses = loss_fn()
    total = losses["loss_total"]
    total.backward()  # every rank takes part in DDP's all-reduce, even with a NaN loss
    values = {k: float(v.detach()) for k, v in losses.items()}
    grad_norm = clip_gradients(params, grad_clip)
    bad = _any_rank(not (math.isfinite(values["loss_total"]) and math.isfinite(grad_norm)))
    if bad:
        optimizer.zero_grad(set_to_none=False)
        return StepOutcome(values, grad_norm, applied=False)
    optimizer.step()
    return StepOutcome(values, grad_norm, applied=True)


class NonFiniteGuard:
    """Counts skipped (non-finite) steps; `update(applied)` raises `NonFiniteLossError` after `max_in_row`
    consecutive skipped steps. `total` counts every skipped step."""

    def __init__(self, max_in_row: int, total: int = 0):
        if max_in_row < 1:
            raise ValueError(f"max_in_row must be >= 1, got {max_in_row}")
        self.max_in_row = max_in_row
        self.in_row = 0
        self.total = total

    def update(self, outcome: StepOutcome, step: int) -> None:
        if outcome.applied:
            self.in_row = 0
            return
        self.in_row += 1
        self.total += 1
        if self.in_row >= self.max_in_row:
            raise NonFiniteLossError(
                f"{self.in_row} consecutive steps had a non-finite loss or gradient (last at step {step}, losses "
                f"{outcome.losses}, grad norm {outcome.grad_norm}); stopping (optim.max_nonfinite_in_row="
                f"{self.max_in_row})"
            )
