"""egomono4d.reconstruction: whole clips from windows — window inputs, batched inference, Sim(3) stitching.

`reconstruct_clip(frames, predictor, flows=...)` does it all; `make_windows` / `predict_windows` /
`stitch_windows` are the separate steps (the Ray service batches windows of several clips itself).
`ProvidedDepthPredictor` is the RGB-D path (given depth + K + flow, poses by weighted Procrustes).
`refine_clip(window_outputs, windows, tracks=..., config=RefineConfig())` stitches with one camera per
clip, a global pose graph over the windows (GTSAM or scipy) and optional bundle adjustment.
"""

from .clip import reconstruct_clip, resolve_flows
from .provided_depth import ProvidedDepthConfig, ProvidedDepthPredictor, rgbd_window_outputs
from .refine import RefineConfig, refine_clip
from .stitching import StitchConfig, scene_extent, stitch_windows, validate_windows
from .types import ClipReconstruction, RefineReport, WindowAlignment
from .windows import WindowBatch, WindowPredictor, make_windows, model_videos, predict_windows

__all__ = [
    "ClipReconstruction",
    "ProvidedDepthConfig",
    "ProvidedDepthPredictor",
    "RefineConfig",
    "RefineReport",
    "StitchConfig",
    "WindowAlignment",
    "WindowBatch",
    "WindowPredictor",
    "make_windows",
    "model_videos",
    "predict_windows",
    "reconstruct_clip",
    "refine_clip",
    "resolve_flows",
    "rgbd_window_outputs",
    "scene_extent",
    "stitch_windows",
    "validate_windows",
]
