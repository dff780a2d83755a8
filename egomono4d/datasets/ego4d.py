"""Ego4D as distributed: `ego4d.json` (per video: video_uid, duration_sec, video_metadata.fps /
num_frames), videos `v2/full_scale/<video_uid>.mp4` (canonical clips `v2/clips/<clip_uid>.mp4`),
narrations `v2/annotations/narration.json` and hand-object interactions `v2/annotations/fho_main.json`.

narration.json: {video_uid: {"narration_pass_1": {"narrations": [{"timestamp_sec",
"timestamp_frame", "narration_text", "annotation_uid"}, ...]}, "narration_pass_2": ...}}. A
narration is a point in time: its clip is a window `before` / `after` seconds around it.
fho_main.json: {"videos": [{"video_uid", "annotated_intervals": [{"clip_uid", "narrated_actions":
[{"narration_annotation_uid", "narration_text", "start_sec", "end_sec", "start_frame",
"end_frame", "structured_verb", "critical_frames": {"pre_frame", "contact_frame", "pnr_frame",
"post_frame"}, "is_valid_action", "is_rejected", "is_invalid_annotation", "frames": [{"boxes": [{"object_type", "structured_noun"}]}]}]}]}]}.
Frames are 0-based positions in the full-scale video.
"""

from __future__ import annotations

import json
from pathlib import Path

from egomono4d.datasets.plan import PlanIssue
from egomono4d.datasets.source import SourceVideo
from egomono4d.io.annotation import Annotation

__all__ = ["DATASET", "find_ego4d_videos", "read_ego4d_fho", "read_ego4d_metadata", "read_ego4d_narrations"]

DATASET = "ego4d"
DEFAULT_FPS = 30.0


def _load(path: Path, what: str):
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"Ego4D {what} {path}: cannot read JSON ({error})") from None


def read_ego4d_metadata(path: str | Path) -> dict[str, dict]:
    """video_uid → {"fps", "num_frames", "duration_sec"} from `ego4d.json`."""
    data = _load(Path(path), "metadata")
    if not isinstance(data, dict) or not isinstance(data.get("videos"), list):
        raise ValueError(f"Ego4D metadata {path}: expected {{'videos': [...]}}")
    out = {}
    for video in data["videos"]:
        meta = video.get("video_metadata") or {}
        out[video["video_uid"]] = {
            "fps": float(meta.get("fps") or DEFAULT_FPS), "num_frames": meta.get("num_frames"),
            "duration_sec": float(video.get("duration_sec") or meta.get("video_duration_sec") or 0.0),
        }  # fmt: skip
    return out


def read_ego4d_narrations(
    path: str | Path, metadata: dict[str, dict], *, before: float = 1.0, after: float = 1.0,
    passes: tuple[str, ...] = ("narration_pass_1",), videos: list[str] | None = None,
) -> tuple[list[Annotation], list[PlanIssue]]:
    """One annotation per narration: a window [t - before, t + after] seconds around `timestamp_sec`
    (frames from `timestamp_frame` and the video's fps); the key is the narration's `annotation_uid`
    (else `<video_uid>_<pass>_<index>`)."""
    data = _load(Path(path), "narrations")
    if not isinstance(data, dict):
        raise ValueError(f"Ego4D narrations {path}: expected {{video_uid: {{narration_pass_1: ...}}}}")
    annotations, issues = [], []
    for video_uid in sorted(data):
        if videos and video_uid not in videos:
            continue
        fps = float((metadata.get(video_uid) or {}).get("fps") or DEFAULT_FPS)
        for name in passes:
            narrations = ((data[video_uid] or {}).get(name) or {}).get("narrations") or []
            for index, item in enumerate(narrations):
                own = item.get("annotation_uid") or f"{video_uid}_{name}_{index:06d}"
                try:
                    t = float(item["timestamp_sec"])
                    frame = int(item.get("timestamp_frame", round(t * fps)))
                    annotations.append(Annotation(
                        dataset=DATASET, annotation_id=str(own), video_id=video_uid,
                        # the window is clipped at the video's start (a narration in its first second)
                        start_frame=max(0, frame - round(before * fps)), stop_frame=frame + round(after * fps),
                        start_time=max(0.0, t - before), stop_time=t + after, frame_base=0,
                        narration=str(item.get("narration_text", "")), split=name,
                    ))  # fmt: skip
                except (KeyError, TypeError, ValueError) as error:
                    issues.append(PlanIssue("unparsable_row", str(own),
                                            f"{path}: {video_uid} {name}[{index}]: cannot parse ({error!r}); skipped"))  # fmt: skip
    return annotations, issues


