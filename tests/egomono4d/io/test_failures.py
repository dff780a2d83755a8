"""One failure type with one-line reasons (issue 9, item 8: ANSI-coloured tracebacks, doubled prefixes)."""

from __future__ import annotations

from egomono4d.io import ClipFailure, ClipValidationError, clean_reason, describe_error


def test_reasons_are_one_clean_line():
    raw = "\x1b[31mRuntimeError: RuntimeError: \x1b[0mreplica died\n  File x.py, line 3\n"
    assert clean_reason(raw) == "RuntimeError: replica died | File x.py, line 3"
    assert describe_error(ValueError("ValueError: bad")) == "ValueError: bad"
    assert describe_error(KeyError("k")) == "KeyError: 'k'"
    assert describe_error(ClipValidationError("k.json: fps=0", member="k.json")) == "k.json: fps=0"


def test_clip_failure_from_exception_names_clip_member_and_stage():
    exc = ClipValidationError("k.0003.png: undecodable image", member="k.0003.png")
    f = ClipFailure.from_exception("k", exc, shard_id="s-1")
    assert (f.key, f.member, f.shard_id, f.stage, f.reason) == ("k", "k.0003.png", "s-1", "decode",
                                                                "k.0003.png: undecodable image")
    g = ClipFailure.from_exception("k", ZeroDivisionError("\x1b[1mdivision by zero\x1b[0m"), stage="finish")
    assert g.reason == "finish: ZeroDivisionError: division by zero" and g.member is None
    assert ClipFailure("k", "\x1b[31mred\x1b[0m\nsecond").reason == "red | second"
