"""`Annotation`: the identity and language of one annotated action in a source video.

It travels with a clip from the dataset readers (`egomono4d.datasets`) through the clip's
`{key}.json` (`ClipMetadata.annotation`), the `clips` output table (typed columns, see
`ANNOTATION_COLUMNS`), `open_output` / `FlowLabelDataset` samples and the General Flow export's
instruction text.

Frame numbers are in the dataset's own numbering (`frame_base`: 1 for EPIC-KITCHENS, whose
first frame is `frame_0000000001.jpg`; 0 for Ego4D and HOI4D) and refer to the full source
video at its native frame rate; times are seconds from the start of that video.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

__all__ = ["ANNOTATION_COLUMNS", "Annotation", "annotation_from_row", "annotation_row"]


@dataclass(frozen=True)
class Annotation:
    """One annotated action segment (or a window around a narration's timestamp).

    dataset: "epic-kitchens-100", "ego4d", "hoi4d", ...
    annotation_id: the dataset's own id (EPIC `narration_id`, Ego4D narration `annotation_uid`
        or FHO `narration_annotation_uid`, HOI4D sequence path).
    video_id: the source video (EPIC `video_id`, Ego4D `video_uid`).
    participant_id: who recorded it (EPIC `participant_id`; Ego4D/HOI4D: empty or the camera wearer).
    start_frame / stop_frame: the segment in the source video, inclusive, dataset numbering (`frame_base`).
    start_time / stop_time: seconds in the source video (the annotation's own timestamps when it has them).
    narration: free text, verbatim (UTF-8; non-ASCII kept).
    verb / noun and their classes (-1 = none), all_nouns / all_noun_classes (EPIC's lists).
    critical_frames: Ego4D FHO `pre_frame` / `contact_frame` / `pnr_frame` / `post_frame` (dataset numbering), if any.
    split: the dataset's split of the annotation file ("train", "validation", ...), or "".
    part / num_parts: a long segment split into several clips (0-based part of num_parts);
        `parent_id` is then the whole segment's clip key.
    """

    dataset: str
    annotation_id: str
    video_id: str
    start_frame: int
    stop_frame: int
    start_time: float = 0.0
    stop_time: float = 0.0
    frame_base: int = 0
    participant_id: str = ""
    narration: str = ""
    verb: str = ""
    verb_class: int = -1
    noun: str = ""
    noun_class: int = -1
    all_nouns: tuple[str, ...] = ()
    all_noun_classes: tuple[int, ...] = ()
    critical_frames: dict[str, int] = field(default_factory=dict)
    split: str = ""
    part: int = 0
    num_parts: int = 1
    parent_id: str = ""

    @property
    def instruction(self) -> str:
        """The text a language-conditioned consumer gets: "verb noun" when both exist, else the narration."""
        if self.verb and self.noun:
            return f"{self.verb} {self.noun}"
        return self.narration

    def to_json_dict(self) -> dict:
        out = asdict(self)
        out["all_nouns"] = list(self.all_nouns)
        out["all_noun_classes"] = list(self.all_noun_classes)
        out["critical_frames"] = dict(self.critical_frames)
        return out

    @staticmethod
    def from_json_dict(data: object, *, member: str = "annotation") -> Annotation:
        if not isinstance(data, dict):
            raise ValueError(f"{member}: expected a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(Annotation)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{member}: unknown field(s) {', '.join(unknown)}")
        missing = [n for n in ("dataset", "annotation_id", "video_id", "start_frame", "stop_frame") if n not in data]
        if missing:
            raise ValueError(f"{member}: missing field(s) {', '.join(missing)}")
        values = dict(data)
        try:
            values["all_nouns"] = tuple(str(n) for n in values.get("all_nouns", ()))
            values["all_noun_classes"] = tuple(int(n) for n in values.get("all_noun_classes", ()))
            values["critical_frames"] = {str(k): int(v) for k, v in dict(values.get("critical_frames", {})).items()}
            for name in ("start_frame", "stop_frame", "frame_base", "verb_class", "noun_class", "part", "num_parts"):
                if name in values:
                    values[name] = int(values[name])
            for name in ("start_time", "stop_time"):
                if name in values:
                    values[name] = float(values[name])
        except (TypeError, ValueError) as error:
            raise ValueError(f"{member}: bad value ({error})") from None
        return Annotation(**values)


# The `clips` table's typed annotation columns: (column, arrow type name, how to get it from an Annotation).
# Column names carry an `annotation_` prefix only where a bare name would clash with the clip's own columns.
ANNOTATION_COLUMNS: tuple[tuple[str, str], ...] = (
    ("dataset", "string"),
    ("annotation_id", "string"),
    ("video_id", "string"),
    ("participant_id", "string"),
    ("segment_start_frame", "int64"),
    ("segment_stop_frame", "int64"),
    ("segment_start_time", "float64"),
    ("segment_stop_time", "float64"),
    ("narration", "string"),
    ("verb", "string"),
    ("verb_class", "int64"),
    ("noun", "string"),
    ("noun_class", "int64"),
    ("all_nouns", "list<string>"),
    ("all_noun_classes", "list<int64>"),
    ("frame_base", "int64"),
    ("pre_frame", "int64"),
    ("contact_frame", "int64"),
    ("pnr_frame", "int64"),
    ("post_frame", "int64"),
    ("annotation_split", "string"),
    ("part", "int64"),
    ("num_parts", "int64"),
    ("parent_id", "string"),
)


def annotation_row(annotation: Annotation | None) -> dict:
    """The `clips` columns of `ANNOTATION_COLUMNS` for one clip (None values where it has no annotation)."""
    if annotation is None:
        return {name: None for name, _ in ANNOTATION_COLUMNS}
    a = annotation
    return {
        "dataset": a.dataset, "annotation_id": a.annotation_id, "video_id": a.video_id,
        "participant_id": a.participant_id, "segment_start_frame": a.start_frame,
        "segment_stop_frame": a.stop_frame, "segment_start_time": a.start_time,
        "segment_stop_time": a.stop_time, "narration": a.narration, "verb": a.verb,
        "verb_class": a.verb_class, "noun": a.noun, "noun_class": a.noun_class,
        "all_nouns": list(a.all_nouns), "all_noun_classes": list(a.all_noun_classes), "frame_base": a.frame_base,
        "pre_frame": a.critical_frames.get("pre_frame"), "contact_frame": a.critical_frames.get("contact_frame"),
        "pnr_frame": a.critical_frames.get("pnr_frame"), "post_frame": a.critical_frames.get("post_frame"),
        "annotation_split": a.split, "part": a.part, "num_parts": a.num_parts, "parent_id": a.parent_id,
    }  # fmt: skip


def annotation_from_row(row: dict) -> Annotation | None:
    """The `Annotation` of a `clips` row (`open_output(url).clip(key).info`, a DuckDB / pyarrow row), or None
    when the clip has none. Inverse of `annotation_row` (times and frames as stored)."""
    if not row or row.get("annotation_id") is None:
        return None
    critical = {k: int(row[k]) for k in ("pre_frame", "contact_frame", "pnr_frame", "post_frame")
                if row.get(k) is not None}  # fmt: skip
    get = lambda name, default: default if row.get(name) is None else row[name]
    return Annotation(
        dataset=get("dataset", ""), annotation_id=row["annotation_id"], video_id=get("video_id", ""),
        participant_id=get("participant_id", ""), start_frame=int(get("segment_start_frame", 0)),
        stop_frame=int(get("segment_stop_frame", 0)), start_time=float(get("segment_start_time", 0.0)),
        stop_time=float(get("segment_stop_time", 0.0)), narration=get("narration", ""), verb=get("verb", ""),
        verb_class=int(get("verb_class", -1)), noun=get("noun", ""), noun_class=int(get("noun_class", -1)),
        all_nouns=tuple(get("all_nouns", ())), all_noun_classes=tuple(int(c) for c in get("all_noun_classes", ())),
        frame_base=int(get("frame_base", 0)), critical_frames=critical, split=get("annotation_split", ""),
        part=int(get("part", 0)), num_parts=int(get("num_parts", 1)), parent_id=get("parent_id", ""),
    )  # fmt: skip
