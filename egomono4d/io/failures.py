"""One clip-level failure type: `ClipFailure` (a clip that could not become a result) and the
`ClipValidationError` a decoder raises for it.

Every reason is one clean line naming the member (`<key>.<suffix>`, or the key) and the problem:
no ANSI colour codes, no traceback, no doubled exception prefix ("ValueError: ValueError: ...").
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from egomono4d.io.clip import ClipMetadata

_ANSI = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]|\x1b[@-Z\\-_]")
_PREFIX = re.compile(r"^(?:[A-Za-z_][\w.]*(?:Error|Exception|error|Failure|Failed)\s*:\s*)+")


def clean_reason(text: str, *, max_chars: int = 2000) -> str:
    """One line: ANSI codes removed, whitespace collapsed, repeated `XError: ` prefixes collapsed to one."""
    text = _ANSI.sub("", str(text))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    line = " | ".join(lines) if len(lines) <= 3 else " | ".join([lines[0], lines[-1]])
    m = _PREFIX.match(line)
    if m:
        parts = [p.strip() for p in m.group(0).split(":") if p.strip()]
        line = f"{parts[-1]}: {line[m.end():]}" if parts else line[m.end():]
    return line[:max_chars]


class ClipValidationError(ValueError):
    """A clip sample is malformed; the message names the member/field and the problem.

    member: `<key>.<suffix>` (or the key) that failed, when known."""

    def __init__(self, message: str, *, member: str | None = None):
        super().__init__(clean_reason(message))
        self.member = member


def describe_error(exc: BaseException) -> str:
    """`TypeName: message` of an exception, as one clean line (no doubled prefix)."""
    if isinstance(exc, ClipValidationError):
        return str(exc)
    msg = clean_reason(str(exc))
    name = type(exc).__name__
    if not msg:
        return name
    if msg.startswith(f"{name}:") or msg.startswith(f"{name} "):
        return msg
    return f"{name}: {msg}"


@dataclass
class ClipFailure:
    """A clip that could not become a result: its key, where it failed and why.

    key: the sample's key; reason: one clean line naming the member and the problem;
    member: the member that failed (`<key>.0003.png`, `<key>.json`, ...) when known;
    shard_id: the output name of its shard ("" when unknown); metadata: the clip's `ClipMetadata`
    when it was read (failure rows carry fps/source_video); stage: `decode` | `correspond` |
    `infer` | `finish` | `commit` (where it failed).
    """

    key: str
    reason: str
    member: str | None = None
    shard_id: str = ""
    metadata: ClipMetadata | None = None
    stage: str = "decode"

    def __post_init__(self) -> None:
        self.reason = clean_reason(self.reason)

    @staticmethod
    def from_exception(
        key: str,
        exc: BaseException,
        *,
        stage: str = "decode",
        shard_id: str = "",
        member: str | None = None,
        metadata: ClipMetadata | None = None,
    ) -> ClipFailure:
        """The failure of clip `key` caused by `exc` (reason `"<member>: <problem>"` for decoder errors)."""
        member = member or getattr(exc, "member", None)
        reason = describe_error(exc)
        if stage != "decode" and not reason.startswith(f"{stage}:"):
            reason = f"{stage}: {reason}"
        return ClipFailure(key=key, reason=reason, member=member, shard_id=shard_id, metadata=metadata, stage=stage)
