"""Listing input shards: brace ranges, globs and plain fsspec URLs -> a sorted list, de-duplicated by
canonical URL (`egomono4d.io.canonical_url`: `file://x`, `x` and a symlink to it are one shard). A shard's
output name is `egomono4d.io.shard_id(url)`."""

from __future__ import annotations

import re
from concurrent.futures import ThreadPoolExecutor

import fsspec

from egomono4d.io.identity import dedupe_shard_urls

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


def list_shards(patterns: list[str], *, check_exists: bool = True, max_workers: int = 64) -> list[str]:
    """Expand every pattern; globs are listed through fsspec; the existence of plain URLs (e.g. a
    100k-shard brace range on an object store) is checked in parallel. Raises `FileNotFoundError`
    naming a pattern that matches nothing (a typo must not silently run an empty job)."""
    def expand(url: str) -> list[str]:
        fs, path = fsspec.core.url_to_fs(url)
        protocol = url.split("://")[0] + "://" if "://" in url else ""
        if _has_glob(path):
            return [protocol + p if protocol else p for p in sorted(fs.glob(path))]
        return [url] if not check_exists or fs.exists(path) else []

    urls: list[str] = []
    for pattern in patterns:
        candidates = expand_braces(pattern)
        if len(candidates) > 8:
            with ThreadPoolExecutor(max_workers=min(max_workers, len(candidates))) as pool:
                found = list(pool.map(expand, candidates))
        else:
            found = [expand(u) for u in candidates]
        matched = [u for group in found for u in group]
        if not matched:
            raise FileNotFoundError(f"inputs.shards: pattern {pattern!r} matches no file")
        urls.extend(matched)
    return dedupe_shard_urls(urls)
