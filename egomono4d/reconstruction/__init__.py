"""egomono4d.reconstruction: whole clips from windows — window inputs, batched inference, Sim(3) stitching.

`reconstruct_clip(frames, predictor, flows=...)` does it all; `make_windows` / `predict_windows` /
`stitch_windows` are the separate steps (the Ray service batches windows of several clips itself).
`ProvidedDepthPredictor` is the RGB-D path (given depth + K + flow, poses by weighted Procrustes).
"""

from .clip import reconstruct_clip, resolve_flows
from .provided_depth import ProvidedDepthConfig, ProvidedDepthPredictor
from .stitching import StitchConfig, scene_extent, stitch_windows, validate_windows
from .types import ClipReconstruction, WindowAlignment
from .windows import WindowBatch, WindowPredictor, make_windows, model_videos, predict_windows

__all__ = [
    "ClipReconstruction",
    "ProvidedDepthConfig",
    "ProvidedDepthPredictor",
    "StitchConfig",
    "WindowAlignment",
    "WindowBatch",
    "WindowPredictor",
    "make_windows",
    "model_videos",
    "predict_windows",
    "reconstruct_clip",
    "resolve_flows",
    "scene_extent",
    "stitch_windows",
    "validate_windows",
]
