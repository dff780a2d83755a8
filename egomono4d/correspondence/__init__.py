"""egomono4d.correspondence: optical flow, long-term 2D tracks, static/dynamic masks and 3D flow labels.

Units follow docs/conventions.md: flows and tracks in **pixels** (xy, pixel centres at +0.5),
`forward[t]` frame t → t+1, `backward[t]` frame t+1 → t; the model's normalized flows come from
`FlowResult.to_model_inputs()` (pixels divided by (W, H)). Poses are camera-to-world.

- Flow:   `FlowConfig` (name "dis" | "gmflow") + `get_flow_provider(cfg).compute(frames) -> FlowResult`
- Tracks: `TrackConfig` (name "flow_chain" | "klt" | "cotracker") + `get_track_provider(cfg).track(...) -> Tracks2D`
- Masks:  `epipolar_dynamic_masks`, `flow_residual_dynamic_masks`, `merge_segmenter_masks` -> `DynamicMasks`
          and `flying_pixel_masks` (numpy adapter of `egomono4d.geometry.flying_pixel_mask`)
- 3D flow labels: `lift_tracks_to_3d(tracks, world_points, extrinsics, ...) -> Tracks3D`
- Bench:  `egomono4d bench correspondence` (`service.bench.correspondence`)
"""

import importlib

# name -> submodule; each submodule is imported when one of its names is first read (PEP 562), so a reader of
# `Tracks3D` / `TrackSpans` (egomono4d.io, the committers) does not import torch and OpenCV with the flow code
_SUBMODULE = {
    **dict.fromkeys(["DISFlowProvider", "FlowConfig", "FlowProvider", "GMFlowProvider", "get_flow_provider"], "flow"),
    **dict.fromkeys(["FlowResult", "flow_to_normalized", "flow_to_pixels"], "flow_result"),
    "lift_tracks_to_3d": "lift",
    "Tracks3D": "tracks3d",
    "TrackSpans": "spans",
    **dict.fromkeys(["DynamicMasks", "epipolar_dynamic_masks", "flow_residual_dynamic_masks", "flying_pixel_masks",
                     "merge_segmenter_masks", "rigid_flow"], "masks"),
    **dict.fromkeys(["CoTrackerSlot", "FlowChainTracker", "KLTTracker", "TrackConfig", "TrackProvider", "Tracks2D",
                     "get_track_provider", "query_grid"], "tracks"),
}


def __getattr__(name: str):
    if name in _SUBMODULE:
        value = getattr(importlib.import_module(f"{__name__}.{_SUBMODULE[name]}"), name)
        globals()[name] = value  # read once
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "CoTrackerSlot",
    "DISFlowProvider",
    "DynamicMasks",
    "FlowChainTracker",
    "FlowConfig",
    "FlowProvider",
    "FlowResult",
    "GMFlowProvider",
    "KLTTracker",
    "TrackConfig",
    "TrackProvider",
    "TrackSpans",
    "Tracks2D",
    "Tracks3D",
    "epipolar_dynamic_masks",
    "flow_residual_dynamic_masks",
    "flow_to_normalized",
    "flow_to_pixels",
    "flying_pixel_masks",
    "get_flow_provider",
    "get_track_provider",
    "lift_tracks_to_3d",
    "merge_segmenter_masks",
    "query_grid",
    "rigid_flow",
]
