"""`FlowLabelDataset` over a committed output: values against the Parquet files read by pyarrow, the
world → first-camera change by hand, exactly-once placement over 2 DataLoader workers × 2 ranks,
committed shards only, RGB from the input shards; and the Ray Data recipe of docs/formats.md."""

from __future__ import annotations

import os

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from torch.utils.data import DataLoader

from egomono4d.commit import ShardOutputWriter
from egomono4d.io import Clip, ClipMetadata, ClipResult, ClipShardWriter, Tracks3D, clip_row
from egomono4d.io.flow_labels import FlowLabelDataset
from tests.egomono4d.export.sample_clip import make_clip

T = 5


def _commit(root, shard_id, clips, input_url="", commit=True):
    writer = ShardOutputWriter(
        str(root), shard_id, spec_hash="test", depth_units="metric", input_url=input_url
    )
    for clip in clips:
        n = clip.tracks_3d.shape[1]
        cam0 = np.einsum("ij,tnj->tni", np.linalg.inv(clip.extrinsics[0])[:3, :3], clip.tracks_3d) + np.linalg.inv(
            clip.extrinsics[0])[:3, 3]  # fmt: skip
        tracks = Tracks3D.from_dense(np.full((n, 2), 3.5), np.zeros(n, np.int64), clip.tracks_3d, cam0, clip.tracks_visible,
                          np.ones(n))  # fmt: skip
        result = ClipResult(key=clip.key, depths=clip.depths, confidence=clip.confidence, intrinsics=clip.intrinsics,
                            extrinsics=clip.extrinsics, flying=clip.flying, dynamic=clip.dynamic, tracks=tracks)  # fmt: skip
        writer.add_clip(
            result, clip_row(clip.key, shard_id, "ok", num_frames=clip.num_frames, depth_units="metric")
        )
    if commit:
        writer.commit()
    return writer


@pytest.fixture(scope="module")
def output(tmp_path_factory):
    """Two committed shards of 3 clips each (+ an input shard with their RGB) and one uncommitted shard."""
    base = tmp_path_factory.mktemp("labels")
    root = base / "out"
    clips = {}
    for s in range(2):
        batch = []
        for c in range(3):
            clip = make_clip(num_frames=T, seed=10 * s + c)
            clip.key = f"kitchen/P0{s}_{c}"
            batch.append(clip)
            clips[clip.key] = clip
        url = str(base / f"in-{s}.tar")
        with ClipShardWriter(url, frame_format="png") as w:
            for clip in batch:
                w.write(Clip(clip.key, clip.frames, ClipMetadata(fps=10.0)))
        _commit(root, f"in-{s}", batch, input_url=url if s == 0 else "")
    ghost = make_clip(num_frames=T, seed=99)
    ghost.key = "ghost/uncommitted"
    _commit(root, "in-2", [ghost], commit=False)  # staged, never committed
    return str(root), clips, base


def _all(ds, **loader):
    return list(DataLoader(ds, batch_size=None, **loader))


