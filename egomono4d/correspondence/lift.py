"""3D flow labels: 2D tracks lifted onto per-frame world point clouds.

`lift_tracks_to_3d` samples each frame's world points (T, H, W, 3) at the track positions,
bilinearly and visibility-aware: a sample never blends across a depth edge. Rule: at a track
position the 4 bilinear neighbours' z-depths are compared; if (max − min) / min > `edge_threshold`
(or any neighbour is a flying pixel), the sample is a depth edge and
- edge_policy "nearest" (default): the nearest neighbour's point is taken (quality 0.5), unless
  that pixel is flying or has no valid depth, then the sample is invalid;
- edge_policy "invalid": the sample is invalid.
Invalid samples (and frames where the 2D track is not visible or leaves the image) are not
visible in 3D and hold NaN. Tracks are held over their span only (`Tracks3D.spans`): the lifting samples
only the 2D spans' positions, and each 3D span runs from the track's first to its last lifted frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from .sampling import bilinear_taps
from .spans import TrackSpans
from .tracks import Tracks2D


def _numpy(array, name: str) -> np.ndarray:
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    if not isinstance(array, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array or torch tensor, got {type(array).__name__}")
    return array


@dataclass
class Tracks3D:
    """3D trajectories of N tracks over a T-frame clip, each held over its span only — the one 3D-track type
    (library, service, `tracks3d` table; docs/formats.md).

    query_points:    (N, 2) float32 pixels where each track was queried (seeded)
    query_frame:     (N,) int64 frame of each query
    spans:           `TrackSpans`: track n covers frames start[n] .. start[n] + length[n] - 1, from its first to
                     its last 3D-visible frame (length 0 and start = the query frame when never visible)
    span_xyz_world:  (P, 3) float32 (float64 if built so by hand) world frame (metres if the point clouds are metric), packed track-major
                     (P = spans.num_positions); NaN where not visible inside the span
    span_xyz_camera0: (P, 3) float32 the same in the first camera's frame (OpenCV axes)
    span_visible:    (P,) bool, 2D-visible and lifted from valid depth
    confidence:      (N,) float32 in [0, 1], the mean of the quality over the T frames (0 outside the span)
    span_quality:    (P,) float32 or None: 1 bilinear sample, 0.5 nearest neighbour at a depth edge, 0 invalid
    notes:           reasons to distrust the result

    Dense (T, N, ...) views — `xyz_world`, `xyz_camera0` (NaN outside the spans), `visible`, `quality` — are made
    on each access (O(T · N)), for frame-major consumers; `start_frame` is `spans.start`.
    """

    query_points: np.ndarray
    query_frame: np.ndarray
    spans: TrackSpans
    span_xyz_world: np.ndarray
    span_xyz_camera0: np.ndarray
    span_visible: np.ndarray
    confidence: np.ndarray
    span_quality: np.ndarray | None = None
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        n, p = self.spans.num_tracks, self.spans.num_positions
        self.span_xyz_world = np.asarray(self.span_xyz_world)  # float32 from the lifting and the reader; a
        self.span_xyz_camera0 = np.asarray(self.span_xyz_camera0)  # hand-built float64 one stays float64
        self.span_visible = np.asarray(self.span_visible, bool)
        for name, shape in (("span_xyz_world", (p, 3)), ("span_xyz_camera0", (p, 3)), ("span_visible", (p,)),
                            ("query_points", (n, 2)), ("confidence", (n,))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Tracks3D.{name}: shape {np.shape(getattr(self, name))}, expected {shape}")
        if self.span_quality is not None and np.shape(self.span_quality) != (p,):
            raise ValueError(f"Tracks3D.span_quality: shape {np.shape(self.span_quality)}, expected {(p,)}")
        self.query_frame = np.broadcast_to(np.asarray(self.query_frame, np.int64), (n,)).copy()

    @classmethod
    def from_dense(cls, query_points, query_frame, xyz_world, xyz_camera0, visible, confidence,
                   quality=None, notes: tuple[str, ...] = ()) -> Tracks3D:
        """From dense (T, N, 3) trajectories and (T, N) `visible` (the layout of schema ≤ 1.4): each span runs
        from the track's first to its last visible frame."""
        visible = np.asarray(visible, bool)
        t, n = visible.shape
        for name, value in (("xyz_world", xyz_world), ("xyz_camera0", xyz_camera0)):
            if np.shape(value) != (t, n, 3):
                raise ValueError(f"Tracks3D.{name}: shape {np.shape(value)}, expected {(t, n, 3)}")
        query_frame = np.broadcast_to(np.asarray(query_frame, np.int64), (n,))
        spans, (frame, track) = TrackSpans.from_mask(visible, query_frame)
        return cls(
            query_points=np.asarray(query_points, np.float32), query_frame=query_frame, spans=spans,
            span_xyz_world=np.asarray(xyz_world)[frame, track],
            span_xyz_camera0=np.asarray(xyz_camera0)[frame, track], span_visible=visible[frame, track],
            confidence=np.asarray(confidence, np.float32).reshape(n),
            span_quality=None if quality is None else np.asarray(quality, np.float32)[frame, track], notes=tuple(notes),
        )

    @property
    def num_frames(self) -> int:
        return self.spans.num_frames

    @property
    def num_tracks(self) -> int:
        return self.spans.num_tracks

    @property
    def start_frame(self) -> np.ndarray:
        """(N,) int64 first frame of each span (the query frame for a never-visible track)."""
        return self.spans.start

    @property
    def xyz_world(self) -> np.ndarray:
        """(T, N, 3) float32 dense view, NaN where not visible; made on each access."""
        return self.spans.dense(self.span_xyz_world, np.nan)

    @property
    def xyz_camera0(self) -> np.ndarray:
        """(T, N, 3) float32 dense view, NaN where not visible; made on each access."""
        return self.spans.dense(self.span_xyz_camera0, np.nan)

    @property
    def visible(self) -> np.ndarray:
        """(T, N) bool dense view; made on each access."""
        return self.spans.dense(self.span_visible, False)

    @property
    def quality(self) -> np.ndarray | None:
        """(T, N) float32 dense view (0 outside the spans) or None; made on each access."""
        return None if self.span_quality is None else self.spans.dense(self.span_quality, np.float32(0))

    def general_flow_layout(self) -> np.ndarray:
        """(N, T, 3) per-track trajectories in the first camera's frame (General Flow's layout)."""
        return np.ascontiguousarray(self.xyz_camera0.transpose(1, 0, 2))


