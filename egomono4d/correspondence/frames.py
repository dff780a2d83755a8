"""Validation of the frame stacks that correspondence providers consume."""

from __future__ import annotations

import cv2
import numpy as np
import torch


def as_frames(frames, *, name: str = "frames", min_frames: int = 1) -> np.ndarray:
    """Check and return a clip as a contiguous (T, H, W, 3) uint8 RGB numpy array.

    Accepts numpy or torch uint8. Raises ValueError naming `name` and the problem for a wrong
    rank, channel count, dtype, empty image or fewer than `min_frames` frames.
    """
    if isinstance(frames, torch.Tensor):
        frames = frames.detach().cpu().numpy()
    if not isinstance(frames, np.ndarray):
        raise ValueError(f"{name}: expected a (T, H, W, 3) uint8 array, got {type(frames).__name__}")
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (T, H, W, 3) RGB, got {tuple(frames.shape)}")
    if frames.dtype != np.uint8:
        raise ValueError(f"{name}: expected dtype uint8 (0..255 RGB), got {frames.dtype}")
    if frames.shape[1] < 2 or frames.shape[2] < 2:
        raise ValueError(f"{name}: image size {frames.shape[1]}×{frames.shape[2]} is too small (need ≥ 2×2)")
    if frames.shape[0] < min_frames:
        raise ValueError(f"{name}: need at least {min_frames} frame(s), got {frames.shape[0]}")
    return np.ascontiguousarray(frames)


def as_clip_list(clips, *, name: str = "clips") -> list[np.ndarray]:
    """A batch of clips — a list of (T, H, W, 3) arrays or one (B, T, H, W, 3) array — as a list."""
    if isinstance(clips, torch.Tensor):
        clips = clips.detach().cpu().numpy()
    if isinstance(clips, np.ndarray):
        if clips.ndim != 5:
            raise ValueError(f"{name}: expected (B, T, H, W, 3) or a list of clips, got shape {clips.shape}")
        clips = list(clips)
    if not isinstance(clips, (list, tuple)):
        raise ValueError(f"{name}: expected a list of clips or a (B, T, H, W, 3) array, got {type(clips).__name__}")
    return [as_frames(clip, name=f"{name}[{i}]") for i, clip in enumerate(clips)]


def uniform_frame_notes(frames: np.ndarray, *, min_std: float = 1.0) -> tuple[str, ...]:
    """Notes for frames with (almost) no texture, where flow and tracks are meaningless: a frame whose
    largest per-channel intensity standard deviation (population, over its pixels) is below `min_std`.
    frames: (T, H, W, 3) uint8 (`cv2.meanStdDev`, one pass in C; numpy's std converts to float64 first)."""
    notes = []
    for t, frame in enumerate(frames):
        std = float(cv2.meanStdDev(np.ascontiguousarray(frame))[1].max())
        if std < min_std:
            notes.append(f"frame {t} is uniform (intensity std {std:.2f} < {min_std}): its flow is undetermined")
    return tuple(notes)
