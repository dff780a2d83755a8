"""Long-term 2D point tracks for a query grid (or any queries), chosen by a typed `TrackConfig`.

Positions are continuous pixel coordinates, xy, pixel centres at +0.5 (docs/conventions.md).
Tracks run forward and backward in time from each query's frame. With `seed_every = K` (and the
default grid queries) the tracks cover the whole clip: every K frames after the query frame, each
cell of the grid_size × grid_size partition of the image that holds no visible track gets a new
query at its centre, tracked forward from there (its query frame is its start frame). A track that fails a check
(forward-backward inconsistency, leaving the image, a failed KLT status) is **lost**: it is
invisible from then on (lost tracks are never re-found): each track is visible over one span of frames,
and only those positions are tracked and held (`Tracks2D.spans`); the dense `positions` view holds a
lost track's last estimate (frozen), which carries no information.

Providers (`get_track_provider(cfg)`):
Every provider also applies an appearance check (unless `appearance_threshold` is None): a track
is lost when its colour (Gaussian-blurred, σ = 1 px) jumps by more than the threshold in some
channel — against the previous frame (default "previous", safe under the lighting and exposure
changes of real video) or against the query frame ("query", stricter: it also catches slow
slides onto an occluder, which the forward-backward check misses when the occluder's flow is
smooth, but it loses most tracks of real egocentric clips).

- "flow_chain": chains dense flow (`FlowResult`, computed with `cfg.flow` when not given), with
  bilinear sub-pixel sampling and a per-step forward-backward check at the track's position.
- "klt":        pyramidal Lucas-Kanade (cv2.calcOpticalFlowPyrLK) frame to frame, with a
  forward-backward check.
- "cotracker":  the slot for CoTracker (the reference's tracker); it needs weights and the network,
  which this build does not ship, so it raises a clear error.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

import cv2
import numpy as np

from .flow import FlowConfig, get_flow_provider
from .flow_result import FlowResult
from .frames import as_clip_list, as_frames, uniform_frame_notes
from .sampling import bilinear_sample
from .spans import TrackSpans


@dataclass
class Tracks2D:
    """N tracks of a T-frame clip, each held over its span only (`TrackSpans`, docs/formats.md).

    spans:         where each track lives: frames spans.start[n] .. spans.start[n] + spans.length[n] - 1
                   (the tracker's tracks are visible exactly there: a lost track is never re-found)
    span_xy:       (P, 2) float32 pixels (xy), the positions inside the spans, packed track-major (P = spans.num_positions)
    span_visible:  (P,) bool (tracked and not occluded); all True for the trackers' tracks
    query_points:  (N, 2) float32 pixels, where each track starts
    query_frames:  (N,) int64, the frame of each query (the track's position there is its query point)
    notes:         reasons to distrust the result (e.g. uniform frames)

    `positions` (T, N, 2) and `visible` (T, N) are dense views made on each access (O(T · N)) for the
    frame-major consumers (refinement, fitting, training): outside its span a track holds its nearest span
    end's position (the frozen estimate of a lost track) and is not visible.
    """

    spans: TrackSpans
    span_xy: np.ndarray
    span_visible: np.ndarray
    query_points: np.ndarray
    query_frames: np.ndarray
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        n, p = self.spans.num_tracks, self.spans.num_positions
        self.span_xy = np.asarray(self.span_xy, np.float32)
        self.span_visible = np.asarray(self.span_visible, bool)
        if self.span_xy.shape != (p, 2) or self.span_visible.shape != (p,):
            raise ValueError(f"Tracks2D: span_xy {self.span_xy.shape} / span_visible {self.span_visible.shape} do not "
                             f"match the spans' {p} positions")
        if self.query_points.shape != (n, 2) or self.query_frames.shape != (n,):
            raise ValueError(
                f"Tracks2D: query_points {self.query_points.shape} / query_frames {self.query_frames.shape} "
                f"do not match {n} tracks"
            )

    @classmethod
    def from_dense(cls, positions, visible, query_points, query_frames, notes: tuple[str, ...] = ()) -> Tracks2D:
        """From dense (T, N, 2) `positions` and (T, N) `visible`: each track's span runs from its first to its
        last visible frame (a never-visible track gets length 0 at its query frame)."""
        positions, visible = np.asarray(positions, np.float32), np.asarray(visible, bool)
        t, n = visible.shape
        if positions.shape != (t, n, 2):
            raise ValueError(f"Tracks2D: positions {positions.shape} do not match visible {visible.shape}")
        query_frames = np.asarray(query_frames, np.int64)
        spans, (frame, track) = TrackSpans.from_mask(visible, np.broadcast_to(query_frames, (n,)) if n else query_frames)
        return cls(spans, positions[frame, track], visible[frame, track], np.asarray(query_points, np.float32),
                   query_frames, tuple(notes))

    @property
    def num_frames(self) -> int:
        return self.spans.num_frames

    @property
    def num_tracks(self) -> int:
        return self.spans.num_tracks

    @property
    def positions(self) -> np.ndarray:
        """(T, N, 2) float32 dense view (see the class docstring); made on each access."""
        return self.spans.edge_dense(self.span_xy, self.query_points)

    @property
    def visible(self) -> np.ndarray:
        """(T, N) bool dense view; made on each access."""
        return self.spans.dense(self.span_visible, False)

    def select(self, index) -> Tracks2D:
        """A subset of the tracks (index: slice, int array or bool mask over N)."""
        spans, rows = self.spans.select(index)
        return Tracks2D(spans, self.span_xy[rows], self.span_visible[rows], self.query_points[index],
                        self.query_frames[index], self.notes)


DEFAULT_TRACK_GRID = 35  # the reference's CoTracker grid (35 × 35 queries): THE default of every track grid


def query_grid(height: int, width: int, grid_size: int = DEFAULT_TRACK_GRID,
               layout: Literal["cells", "linspace"] = "cells") -> np.ndarray:
    """(grid_size², 2) float32 continuous pixel positions of a uniform G×G query grid, row-major (x fastest).

    THE track-grid rule, two named layouts: `cells` (trackers, reconstruct jobs): the centres of a G×G
    partition of the image, (i + 0.5) · W / G; `linspace` (training; the reference's loss-parity tracks):
    pixel centres linspace(0, W − 1, G) + 0.5 (the grid's corners are the corner pixels)."""
    if grid_size < 1:
        raise ValueError(f"grid_size must be ≥ 1, got {grid_size}")
    if layout == "cells":
        xs = (np.arange(grid_size, dtype=np.float32) + 0.5) * (width / grid_size)
        ys = (np.arange(grid_size, dtype=np.float32) + 0.5) * (height / grid_size)
    elif layout == "linspace":
        xs = np.linspace(0, width - 1, grid_size, dtype=np.float64) + 0.5
        ys = np.linspace(0, height - 1, grid_size, dtype=np.float64) + 0.5
    else:
        raise ValueError(f"query_grid layout must be 'cells' or 'linspace', got {layout!r}")
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    return np.stack([gx.ravel(), gy.ravel()], axis=-1).astype(np.float32)


@dataclass
class TrackConfig:
    """Which tracker and its settings.

    name:          "flow_chain" (default) | "klt" | "cotracker" (needs weights; not shipped)
    grid_size:     default queries: a grid_size × grid_size grid (35 like the reference)
    query_frame:   frame of the default grid queries
    fb_threshold:  pixels; a step is kept when |f + b|² < fb_alpha (|f|² + |b|²) + fb_threshold²
                   (fb_alpha from `flow`), checked at the track's sub-pixel position
    appearance_threshold: grey levels (0..255); max_c |colour - reference colour| above it loses
                   the track (None: no appearance check)
    appearance_reference: "previous" (the track's colour one step before) or "query". Measured
                   (threshold 30): share of ground-truth occlusions flagged on the synthetic room
                   0.82 (off) / 0.83 (previous) / 0.89 (query), survivors 0.999 / 0.995 / 0.984;
                   tracks kept over 40 real Epic-Kitchens frames 0.165 / 0.163 / 0.091
    flow:          flow provider settings for "flow_chain" when flows are not passed in
    klt_window, klt_levels: cv2.calcOpticalFlowPyrLK window size (pixels) and pyramid levels
    weights:       CoTracker checkpoint
    seed_every:    K: seed new queries every K frames in grid cells no visible track covers (None: only
                   the query-frame grid, the reference's behaviour)
    """

    name: Literal["flow_chain", "klt", "cotracker"] = "flow_chain"
    grid_size: int = DEFAULT_TRACK_GRID
    query_frame: int = 0
    fb_threshold: float = 1.0
    appearance_threshold: float | None = 30.0
    appearance_reference: Literal["previous", "query"] = "previous"
    flow: FlowConfig = field(default_factory=FlowConfig)
    klt_window: int = 21
    klt_levels: int = 3
    weights: str | None = None
    seed_every: int | None = None

    def __post_init__(self) -> None:
        if self.seed_every is not None and not (isinstance(self.seed_every, int) and self.seed_every >= 1):
            raise ValueError(f"TrackConfig.seed_every must be an int >= 1 or None, got {self.seed_every!r}")
        if self.name not in TRACK_PROVIDERS:
            raise ValueError(f"TrackConfig.name: unknown tracker {self.name!r}; choose from {sorted(TRACK_PROVIDERS)}")
        if self.grid_size < 1 or self.fb_threshold <= 0:
            raise ValueError(f"TrackConfig: grid_size ≥ 1 and fb_threshold > 0 required, got {self.grid_size}, {self.fb_threshold}")
        if self.appearance_threshold is not None and self.appearance_threshold <= 0:
            raise ValueError(f"TrackConfig.appearance_threshold must be > 0 or None, got {self.appearance_threshold}")
        if self.appearance_reference not in ("previous", "query"):
            raise ValueError(f"TrackConfig.appearance_reference: expected 'previous' or 'query', got {self.appearance_reference!r}")
        if self.klt_window < 3 or self.klt_levels < 0:
            raise ValueError(f"TrackConfig: klt_window ≥ 3 and klt_levels ≥ 0 required, got {self.klt_window}, {self.klt_levels}")


class TrackProvider(Protocol):
    cfg: TrackConfig

    def track(self, frames, queries=None, query_frames=None, flows: FlowResult | None = None) -> Tracks2D:
        """frames (T, H, W, 3) uint8 -> Tracks2D for `queries` (N, 2) pixels (default: the grid)."""
        ...


def _prepare_queries(cfg: TrackConfig, shape: tuple[int, ...], queries, query_frames) -> tuple[np.ndarray, np.ndarray]:
    t, h, w = shape[:3]
    if queries is None:
        queries = query_grid(h, w, cfg.grid_size)
        if query_frames is None:
            query_frames = cfg.query_frame
    queries = np.asarray(queries, dtype=np.float32)
    if queries.ndim != 2 or queries.shape[1] != 2:
        raise ValueError(f"queries: expected (N, 2) xy pixels, got shape {queries.shape}")
    n = queries.shape[0]
    if query_frames is None:
        query_frames = 0
    query_frames = np.broadcast_to(np.asarray(query_frames, dtype=np.int64), (n,)).copy()
    if n and (query_frames.min() < 0 or query_frames.max() >= t):
        raise ValueError(f"query_frames: must lie in [0, {t - 1}] for a clip of {t} frames, got {query_frames.min()}..{query_frames.max()}")
    outside = ~np.isfinite(queries).all(axis=1) | (queries[:, 0] < 0) | (queries[:, 0] >= w) | (queries[:, 1] < 0) | (queries[:, 1] >= h)
    if outside.any():
        raise ValueError(f"queries: {int(outside.sum())} of {n} points lie outside the {w}×{h} image (e.g. {queries[outside][0].tolist()})")
    return queries, query_frames


class _Stepper(Protocol):
    def __call__(self, source: int, target: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class AppearanceCheck:
    """Colour constancy of a track: blurred colour within `threshold` grey levels of its reference
    (the query's colour, or the previous frame's when `follow` is set)."""

    def __init__(self, frames: np.ndarray, threshold: float, follow: bool, sigma: float = 1.0) -> None:
        self.threshold = threshold
        self.follow = follow
        self.blurred = [cv2.GaussianBlur(frame.astype(np.float32), (0, 0), sigma) for frame in frames]

    def colours(self, frame: int, points: np.ndarray) -> np.ndarray:
        return bilinear_sample(self.blurred[frame], points)[0]

    def check(self, frame: int, points: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """(N,) bool colour within the threshold; updates `reference` (N, 3) in place when following."""
        colours = self.colours(frame, points)
        ok = np.abs(colours - reference).max(axis=1) <= self.threshold
        if self.follow:
            reference[ok] = colours[ok]
        return ok


def _sweep(
    t: int, queries: np.ndarray, query_frames: np.ndarray, step: _Stepper, appearance: AppearanceCheck | None,
    direction: int, seeding: tuple[np.ndarray, int, int, int, int] | None = None,
) -> tuple[list[tuple[np.ndarray, int, np.ndarray]], np.ndarray, np.ndarray]:
    """One pass over the frames in `direction` (+1 forward, -1 backward) moving every live track at once:
    each query joins at its query frame, a track stops at its first failed step (`step(source, target, points)
    -> (new_points, ok)`, then the appearance check). One `step` call per frame for all live tracks, so the
    work is O(positions tracked) with a per-frame overhead, never per (seed group, frame).
    seeding (forward only): (grid (G², 2), grid_size, every K, height, width): at frames q0 + K, q0 + 2K, ...
    the grid cells holding no live track get a new query, tracked forward from there.
    Returns ([(track ids, frame, (M, 2) float32 positions) per step], seed points (S, 2), seed frames (S,))."""
    frames = range(int(query_frames.min()), t) if direction > 0 else range(int(query_frames.max()), -1, -1)
    joining = {int(q): np.flatnonzero(query_frames == q) for q in np.unique(query_frames)}
    seed_at = set()
    if seeding is not None:
        grid, grid_size, every, h, w = seeding
        seed_at = set(range(int(query_frames.min()) + every, t, every))
    ids = np.zeros(0, np.int64)
    pos = np.zeros((0, 2), np.float64)
    ref = np.zeros((0, 3), np.float32)
    records: list[tuple[np.ndarray, int, np.ndarray]] = []
    seeds, seed_frames = [], []
    next_id = queries.shape[0]
    previous = None
    for frame in frames:
        if previous is not None and ids.size:
            new, ok = step(previous, frame, pos)
            if appearance is not None and ok.any():
                sel = np.flatnonzero(ok)
                kept_ref = ref[sel]
                ok[sel] &= appearance.check(frame, new[sel], kept_ref)
                ref[sel] = kept_ref
            ids, pos, ref = ids[ok], np.asarray(new[ok], np.float64), ref[ok]
            records.append((ids, frame, pos.astype(np.float32)))
        joiners = []
        if frame in joining:
            joiners.append((joining[frame], queries[joining[frame]]))
        if frame in seed_at:
            empty = _uncovered_cells(pos, h, w, grid_size)
            if empty.any():
                points = grid[empty]
                joiners.append((np.arange(next_id, next_id + len(points), dtype=np.int64), points))
                next_id += len(points)
                seeds.append(points)
                seed_frames.append(np.full(len(points), frame, np.int64))
        for idx, points in joiners:
            ids = np.concatenate([ids, idx])
            pos = np.concatenate([pos, points.astype(np.float64)])
            if appearance is not None:
                ref = np.concatenate([ref, appearance.colours(frame, points)])
            else:
                ref = np.concatenate([ref, np.zeros((len(points), 3), np.float32)])
        previous = frame
    if not seeds:
        return records, np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
    return records, np.concatenate(seeds).astype(np.float32), np.concatenate(seed_frames)


def _pack(t: int, queries: np.ndarray, query_frames: np.ndarray,
          records: list[tuple[np.ndarray, int, np.ndarray]]) -> tuple[TrackSpans, np.ndarray]:
    """(spans, (P, 2) float32 packed positions) from each query's own position and the sweeps' records."""
    n = queries.shape[0]
    ids = np.concatenate([np.arange(n, dtype=np.int64)] + [r[0] for r in records])
    frames = np.concatenate([query_frames] + [np.full(len(r[0]), r[1], np.int64) for r in records])
    xys = np.concatenate([queries.astype(np.float32)] + [r[2] for r in records])
    order = np.lexsort((frames, ids))  # track-major, frame order: each track's frames are contiguous
    length = np.bincount(ids, minlength=n).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(length)])[:-1].astype(np.int64)
    return TrackSpans(t, frames[order][offsets] if n else np.zeros(0, np.int64), length), xys[order]


def _uncovered_cells(points: np.ndarray, h: int, w: int, grid_size: int) -> np.ndarray:
    """(G²,) bool: cells of the grid_size × grid_size partition of the image holding none of `points` (N, 2)."""
    covered = np.zeros(grid_size * grid_size, bool)
    if points.size:
        col = np.clip((points[:, 0] * grid_size / w).astype(np.int64), 0, grid_size - 1)
        row = np.clip((points[:, 1] * grid_size / h).astype(np.int64), 0, grid_size - 1)
        covered[row * grid_size + col] = True
    return ~covered


def _track_clip(
    cfg: TrackConfig, shape: tuple[int, ...], queries, query_frames, step: _Stepper, appearance: AppearanceCheck | None
) -> tuple[TrackSpans, np.ndarray, np.ndarray, np.ndarray]:
    """(spans, packed positions, queries, query_frames): the given/grid queries tracked both ways, plus covering
    seeds (seed_every, tracked forward from their frame)."""
    t, h, w = shape[:3]
    covering = cfg.seed_every is not None and queries is None
    queries, query_frames = _prepare_queries(cfg, shape, queries, query_frames)
    if queries.shape[0] == 0:
        return TrackSpans(t, np.zeros(0, np.int64), np.zeros(0, np.int64)), np.zeros((0, 2), np.float32), queries, query_frames
    seeding = (query_grid(h, w, cfg.grid_size), cfg.grid_size, cfg.seed_every, h, w) if covering else None
    forward, seeds, seed_frames = _sweep(t, queries, query_frames, step, appearance, 1, seeding)
    backward, _, _ = _sweep(t, queries, query_frames, step, appearance, -1)
    queries, query_frames = np.concatenate([queries, seeds]), np.concatenate([query_frames, seed_frames])
    spans, xy = _pack(t, queries, query_frames, forward + backward)
    return spans, xy, queries, query_frames


def _appearance(cfg: TrackConfig, frames: np.ndarray) -> AppearanceCheck | None:
    if cfg.appearance_threshold is None:
        return None
    return AppearanceCheck(frames, cfg.appearance_threshold, follow=cfg.appearance_reference == "previous")


def _inside(points: np.ndarray, h: int, w: int) -> np.ndarray:
    return np.isfinite(points).all(axis=1) & (points[:, 0] >= 0) & (points[:, 0] < w) & (points[:, 1] >= 0) & (points[:, 1] < h)


class FlowChainTracker:
    """Chains dense flow; each step samples forward (or backward) flow bilinearly at the track and
    keeps it only if the reverse flow at the landing point brings it back (forward-backward check)."""

    def __init__(self, cfg: TrackConfig) -> None:
        self.cfg = cfg
        self._flow_provider = None

    def _flows(self, frames: np.ndarray, flows: FlowResult | None) -> FlowResult:
        if flows is None:
            if self._flow_provider is None:
                self._flow_provider = get_flow_provider(self.cfg.flow)
            return self._flow_provider.compute(frames)
        if flows.num_frames != frames.shape[0] or (flows.height, flows.width) != frames.shape[1:3]:
            raise ValueError(
                f"flows: a FlowResult of {flows.num_frames} frames at {flows.height}×{flows.width} does not match "
                f"frames {tuple(frames.shape[:3])}"
            )
        return flows

    def track(self, frames, queries=None, query_frames=None, flows: FlowResult | None = None) -> Tracks2D:
        frames = as_frames(frames, name="frames")
        t, h, w = frames.shape[:3]
        flow = self._flows(frames, flows) if t > 1 else None
        alpha, beta = self.cfg.flow.fb_alpha, self.cfg.fb_threshold**2

        def step(source: int, target: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if target == source + 1:
                there, back = flow.forward[source], flow.backward[source]
            else:
                there, back = flow.backward[target], flow.forward[target]
            f, _ = bilinear_sample(there, points)
            moved = points + f
            b, _ = bilinear_sample(back, moved)
            error = np.square(f + b).sum(axis=1)
            bound = alpha * (np.square(f).sum(axis=1) + np.square(b).sum(axis=1)) + beta
            return moved, _inside(moved, h, w) & (error < bound)

        spans, xy, queries, query_frames = _track_clip(
            self.cfg, frames.shape, queries, query_frames, step, _appearance(self.cfg, frames) if t > 1 else None
        )
        notes = uniform_frame_notes(frames) + (flow.notes if flow is not None and flows is not None else ())
        return Tracks2D(spans, xy, np.ones(len(xy), bool), queries, query_frames, tuple(dict.fromkeys(notes)))

    def track_batch(self, clips, queries=None, query_frames=None) -> list[Tracks2D]:
        return [self.track(clip, queries, query_frames) for clip in as_clip_list(clips)]


class KLTTracker:
    """Pyramidal Lucas-Kanade frame to frame (OpenCV), forward-backward checked at every step."""

    def __init__(self, cfg: TrackConfig) -> None:
        self.cfg = cfg
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)

    def _lk(self, a: np.ndarray, b: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        size = (self.cfg.klt_window, self.cfg.klt_window)
        # OpenCV puts pixel centres at integers: shift by half a pixel each way
        moved, status, _ = cv2.calcOpticalFlowPyrLK(
            a, b, (points - 0.5).astype(np.float32).reshape(-1, 1, 2), None,
            winSize=size, maxLevel=self.cfg.klt_levels, criteria=self._criteria,
        )
        return moved.reshape(-1, 2).astype(np.float64) + 0.5, status.reshape(-1).astype(bool)

    def track(self, frames, queries=None, query_frames=None, flows: FlowResult | None = None) -> Tracks2D:
        frames = as_frames(frames, name="frames")
        t, h, w = frames.shape[:3]
        gray = [cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) for frame in frames]

        def step(source: int, target: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if points.shape[0] == 0:
                return points, np.zeros(0, bool)
            moved, ok = self._lk(gray[source], gray[target], points)
            back, ok_back = self._lk(gray[target], gray[source], moved)
            consistent = np.linalg.norm(back - points, axis=1) < self.cfg.fb_threshold
            return moved, ok & ok_back & consistent & _inside(moved, h, w)

        spans, xy, queries, query_frames = _track_clip(
            self.cfg, frames.shape, queries, query_frames, step, _appearance(self.cfg, frames) if t > 1 else None
        )
        return Tracks2D(spans, xy, np.ones(len(xy), bool), queries, query_frames, uniform_frame_notes(frames))

    def track_batch(self, clips, queries=None, query_frames=None) -> list[Tracks2D]:
        return [self.track(clip, queries, query_frames) for clip in as_clip_list(clips)]


class CoTrackerSlot:
    """The place of CoTracker (the reference's tracker, grid 35 queried at frame 0).

    Without `cfg.weights` it raises "weights required"; with weights it raises because the
    network itself is not part of this build (use "flow_chain" or "klt").
    """

    def __init__(self, cfg: TrackConfig) -> None:
        self.cfg = cfg
        if not cfg.weights:
            raise ValueError(
                "CoTracker track provider: weights required (set TrackConfig.weights to a CoTracker v2 "
                "checkpoint), or use name='flow_chain' / 'klt', which need no weights"
            )
        raise NotImplementedError(
            f"CoTracker track provider: weights given ({cfg.weights}) but the CoTracker network is not part of "
            "this build; use name='flow_chain' or 'klt'"
        )

    def track(self, frames, queries=None, query_frames=None, flows: FlowResult | None = None) -> Tracks2D:
        raise NotImplementedError("CoTracker is not part of this build")


TRACK_PROVIDERS: dict[str, Callable[[TrackConfig], TrackProvider]] = {
    "flow_chain": FlowChainTracker,
    "klt": KLTTracker,
    "cotracker": CoTrackerSlot,
}


def get_track_provider(cfg: TrackConfig | None = None) -> TrackProvider:
    """Build the track provider named by `cfg.name` (default: chained DIS flow)."""
    cfg = cfg or TrackConfig()
    return TRACK_PROVIDERS[cfg.name](cfg)
