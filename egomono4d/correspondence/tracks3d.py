"""`Tracks3D`: the one 3D-track type (library, service, the `tracks3d` table) — numpy only, no torch.

Kept apart from the lifting (`lift.py`, torch) so that what stores and reads tracks (`egomono4d.io`, the
committers, the readers) does not import torch. Layout and units: docs/formats.md (`tracks3d`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .spans import TrackSpans

__all__ = ["Tracks3D"]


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
