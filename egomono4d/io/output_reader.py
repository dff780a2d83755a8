"""`open_output(url)`: read a job's committed outputs back as per-clip numpy arrays.

Only shards with a valid manifest (committed) are visible; manifests are read in parallel, and an
empty/corrupt one is reported (`reader.problems`, a warning) and its shard skipped, never a crash.
A clip key committed by two shards (outputs written before keys were checked at commit) is seen
once, from the earlier commit, and reported. Tables are read lazily (`dataset(table)`: a pyarrow
dataset over the committed files). Arrays follow docs/conventions.md:
depths (T,H,W) float32 z-depth, confidence (T,H,W) in [0,1], intrinsics (T,3,3) pixels,
extrinsics (T,4,4) camera-to-world, flying/dynamic (T,H,W) bool, world_points (T,H,W,3).
"""

from __future__ import annotations

import json
import warnings

import fsspec
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from egomono4d.io.manifests import read_manifests
from egomono4d.io.outputs import (
    JOB_FILE,
    SCHEMAS,
    SUMMARY_FILE,
    ClipResult,
    decode_frames,
    decode_tracks,
)


class OutputReader:
    """A committed output root. `keys()` lists ok clips; `clip(key)` returns a `ClipResult`."""

    def __init__(self, url: str):
        self.url = url.rstrip("/")
        self.fs, self._root = fsspec.core.url_to_fs(self.url)
        self._root = self._root.rstrip("/")
        if not self.fs.isdir(self._root):
            raise FileNotFoundError(f"open_output: output root {url!r} does not exist")
        manifests, self.problems = read_manifests(self.url)
        order = sorted(manifests.items(), key=lambda kv: (kv[1].get("committed_at", 0), kv[0]))
        self.manifests: dict[str, dict] = dict(order)
        self._key_to_shard: dict[str, str] = {}
        for shard_id, m in self.manifests.items():
            for key in m["clips_ok"]:
                if key in self._key_to_shard:
                    self.problems.append(
                        f"clip {key!r} appears in shards {self._key_to_shard[key]} and {shard_id}: "
                        f"reading it from {self._key_to_shard[key]} (the earlier commit)"
                    )
                    continue
                self._key_to_shard[key] = shard_id
        for problem in self.problems:
            warnings.warn(f"open_output({url!r}): {problem}", stacklevel=3)
        self._cache: dict[tuple[str, str], pa.Table] = {}

    @property
    def job(self) -> dict | None:
        path = f"{self._root}/{JOB_FILE}"
        if not self.fs.exists(path):
            return None
        with self.fs.open(path, "rb") as f:
            return json.loads(f.read())

    @property
    def summary(self) -> dict | None:
        path = f"{self._root}/{SUMMARY_FILE}"
        if not self.fs.exists(path):
            return None
        with self.fs.open(path, "rb") as f:
            return json.loads(f.read())

    def keys(self) -> list[str]:
        """Keys of the successfully reconstructed clips of all committed shards (sorted)."""
        return sorted(self._key_to_shard)

    def failed_keys(self) -> list[str]:
        return sorted(k for m in self.manifests.values() for k in m["clips_failed"])

    def files(self, table: str) -> list[str]:
        """Full URLs of one table's committed files."""
        proto = self.url.split("://")[0] + "://" if "://" in self.url else ""
        return [f"{proto}{self._root}/{m['files'][table]}" for m in self.manifests.values()]

    def _table(self, shard_id: str, table: str) -> pa.Table:
        ck = (shard_id, table)
        if ck not in self._cache:
            if len(self._cache) > 6:
                self._cache.clear()
            path = f"{self._root}/{self.manifests[shard_id]['files'][table]}"
            with self.fs.open(path, "rb") as f:
                self._cache[ck] = pq.read_table(f)
        return self._cache[ck]

    def dataset(self, table: str):
        """A lazy `pyarrow.dataset.Dataset` over one table's committed files (filter/scan it; nothing is
        read until then)."""
        import pyarrow.dataset as ds  # pyarrow's dataset layer only for scans

        paths = [f"{self._root}/{m['files'][table]}" for m in self.manifests.values()]
        return ds.dataset(paths, schema=SCHEMAS[table], format="parquet", filesystem=self.fs)

    def table(self, table: str) -> pa.Table:
        """One table over all committed shards, materialized (small outputs; else `dataset(table)`)."""
        return self.dataset(table).to_table()

    def metadata(self, table: str = "frames") -> dict[str, str]:
        """The Parquet key-value metadata of the first committed file of `table`."""
        for shard_id in self.manifests:
            path = f"{self._root}/{self.manifests[shard_id]['files'][table]}"
            with self.fs.open(path, "rb") as f:
                meta = pq.read_schema(f).metadata or {}
            return {k.decode(): v.decode() for k, v in meta.items()}
        return {}

    def clip(self, key: str) -> ClipResult:
        if key not in self._key_to_shard:
            raise KeyError(f"open_output: clip {key!r} not found among {len(self._key_to_shard)} committed clips")
        shard = self._key_to_shard[key]
        mask = lambda t: pc.equal(t["clip_key"], key)
        frames_t = self._table(shard, "frames")
        arrays = decode_frames(frames_t.filter(mask(frames_t)))
        tracks_t = self._table(shard, "tracks3d")
        tracks = decode_tracks(tracks_t.filter(mask(tracks_t)))
        clips_t = self._table(shard, "clips")
        rows = clips_t.filter(mask(clips_t)).to_pylist()
        arrays.pop("frame_index")
        return ClipResult(key=key, tracks=tracks, info=rows[0] if rows else {}, **arrays)

    def __iter__(self):
        for key in self.keys():
            yield self.clip(key)

    def __len__(self) -> int:
        return len(self._key_to_shard)


def open_output(url: str) -> OutputReader:
    """Open a job's output root (local path or fsspec URL) for reading committed clips."""
    return OutputReader(url)
