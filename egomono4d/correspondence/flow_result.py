"""`FlowResult`: bidirectional optical flow of one clip, plus its validity and photometric masks.

Units and directions (docs/conventions.md): flows are in **pixels**, xy order, displacement of a
pixel centre; `forward[t]` maps frame t → t+1 and lives on frame t's pixels, `backward[t]` maps
frame t+1 → t and lives on frame t+1's pixels. The model consumes **normalized** flows (pixels
divided by (W, H)); `to_model_inputs` converts.
"""

from __future__ import annotations

import numpy as np
import torch

from .consistency import photometric_masks


def flow_to_normalized(flow, height: int, width: int):
    """Pixel flow (..., 2) -> normalized flow (divided by (W, H)); numpy or torch in, same out."""
    scale = (float(width), float(height))
    if isinstance(flow, torch.Tensor):
        return flow / flow.new_tensor(scale)
    return (np.asarray(flow) / np.asarray(scale, dtype=np.float32)).astype(np.float32)


def flow_to_pixels(flow_normalized, height: int, width: int):
    """Normalized flow (..., 2) -> pixel flow (multiplied by (W, H)); numpy or torch in, same out."""
    scale = (float(width), float(height))
    if isinstance(flow_normalized, torch.Tensor):
        return flow_normalized * flow_normalized.new_tensor(scale)
    return (np.asarray(flow_normalized) * np.asarray(scale, dtype=np.float32)).astype(np.float32)


class FlowResult:
    """Bidirectional flow of a clip of T frames at H×W (numpy arrays).

    forward:               (T-1, H, W, 2) float32 pixels, frame t -> t+1, on frame t's pixels
    backward:              (T-1, H, W, 2) float32 pixels, frame t+1 -> t, on frame t+1's pixels
    forward_valid:         (T-1, H, W) bool, forward-backward consistent and landing inside the image
    backward_valid:        (T-1, H, W) bool, the same for the backward flow
    forward_photometric:   (T-1, H, W) float32 in [0, 1], (1 - max_c |I_t - warp(I_t+1)|)^8 (reference mask)
    backward_photometric:  (T-1, H, W) float32 in [0, 1], (1 - max_c |I_t+1 - warp(I_t)|)^8
    notes:                 reasons a consumer should distrust parts of the result (e.g. uniform frames)

    The photometric masks are given, or made on first read from `frames` (the clip's (T, H, W, 3) RGB, held
    by reference: not to be modified while the masks are unread) with exponent `photometric_power` (`consistency.photometric_masks`): only training's loss
    weights read them, so a reconstruction never pays for them.
    """

    def __init__(self, forward: np.ndarray, backward: np.ndarray, forward_valid: np.ndarray,
                 backward_valid: np.ndarray, forward_photometric: np.ndarray | None = None,
                 backward_photometric: np.ndarray | None = None, notes: tuple[str, ...] = (), *,
                 frames: np.ndarray | None = None, photometric_power: float = 8.0) -> None:
        if (forward_photometric is None) != (backward_photometric is None):
            raise ValueError("FlowResult: give both photometric masks or neither")
        if forward_photometric is None and frames is None:
            raise ValueError("FlowResult: give the photometric masks or the frames they are made from")
        self.forward, self.backward = forward, backward
        self.forward_valid, self.backward_valid = forward_valid, backward_valid
        self.notes = tuple(notes)
        self.photometric_power = float(photometric_power)
        self._photometric = None if forward_photometric is None else (forward_photometric, backward_photometric)
        self._frames = None if forward_photometric is not None else frames

    def __repr__(self) -> str:
        made = "made" if self._photometric is not None else "lazy"
        return f"FlowResult({self.num_frames} frames, {self.height}x{self.width}, photometric {made}, notes={self.notes})"

    def _masks(self) -> tuple[np.ndarray, np.ndarray]:
        if self._photometric is None:
            self._photometric = photometric_masks(self._frames, self.forward, self.backward, self.photometric_power)
            self._frames = None
        return self._photometric

    @property
    def photometric_made(self) -> bool:
        """Whether the photometric masks exist yet (given, or made by a read)."""
        return self._photometric is not None

    @property
    def forward_photometric(self) -> np.ndarray:
        return self._masks()[0]

    @property
    def backward_photometric(self) -> np.ndarray:
        return self._masks()[1]

    @property
    def num_pairs(self) -> int:
        return int(self.forward.shape[0])

    @property
    def num_frames(self) -> int:
        return self.num_pairs + 1

    @property
    def height(self) -> int:
        return int(self.forward.shape[1])

    @property
    def width(self) -> int:
        return int(self.forward.shape[2])

    def forward_normalized(self) -> np.ndarray:
        """(T-1, H, W, 2) forward flow divided by (W, H)."""
        return flow_to_normalized(self.forward, self.height, self.width)

    def backward_normalized(self) -> np.ndarray:
        """(T-1, H, W, 2) backward flow divided by (W, H)."""
        return flow_to_normalized(self.backward, self.height, self.width)

    def frames(self, start: int, stop: int) -> FlowResult:
        """The flow of frames [start, stop) (pairs start .. stop-2), e.g. one window of the clip."""
        if not 0 <= start < stop <= self.num_frames:
            raise ValueError(f"frames({start}, {stop}): range outside the clip's {self.num_frames} frames")
        pairs = slice(start, stop - 1)
        if self._photometric is None:  # still lazy: the window's masks are made from its own frames when read
            return FlowResult(self.forward[pairs], self.backward[pairs], self.forward_valid[pairs],
                              self.backward_valid[pairs], notes=self.notes, frames=self._frames[start:stop],
                              photometric_power=self.photometric_power)
        return FlowResult(
            self.forward[pairs],
            self.backward[pairs],
            self.forward_valid[pairs],
            self.backward_valid[pairs],
            self.forward_photometric[pairs],
            self.backward_photometric[pairs],
            self.notes,
        )

    def to_model_inputs(self, device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(flows_forward, flows_backward) as torch (1, T-1, H, W, 2) **normalized**, for `forward_window`."""
        fwd = torch.from_numpy(self.forward_normalized()).unsqueeze(0).to(device)
        bwd = torch.from_numpy(self.backward_normalized()).unsqueeze(0).to(device)
        return fwd, bwd

    @staticmethod
    def batch_model_inputs(
        results: list[FlowResult], device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Windows of equal length and size -> (flows_forward, flows_backward) (B, F-1, H, W, 2) normalized."""
        if not results:
            raise ValueError("batch_model_inputs: no FlowResults given")
        shapes = {r.forward.shape for r in results}
        if len(shapes) != 1:
            raise ValueError(f"batch_model_inputs: windows differ in shape {sorted(shapes)}; batch equal windows only")
        pairs = [r.to_model_inputs(device) for r in results]
        return torch.cat([p[0] for p in pairs]), torch.cat([p[1] for p in pairs])

    def masks_to_torch(self, device: torch.device | str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(forward_mask, backward_mask) (1, T-1, H, W) float: photometric mask × validity (loss weights)."""
        fwd = self.forward_photometric * self.forward_valid
        bwd = self.backward_photometric * self.backward_valid
        return (
            torch.from_numpy(fwd.astype(np.float32)).unsqueeze(0).to(device),
            torch.from_numpy(bwd.astype(np.float32)).unsqueeze(0).to(device),
        )
