"""Result types of whole-clip reconstruction: `ClipReconstruction` and per-window `WindowAlignment`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from jaxtyping import Bool, Float
from torch import Tensor

from egomono4d.io.outputs import ClipResult


@dataclass
class WindowAlignment:
    """How one window was placed in the clip's world frame.

    start, stop:        clip frames [start, stop) of the window
    overlap:            frames shared with what was stitched before it (0 for the first window)
    scale, rotation (3×3 nested list), translation (3,): the Sim(3) x_world = s R x_window + t
                        applied to the window (identity for the first window); its depths were
                        multiplied by `scale`
    residual:           confidence-weighted RMS distance (world units) between the aligned window's
                        points and the stitched points on the overlap frames (0 for the first window)
    relative_residual:  residual / scene extent of the clip
    fit_valid:          the confidence-weighted Umeyama fit was well posed (egomono4d.geometry.alignment);
                        False when it was not (the window was then aligned with uniform weights on
                        its finite points, or left at the identity if even that was degenerate)
    drift:              residual is an outlier (rule in egomono4d.reconstruction.stitching) or the fit
                        was not valid: the window's scale/pose may be inconsistent with its neighbours
    """

    start: int
    stop: int
    overlap: int
    scale: float
    rotation: list[list[float]]
    translation: list[float]
    residual: float
    relative_residual: float
    fit_valid: bool
    drift: bool

    def matrix(self) -> np.ndarray:
        """The 4×4 Sim(3) matrix [[s R, t], [0, 1]] (float64)."""
        out = np.eye(4)
        out[:3, :3] = self.scale * np.asarray(self.rotation, dtype=np.float64)
        out[:3, 3] = self.translation
        return out

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class RefineReport:
    """What the clip refinement (egomono4d.reconstruction.refine) did; recorded per clip in `clips`.

    solver:               "gtsam" | "scipy" (pose graph), "none" when refinement was off
    num_edges, num_overlap_edges, num_track_edges, num_keyframe_edges, num_loop_edges: pose-graph edges
                          used (keyframe: direct flow between windows' first frames; loop: revisits)
    keyframe_pairs_tried, loop_pairs_tried: pairs measured (kept ones are the edges above)
    num_tracks:           2D tracks offered to the refinement (0: overlap edges only)
    residual_before/after: median over the edges of the RMS world distance between an edge's
                          corresponding points, for the greedy chain (before) and the solved graph
                          (after), divided by the clip's scene extent
    cost_before/after:    the solver's robust whitened cost
    intrinsics_spread:    max over windows of |window focal / clip focal − 1| (0: one camera anyway)
    one_camera:           the windows were re-expressed with one clip camera
    fixed_scale:          metric windows, scale 1 by construction (SE(3) graph)
    track_posed_frames:   frames whose pose was re-solved from track anchors (track_poses.py)
    frame_posed_frames:   frames between keyframes whose pose was measured against the keyframes
                          around them (keyframes.frame_poses)
    bundle_adjustment:    bundle adjustment ran; ba_* its figures (see bundle_adjustment.py)
    deviation:            RMS distance between the refined and the unrefined (greedy chain) camera
                          positions over the scene extent
    chain_drift:          the chain's own measured inconsistency: the largest RMS world distance, under the
                          unrefined (chained) placement, between the corresponding points of an edge that is
                          not the chain's (keyframe, loop, track), over the scene extent (0: no such edge)
    rejected:             the refinement was rejected (reject_reason says why) and the clip keeps the
                          unrefined stitching; the figures above are those of the rejected solution
    seconds:              wall time of the refinement
    """

    solver: str = "none"
    num_edges: int = 0
    num_overlap_edges: int = 0
    num_track_edges: int = 0
    num_keyframe_edges: int = 0
    num_loop_edges: int = 0
    keyframe_pairs_tried: int = 0
    loop_pairs_tried: int = 0
    num_tracks: int = 0
    residual_before: float = 0.0
    residual_after: float = 0.0
    cost_before: float = 0.0
    cost_after: float = 0.0
    intrinsics_spread: float = 0.0
    one_camera: bool = False
    fixed_scale: bool = False
    track_posed_frames: int = 0
    frame_posed_frames: int = 0
    bundle_adjustment: bool = False
    ba_tracks: int = 0
    ba_observations: int = 0
    ba_reprojection_before: float = 0.0
    ba_reprojection_after: float = 0.0
    deviation: float = 0.0
    chain_drift: float = 0.0
    rejected: bool = False
    reject_reason: str = ""
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ClipReconstruction:
    """A stitched clip of T frames at H×W in one world frame (frame 0's camera = identity).

    depths:                (T, H, W) z-depth in the clip's (first window's) scale — window scales applied
    intrinsics_normalized: (T, 3, 3) normalized intrinsics (fx/W, fy/H, cx/W, cy/H)
    intrinsics_pixels:     (T, 3, 3) pixel intrinsics (pixel centres at i + 0.5)
    extrinsics:            (T, 4, 4) camera-to-world, rigid (SE(3)) for the scaled depths
    confidence:            (T, H, W) in [0, 1]: frame t ≥ 1 carries the window confidence of pair
                           (t-1, t) (defined on frame t's pixels); frame 0 has no pair and is 1
    flying:                (T, H, W) bool flying pixels (OR over the windows that saw the frame)
    world_points:          (T, H, W, 3) world-frame points of every pixel
    windows:               one WindowAlignment per window, in clip order
    scene_extent:          robust diagonal of the non-flying world points' bounding box (world units)
    refinement:            what `refine_clip` did (None: plain `stitch_windows`)
    """

    depths: Float[Tensor, "frame height width"]
    intrinsics_normalized: Float[Tensor, "frame 3 3"]
    intrinsics_pixels: Float[Tensor, "frame 3 3"]
    extrinsics: Float[Tensor, "frame 4 4"]
    confidence: Float[Tensor, "frame height width"]
    flying: Bool[Tensor, "frame height width"]
    world_points: Float[Tensor, "frame height width 3"]
    windows: list[WindowAlignment] = field(default_factory=list)
    scene_extent: float = 0.0
    refinement: RefineReport | None = None

    @property
    def num_frames(self) -> int:
        return int(self.depths.shape[0])

    @property
    def drift_flags(self) -> list[bool]:
        return [w.drift for w in self.windows]

    def to_numpy(self, key: str) -> ClipResult:
        """THE stored form of this clip (`egomono4d.io.ClipResult`: what the writer takes and `open_output`
        reads back), nothing recomputed: depths, confidence, world points float32; pixel K and
        camera-to-world poses float64; flying bool. What is not the reconstruction's (3D tracks, dynamic
        masks, the `clips` row: `windows`, `refinement`) the finish stage adds."""
        def arr(x: Tensor, dtype: Any) -> np.ndarray:  # a view of the tensor's memory where the dtype already fits
            return x.detach().to("cpu", torch.float64 if dtype == np.float64 else x.dtype).numpy().astype(dtype, copy=False)

        return ClipResult(
            key=key,
            depths=arr(self.depths, np.float32),
            confidence=arr(self.confidence, np.float32),
            intrinsics=arr(self.intrinsics_pixels, np.float64),
            extrinsics=arr(self.extrinsics, np.float64),
            flying=self.flying.detach().cpu().numpy().astype(bool),
            world_points=arr(self.world_points, np.float32),
        )
