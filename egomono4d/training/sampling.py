"""Which clip, which frames and which augmentation each training sample gets: a pure function of
(seed, epoch, rank, step), so a resumed run sees exactly the samples an uninterrupted one would.

Per epoch the clips are visited in a random permutation (`numpy.random.default_rng((seed, epoch))`).
Step `s` of rank `r` (of `world_size`) with `batch_size` samples per rank takes the samples with *global*
indices g = (s·world_size + r)·batch_size + i, i < batch_size; sample g uses clip `permutation[g]` and its
own generator `default_rng((seed, epoch, g, 1))` for everything random about it, so a sample does not
depend on how many ranks share the epoch. An epoch has ⌊num_clips / (world_size·batch_size)⌋ steps
(the remainder is dropped, like a `DistributedSampler` with drop_last).

Per sample (the reference's `FrameSamplerPretrainInterval` + `egomono4d_data_augmentation`):
- a segment of `span` frames of the clip (uniform; the reference's sequences are 20-frame clips), then
  **two independent sub-clips** of `frames` frames each, each with its own interval k uniform in
  [1, max_interval] (reduced to what the segment allows) and start uniform in [0, L − 1 − k·(frames − 1)]
  (the reference's torch.randint excludes the last start; included here);
  a segment shorter than `frames` repeats its last frame (reference);
- colour jitter drawn per sub-clip; time reversal and horizontal flip, each with probability 1/3,
  drawn once for both sub-clips.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .augment import JitterParams


@dataclass
class SamplingConfig:
    """How training samples are drawn from clips.

    frames:        frames per sub-clip (the network's window, 4)
    max_interval:  frame interval uniform in [1, max_interval] (4; the reference uses 3 on Epic-Kitchens)
    span:          frames of the segment both sub-clips come from (20, the reference's clip length);
                   None = the whole clip
    p_reverse:     probability of time reversal (1/3), both sub-clips together
    p_flip:        probability of a horizontal flip (1/3), both sub-clips together
    jitter:        ColorJitter strength (brightness = contrast = saturation = hue = 0.25); 0 = off
    """

    name: Literal["subclips"] = "subclips"
    frames: int = 4
    max_interval: int = 4
    span: int | None = 20
    p_reverse: float = 1.0 / 3.0
    p_flip: float = 1.0 / 3.0
    jitter: float = 0.25

    def __post_init__(self) -> None:
        if self.frames < 2:
            raise ValueError(f"sampling.frames must be >= 2, got {self.frames}")
        if self.max_interval < 1:
            raise ValueError(f"sampling.max_interval must be >= 1, got {self.max_interval}")
        if self.span is not None and self.span < 1:
            raise ValueError(f"sampling.span must be >= 1 or None, got {self.span}")
        for name in ("p_reverse", "p_flip"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"sampling.{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.jitter <= 0.5:
            raise ValueError(f"sampling.jitter must be in [0, 0.5], got {self.jitter}")


@dataclass(frozen=True)
class SamplePlan:
    """Everything random about one training sample (two sub-clips of one clip)."""

    global_index: int
    clip_index: int
    frame_indices: tuple[tuple[int, ...], tuple[int, ...]]
    reverse: bool
    flip: bool
    jitter: tuple[JitterParams, JitterParams] | None = field(default=None)


def steps_per_epoch(num_clips: int, world_size: int, batch_size: int) -> int:
    """Whole steps per epoch: ⌊num_clips / (world_size · batch_size)⌋."""
    if world_size < 1 or batch_size < 1:
        raise ValueError(f"world_size and batch_size must be >= 1, got {world_size}, {batch_size}")
    return num_clips // (world_size * batch_size)


def epoch_permutation(seed: int, epoch: int, num_clips: int) -> np.ndarray:
    """The clip order of an epoch: a permutation of range(num_clips), a function of (seed, epoch) only."""
    return np.random.default_rng((int(seed), int(epoch))).permutation(num_clips)


def global_indices(rank: int, world_size: int, step: int, batch_size: int) -> list[int]:
    """The epoch-global sample indices of (rank, step): (step·world_size + rank)·batch_size + i."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
    base = (step * world_size + rank) * batch_size
    return [base + i for i in range(batch_size)]


def sample_rng(seed: int, epoch: int, global_index: int, attempt: int = 0) -> np.random.Generator:
    """The generator of one sample (attempt > 0: a replacement draw after a failed clip)."""
    return np.random.default_rng((int(seed), int(epoch), int(global_index), 1, int(attempt)))


def subclip_indices(rng: np.random.Generator, length: int, frames: int, max_interval: int) -> tuple[int, ...]:
    """Frame indices of one sub-clip inside a segment of `length` frames (reference interval sampler)."""
    if length < frames:  # not enough frames: repeat the last one
        return tuple(min(i, length - 1) for i in range(frames))
    max_interval = min(max_interval, (length - 1) // (frames - 1))
    interval = int(rng.integers(1, max_interval + 1))
    start = int(rng.integers(0, length - 1 - interval * (frames - 1) + 1))
    return tuple(start + i * interval for i in range(frames))


def plan_sample(
    cfg: SamplingConfig, seed: int, epoch: int, global_index: int, clip_index: int, num_frames: int, attempt: int = 0
) -> SamplePlan:
    """The sample's two sub-clips (frame indices into the clip) and augmentation — pure function of its inputs."""
    if num_frames < 1:
        raise ValueError(f"clip {clip_index} has no frames")
    rng = sample_rng(seed, epoch, global_index, attempt)
    span = num_frames if cfg.span is None else min(cfg.span, num_frames)
    offset = int(rng.integers(0, num_frames - span + 1))
    pair = tuple(
        tuple(offset + i for i in subclip_indices(rng, span, cfg.frames, cfg.max_interval)) for _ in range(2)
    )
    jitter = (JitterParams.draw(rng, cfg.jitter), JitterParams.draw(rng, cfg.jitter)) if cfg.jitter > 0 else None
    reverse = bool(rng.uniform() < cfg.p_reverse)
    flip = bool(rng.uniform() < cfg.p_flip)
    return SamplePlan(global_index, clip_index, pair, reverse, flip, jitter)
