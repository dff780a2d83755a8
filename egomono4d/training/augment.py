"""The reference's training augmentation on one sub-clip (`dataset/dataset.py::egomono4d_data_augmentation`).

- **Colour jitter** per sub-clip (one draw for all its frames): torchvision's `ColorJitter(brightness=0.25,
  contrast=0.25, saturation=0.25, hue=0.25)` — factors b, c, s uniform in [0.75, 1.25], hue shift h uniform
  in [−0.25, 0.25] (fraction of the colour wheel), the four operations in a random order. Reimplemented
  here (torchvision is not a dependency) with torchvision's formulas: brightness x·b; contrast blends with
  the mean of the frame's grey image (ITU-R 601: 0.299 R + 0.587 G + 0.114 B); saturation blends with the
  grey image; hue rotates H in HSV; each step clamps to [0, 1]. The result is quantized back to uint8
  (the flows and the photometric masks are computed on uint8 frames; the network sees k/255).
- **Time reversal** (p = 1/3) and **horizontal flip** (p = 1/3), one decision for both sub-clips of a
  sample. A flip mirrors every per-pixel label and sets cx → 1 − cx (normalized K; prior points then get
  x → −x, exactly `unproject` of the mirrored depth with the mirrored K). Time reversal reverses every
  per-frame array (the reference forgets to reverse its per-frame intrinsics; here they follow their frames).

Flows and tracks are computed *after* augmentation from the augmented frames, as the reference does (its
GMFlow / CoTracker run in the training step). When a `SubClip` already carries flows or tracks (e.g. cached),
the transforms update them consistently: flip → flow fields mirrored with x components negated, track x →
W − x; time reversal → forward and backward swapped and reversed (with their masks). Tracks queried at frame 0
cannot be time-reversed (they would start at the last frame): `reverse_time` drops them (`tracks=None`) so
the caller recomputes them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..correspondence import FlowResult, Tracks2D


@dataclass
class SubClip:
    """One sub-clip of F frames at H×W with its labels (numpy; what augmentation and flow see).

    frames:           (F, H, W, 3) uint8 RGB
    prior_depth:      (F, H, W) float32 prior z-depth
    prior_intrinsics: (F, 3, 3) float32 **normalized** K of the prior
    non_flying:       (F, H, W) float32 in {0, 1}
    static:           (F, H, W) float32 in {0, 1} (1 = static)
    flows:            optional `FlowResult` of the F frames: forward / backward (F-1, H, W, 2) **pixels**, their
                      validity and photometric masks (F-1, H, W) (the masks in [0, 1] weigh the flow losses)
    tracks:           optional `Tracks2D` (pixels; dense `positions` (F, N, 2), `visible` (F, N)), queried at
                      frame 0
    indices:          (F,) the frames' indices in the source clip (after any reversal)
    """

    frames: np.ndarray
    prior_depth: np.ndarray
    prior_intrinsics: np.ndarray
    non_flying: np.ndarray
    static: np.ndarray
    flows: FlowResult | None = None
    tracks: Tracks2D | None = None
    indices: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        f, h, w = self.frames.shape[:3]
        return f, h, w


# ------------------------------------------------------------------------------------------- colour jitter


@dataclass(frozen=True)
class JitterParams:
    """One ColorJitter draw: factors (1 = identity), hue shift in turns, and the order of the 4 operations."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0
    order: tuple[int, ...] = (0, 1, 2, 3)  # 0 brightness, 1 contrast, 2 saturation, 3 hue

    @staticmethod
    def draw(rng: np.random.Generator, strength: float = 0.25) -> JitterParams:
        """torchvision's ColorJitter(strength, strength, strength, hue=strength) sampling."""
        lo, hi = max(0.0, 1.0 - strength), 1.0 + strength
        order = tuple(int(i) for i in rng.permutation(4))
        b, c, s = (float(rng.uniform(lo, hi)) for _ in range(3))
        return JitterParams(b, c, s, float(rng.uniform(-strength, strength)), order)


def _grey(rgb: np.ndarray) -> np.ndarray:
    return 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]


def _blend(a: np.ndarray, b: np.ndarray, factor: float) -> np.ndarray:
    return np.clip(factor * a + (1.0 - factor) * b, 0.0, 1.0)


def _rotate_hue(rgb: np.ndarray, shift: float) -> np.ndarray:
    """Hue rotation by `shift` turns in HSV (torchvision's `adjust_hue`), rgb float in [0, 1]."""
    hsv = cv2.cvtColor(rgb.astype(np.float32), cv2.COLOR_RGB2HSV)  # H in degrees [0, 360)
    hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * shift, 360.0)
    return np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0.0, 1.0)


