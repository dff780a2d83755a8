"""`TrackSpans`: where each of N tracks lives in a T-frame clip, so tracks are held over their span only.

Track n covers frames `start[n] .. start[n] + length[n] - 1` (length 0: a track with no position). The
per-position arrays of a set of tracks (2D positions, 3D points, visibility, quality) are **packed
track-major**: track n's rows are `offsets[n] : offsets[n + 1]` (P = length.sum() rows), in frame order.
Memory and work are O(P), the number of positions inside the spans, not O(T · N).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackSpans:
    """num_frames: T, the clip's frames; start, length: (N,) int64 frames (0 ≤ start, start + length ≤ T)."""

    num_frames: int
    start: np.ndarray
    length: np.ndarray

    def __post_init__(self) -> None:
        start = np.asarray(self.start, np.int64).reshape(-1)
        length = np.asarray(self.length, np.int64).reshape(-1)
        object.__setattr__(self, "start", start)
        object.__setattr__(self, "length", length)
        object.__setattr__(self, "num_frames", int(self.num_frames))
        if start.shape != length.shape:
            raise ValueError(f"TrackSpans: start {start.shape} and length {length.shape} differ")
        if start.size and (start.min() < 0 or length.min() < 0 or (start + length).max() > self.num_frames):
            bad = int(np.flatnonzero((start < 0) | (length < 0) | (start + length > self.num_frames))[0])
            raise ValueError(f"TrackSpans: track {bad} spans frames {start[bad]}..{start[bad] + length[bad] - 1}, "
                             f"outside a clip of {self.num_frames} frames")

    @property
    def num_tracks(self) -> int:
        return int(self.start.shape[0])

    @property
    def num_positions(self) -> int:
        return int(self.length.sum())

    @property
    def offsets(self) -> np.ndarray:
        """(N + 1,) int64 row offsets of each track in the packed arrays."""
        return np.concatenate([[0], np.cumsum(self.length)]).astype(np.int64)

    def tracks(self) -> np.ndarray:
        """(P,) int64 track of each packed position."""
        return np.repeat(np.arange(self.num_tracks, dtype=np.int64), self.length)

    def frames(self) -> np.ndarray:
        """(P,) int64 frame of each packed position."""
        return np.repeat(self.start - self.offsets[:-1], self.length) + np.arange(self.num_positions, dtype=np.int64)

    def dense(self, values: np.ndarray, fill) -> np.ndarray:
        """(T, N, ...) from packed (P, ...) `values`, `fill` outside the spans."""
        values = np.asarray(values)
        out = np.full((self.num_frames, self.num_tracks, *values.shape[1:]), fill, values.dtype)
        out[self.frames(), self.tracks()] = values
        return out

    def edge_dense(self, values: np.ndarray, outside: np.ndarray) -> np.ndarray:
        """(T, N, ...) from packed `values`, each frame outside a span holding the span's nearest end value
        (before the start: the first, after the end: the last); `outside` (N, ...) for tracks of length 0."""
        values = np.asarray(values)
        offsets = self.offsets
        frame = np.arange(self.num_frames, dtype=np.int64)[:, None]
        k = np.clip(frame - self.start[None], 0, np.maximum(self.length - 1, 0)[None])  # (T, N)
        rows = np.minimum(offsets[:-1][None] + k, max(self.num_positions - 1, 0))
        out = values[rows] if self.num_positions else np.zeros((self.num_frames, self.num_tracks, *values.shape[1:]),
                                                               values.dtype)
        empty = self.length == 0
        if empty.any():
            out[:, empty] = np.asarray(outside, values.dtype)[empty][None]
        return out

    def gather(self, dense: np.ndarray) -> np.ndarray:
        """(P, ...) the values of (T, N, ...) `dense` inside the spans (the inverse of `dense`)."""
        return np.asarray(dense)[self.frames(), self.tracks()]

    def rows(self, tracks: np.ndarray) -> np.ndarray:
        """(P',) int64 packed rows of the given tracks (int indices), in their order."""
        tracks = np.asarray(tracks, np.int64)
        offsets = self.offsets
        sub = TrackSpans(self.num_frames, self.start[tracks], self.length[tracks])
        return np.repeat(offsets[:-1][tracks] - sub.offsets[:-1], sub.length) + np.arange(sub.num_positions)

    def rows_at(self, frames) -> np.ndarray:
        """(S, N) int64 packed row of every track at each of `frames` (S,), -1 where outside its span."""
        frames = np.asarray(frames, np.int64).reshape(-1, 1)
        k = frames - self.start[None]
        inside = (k >= 0) & (k < self.length[None])
        return np.where(inside, self.offsets[:-1][None] + k, -1)

    def select(self, index) -> tuple[TrackSpans, np.ndarray]:
        """(spans of the tracks `index` (slice, int array or bool mask over N), their packed rows)."""
        tracks = np.arange(self.num_tracks, dtype=np.int64)[index]
        return TrackSpans(self.num_frames, self.start[tracks], self.length[tracks]), self.rows(tracks)

    def window(self, first: int, stop: int) -> tuple[TrackSpans, np.ndarray, np.ndarray]:
        """The tracks cut to frames [first, stop): (spans in window frames (T' = stop - first), the kept tracks'
        indices (those with a position in the window), their packed rows inside the window)."""
        lo = np.maximum(self.start, first)
        hi = np.minimum(self.start + self.length, stop)
        kept = np.flatnonzero(hi > lo)
        cut = TrackSpans(stop - first, lo[kept] - first, hi[kept] - lo[kept])
        rows = np.repeat(self.offsets[:-1][kept] + lo[kept] - self.start[kept] - cut.offsets[:-1], cut.length)
        return cut, kept, rows + np.arange(cut.num_positions)

    def trimmed(self, keep: np.ndarray, empty_start: np.ndarray) -> tuple[TrackSpans, np.ndarray]:
        """Spans cut to the first..last True of packed `keep` (P,) bool per track (length 0 and start
        `empty_start[n]` when none): (the new spans, their rows in the packed arrays)."""
        keep = np.asarray(keep, bool)
        track = self.tracks()[keep]
        rows = np.flatnonzero(keep)
        first = np.full(self.num_tracks, -1, np.int64)
        last = np.full(self.num_tracks, -2, np.int64)
        if rows.size:
            ids, at = np.unique(track, return_index=True)
            first[ids] = rows[at]
            ids, at = np.unique(track[::-1], return_index=True)
            last[ids] = rows[::-1][at]
        length = last - first + 1
        has = length > 0
        start = np.where(has, self.start + first - self.offsets[:-1], np.asarray(empty_start, np.int64))
        cut = TrackSpans(self.num_frames, start, np.where(has, length, 0))
        return cut, np.repeat(first - cut.offsets[:-1], cut.length) + np.arange(cut.num_positions)

    @staticmethod
    def from_mask(mask: np.ndarray, empty_start: np.ndarray) -> tuple[TrackSpans, np.ndarray]:
        """Spans of (T, N) bool `mask` from each track's first to last True (start `empty_start[n]` when
        never True): (the spans, their positions' (frame, track) index into (T, N) arrays as a (2, P) array)."""
        mask = np.asarray(mask, bool)
        t, n = mask.shape
        whole = TrackSpans(t, np.zeros(n, np.int64), np.full(n, t, np.int64))
        cut, rows = whole.trimmed(mask.T.reshape(-1), empty_start)
        return cut, np.stack([whole.frames()[rows], whole.tracks()[rows]])

    @staticmethod
    def concatenate(parts: list[TrackSpans]) -> TrackSpans:
        """The tracks of several span sets of one clip, one after the other."""
        if not parts:
            raise ValueError("TrackSpans.concatenate: no parts")
        return TrackSpans(parts[0].num_frames, np.concatenate([p.start for p in parts]),
                          np.concatenate([p.length for p in parts]))
