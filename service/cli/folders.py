"""Where a command writes (`export --out`, `report --out`, `shards synth --output`, `view --png/--rrd`): the one
check that a folder can be created and written into, and the one-line refusal (exit 2) when it cannot."""

from __future__ import annotations

import sys
from pathlib import Path


def out_folder_problem(out: str) -> str | None:
    """Why the folder `out` cannot be created or written into (None: it can): it, or a folder above it, is a file."""
    path = Path(out)
    for p in (path, *path.parents):
        if p.exists():
            if p.is_dir():
                return None
            return f"{str(p)!r} is a file, not a folder" if p == path else \
                f"{str(p)!r} is a file, so nothing can be created under it"
    return None


def refuse_out_folder(command: str, flag: str, path: str, folder: str | None = None) -> bool:
    """True, after `error: COMMAND FLAG 'PATH': why` on stderr, when `folder` (default: `path` itself) cannot be
    created or written into; the command then exits 2."""
    problem = out_folder_problem(path if folder is None else folder)
    if problem:
        print(f"error: {command} {flag} {path!r}: {problem}", file=sys.stderr)
    return problem is not None
