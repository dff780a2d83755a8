"""The clip plan of an annotated dataset: annotations + source videos → clips (a pure function).

`plan_segment_clips(annotations, videos, config)` gives one clip per annotated segment (EPIC
action segment, Ego4D narration window or FHO action, HOI4D sequence): its key, the 0-based
frame positions it reads from its video (context before/after, subsampled to `target_fps`), its
fps, and the `Annotation` it carries. A segment longer than `max_seconds` becomes parts that
overlap by `overlap_seconds` (linked: `part`, `num_parts`, `parent_id`); a clip with fewer than
`min_frames` frames is dropped. Every dropped or adjusted segment is a `PlanIssue` with a kind
from `ISSUE_KINDS`, counted in the plan, never silent.

Keys: `<video_id>-<start position, 9 digits>-<annotation id>[-part<NN>]` — the dataset's own
id, stable across runs, and sorting by key sorts by video then time (shards group a video's clips).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace

from egomono4d.datasets.source import SourceVideo
from egomono4d.io.annotation import Annotation

__all__ = ["ISSUE_KINDS", "PlanIssue", "PlannedClip", "SegmentPlan", "SegmentPlanConfig", "plan_segment_clips"]

ISSUE_KINDS = {
    # dropped
    "missing_video": "the segment's video is missing or unreadable",
    "stop_before_start": "the segment's stop frame is before its start frame",
    "past_video_end": "the segment starts at or after the video's last frame",
    "too_short": "fewer than min_frames frames after context and subsampling",
    "duplicate_annotation": "an annotation id seen twice for one video",
    "unparsable_row": "an annotation row whose values cannot be parsed (by the dataset reader)",
    "invalid_action": "an Ego4D FHO action marked rejected or not valid (by the dataset reader)",
    # kept, adjusted or flagged
    "truncated_at_video_end": "the segment ran past the video's end; cut at its last frame",
    "frame_base_mismatch": "a frame number below the dataset's first frame number (0 in a 1-based file), or frame "
    "files numbered from another base than the annotations (read by position)",
    "fps_differs_from_nominal": "the video's fps differs from the dataset's nominal; frames located by timestamp",
    "overlapping_segments": "the segment overlaps an earlier one of the same video (kept: both clips)",
    "non_ascii_narration": "the narration has non-ASCII characters (kept verbatim, UTF-8)",
    "split_long": "longer than max_seconds: split into overlapping, linked parts",
}


@dataclass(frozen=True)
class SegmentPlanConfig:
    """context_before / context_after: seconds added before / after each segment;
    target_fps: subsample to about this rate (step = round(fps / target_fps)), None = every frame;
    max_seconds: longest clip (longer segments split into parts), None = no limit;
    overlap_seconds: overlap of consecutive parts; min_frames: shortest clip kept (after subsampling);
    fps_tolerance: relative difference from the nominal fps that counts as different."""

    context_before: float = 0.0
    context_after: float = 0.0
    target_fps: float | None = None
    max_seconds: float | None = None
    overlap_seconds: float = 0.5
    min_frames: int = 4
    fps_tolerance: float = 0.01

    def __post_init__(self) -> None:
        checks = [
            (self.context_before >= 0 and self.context_after >= 0, "context_before/after must be >= 0 s"),
            (self.target_fps is None or self.target_fps > 0, f"target_fps must be > 0, got {self.target_fps}"),
            (self.max_seconds is None or self.max_seconds > 0, f"max_seconds must be > 0, got {self.max_seconds}"),
            (self.overlap_seconds >= 0, f"overlap_seconds must be >= 0, got {self.overlap_seconds}"),
            (self.min_frames >= 2, f"min_frames must be >= 2, got {self.min_frames}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"segment plan: {message}")


@dataclass(frozen=True)
class PlannedClip:
    """key; video_id; positions: 0-based frame indices in the source video, increasing;
    fps: of the clip (source fps / step); annotation: with `part`, `num_parts`, `parent_id` set."""

    key: str
    video_id: str
    positions: tuple[int, ...]
    fps: float
    annotation: Annotation

    @property
    def num_frames(self) -> int:
        return len(self.positions)


@dataclass(frozen=True)
class PlanIssue:
    """kind: one of ISSUE_KINDS; annotation_id: which annotation; message: what and what was done."""

    kind: str
    annotation_id: str
    message: str


@dataclass
class SegmentPlan:
    clips: list[PlannedClip] = field(default_factory=list)
    issues: list[PlanIssue] = field(default_factory=list)

    @property
    def counts(self) -> dict[str, int]:
        """Issues by kind (every kind present, zeros included), sorted by kind."""
        found = Counter(i.kind for i in self.issues)
        return {kind: found.get(kind, 0) for kind in sorted(ISSUE_KINDS)}

    @property
    def num_frames(self) -> int:
        return sum(c.num_frames for c in self.clips)


def _safe(text: str) -> str:
    return "".join(c if c.isascii() and (c.isalnum() or c in "-_") else "_" for c in text)


def plan_segment_clips(
    annotations: list[Annotation], videos: dict[str, SourceVideo], config: SegmentPlanConfig
) -> SegmentPlan:
    """The clips of `annotations` over `videos` (by video_id); see the module docstring."""
    plan = SegmentPlan()
    issue = lambda kind, a, message: plan.issues.append(PlanIssue(kind, a.annotation_id, message))
    order = sorted(annotations, key=lambda a: (a.video_id, a.start_frame, a.stop_frame, a.annotation_id))
    seen: set[tuple[str, str]] = set()
    reach: dict[str, tuple[int, str]] = {}  # per video: the furthest stop position so far and whose
    for a in order:
        name = f"{a.dataset} {a.annotation_id} (video {a.video_id}, frames {a.start_frame}-{a.stop_frame})"
        if (a.video_id, a.annotation_id) in seen:
            issue("duplicate_annotation", a, f"{name}: the id appears twice; second dropped")
            continue
        seen.add((a.video_id, a.annotation_id))
        if not a.narration.isascii():
            issue("non_ascii_narration", a, f"{name}: narration {a.narration!r} has non-ASCII characters; kept")
        video = videos.get(a.video_id)
        if video is None or video.error:
            why = video.error if video is not None else f"video {a.video_id} is not in the dataset's videos"
            issue("missing_video", a, f"{name}: {why}; dropped")
            continue
        fps = video.fps
        start, stop = a.start_frame - a.frame_base, a.stop_frame - a.frame_base
        if video.kind != "video" and video.first_number != a.frame_base:
            issue("frame_base_mismatch", a,
                  f"{name}: the frame files of {a.video_id} are numbered from {video.first_number}, the annotations "
                  f"from {a.frame_base}; read by position (annotation frame {a.start_frame} = file number "
                  f"{start + video.first_number})")  # fmt: skip
        if video.nominal_fps and abs(fps - video.nominal_fps) > config.fps_tolerance * video.nominal_fps:
            if a.stop_time > a.start_time >= 0:
                start, stop = round(a.start_time * fps), round(a.stop_time * fps)
                how = f"frames {start}-{stop} located by timestamp"
            else:
                how = "no timestamps: frame numbers used as given"
            issue("fps_differs_from_nominal", a,
                  f"{name}: video {a.video_id} runs at {fps:g} fps, the dataset's nominal is {video.nominal_fps:g}; {how}")  # fmt: skip
        if min(start, stop) < 0:
            issue("frame_base_mismatch", a,
                  f"{name}: frame numbers below the first frame number {a.frame_base} (a 0-based number in a "
                  f"{a.frame_base}-based file?); clamped to the first frame")  # fmt: skip
            start, stop = max(start, 0), max(stop, 0)
        if stop < start:
            issue("stop_before_start", a, f"{name}: stop frame {a.stop_frame} < start frame {a.start_frame}; dropped")
            continue
        if start >= video.num_frames:
            issue("past_video_end", a,
                  f"{name}: starts at position {start}, the video has {video.num_frames} frames; dropped")  # fmt: skip
            continue
        if stop >= video.num_frames:
            issue("truncated_at_video_end", a,
                  f"{name}: stops at position {stop}, the video has {video.num_frames} frames; cut at {video.num_frames - 1}")  # fmt: skip
            stop = video.num_frames - 1
        previous = reach.get(a.video_id)
        if previous is not None and start <= previous[0]:
            issue("overlapping_segments", a, f"{name}: overlaps {previous[1]} (until position {previous[0]}); both kept")
        if previous is None or stop > previous[0]:
            reach[a.video_id] = (stop, a.annotation_id)
        first = max(0, start - round(config.context_before * fps))
        last = min(video.num_frames - 1, stop + round(config.context_after * fps))
        step = 1 if config.target_fps is None else max(1, round(fps / config.target_fps))
        positions = tuple(range(first, last + 1, step))
        clip_fps = fps / step
        if len(positions) < config.min_frames:
            issue("too_short", a, f"{name}: {len(positions)} frames at {clip_fps:g} fps < min_frames={config.min_frames}; dropped")
            continue
        key = f"{_safe(a.video_id)}-{start:09d}-{_safe(a.annotation_id)}"
        parts = _split(len(positions), clip_fps, config)
        if len(parts) > 1:
            issue("split_long", a, f"{name}: {len(positions) / clip_fps:.1f} s > max_seconds={config.max_seconds}; "
                                   f"{len(parts)} parts")  # fmt: skip
            for number, (lo, hi) in enumerate(parts):
                part = replace(a, part=number, num_parts=len(parts), parent_id=key)
                plan.clips.append(PlannedClip(f"{key}-part{number:02d}", a.video_id, positions[lo:hi], clip_fps, part))
        else:
            plan.clips.append(PlannedClip(key, a.video_id, positions, clip_fps, a))
    plan.clips.sort(key=lambda c: c.key)
    return plan


def _split(length: int, fps: float, config: SegmentPlanConfig) -> list[tuple[int, int]]:
    """[lo, hi) ranges of at most max_seconds each, consecutive ones overlapping by overlap_seconds;
    the last part is moved back to full length (never a stub)."""
    if config.max_seconds is None:
        return [(0, length)]
    size = max(config.min_frames, math.floor(config.max_seconds * fps))
    if length <= size:
        return [(0, length)]
    overlap = min(size - 1, round(config.overlap_seconds * fps))
    stride = size - overlap
    count = math.ceil((length - size) / stride) + 1
    return [(i * stride, i * stride + size) if i < count - 1 else (length - size, length) for i in range(count)]
