"""The fenced blocks of README.md and docs/*.md, for the doc tests (tests/docs/test_docs.py).

EXECUTED docs (README.md, docs/quickstart.md, docs/operations.md, docs/job-spec.md): every block runs, on tiny
data, in one sandbox folder shared by the session (the repository's `jobs/`, the quickstart's synthetic shards
`shards/` and its output `out/quickstart`, made once by running the quickstart's first block):

    bash (or no language)   each command: an `egomono4d …` line through the CLI's own `main` in this process
                            (the session's Ray cluster: no start per command), anything else with bash; exit 0
    python                  executed
    yaml                    a job spec (`kind:` reconstruct / pseudolabel / train / evaluate, or `inputs:`) is
                            validated by its kind's loader; one whose first line is `# file: NAME` is also
                            written to the sandbox as NAME, for the commands after it

A block that cannot run here says so on its FIRST LINE, visibly, in the doc itself:

    # needs: a Ray cluster at http://head:8265 (tests/service/cli/test_live_head.py runs these on a live head)

It is not run; the runner lists it with its reason (`egomono4d` lines are still parse-checked).

Every other doc's blocks (and the `# needs:` blocks) are CHECKED: every `egomono4d …` command is parsed by the
CLI's own parser (the command exists, its flags exist, required arguments are given); python is compiled and its
import lines executed; yaml specs validated. Notation the parse check understands (not in executed blocks):
`[--flag]` (optional: checked with the flag), `a|b|c` outside quotes (the first is checked), `…`/`...`
arguments, a trailing `\\` continues the line, `# comment`.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
EXECUTED = ("README.md", "docs/quickstart.md", "docs/operations.md", "docs/job-spec.md")
NEEDS = re.compile(r"^\s*#\s*needs:\s*(.+?)\s*$")
FILE = re.compile(r"^\s*#\s*file:\s*(\S+)\s*$")


@dataclass(frozen=True)
class Block:
    doc: str  # path relative to the repository
    line: int  # 1-based line of the opening fence
    lang: str  # "bash" for a fence without a language
    text: str
    mode: str  # "run" (an executed doc's block) | "needs" (marked: not run, listed) | "check"
    reason: str = ""  # what a "needs" block needs

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.line}"

    @property
    def file(self) -> str | None:
        """`# file: NAME` on a yaml block's first line: the name it is written under in the sandbox."""
        first = self.text.splitlines()[0] if self.text else ""
        match = FILE.match(first)
        return match.group(1) if match and self.lang in ("yaml", "yml") else None


def blocks(paths: list[Path] = DOCS) -> list[Block]:
    out = []
    for path in paths:
        doc = str(path.relative_to(REPO))
        lines = path.read_text().splitlines()
        i = 0
        while i < len(lines):
            fence = re.match(r"^(\s*)```(\w*)\s*$", lines[i])
            if not fence:
                i += 1
                continue
            start, lang = i, fence.group(2).lower() or "bash"
            j = i + 1
            while j < len(lines) and not re.match(r"^\s*```\s*$", lines[j]):
                j += 1
            text = "\n".join(lines[start + 1: j])
            needs = NEEDS.match(text.splitlines()[0]) if text else None
            mode = "needs" if needs else "run" if doc in EXECUTED else "check"
            out.append(Block(doc, start + 1, lang, text, mode, needs.group(1) if needs else ""))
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


SHELL_SYNTAX = re.compile(r"[|&;<>$`()]")


def in_process_argv(command: str) -> list[str] | None:
    """The argv of an `egomono4d …` command that runs through the CLI's `main` in this process: no shell
    syntax (pipes, redirects, variables, `&&`) outside quotes and no environment assignment; else None (bash)."""
    try:
        lexer = shlex.shlex(command, posix=True, punctuation_chars=False)
        lexer.whitespace_split = True
        lexer.commenters = "#"
        words = list(lexer)
    except ValueError:
        return None
    if not words or words[0] != "egomono4d":
        return None
    unquoted = re.sub(r"'[^']*'|\"[^\"]*\"", "", command.split(" #", 1)[0])
    if SHELL_SYNTAX.search(unquoted):
        return None
    return words[1:]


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