_LIFT_CHUNK = 1 << 18  # span positions lifted per pass (bounded temporaries, ~100 B per position)


def _lift_rows(rows, frames, tracks, points, depth, world_to_cam, flying, edge_threshold, edge_policy, out, quality):
    """Lift the span positions `rows` (their frames `frames`, in frame order) into `out` / `quality` (the rule of
    the module docstring); every value is computed per position, as one frame at a time would."""
    h, w = points.shape[1:3]
    taps = bilinear_taps(tracks.span_xy[rows], h, w)
    usable = taps.inside & tracks.span_visible[rows]

    corner_points = taps.corners(points, frames).astype(np.float64)  # each position's own frame
    if world_to_cam is not None:  # no depth given: the z of the world points in each camera, frame by frame
        corner_d = np.empty(corner_points.shape[:2])
        cut = np.flatnonzero(np.diff(frames)) + 1
        for part in np.split(np.arange(rows.size), cut):
            frame = int(frames[part[0]])
            corner_d[part] = np.einsum("j,mkj->mk", world_to_cam[frame, 2, :3], corner_points[part]) + \
                world_to_cam[frame, 2, 3]
    else:
        corner_d = taps.corners(depth, frames).astype(np.float64)
    corner_good = np.isfinite(corner_d) & (corner_d > 0) & np.isfinite(corner_points).all(axis=-1)
    if flying is not None:
        corner_good &= ~taps.corners(flying, frames)
    corner_depth = np.where(corner_good, corner_d, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        spread = (corner_depth.max(axis=1) - corner_depth.min(axis=1)) / corner_depth.min(axis=1)
    smooth = usable & corner_good.all(axis=1) & (spread <= edge_threshold)
    if smooth.any():  # bilinear from the corners already read
        out[rows[smooth]] = taps.interpolate(corner_points[smooth], smooth)
        quality[rows[smooth]] = 1.0
    if edge_policy == "nearest":
        nearest = taps.nearest_corner()
        picked = np.arange(rows.size)
        nearest_ok = usable & ~smooth & corner_good[picked, nearest]
        if nearest_ok.any():
            out[rows[nearest_ok]] = corner_points[picked, nearest][nearest_ok]
            quality[rows[nearest_ok]] = 0.5


def lift_tracks_to_3d(
    tracks: Tracks2D,
    world_points,
    extrinsics,
    depth=None,
    flying=None,
    *,
    edge_threshold: float = 0.05,
    edge_policy: Literal["nearest", "invalid"] = "nearest",
) -> Tracks3D:
    """Lift `tracks` onto `world_points` (T, H, W, 3) world frame with `extrinsics` (T, 4, 4) camera-to-world.

    depth:  (T, H, W) z-depth used for the edge test; default: the z of `world_points` in each camera.
    flying: (T, H, W) bool flying pixels (e.g. `egomono4d.geometry.flying_pixel_mask`), never sampled.
    edge_threshold: relative depth spread of the 4 bilinear neighbours that counts as a depth edge.
    See the module docstring for the edge rule. Only the tracks' span positions are sampled (O(P) work);
    the 3D spans are the 2D spans cut to the first..last lifted frame. numpy or torch in, numpy out.
    """
    if edge_policy not in ("nearest", "invalid"):
        raise ValueError(f"edge_policy: expected 'nearest' or 'invalid', got {edge_policy!r}")
    if not edge_threshold > 0:
        raise ValueError(f"edge_threshold must be > 0, got {edge_threshold}")
    # Only the four bilinear neighbours of each span position are read (O(P) work, no full-frame copies):
    # float32 inputs are gathered as they are and promoted to float64 by the interpolation weights.
    points = _numpy(world_points, "world_points")
    poses = _numpy(extrinsics, "extrinsics").astype(np.float64)
    t, n = tracks.num_frames, tracks.num_tracks
    if points.ndim != 4 or points.shape[0] != t or points.shape[-1] != 3:
        raise ValueError(f"world_points: expected shape ({t}, H, W, 3) for {t}-frame tracks, got {points.shape}")
    h, w = points.shape[1:3]
    if poses.shape != (t, 4, 4):
        raise ValueError(f"extrinsics: expected shape ({t}, 4, 4), got {poses.shape}")
    world_to_cam = None
    if depth is None:  # the z of the world points in each camera, at the neighbours only
        world_to_cam = np.linalg.inv(poses)
    else:
        depth = _numpy(depth, "depth")
        if depth.shape != (t, h, w):
            raise ValueError(f"depth: expected shape {(t, h, w)}, got {depth.shape}")
    if flying is not None:
        flying = _numpy(flying, "flying")
        if flying.shape != (t, h, w) or flying.dtype != bool:
            raise ValueError(f"flying: expected a bool array of shape {(t, h, w)}, got {flying.dtype} {flying.shape}")

    spans = tracks.spans
    p = spans.num_positions
    out = np.full((p, 3), np.nan, np.float32)
    quality = np.zeros(p, np.float32)
    frame_of = spans.frames()
    order = np.argsort(frame_of, kind="stable")
    bounds = np.searchsorted(frame_of[order], np.arange(t + 1))
    # positions of several frames at once (each read from its own frame), at most _LIFT_CHUNK per pass
    first = 0
    while first < t:
        stop = max(first + 1, int(np.searchsorted(bounds, bounds[first] + _LIFT_CHUNK, side="right")) - 1)
        stop = min(stop, t)
        rows = order[bounds[first]:bounds[stop]]
        if rows.size:
            _lift_rows(rows, frame_of[rows], tracks, points, depth, world_to_cam, flying, edge_threshold,
                       edge_policy, out, quality)
        first = stop
    lifted, rows = spans.trimmed(quality > 0, tracks.query_frames)
    out, quality = out[rows], quality[rows]
    total = np.bincount(lifted.tracks(), weights=quality, minlength=n)  # sums of 0 / 0.5 / 1: exact
    confidence = total.astype(np.float32) / np.float32(t) if t else np.zeros(n, np.float32)
    world_to_first = np.linalg.inv(poses[0]) if t else np.eye(4)
    first = (out.astype(np.float64) @ world_to_first[:3, :3].T + world_to_first[:3, 3]).astype(np.float32)
    return Tracks3D(
        query_points=np.asarray(tracks.query_points, np.float32), query_frame=tracks.query_frames, spans=lifted,
        span_xyz_world=out, span_xyz_camera0=first, span_visible=quality > 0, confidence=confidence,
        span_quality=quality, notes=tracks.notes,
    )
