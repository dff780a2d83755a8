"""EPIC-KITCHENS-100 as distributed: action segments from `EPIC_100_train.csv` /
`EPIC_100_validation.csv`, videos `PXX/videos/PXX_YY.MP4` or frames
`PXX/rgb_frames/PXX_YY/frame_%010d.jpg` (or one `PXX/rgb_frames/PXX_YY.tar` per video).

Columns (epic-kitchens-100-annotations): narration_id, participant_id, video_id,
narration_timestamp, start_timestamp, stop_timestamp (HH:MM:SS.fff), start_frame, stop_frame
(1-based: frame 1 is `frame_0000000001.jpg`), narration, verb, verb_class, noun, noun_class,
all_nouns, all_noun_classes (Python list literals). Frame rates: `EPIC_100_video_info.csv`
(video_id, duration, fps, resolution) where present, else the documented rule — EK-55 videos
(`P01_01`) 60 fps, the EPIC-100 extension (`P01_101`) 50 fps.
"""

from __future__ import annotations

import ast
import csv
from pathlib import Path

from egomono4d.datasets.plan import PlanIssue
from egomono4d.datasets.source import SourceVideo
from egomono4d.io.annotation import Annotation

__all__ = ["COLUMNS", "DATASET", "SEGMENT_COLUMNS", "find_epic_videos", "nominal_fps", "parse_timestamp", "read_epic_annotations"]

DATASET = "epic-kitchens-100"
FRAME_BASE = 1
COLUMNS = ("narration_id", "participant_id", "video_id", "narration_timestamp", "start_timestamp",
           "stop_timestamp", "start_frame", "stop_frame", "narration", "verb", "verb_class", "noun",
           "noun_class", "all_nouns", "all_noun_classes")  # fmt: skip
# the segment columns every EPIC-100 file has (EPIC_100_test_timestamps.csv has only these, no language)
SEGMENT_COLUMNS = ("narration_id", "participant_id", "video_id", "start_timestamp", "stop_timestamp", "start_frame",
                   "stop_frame")  # fmt: skip
VIDEO_INFO = "EPIC_100_video_info.csv"


def parse_timestamp(text: str) -> float:
    """`HH:MM:SS.fff` → seconds."""
    hours, minutes, seconds = text.strip().split(":")
    return int(hours) * 3600 + int(minutes) * 60 + float(seconds)


def nominal_fps(video_id: str) -> float:
    """The documented rate: 50 fps for the extension's 3-digit videos (`P01_101`), 60 for EK-55's (`P01_01`)."""
    return 50.0 if len(video_id.rsplit("_", 1)[-1]) >= 3 else 60.0


def _split_of(path: Path) -> str:
    stem = path.stem.lower()
    for split in ("train", "validation", "test"):
        if split in stem:
            return split
    return ""


