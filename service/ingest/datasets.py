"""Dataset sources for `shards make --dataset …`: a publisher's layout + annotations → a clip plan.

One typed config per dataset (`name: Literal`), `get_dataset_plan(cfg, segment)` reads the
annotations and finds the videos (`egomono4d.datasets`), runs the pure clip plan
(`plan_segment_clips`) and returns the `ClipPlan`s `make_shards` writes plus a report of every
issue, by kind (stored in the ingest `index.json` under "dataset"). `dry_run_summary` tells the
clips, frames and an estimated compute budget before anything is decoded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from egomono4d.datasets.plan import PlanIssue, SegmentPlan, SegmentPlanConfig, plan_segment_clips
from service.ingest.make import ClipPlan

__all__ = [
    "DatasetConfig", "DatasetPlan", "Ego4DConfig", "EpicKitchensConfig", "HOI4DConfig",
    "dry_run_summary", "get_dataset_plan", "seconds_per_frame_from_bench",
]  # fmt: skip

# What one frame costs to reconstruct, for the dry run's budget: an assumption to replace with your own
# `egomono4d bench pipeline` figure (--seconds-per-frame); stated as such wherever it is printed.
ASSUMED_SECONDS_PER_FRAME = 0.25


@dataclass(frozen=True)
class EpicKitchensConfig:
    """EPIC-KITCHENS-100: `root` holds PXX/videos/PXX_YY.MP4 or PXX/rgb_frames/…; `annotations`: the CSVs."""

    name: Literal["epic-kitchens-100"] = "epic-kitchens-100"
    root: str = ""
    annotations: tuple[str, ...] = ()
    participants: tuple[str, ...] = ()
    videos: tuple[str, ...] = ()


@dataclass(frozen=True)
class Ego4DConfig:
    """Ego4D: `root` holds ego4d.json and v2/; clips from narrations (a window `before`/`after` s around
    each) or from FHO narrated actions."""

    name: Literal["ego4d"] = "ego4d"
    root: str = ""
    source: Literal["narrations", "fho"] = "narrations"
    passes: tuple[str, ...] = ("narration_pass_1",)
    before: float = 1.0
    after: float = 1.0
    videos: tuple[str, ...] = ()
    canonical_clips: bool = False  # FHO: read v2/clips/<clip_uid>.mp4 (clip-relative frames) instead of full_scale


@dataclass(frozen=True)
class HOI4DConfig:
    """HOI4D: `root` holds ZY2021080000*/H*/C*/N*/S*/s*/T*/align_rgb|align_depth and camera_params/."""

    name: Literal["hoi4d"] = "hoi4d"
    root: str = ""


DatasetConfig = EpicKitchensConfig | Ego4DConfig | HOI4DConfig


@dataclass
class DatasetPlan:
    name: str
    clips: list[ClipPlan]
    plan: SegmentPlan
    reader_issues: list[PlanIssue] = field(default_factory=list)

    @property
    def issues(self) -> list[PlanIssue]:
        return [*self.reader_issues, *self.plan.issues]

    def report(self) -> dict:
        """The index.json "dataset" entry: counts by issue kind and every issue, named."""
        counts = dict(self.plan.counts)
        for issue in self.reader_issues:
            counts[issue.kind] = counts.get(issue.kind, 0) + 1
        return {
            "name": self.name, "num_clips": len(self.clips), "num_frames": sum(len(c.indices) for c in self.clips),
            "counts": dict(sorted(counts.items())),
            "issues": [{"kind": i.kind, "annotation_id": i.annotation_id, "message": i.message} for i in self.issues],
        }  # fmt: skip


def _read(cfg: DatasetConfig):
    from egomono4d.datasets import ego4d, epic_kitchens, hoi4d

    root = Path(cfg.root)
    if not root.is_dir():
        raise ValueError(f"--dataset {cfg.name}: {root} is not a folder")
    if isinstance(cfg, EpicKitchensConfig):
        if not cfg.annotations:
            raise ValueError("--dataset epic-kitchens-100: give --annotations EPIC_100_train.csv (and/or validation)")
        annotations, issues = [], []
        for path in cfg.annotations:
            found, problems = epic_kitchens.read_epic_annotations(
                path, participants=list(cfg.participants) or None, videos=list(cfg.videos) or None
            )
            annotations += found
            issues += problems
        videos = epic_kitchens.find_epic_videos(root, [a.video_id for a in annotations],
                                                annotations_file=cfg.annotations[0])  # fmt: skip
        return annotations, videos, issues
    if isinstance(cfg, Ego4DConfig):
        metadata = ego4d.read_ego4d_metadata(root / "ego4d.json")
        only = list(cfg.videos) or None
        if cfg.canonical_clips and cfg.source != "fho":
            raise ValueError("--dataset ego4d: --canonical-clips needs --fho (narrations are timed in the full-scale videos)")
        if cfg.source == "fho":
            annotations, issues = ego4d.read_ego4d_fho(root / "v2" / "annotations" / "fho_main.json", videos=only,
                                                       canonical_clips=cfg.canonical_clips)  # fmt: skip
        else:
            annotations, issues = ego4d.read_ego4d_narrations(
                root / "v2" / "annotations" / "narration.json", metadata, before=cfg.before, after=cfg.after,
                passes=cfg.passes, videos=only,
            )  # fmt: skip
        videos = ego4d.find_ego4d_videos(root, [a.video_id for a in annotations], metadata,
                                         canonical_clips=cfg.canonical_clips)  # fmt: skip
        return annotations, videos, issues
    annotations, videos = hoi4d.find_hoi4d_sequences(root)
    if not annotations:
        raise ValueError(f"--dataset hoi4d: no ZY*/H*/C*/N*/S*/s*/T*/align_rgb sequence under {root}")
    return annotations, videos, []


def get_dataset_plan(cfg: DatasetConfig, segment: SegmentPlanConfig) -> DatasetPlan:
    """Read the dataset, plan its clips; ValueError (naming the file) when the annotations cannot be read."""
    annotations, videos, reader_issues = _read(cfg)
    plan = plan_segment_clips(annotations, videos, segment)
    clips = [
        ClipPlan(
            key=c.key, sequence=c.video_id, indices=list(c.positions), fps=c.fps,
            numbers=[p + c.annotation.frame_base for p in c.positions],
            source=videos[c.video_id], annotation=c.annotation,
        )
        for c in plan.clips
    ]
    return DatasetPlan(cfg.name, clips, plan, reader_issues)


def seconds_per_frame_from_bench(path: str | Path) -> float:
    """1 / `end_to_end_fps` of an `egomono4d bench pipeline --json FILE` result (the key anywhere in it)."""
    import json

    try:
        figures = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"--bench-json {path}: cannot read ({error})") from None
    stack, found = [figures], []
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            found += [v for k, v in node.items() if k == "end_to_end_fps" and isinstance(v, int | float) and v > 0]
            stack += list(node.values())
        elif isinstance(node, list):
            stack += node
    if not found:
        raise ValueError(f"--bench-json {path}: no positive end_to_end_fps (write it with `egomono4d bench pipeline --json`)")
    return 1.0 / max(found)


def dry_run_summary(plan: DatasetPlan, seconds_per_frame: float | None = None, source: str = "") -> str:
    """Clips, frames, videos and an estimated compute budget (frames x seconds_per_frame), before decoding.

    seconds_per_frame: measured (`source` says where from), else ASSUMED_SECONDS_PER_FRAME, printed as an assumption."""
    frames = sum(len(c.indices) for c in plan.clips)
    videos = len({c.sequence for c in plan.clips})
    where = source or "given"
    if seconds_per_frame is None:
        seconds_per_frame = ASSUMED_SECONDS_PER_FRAME
        where = "assumed; measure yours with `egomono4d bench pipeline --json F` and pass --bench-json F"
    hours = frames * seconds_per_frame / 3600
    lines = [
        f"{plan.name}: {len(plan.clips)} clips, {frames} frames from {videos} videos",
        f"estimated compute: {hours:.2f} replica-hours at {seconds_per_frame:.4g} s/frame ({where})",
    ]
    counts = {k: v for k, v in plan.report()["counts"].items() if v}
    if counts:
        lines.append("issues: " + ", ".join(f"{k}={v}" for k, v in counts.items()))
    return "\n".join(lines)
