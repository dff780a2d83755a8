"""Listing input shards: brace ranges, globs and plain fsspec URLs -> a sorted, de-duplicated list."""

from __future__ import annotations

import hashlib
import os
import re

import fsspec

_BRACE_RANGE = re.compile(r"\{(\d+)\.\.(\d+)\}")
_BRACE_LIST = re.compile(r"\{([^{}]*,[^{}]*)\}")


def expand_braces(pattern: str) -> list[str]:
    """`a-{000..002}.tar` -> [a-000.tar, a-001.tar, a-002.tar]; `{x,y}` lists too (webdataset style)."""
    m = _BRACE_RANGE.search(pattern)
    if m:
        lo, hi = m.group(1), m.group(2)
        if int(hi) < int(lo):
            raise ValueError(f"shard pattern {pattern!r}: range {{{lo}..{hi}}} is empty")
        width = len(lo) if lo.startswith("0") else 0
        out = []
        for i in range(int(lo), int(hi) + 1):
            out.extend(expand_braces(pattern[: m.start()] + str(i).zfill(width) + pattern[m.end() :]))
        return out
    m = _BRACE_LIST.search(pattern)
    if m:
        out = []
        for item in m.group(1).split(","):
            out.extend(expand_braces(pattern[: m.start()] + item + pattern[m.end() :]))
        return out
    return [pattern]


def _has_glob(url: str) -> bool:
    return any(c in url for c in "*?[")


def list_shards(patterns: list[str], *, check_exists: bool = True) -> list[str]:
    """Expand every pattern; globs are listed through fsspec. Raises `FileNotFoundError` naming a
    pattern that matches nothing (a typo must not silently run an empty job)."""
    urls: list[str] = []
    for pattern in patterns:
        matched: list[str] = []
        for url in expand_braces(pattern):
            fs, path = fsspec.core.url_to_fs(url)
            protocol = url.split("://")[0] + "://" if "://" in url else ""
            if _has_glob(path):
                matched.extend(protocol + p if protocol else p for p in sorted(fs.glob(path)))
            elif not check_exists or fs.exists(path):
                matched.append(url)
        if not matched:
            raise FileNotFoundError(f"inputs.shards: pattern {pattern!r} matches no file")
        urls.extend(matched)
    seen: set[str] = set()
    unique = []
    for u in urls:
        if u not in seen:
            seen.add(u)
            unique.append(u)
    return unique


def shard_id(url: str) -> str:
    """Output name of an input shard: its file stem + 8 hex of SHA-1(url) (unique across folders)."""
    base = os.path.basename(url.rstrip("/"))
    stem = base[: -len(".tar")] if base.endswith(".tar") else base
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", stem)[:80] or "shard"
    return f"{stem}-{hashlib.sha1(url.encode()).hexdigest()[:8]}"