def read_epic_annotations(
    path: str | Path, *, participants: list[str] | None = None, videos: list[str] | None = None
) -> tuple[list[Annotation], list[PlanIssue]]:
    """The action segments of one EPIC-100 annotation CSV (optionally only some participants / videos).

    `EPIC_100_test_timestamps.csv` (segments without language) gives annotations with blank text.
    A file without the official columns raises ValueError naming the file and the missing columns;
    a row whose values cannot be parsed is a `PlanIssue("unparsable_row")` and the rest go on.
    """
    path = Path(path)
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as error:
        raise ValueError(f"EPIC annotations {path}: cannot open ({error})") from None
    annotations, issues = [], []
    split = _split_of(path)
    with handle:
        reader = csv.DictReader(handle)
        names = reader.fieldnames or []
        missing = [c for c in SEGMENT_COLUMNS if c not in names]
        language = all(c in names for c in COLUMNS)
        if missing or not (language or "test" in split):
            absent = missing or [c for c in COLUMNS if c not in names]
            raise ValueError(f"EPIC annotations {path}: missing column(s) {', '.join(absent)} "
                             f"(has {', '.join(names)})")  # fmt: skip
        for line, row in enumerate(reader, start=2):
            if participants and row["participant_id"] not in participants:
                continue
            if videos and row["video_id"] not in videos:
                continue
            try:
                text = {} if not language else dict(
                    narration=row["narration"], verb=row["verb"], verb_class=int(row["verb_class"]),
                    noun=row["noun"], noun_class=int(row["noun_class"]),
                    all_nouns=tuple(str(n) for n in ast.literal_eval(row["all_nouns"])),
                    all_noun_classes=tuple(int(n) for n in ast.literal_eval(row["all_noun_classes"])),
                )  # fmt: skip
                annotations.append(Annotation(
                    dataset=DATASET, annotation_id=row["narration_id"], video_id=row["video_id"],
                    participant_id=row["participant_id"], start_frame=int(row["start_frame"]),
                    stop_frame=int(row["stop_frame"]), start_time=parse_timestamp(row["start_timestamp"]),
                    stop_time=parse_timestamp(row["stop_timestamp"]), frame_base=FRAME_BASE, split=split, **text,
                ))  # fmt: skip
            except (ValueError, SyntaxError, TypeError) as error:
                issues.append(PlanIssue("unparsable_row", row.get("narration_id") or f"line {line}",
                                        f"{path}:{line}: cannot parse ({error}); row skipped"))  # fmt: skip
    return annotations, issues


def _video_info(root: Path, annotations_file: Path | None) -> dict[str, float]:
    for folder in ([annotations_file.parent] if annotations_file else []) + [root]:
        info = folder / VIDEO_INFO
        if info.is_file():
            with info.open(newline="", encoding="utf-8") as handle:
                return {row["video_id"]: float(row["fps"]) for row in csv.DictReader(handle)}
    return {}


def find_epic_videos(
    root: str | Path, video_ids: list[str], *, annotations_file: str | Path | None = None
) -> dict[str, SourceVideo]:
    """Each video id → its video file, frame folder or frame tar under `root` (first found, in that order).

    A video found nowhere is a SourceVideo with `error` set (the plan reports its segments as missing_video).
    """
    root = Path(root)
    fps_of = _video_info(root, Path(annotations_file) if annotations_file else None)
    found: dict[str, SourceVideo] = {}
    for video_id in sorted(set(video_ids)):
        participant = video_id.split("_")[0]
        nominal = fps_of.get(video_id, nominal_fps(video_id))
        candidates = [root / participant / "videos" / f"{video_id}{s}" for s in (".MP4", ".mp4")]
        frames = root / participant / "rgb_frames" / video_id
        tar = root / participant / "rgb_frames" / f"{video_id}.tar"
        video = next((c for c in candidates if c.is_file()), None)
        if video is not None:
            found[video_id] = SourceVideo.from_video_file(video_id, video, nominal)
        elif frames.is_dir():
            numbers = [int(p.stem[6:]) for p in frames.iterdir()
                       if p.name.startswith("frame_") and p.suffix == ".jpg" and p.stem[6:].isdigit()]  # fmt: skip
            # EPIC's extraction numbers from 1; a folder numbered from 0 is read by position (the plan says so)
            first = min(numbers, default=1)
            found[video_id] = SourceVideo(video_id, "frames", str(frames), len(numbers), nominal, nominal,
                                          first_number=first)  # fmt: skip
        elif tar.is_file():
            found[video_id] = _tar_source(video_id, tar, nominal)
        else:
            found[video_id] = SourceVideo.missing(video_id, [*candidates, frames, tar], nominal)
    return found


def _tar_source(video_id: str, tar: Path, fps: float) -> SourceVideo:
    import tarfile

    try:
        with tarfile.open(tar) as handle:
            count = sum(1 for m in handle.getmembers() if m.isfile() and Path(m.name).name.startswith("frame_"))
    except (OSError, tarfile.TarError) as error:
        return SourceVideo(video_id, "tar", str(tar), 0, fps, fps, error=f"{tar}: cannot read the frame tar ({error})")
    return SourceVideo(video_id, "tar", str(tar), count, fps, fps)