def read_ego4d_fho(
    path: str | Path, *, videos: list[str] | None = None, valid_only: bool = True, canonical_clips: bool = False
) -> tuple[list[Annotation], list[PlanIssue]]:
    """One annotation per FHO narrated action (start_frame..end_frame, verb, object of change, critical
    frames); rejected or invalid actions are skipped when `valid_only` (counted as `invalid_action`).

    canonical_clips: locate the actions in the canonical clips `v2/clips/<clip_uid>.mp4` instead of the
    full-scale videos — `video_id` is then the interval's `clip_uid`, the frames `clip_start_frame` /
    `clip_end_frame` and the critical frames `clip_critical_frames` (`videos` filters by video_uid)."""
    data = _load(Path(path), "FHO annotations")
    if not isinstance(data, dict) or not isinstance(data.get("videos"), list):
        raise ValueError(f"Ego4D FHO annotations {path}: expected {{'videos': [...]}}")
    annotations, issues = [], []
    for video in data["videos"]:
        video_uid = video.get("video_uid", "")
        if videos and video_uid not in videos:
            continue
        for interval in video.get("annotated_intervals") or []:
            for index, action in enumerate(interval.get("narrated_actions") or []):
                own = str(action.get("narration_annotation_uid") or f"{video_uid}_{interval.get('clip_uid')}_{index}")
                if valid_only and (action.get("is_rejected") or action.get("is_invalid_annotation")
                                   or action.get("is_valid_action") is False):  # fmt: skip
                    issues.append(PlanIssue("invalid_action", own, f"{path}: {own} is rejected or not a valid action; skipped"))
                    continue
                try:
                    prefix = "clip_" if canonical_clips else ""
                    critical = {k: int(v) for k, v in (action.get(f"{prefix}critical_frames") or {}).items()
                                if k in ("pre_frame", "contact_frame", "pnr_frame", "post_frame") and v is not None}  # fmt: skip
                    nouns = [box.get("structured_noun") for frame in action.get("frames") or []
                             for box in frame.get("boxes") or [] if box.get("object_type") == "object_of_change"]  # fmt: skip
                    noun = next((n for n in nouns if n), "")
                    annotations.append(Annotation(
                        dataset=DATASET, annotation_id=own,
                        video_id=str(interval["clip_uid"]) if canonical_clips else video_uid,
                        start_frame=int(action[f"{prefix}start_frame"]), stop_frame=int(action[f"{prefix}end_frame"]),
                        start_time=float(action.get(f"{prefix}start_sec") or 0.0),
                        stop_time=float(action.get(f"{prefix}end_sec") or 0.0),
                        narration=str(action.get("narration_text", "")),
                        verb=str(action.get("structured_verb") or action.get("freeform_verb") or ""),
                        noun=str(noun), critical_frames=critical, split="fho",
                    ))  # fmt: skip
                except (KeyError, TypeError, ValueError) as error:
                    issues.append(PlanIssue("unparsable_row", own, f"{path}: {own}: cannot parse ({error!r}); skipped"))
    return annotations, issues


def find_ego4d_videos(
    root: str | Path, video_uids: list[str], metadata: dict[str, dict], *, canonical_clips: bool = False
) -> dict[str, SourceVideo]:
    """Each video_uid → `<root>/v2/full_scale/<uid>.mp4` (the metadata's fps as nominal), or a missing entry;
    with `canonical_clips` each id is a clip_uid → `<root>/v2/clips/<uid>.mp4` (canonical clips: 30 fps)."""
    root = Path(root)
    out = {}
    for uid in sorted(set(video_uids)):
        nominal = DEFAULT_FPS if canonical_clips else (metadata.get(uid) or {}).get("fps")
        path = root / "v2" / ("clips" if canonical_clips else "full_scale") / f"{uid}.mp4"
        out[uid] = SourceVideo.from_video_file(uid, path, nominal) if path.is_file() else SourceVideo.missing(uid, [path], nominal)
    return out