def _spans(visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first, last) visible frame of each track of a (T, N) mask (-1, -2 when never visible), by hand."""
    seen = [np.flatnonzero(visible[:, n]) for n in range(visible.shape[1])]
    return (np.array([s[0] if s.size else -1 for s in seen]), np.array([s[-1] if s.size else -2 for s in seen]))


def test_whole_clips_match_the_parquet_files(output):
    root, clips, _ = output
    samples = _all(FlowLabelDataset(root))
    assert sorted(s["key"] for s in samples) == sorted(clips)  # committed shards only: no ghost
    tracks = pq.read_table(os.path.join(root, "tracks3d", "in-1.parquet")).to_pydict()  # independent reader
    for sample in samples:
        clip = clips[sample["key"]]
        first, last = _spans(clip.tracks_visible)
        kept = np.flatnonzero(last >= first)  # tracks seen at least once
        assert sample["start"] == 0 and sample["depths"].shape == (T, 24, 32)
        assert sample["tracks_world"].shape == (T, kept.size, 3) and sample["tracks_visible"].dtype == torch.bool
        np.testing.assert_array_equal(sample["track_index"].numpy(), kept)
        vis = clip.tracks_visible[:, kept]
        np.testing.assert_array_equal(sample["tracks_visible"].numpy(), vis)
        np.testing.assert_allclose(sample["tracks_world"].numpy()[vis], clip.tracks_3d[:, kept][vis], atol=1e-6)
        frame = np.arange(T)[:, None]
        outside = (frame < first[kept]) | (frame > last[kept])  # outside the span: not stored
        assert np.isnan(sample["tracks_world"].numpy()[outside]).all()
        np.testing.assert_allclose(sample["extrinsics"].numpy(), clip.extrinsics, atol=1e-12)
        np.testing.assert_allclose(sample["intrinsics"].numpy(), clip.intrinsics, atol=1e-12)
        np.testing.assert_array_equal(sample["dynamic"].numpy(), clip.dynamic)
        assert sample["has_dynamic"] is True
        np.testing.assert_allclose(sample["depths"].numpy(), clip.depths, rtol=1e-3)  # float16 storage
        if sample["shard"] == "in-1":  # the stored spans, expanded by hand: bit for bit
            rows = [i for i, k in enumerate(tracks["clip_key"]) if k == sample["key"]]
            stored = np.full((T, len(rows), 3), np.nan, np.float32)
            for j, i in enumerate(rows):
                start, length = tracks["start_frame"][i], tracks["length"][i]
                stored[start : start + length, j] = np.asarray(tracks["xyz_camera0"][i], np.float32).reshape(length, 3)
            np.testing.assert_array_equal(sample["tracks_first_camera"].numpy(), stored[:, kept])


def test_windows_and_the_first_camera_frame(output):
    root, clips, _ = output
    ds = FlowLabelDataset(root, window=3, stride=1)
    samples = _all(ds)
    assert len(samples) == len(ds) == 6 * 3  # starts 0, 1, 2 of each 5-frame clip
    for sample in samples:
        clip, s = clips[sample["key"]], sample["start"]
        first, last = _spans(clip.tracks_visible)
        kept = np.flatnonzero((first <= s + 2) & (last >= s))  # spans overlapping the window's frames
        assert sample["depths"].shape == (3, 24, 32) and sample["tracks_world"].shape == (3, kept.size, 3)
        np.testing.assert_array_equal(sample["track_index"].numpy(), kept)
        np.testing.assert_allclose(sample["extrinsics"].numpy(), clip.extrinsics[s : s + 3], atol=1e-12)
        # by hand: x_cam = R^T (x_world - c) with the window's first camera-to-world (R, c)
        R, c = clip.extrinsics[s, :3, :3], clip.extrinsics[s, :3, 3]
        expected = (clip.tracks_3d[s : s + 3, kept] - c) @ R
        vis = clip.tracks_visible[s : s + 3, kept]
        np.testing.assert_array_equal(sample["tracks_visible"].numpy(), vis)
        np.testing.assert_allclose(sample["tracks_first_camera"].numpy()[vis], expected[vis], atol=1e-5)
        # a static track seen from its own first camera projects where our pinhole puts it
        static = (kept < 12) & vis[0]
        uv = sample["tracks_first_camera"][0, static].numpy() @ clip.intrinsics[s].T
        assert np.all(uv[:, 2] > 0)
    assert _all(FlowLabelDataset(root, window=6)) == []  # longer than every clip: nothing


def test_two_workers_times_two_ranks_yield_every_window_once(output):
    root, clips, _ = output
    seen = []
    per_consumer = []
    for rank in range(2):
        ds = FlowLabelDataset(root, window=2, stride=1, rank=rank, world_size=2)
        got = [(s["key"], s["start"]) for s in _all(ds, num_workers=2)]
        per_consumer.append(got)
        seen += got
    expected = [(k, s) for k in clips for s in range(T - 1)]
    assert len(seen) == len(set(seen)) == len(expected)  # no duplicates
    assert set(seen) == set(expected)  # union = all
    assert all(got for got in per_consumer)  # every rank gets work


def test_rgb_from_the_input_shards(output):
    root, clips, base = output
    with pytest.raises(KeyError, match="no RGB for clip 'kitchen/P01_0'"):
        _all(FlowLabelDataset(root, rgb=True))  # shard in-1's manifest names no input
    ds = FlowLabelDataset(root, rgb=True, shards=[str(base / "in-1.tar")], window=4, stride=1)
    for sample in _all(ds):
        clip, s = clips[sample["key"]], sample["start"]
        np.testing.assert_array_equal(sample["frames"].numpy(), clip.frames[s : s + 4])


def test_bad_arguments_name_the_problem(output):
    root, _, _ = output
    with pytest.raises(KeyError, match="not committed: ghost/uncommitted"):
        FlowLabelDataset(root, keys=["ghost/uncommitted"])
    with pytest.raises(ValueError, match="window must be"):
        FlowLabelDataset(root, window=0)
    with pytest.raises(ValueError, match="rank 2 outside world_size 2"):
        next(iter(FlowLabelDataset(root, rank=2, world_size=2)))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        FlowLabelDataset(root + "-missing")


@pytest.mark.ray
def test_ray_data_recipe_reads_the_committed_tracks(output, ray_cluster):
    """docs/formats.md "Labels": ray.data.read_parquet on the committed files of open_output."""
    import ray.data

    from egomono4d.io import open_output

    root, clips, _ = output
    out = open_output(root)
    ds = ray.data.read_parquet(out.files("tracks3d")).select_columns(
        ["clip_key", "track_index", "xyz_world", "visible", "start_frame", "length"]
    )
    rows = ds.take_all()
    assert sorted({r["clip_key"] for r in rows}) == sorted(clips)
    assert len(rows) == 13 * len(clips)
    for r in rows:  # each row: the track over its span only (schema 1.5)
        clip, n, start, length = clips[r["clip_key"]], r["track_index"], r["start_frame"], r["length"]
        xyz = np.asarray(r["xyz_world"], np.float32).reshape(length, 3)
        vis = np.asarray(r["visible"], bool)
        np.testing.assert_array_equal(vis, clip.tracks_visible[start : start + length, n])
        np.testing.assert_allclose(xyz[vis], clip.tracks_3d[start : start + length, n][vis], atol=1e-6)
