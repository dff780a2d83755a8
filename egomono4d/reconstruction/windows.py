"""The model's input (`WindowBatch`, for inference and training alike), cutting a clip into it, and running a
predictor over batches of windows.

`make_windows` turns a clip (frames + pixel flows + optional per-frame / per-pair extras) into a
`WindowBatch` of N windows with the model's input layout; `predict_windows` runs any
`WindowPredictor` over it, several windows per forward call. The Ray service may concatenate
`WindowBatch`es of several clips (same F, H, W) and split the outputs back per clip. A training batch is a
`WindowBatch` too (built by `egomono4d.training.data.collate`), with `targets` (`WindowTargets`: what the
losses compare the window output with).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from jaxtyping import Bool, Float
from torch import Tensor

from egomono4d.geometry import all_finite, plan_windows
from egomono4d.model.output import WindowOutput

__all__ = [
    "WindowBatch",
    "WindowPredictor",
    "WindowTargets",
    "as_tensor",
    "make_windows",
    "model_videos",
    "predict_windows",
]


@runtime_checkable
class WindowPredictor(Protocol):
    """Anything with the model's window signature (EgoMono4D, ProvidedDepthPredictor, test doubles).

    videos (B, F, 3, H, W) float RGB in [0, 1]; flows_forward / flows_backward (B, F-1, H, W, 2)
    **normalized** (pixels / (W, H)); extras: per-window tensors from `WindowBatch.extras`.
    """

    def forward_window(
        self, videos: Tensor, flows_forward: Tensor, flows_backward: Tensor, **extras: Tensor
    ) -> WindowOutput: ...


def as_tensor(name: str, value: Any, dtype: torch.dtype | None = None) -> Tensor:
    """numpy / torch / nested lists → tensor (no copy where possible); clear error naming the input."""
    if isinstance(value, Tensor):
        out = value
    else:
        try:
            out = torch.from_numpy(np.ascontiguousarray(value))
        except (TypeError, ValueError) as error:
            raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(value).__name__}") from error
    return out if dtype is None else out.to(dtype)


@dataclass
class WindowTargets:
    """What the training losses compare a batch's window output with (`egomono4d.losses.losses_on_batch`);
    N rows (2k, 2k+1: the two sub-clips of one clip, the camera-consistency pair), F frames at H×W:

    flows_forward_mask:  (N, F-1, H, W) float photometric flow confidence in [0, 1] (on frame t's pixels)
    flows_backward_mask: (N, F-1, H, W) the same for the backward flow (on frame t+1's pixels)
    prior_points:        (N, F, H, W, 3) float the prior's camera-space points (e.g. UniDepth, metres)
    non_flying:          (N, F, H, W) float 1 − flying pixel of the prior depth
    static_masks:        (N, F, H, W) float 1 on static scene, 0 on hands / moving objects
    track_xy:            (N, F, T, 2) float **normalized** positions of T tracks (queried at frame 0)
    track_visibility:    (N, F, T) bool
    """

    flows_forward_mask: Float[Tensor, "n pair h w"]
    flows_backward_mask: Float[Tensor, "n pair h w"]
    prior_points: Float[Tensor, "n frame h w 3"]
    non_flying: Float[Tensor, "n frame h w"]
    static_masks: Float[Tensor, "n frame h w"]
    track_xy: Float[Tensor, "n frame track 2"]
    track_visibility: Bool[Tensor, "n frame track"]

    def to(self, device: torch.device | str) -> WindowTargets:
        """Every tensor on `device`."""
        return WindowTargets(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


@dataclass
class WindowBatch:
    """Model inputs of N windows of F frames at H×W — what the network sees, at inference and in training.

    windows:         (start, stop) clip frames per window, length N (a training batch: (0, F) per row, each
                     row a whole sub-clip)
    videos:          (N, F, 3, H, W) uint8 RGB 0–255 (from uint8 frames; possibly a channel-last view) or
                     float32 RGB in [0, 1]; `predict_windows` hands the model contiguous float32 in [0, 1]
                     (`model_videos`)
    flows_forward:   (N, F-1, H, W, 2) float32 normalized, frame t → t+1
    flows_backward:  (N, F-1, H, W, 2) float32 normalized, frame t+1 → t
    extras:          name → (N, F, ...) per-frame or (N, F-1, ...) per-pair tensors, passed to the
                     predictor as keyword arguments (a clip's supplied camera: `intrinsics_pixels`
                     (N, F, 3, 3) **pixel** K, the one name and convention every predictor reads)
    targets:         a training batch's supervision (`WindowTargets`); None at inference
    """

    windows: list[tuple[int, int]]
    videos: Tensor
    flows_forward: Float[Tensor, "n pair h w 2"]
    flows_backward: Float[Tensor, "n pair h w 2"]
    extras: dict[str, Tensor] = field(default_factory=dict)
    targets: WindowTargets | None = None

    def __len__(self) -> int:
        return len(self.windows)

    def to(self, device: torch.device | str) -> WindowBatch:
        """Every tensor (inputs, extras, targets) on `device`."""
        return WindowBatch(
            list(self.windows),
            self.videos.to(device),
            self.flows_forward.to(device),
            self.flows_backward.to(device),
            {name: value.to(device) for name, value in self.extras.items()},
            None if self.targets is None else self.targets.to(device),
        )

    @staticmethod
    def concatenate(batches: Sequence[WindowBatch]) -> WindowBatch:
        """One batch of the windows of `batches` (e.g. of several clips), in order.

        All must share F, H, W and the same extras names; `windows` then repeats clip-local ranges,
        so split the predictions back with `len(batch)` of each part. One batch is returned as it is (no copy
        of a clip's windows).
        """
        if not batches:
            raise ValueError("WindowBatch.concatenate needs at least one batch")
        if len(batches) == 1 and batches[0].targets is None:
            return batches[0]
        if any(b.targets is not None for b in batches):
            raise ValueError("WindowBatch.concatenate joins inference windows; training batches come from collate")
        names = set(batches[0].extras)
        for i, b in enumerate(batches):
            if set(b.extras) != names:
                raise ValueError(f"batch {i} has extras {sorted(b.extras)}, batch 0 has {sorted(names)}")
            if b.videos.shape[1:] != batches[0].videos.shape[1:]:
                raise ValueError(
                    f"batch {i} has windows of shape {tuple(b.videos.shape[1:])}, batch 0 "
                    f"{tuple(batches[0].videos.shape[1:])}: only equal window sizes batch together"
                )
        return WindowBatch(
            windows=[w for b in batches for w in b.windows],
            videos=torch.cat([b.videos for b in batches]),
            flows_forward=torch.cat([b.flows_forward for b in batches]),
            flows_backward=torch.cat([b.flows_backward for b in batches]),
            extras={n: torch.cat([b.extras[n] for b in batches]) for n in sorted(names)},
        )

    def select(self, index: slice) -> WindowBatch:
        """The windows `index` (a slice) of the batch (inputs, extras and targets)."""
        targets = self.targets
        if targets is not None:
            targets = WindowTargets(**{f.name: getattr(targets, f.name)[index] for f in fields(targets)})
        return WindowBatch(
            self.windows[index],
            self.videos[index],
            self.flows_forward[index],
            self.flows_backward[index],
            {name: value[index] for name, value in self.extras.items()},
            targets,
        )


def _check_frames(frames: Tensor) -> Tensor:
    """frames (T, H, W, 3) uint8 (kept) or float in [0, 1] (as float32)."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must have shape (T, H, W, 3), got {tuple(frames.shape)}")
    if frames.dtype == torch.uint8:
        return frames
    if frames.dtype.is_floating_point:
        frames = frames.to(torch.float32)
        if frames.numel() and not (all_finite(frames) and frames.min() >= 0 and frames.max() <= 1):
            raise ValueError("frames given as floats must be finite RGB in [0, 1]")
        return frames
    raise TypeError(f"frames must be uint8 (0-255) or float in [0, 1], got {frames.dtype}")


def model_videos(videos: Tensor, device: torch.device | str | None = None) -> Tensor:
    """A `WindowBatch.videos` slice as the model takes it: contiguous float32 RGB in [0, 1] on `device`.

    uint8 videos travel as bytes and are converted after the move (on the accelerator, if any).
    """
    if device is not None:
        videos = videos.to(device)
    if videos.dtype == torch.uint8:
        return videos.to(torch.float32, memory_format=torch.contiguous_format).div_(255.0)
    return videos.to(torch.float32, memory_format=torch.contiguous_format)


def make_windows(
    frames: Any,
    flows_forward: Any,
    flows_backward: Any,
    *,
    window: int = 4,
    overlap: int = 1,
    extras: Mapping[str, Any] | None = None,
    windows: Sequence[tuple[int, int]] | None = None,
) -> WindowBatch:
    """Cut a clip into windows of model inputs.

    frames: (T, H, W, 3) uint8 or float in [0, 1]; flows_forward / flows_backward: (T-1, H, W, 2)
    in **pixels** (converted to normalized here). extras: arrays whose first dimension is T (sliced
    per window as frames [start, stop)) or T-1 (sliced as pairs [start, stop-1)). windows: an
    explicit plan; by default `plan_windows(T, window, overlap)`.
    """
    frames_t = _check_frames(as_tensor("frames", frames))
    num_frames, height, width = frames_t.shape[:3]
    if num_frames < 1:
        raise ValueError("frames is empty (T = 0)")
    fwd = as_tensor("flows_forward", flows_forward, torch.float32)
    bwd = as_tensor("flows_backward", flows_backward, torch.float32)
    for name, flow in (("flows_forward", fwd), ("flows_backward", bwd)):
        if tuple(flow.shape) != (num_frames - 1, height, width, 2):
            raise ValueError(
                f"{name} must have shape (T-1, H, W, 2) = {(num_frames - 1, height, width, 2)} for "
                f"{num_frames} frames, got {tuple(flow.shape)}"
            )
        if not all_finite(flow):
            raise ValueError(f"{name} contains non-finite values (NaN/inf); mark bad flow with a validity mask")
    scale = torch.tensor([float(width), float(height)])
    plan = list(windows) if windows is not None else plan_windows(num_frames, window, overlap)
    for start, stop in plan:
        if not 0 <= start < stop <= num_frames:
            raise ValueError(f"window {(start, stop)} is outside the clip's {num_frames} frames")
    sizes = {stop - start for start, stop in plan}
    if len(sizes) != 1:
        raise ValueError(f"all windows must have the same number of frames, got sizes {sorted(sizes)}")

    extras_t: dict[str, Tensor] = {}
    for name, value in (extras or {}).items():
        tensor = as_tensor(f"extras[{name!r}]", value)
        if tensor.ndim >= 1 and tensor.shape[0] == num_frames:
            extras_t[name] = torch.stack([tensor[start:stop] for start, stop in plan])
        elif tensor.ndim >= 1 and tensor.shape[0] == num_frames - 1:
            extras_t[name] = torch.stack([tensor[start : stop - 1] for start, stop in plan])
        else:
            raise ValueError(
                f"extras[{name!r}] must have first dimension T={num_frames} (per frame) or "
                f"T-1={num_frames - 1} (per pair), got shape {tuple(tensor.shape)}"
            )
    # frames are stacked in their own dtype (uint8: 4x less to copy and to ship) and viewed channel-first;
    # flows are stacked (one copy) and normalized in place
    return WindowBatch(
        windows=[(int(s), int(e)) for s, e in plan],
        videos=torch.stack([frames_t[start:stop] for start, stop in plan]).permute(0, 1, 4, 2, 3),
        flows_forward=torch.stack([fwd[start : stop - 1] for start, stop in plan]).div_(scale),
        flows_backward=torch.stack([bwd[start : stop - 1] for start, stop in plan]).div_(scale),
        extras=extras_t,
    )


def predict_windows(
    predictor: WindowPredictor,
    batch: WindowBatch,
    *,
    windows_per_batch: int = 8,
    device: torch.device | str | None = None,
    compact: bool = False,
) -> WindowOutput:
    """Run `predictor.forward_window` over the batch, `windows_per_batch` windows per call (no grad).

    Inputs are moved to `device` (default: left where they are) and converted to the model's float32 one
    call's part at a time; outputs are returned on the CPU, concatenated over all windows (B = len(batch)).
    compact: each part's output is made `WindowOutput.compact()` as it arrives (what a replica ships: float16
    weights, surfaces derived), so a clip's full-precision outputs are never all held at once — the
    result equals `predict_windows(...).compact()`. Memory then grows with the clip by 6 bytes per pixel
    per window frame, plus one part's inputs and full outputs.
    """
    if not isinstance(windows_per_batch, int) or windows_per_batch < 1:
        raise ValueError(f"windows_per_batch must be an int >= 1, got {windows_per_batch!r}")
    if not callable(getattr(predictor, "forward_window", None)):
        raise TypeError(f"predictor {type(predictor).__name__} has no forward_window(videos, flows_forward, flows_backward)")
    results: list[WindowOutput] = []
    starts = range(0, len(batch), windows_per_batch)
    # each part's videos converted just before its call (on an accelerator: moved as bytes, converted there):
    # converting every part first held the whole clip's float32 videos (12 bytes per pixel per window frame)
    with torch.no_grad():
        for first in starts:
            part = batch.select(slice(first, first + windows_per_batch))
            move = (lambda x: x.to(device)) if device is not None else (lambda x: x)
            out = predictor.forward_window(
                model_videos(part.videos, device),
                move(part.flows_forward),
                move(part.flows_backward),
                **{name: move(value) for name, value in part.extras.items()},
            )
            if not isinstance(out, WindowOutput):
                raise TypeError(f"{type(predictor).__name__}.forward_window returned {type(out).__name__}, not WindowOutput")
            if out.depths.shape[0] != len(part):
                raise ValueError(f"predictor returned {out.depths.shape[0]} windows for a batch of {len(part)}")
            results.append(out.compact() if compact else out.to("cpu"))
            del out
    return WindowOutput.concatenate(results)
