"""`Annotation` rides in a clip's `{key}.json` (`ClipMetadata.annotation`): round trip through JSON text,
non-ASCII kept, and a malformed annotation is a ClipValidationError naming the member and field."""

from __future__ import annotations

import json

import pytest

from egomono4d.io.annotation import Annotation, annotation_from_row, annotation_row
from egomono4d.io.clip import ClipMetadata, ClipValidationError


def test_annotation_round_trips_through_clip_json():
    a = Annotation("ego4d", "fho-1", "vid", 45, 105, 1.5, 3.5, narration="#C C öffnet die Schublade",
                   verb="open", noun="drawer", critical_frames={"pre_frame": 50, "pnr_frame": 70, "post_frame": 100},
                   all_nouns=("drawer",), all_noun_classes=(8,))  # fmt: skip
    text = json.dumps(ClipMetadata(fps=15.0, annotation=a, extra={"k": 1}).to_json_dict(), ensure_ascii=False)
    back = ClipMetadata.from_json_dict(json.loads(text))
    assert back.annotation == a and back.extra == {"k": 1}
    assert "annotation" not in back.extra
    row = annotation_row(a)
    assert (row["pnr_frame"], row["narration"], row["all_nouns"]) == (70, "#C C öffnet die Schublade", ["drawer"])
    assert annotation_row(None)["verb"] is None
    # the clips row back to the same Annotation
    assert annotation_from_row({"clip_key": "k", **row}) == a
    assert annotation_from_row({"clip_key": "k", **annotation_row(None)}) is None


def test_malformed_annotation_is_named():
    with pytest.raises(ClipValidationError, match=r"clip7\.json: annotation: missing field"):
        ClipMetadata.from_json_dict({"fps": 10, "annotation": {"dataset": "x"}}, member="clip7.json")
    with pytest.raises(ClipValidationError, match="unknown field"):
        ClipMetadata.from_json_dict({"fps": 10, "annotation": {"dataset": "x", "annotation_id": "a", "video_id": "v",
                                                               "start_frame": 0, "stop_frame": 1, "colour": 3}})  # fmt: skip
