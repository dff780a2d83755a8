"""`FlowLabelDataset`: a PyTorch `IterableDataset` of 3D flow labels over a committed output.

For training policies on the labels (General Flow, ATM, Track2Act-style): one sample per clip,
or per fixed-length window of `window` frames every `stride` frames. Reads only committed
shards (`open_output`), and the RGB frames from the input shards when asked.

Sample (a dict; numpy arrays become tensors with `as_tensors=True`, the default), L frames:
    key: str, start: int (first frame of the window in the clip), shard: str (output shard id)
    frames:            (L, H, W, 3) uint8 RGB at output resolution (only with `rgb=True`)
    depths:            (L, H, W) float32 z-depth (metres when `depth_units == "metric"`)
    confidence:        (L, H, W) float32 in [0, 1]
    intrinsics:        (L, 3, 3) float64 pixel intrinsics (pixel centres at i + 0.5)
    extrinsics:        (L, 4, 4) float64 camera-to-world (the clip's world frame)
    dynamic:           (L, H, W) bool dynamic-object mask (all False where the output has none;
                       `has_dynamic` says which)
    flying:            (L, H, W) bool flying-pixel mask
    tracks_world:      (L, N, 3) float32 3D tracks in the clip's world frame, NaN where not visible; the N
                       tracks are those with a stored position in the window (cut from their spans, so
                       a window costs its own frames and tracks, not the clip's T · N)
    tracks_first_camera: (L, N, 3) float32 the same tracks in the camera frame of the window's
                       FIRST frame (= the output's `xyz_camera0` for a whole clip)
    tracks_visible:    (L, N) bool
    track_index:       (N,) int64 each track's index among the clip's tracks (`tracks3d.track_index`)
    query_points:      (N, 2) float32 pixels at the query frame; query_frame: (N,) int64
    (N = 0 when the output has no tracks.)
    annotation:        {column: value} the clip's dataset annotation from the `clips` table (video_id,
                       narration, verb, noun, classes, segment frames, critical frames; see
                       egomono4d.io.annotation.ANNOTATION_COLUMNS; all_nouns / all_noun_classes joined by ","); strings ""
                       and integers -1 where the clip has none, so a DataLoader collates them

Sharding: the clips (sorted by output shard, then key) are cut into contiguous blocks, one per
(DDP rank, DataLoader worker) — rank and world size from the arguments, else from an
initialised `torch.distributed`, else (0, 1) — so every window is yielded exactly once across
all of them and each worker opens as few Parquet files and input shards as possible.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from egomono4d.io.output_reader import open_output
from egomono4d.io.preprocess import Preprocessing
from egomono4d.io.shard_codec import list_shard, load_sample


class FlowLabelDataset(IterableDataset):
    """3D flow labels of a committed output root (local path or fsspec URL).

    output:     the reconstruct job's output root
    window:     frames per sample; None = the whole clip (clips shorter than `window` are skipped)
    stride:     frames between window starts (default: `window`, i.e. no overlap)
    rgb:        also yield `frames`, decoded from the input shards (found through each manifest's
                `input_url`, or among `shards`); a clip whose RGB cannot be found raises KeyError
    shards:     input shard URLs to look for RGB in when the manifests do not name them
    keys:       only these clips (KeyError for a key that is not committed)
    rank, world_size: DDP placement (default: torch.distributed when initialised, else 0 of 1)
    """

    def __init__(
        self,
        output: str,
        *,
        window: int | None = None,
        stride: int | None = None,
        rgb: bool = False,
        shards: Sequence[str] | None = None,
        keys: Sequence[str] | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        as_tensors: bool = True,
    ) -> None:
        super().__init__()
        if window is not None and window < 1:
            raise ValueError(f"FlowLabelDataset: window must be ≥ 1 frames, got {window}")
        if stride is not None and stride < 1:
            raise ValueError(f"FlowLabelDataset: stride must be ≥ 1 frames, got {stride}")
        self.output, self.window, self.stride = output, window, stride or window
        self.rgb, self.shards, self.as_tensors = rgb, list(shards or []), as_tensors
        self._rank, self._world_size = rank, world_size
        reader = open_output(output)
        committed = reader.keys()
        if keys is not None:
            missing = sorted(set(keys) - set(committed))
            if missing:
                raise KeyError(f"{output}: clips not committed: {', '.join(missing[:10])}")
            committed = sorted(set(keys))
        shard_of = {key: reader._key_to_shard[key] for key in committed}
        frames_of = _num_frames(reader, committed)
        self.input_urls = {sid: m.get("input_url") or None for sid, m in reader.manifests.items()}
        job = reader.job or {}
        self.resize = ((job.get("spec") or job).get("resolution") or {}).get("resize", "crop")
        self.clips: list[tuple[str, str, int]] = sorted(
            ((shard_of[k], k, frames_of[k]) for k in committed), key=lambda c: (c[0], c[1])
        )
        self._reader = None
        self._refs: dict[str, dict] = {}

    def __getstate__(self) -> dict:
        """Sent to DataLoader workers without the open reader and shard listings (each worker opens its own)."""
        state = dict(self.__dict__)
        state["_reader"], state["_refs"] = None, {}
        return state

    # -- placement
    def windows(self, num_frames: int) -> list[int]:
        """Start frames of the samples of a clip of `num_frames` frames."""
        if self.window is None:
            return [0]
        return list(range(0, num_frames - self.window + 1, self.stride))

    def __len__(self) -> int:
        """Samples over ALL ranks and workers (this rank/worker yields its share of them)."""
        return sum(len(self.windows(t)) for _, _, t in self.clips)

    def placement(self) -> tuple[int, int]:
        """(index, count) of this (rank, worker) among all consumers."""
        rank, world = self._rank, self._world_size
        if rank is None or world is None:
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                rank = torch.distributed.get_rank() if rank is None else rank
                world = torch.distributed.get_world_size() if world is None else world
            else:
                rank, world = rank or 0, world or 1
        if not 0 <= rank < world:
            raise ValueError(f"FlowLabelDataset: rank {rank} outside world_size {world}")
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        return rank * workers + worker, world * workers

    def my_clips(self) -> list[tuple[str, str, int]]:
        """The contiguous block of (shard, key, num_frames) this rank/worker reads."""
        index, count = self.placement()
        n = len(self.clips)
        return self.clips[math.floor(index * n / count) : math.floor((index + 1) * n / count)]

    # -- reading
    def __iter__(self) -> Iterator[dict[str, Any]]:
        if self._reader is None:
            self._reader = open_output(self.output)
        for shard, key, num_frames in self.my_clips():
            starts = self.windows(num_frames)
            if not starts:
                continue
            result = self._reader.clip(key)
            frames = self._frames(shard, key, result.depths.shape[1:3]) if self.rgb else None
            for start in starts:
                sample = _window(result, shard, start, self.window or num_frames, frames)
                yield _to_tensors(sample) if self.as_tensors else sample

    def _frames(self, shard: str, key: str, out_hw: tuple[int, int]) -> np.ndarray:
        candidates = [self.input_urls.get(shard)] if self.input_urls.get(shard) else []
        candidates += [url for url in self.shards if url not in candidates]
        for url in candidates:
            if url not in self._refs:
                self._refs[url] = {ref.key: ref for ref in list_shard(url)}
            ref = self._refs[url].get(key)
            if ref is not None:

                def resize(native_hw):
                    return Preprocessing.to_resolution(native_hw, out_hw, self.resize)

                return load_sample(url, ref, resize=resize).frames
        raise KeyError(
            f"FlowLabelDataset: no RGB for clip {key!r} (output shard {shard}): its manifest names no input_url "
            f"holding it and it is not in shards={self.shards[:3]}{' ...' if len(self.shards) > 3 else ''}"
        )


def _num_frames(reader, keys: list[str]) -> dict[str, int]:
    """Frames per committed clip, from the `clips` table (one small read per shard)."""
    table = reader.table("clips").select(["clip_key", "status", "num_frames"]).to_pydict()
    frames = {
        k: int(t) for k, s, t in zip(table["clip_key"], table["status"], table["num_frames"]) if s == "ok"
    }
    missing = [k for k in keys if k not in frames]
    if missing:
        raise ValueError(f"{reader.url}: clips table has no ok row for {', '.join(missing[:5])}")
    return frames


def _window(result, shard: str, start: int, length: int, frames: np.ndarray | None) -> dict[str, Any]:
    sl = slice(start, start + length)
    t, h, w = result.depths[sl].shape
    tracks = result.tracks
    if tracks is None:
        world = np.zeros((t, 0, 3), np.float32)
        first = world.copy()
        visible = np.zeros((t, 0), bool)
        track_index = np.zeros(0, np.int64)
        query_points, query_frame = np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
    else:  # the tracks with a position in the window, cut from their spans: O(window · tracks there)
        spans, track_index, rows = tracks.spans.window(start, start + t)
        world_rows = tracks.span_xyz_world[rows]
        if start == 0:
            first_rows = tracks.span_xyz_camera0[rows]  # the stored values, bit for bit
        else:
            world_to_first = np.linalg.inv(result.extrinsics[start])
            first_rows = (world_rows.astype(np.float64) @ world_to_first[:3, :3].T + world_to_first[:3, 3]).astype(
                np.float32)
        world = spans.dense(world_rows, np.nan)
        first = spans.dense(first_rows, np.nan)
        visible = spans.dense(tracks.span_visible[rows], False)
        query_points = np.asarray(tracks.query_points, np.float32)[track_index]
        query_frame = np.asarray(tracks.query_frame, np.int64)[track_index]
    sample = {
        "key": result.key,
        "shard": shard,
        "start": start,
        "depths": np.asarray(result.depths[sl], np.float32),
        "confidence": np.asarray(result.confidence[sl], np.float32),
        "intrinsics": np.asarray(result.intrinsics[sl], np.float64),
        "extrinsics": np.asarray(result.extrinsics[sl], np.float64),
        "flying": np.asarray(result.flying[sl], bool),
        "dynamic": np.zeros((t, h, w), bool)
        if result.dynamic is None
        else np.asarray(result.dynamic[sl], bool),
        "has_dynamic": result.dynamic is not None,
        "tracks_world": world,
        "tracks_first_camera": first,
        "tracks_visible": visible,
        "track_index": track_index,
        "query_points": query_points,
        "query_frame": query_frame,
    }
    if frames is not None:
        sample["frames"] = np.ascontiguousarray(frames[sl])
    sample["annotation"] = _annotation(result.info or {})
    return sample


def _annotation(info: dict) -> dict[str, Any]:
    from egomono4d.io.annotation import ANNOTATION_COLUMNS

    missing = {"string": "", "int64": -1, "float64": float("nan"), "list<string>": "", "list<int64>": ""}
    out = {name: missing[kind] if info.get(name) is None else info[name] for name, kind in ANNOTATION_COLUMNS}
    for name in ("all_nouns", "all_noun_classes"):  # a DataLoader collates strings, not lists of varying length
        if isinstance(out[name], list):
            out[name] = ",".join(str(v) for v in out[name])
    return out


def _to_tensors(sample: dict[str, Any]) -> dict[str, Any]:
    return {
        k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
        for k, v in sample.items()
    }