def color_jitter(frames: np.ndarray, params: JitterParams) -> np.ndarray:
    """frames (F, H, W, 3) uint8 → jittered uint8, the same draw for every frame of the sub-clip."""
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"color_jitter: frames must be (F, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    x = frames.astype(np.float32) / 255.0
    out = np.empty_like(x)
    for i, frame in enumerate(x):
        for op in params.order:
            if op == 0 and params.brightness != 1.0:
                frame = np.clip(frame * params.brightness, 0.0, 1.0)
            elif op == 1 and params.contrast != 1.0:
                frame = _blend(frame, np.float32(_grey(frame).mean()), params.contrast)
            elif op == 2 and params.saturation != 1.0:
                frame = _blend(frame, _grey(frame)[..., None], params.saturation)
            elif op == 3 and params.hue != 0.0:
                frame = _rotate_hue(frame, params.hue)
        out[i] = frame
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------- geometry


def flip_intrinsics(intrinsics: np.ndarray) -> np.ndarray:
    """Normalized K (..., 3, 3) of the horizontally mirrored image: cx → 1 − cx (reference)."""
    flipped = np.array(intrinsics, dtype=np.float32, copy=True)
    flipped[..., 0, 2] = 1.0 - flipped[..., 0, 2]
    return flipped


def flip_horizontal(clip: SubClip) -> SubClip:
    """Mirror left-right: frames and per-pixel labels along W, cx → 1 − cx, flows (x negated), tracks (x → W − x)."""
    _, _, w = clip.shape
    flows = None
    if clip.flows is not None:
        f = clip.flows
        field = lambda a: np.ascontiguousarray(a[:, :, ::-1])  # (F-1, H, W[, 2]) mirrored along W
        vector = lambda a: field(a) * np.array([-1.0, 1.0], dtype=a.dtype)  # pixel flow: x displacement flips
        flows = FlowResult(vector(f.forward), vector(f.backward), field(f.forward_valid), field(f.backward_valid),
                           field(f.forward_photometric), field(f.backward_photometric), f.notes)  # fmt: skip
    tracks = None
    if clip.tracks is not None:
        t = clip.tracks
        mirror_x = lambda xy: np.column_stack([w - xy[:, 0], xy[:, 1]]).astype(np.float32)
        tracks = replace(t, span_xy=mirror_x(t.span_xy), span_visible=t.span_visible.copy(),
                         query_points=mirror_x(t.query_points))  # fmt: skip
    return replace(
        clip,
        frames=np.ascontiguousarray(clip.frames[:, :, ::-1]),
        prior_depth=np.ascontiguousarray(clip.prior_depth[:, :, ::-1]),
        prior_intrinsics=flip_intrinsics(clip.prior_intrinsics),
        non_flying=np.ascontiguousarray(clip.non_flying[:, :, ::-1]),
        static=np.ascontiguousarray(clip.static[:, :, ::-1]),
        flows=flows,
        tracks=tracks,
    )


def reverse_time(clip: SubClip) -> SubClip:
    """Play backwards: every per-frame array reversed; forward ↔ backward flows swapped and reversed.

    Tracks (queried at frame 0) are dropped: recompute them on the result.
    """
    flows = None
    if clip.flows is not None:
        f = clip.flows
        back = lambda a: np.ascontiguousarray(a[::-1])
        flows = FlowResult(back(f.backward), back(f.forward), back(f.backward_valid), back(f.forward_valid),
                           back(f.backward_photometric), back(f.forward_photometric), f.notes)  # fmt: skip
    return replace(
        clip,
        frames=np.ascontiguousarray(clip.frames[::-1]),
        prior_depth=np.ascontiguousarray(clip.prior_depth[::-1]),
        prior_intrinsics=np.ascontiguousarray(clip.prior_intrinsics[::-1]),
        non_flying=np.ascontiguousarray(clip.non_flying[::-1]),
        static=np.ascontiguousarray(clip.static[::-1]),
        flows=flows,
        tracks=None,
        indices=None if clip.indices is None else np.ascontiguousarray(clip.indices[::-1]),
    )


def augment_pair(
    clips: tuple[SubClip, SubClip], jitter: tuple[JitterParams, JitterParams] | None, reverse: bool, flip: bool
) -> tuple[SubClip, SubClip]:
    """The reference's order: colour jitter per sub-clip, then time reversal, then the flip on both."""
    out = []
    for clip, params in zip(clips, jitter or (None, None)):
        if params is not None:
            clip = replace(clip, frames=color_jitter(clip.frames, params))
        if reverse:
            clip = reverse_time(clip)
        if flip:
            clip = flip_horizontal(clip)
        out.append(clip)
    return out[0], out[1]
