"""The fenced blocks of README.md and docs/*.md, for the doc tests (tests/docs/test_docs.py).

A block is checked by its language and an optional marker on the line right above its opening fence:

    <!-- doctest: run -->                  run it on tiny data (bash: each command in a sandbox folder that holds
                                           `shards/` synthetic RGB-D shards and the repository's `jobs/`)
    <!-- doctest: skip needs a Ray cluster at http://head:8265 -->     not run; the reason is required
    (no marker)                            bash: every `egomono4d …` command is parsed by the CLI's own parser
                                           (the command exists, its flags exist, required arguments are given);
                                           python: compiled, and its import lines executed; yaml: a job spec
                                           (`kind:` reconstruct / pseudolabel / train / evaluate, or `inputs:`) is
                                           validated by the loader of its kind

Command-line notation the parser check understands: `[--flag]` (optional: checked with the flag), `a|b|c` outside
quotes (alternatives: the first is checked), `…`/`...` arguments, a trailing `\\` continues the line, `# comment`.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
MARKER = re.compile(r"<!--\s*doctest:\s*(run|skip)\s*(.*?)\s*-->")


@dataclass(frozen=True)
class Block:
    doc: str  # path relative to the repository
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    mode: str  # "run" | "skip" | "check"
    reason: str = ""

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.line}"


def blocks(paths: list[Path] = DOCS) -> list[Block]:
    out = []
    for path in paths:
        lines = path.read_text().splitlines()
        i = 0
        while i < len(lines):
            fence = re.match(r"^(\s*)```(\w*)\s*$", lines[i])
            if not fence:
                i += 1
                continue
            start, lang = i, fence.group(2).lower()
            j = i + 1
            while j < len(lines) and not re.match(r"^\s*```\s*$", lines[j]):
                j += 1
            marker = MARKER.search(lines[start - 1]) if start > 0 else None
            mode, reason = (marker.group(1), marker.group(2)) if marker else ("check", "")
            out.append(Block(str(path.relative_to(REPO)), start + 1, lang, "\n".join(lines[start + 1: j]), mode, reason))
            i = j + 1
    return out


def commands(text: str) -> list[str]:
    """The shell commands of a bash block: continuation lines joined, comments and blank lines dropped."""
    out, current = [], ""
    for raw in text.splitlines():
        line = raw.rstrip()
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        current += line
        stripped = current.strip()
        current = ""
        if stripped and not stripped.startswith("#"):
            out.append(stripped)
    return out


def cli_argv(command: str) -> list[str] | None:
    """The `egomono4d` argv of a documented command (notation resolved), or None for another program."""
    if "egomono4d" not in command.split("#")[0]:
        return None
    try:
        words = shlex.split(command, comments=True)
    except ValueError:  # unbalanced quotes: not a command line the docs show to run
        return None
    while words and re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):  # VAR=value egomono4d ...
        words = words[1:]
    if not words or Path(words[0]).name != "egomono4d":
        return None
    argv = []
    for word in words[1:]:
        if word in ("…", "...") or word.startswith(("|", ">", "2>")):
            if word.startswith(("|", ">")):
                break
            continue
        if word.startswith("[") and word.endswith("]"):
            word = word[1:-1]
            if not word:
                continue
        if "|" in word and not word.startswith(("-", "'", '"')) and "=" not in word:
            word = word.split("|")[0]
        argv.append(word)
    return argv
