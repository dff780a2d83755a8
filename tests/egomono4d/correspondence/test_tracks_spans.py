"""Tracks held and stored over their visible span only (issue 19): the span form against dense references
built by hand, the `tracks3d` table read by pyarrow / DuckDB (not our reader), and older dense outputs
(the golden fixture, schema 1.3; a table written by hand) read through the new reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from egomono4d.correspondence import TrackConfig, Tracks2D, Tracks3D, get_track_provider, lift_tracks_to_3d
from egomono4d.correspondence.spans import TrackSpans
from egomono4d.io.outputs import TRACKS_SCHEMA, ClipResult, decode_tracks, tracks_batch

GOLDEN_TRACKS = Path(__file__).parents[2] / "golden" / "fixtures" / "reconstruct" / "tracks3d.parquet"


def _dense_by_hand(spans: TrackSpans, packed: np.ndarray, fill) -> np.ndarray:
    """(T, N, ...) from packed span rows with a plain loop over tracks (the reference for `TrackSpans.dense`)."""
    out = np.full((spans.num_frames, spans.num_tracks, *packed.shape[1:]), fill, packed.dtype)
    row = 0
    for n in range(spans.num_tracks):
        for k in range(spans.length[n]):
            out[spans.start[n] + k, n] = packed[row]
            row += 1
    assert row == len(packed)
    return out


def test_span_algebra_against_loops():
    rng = np.random.default_rng(0)
    t, n = 9, 7
    visible = rng.uniform(size=(t, n)) > 0.5
    visible[:, 3] = False  # never seen: length 0 at its query frame
    query = np.arange(n) % t
    spans, (frame, track) = TrackSpans.from_mask(visible, query)
    assert frame.tolist() == [s + k for i, s in enumerate(spans.start) for k in range(spans.length[i])]
    assert track.tolist() == [i for i in range(n) for _ in range(spans.length[i])]
    seen = [np.flatnonzero(visible[:, i]) for i in range(n)]
    assert spans.start.tolist() == [int(s[0]) if s.size else int(query[i]) for i, s in enumerate(seen)]
    assert spans.length.tolist() == [int(s[-1] - s[0] + 1) if s.size else 0 for s in seen]
    values = rng.normal(size=(spans.num_positions, 3)).astype(np.float32)
    np.testing.assert_array_equal(spans.dense(values, np.nan), _dense_by_hand(spans, values, np.nan))
    np.testing.assert_array_equal(spans.gather(spans.dense(values, np.nan)), values)
    cut, kept, rows = spans.window(2, 6)  # frames 2..5 of every track that has a position there
    expected = _dense_by_hand(spans, values, np.nan)[2:6]
    assert kept.tolist() == [i for i in range(n) if spans.length[i] and spans.start[i] < 6 and
                             spans.start[i] + spans.length[i] > 2]
    np.testing.assert_array_equal(cut.dense(values[rows], np.nan), expected[:, kept])


def test_tracker_spans_are_exactly_the_visible_frames(planar_scene):
    """Flow-chain tracks with covering seeds: the span of each track is its visible frames, and the dense views
    built from the spans equal a dense array built by hand (positions frozen outside the span)."""
    frames = planar_scene.frames
    tracks = get_track_provider(TrackConfig(grid_size=6, seed_every=4)).track(frames)
    t, n = frames.shape[0], tracks.num_tracks
    assert tracks.num_frames == t and tracks.spans.num_positions == tracks.span_xy.shape[0] < t * n
    visible = _dense_by_hand(tracks.spans, tracks.span_visible, False)
    np.testing.assert_array_equal(tracks.visible, visible)
    for i in range(n):  # visible exactly on [start, start + length): contiguous, never re-found
        on = np.flatnonzero(visible[:, i])
        assert on.tolist() == list(range(tracks.spans.start[i], tracks.spans.start[i] + tracks.spans.length[i]))
        assert tracks.query_frames[i] in on
        np.testing.assert_array_equal(tracks.positions[tracks.query_frames[i], i], tracks.query_points[i])
    positions = _dense_by_hand(tracks.spans, tracks.span_xy, np.nan)
    inside = ~np.isnan(positions[..., 0])
    np.testing.assert_array_equal(tracks.positions[inside], positions[inside])
    for i in range(n):  # outside: the nearest span end (a lost track's frozen estimate)
        s, e = tracks.spans.start[i], tracks.spans.start[i] + tracks.spans.length[i] - 1
        assert (tracks.positions[:s, i] == positions[s, i]).all() and (tracks.positions[e + 1 :, i] == positions[e, i]).all()
    again = Tracks2D.from_dense(tracks.positions, tracks.visible, tracks.query_points, tracks.query_frames)
    np.testing.assert_array_equal(again.span_xy, tracks.span_xy)
    np.testing.assert_array_equal(again.spans.start, tracks.spans.start)


def _lifted(planar_scene) -> Tracks3D:
    tracks = get_track_provider(TrackConfig(grid_size=6, seed_every=4)).track(planar_scene.frames)
    depth = planar_scene.depth.copy()
    depth[:, : depth.shape[1] // 3] = 0  # no depth in the top third: holes and shorter 3D spans
    return lift_tracks_to_3d(tracks, planar_scene.world_points, planar_scene.extrinsics, depth=depth)


def test_stored_spans_read_by_pyarrow_and_duckdb_equal_the_dense_tracks(planar_scene, tmp_path):
    lifted = _lifted(planar_scene)
    t, n = lifted.num_frames, lifted.num_tracks
    world, visible = lifted.xyz_world, lifted.visible  # dense (T, N) views
    path = tmp_path / "tracks3d.parquet"
    result = ClipResult(key="c", depths=np.ones((t, 2, 2)), confidence=np.ones((t, 2, 2)),
                        intrinsics=np.tile(np.eye(3), (t, 1, 1)), extrinsics=np.tile(np.eye(4), (t, 1, 1)),
                        flying=np.zeros((t, 2, 2), bool), tracks=lifted)  # fmt: skip
    pq.write_table(pa.Table.from_batches([tracks_batch(result)]), path)
    rows = pq.read_table(path).to_pylist()  # pyarrow's own reader
    assert len(rows) == n
    total = 0
    for r in rows:
        i, start, length = r["track_index"], r["start_frame"], r["length"]
        on = np.flatnonzero(visible[:, i])
        assert (start, length) == ((int(on[0]), int(on[-1] - on[0] + 1)) if on.size else (int(lifted.query_frame[i]), 0))
        np.testing.assert_array_equal(np.asarray(r["xyz_world"], np.float32).reshape(length, 3), world[start : start + length, i])
        np.testing.assert_array_equal(r["visible"], visible[start : start + length, i])
        total += length
    assert total == lifted.spans.num_positions < t * n  # bytes follow the positions in the spans, not T · N
    duckdb = pytest.importorskip("duckdb")
    (count,) = duckdb.connect().execute(f"SELECT sum(len(xyz_world)) FROM read_parquet('{path}')").fetchone()
    assert count == 3 * total
    back = decode_tracks(pq.read_table(path))  # and our reader gives the same spans back, bit for bit
    np.testing.assert_array_equal(back.xyz_world, world)
    np.testing.assert_array_equal(back.confidence, lifted.confidence)


def test_old_dense_tables_still_read():
    """The golden fixture (schema 1.3: every list holds num_frames positions, NaN where unseen), read by
    pyarrow and reshaped by hand, equals what the new reader gives back from it."""
    table = pq.read_table(GOLDEN_TRACKS)
    assert table.schema.metadata[b"egomono4d.schema_version"] == b"1.3" and "length" not in table.column_names
    for key in sorted(set(table.column("clip_key").to_pylist())):
        rows = sorted((r for r in table.to_pylist() if r["clip_key"] == key), key=lambda r: r["track_index"])
        t = rows[0]["num_frames"]
        world = np.stack([np.asarray(r["xyz_world"], np.float32).reshape(t, 3) for r in rows], 1)
        cam0 = np.stack([np.asarray(r["xyz_camera0"], np.float32).reshape(t, 3) for r in rows], 1)
        visible = np.stack([np.asarray(r["visible"], bool) for r in rows], 1)
        got = decode_tracks(table.filter(pa.compute.equal(table["clip_key"], key)))
        np.testing.assert_array_equal(got.xyz_world, world)
        np.testing.assert_array_equal(got.xyz_camera0, cam0)
        np.testing.assert_array_equal(got.visible, visible)
        assert got.start_frame.tolist() == [r["start_frame"] for r in rows]
        assert got.spans.num_positions < visible.size  # held over the spans only once read


def test_a_hand_written_schema_1_2_table_reads():
    """A table written by hand with pyarrow in the dense layout, without start_frame (schema 1.2)."""
    t = 4
    world = np.array([[[1, 2, 3]], [[np.nan] * 3], [[4, 5, 6]], [[np.nan] * 3]], np.float32)  # (T, 1, 3)
    table = pa.table({
        "clip_key": ["k"], "track_index": pa.array([0], pa.int32()), "query_x": pa.array([1.5], pa.float32()),
        "query_y": pa.array([2.5], pa.float32()), "query_frame": pa.array([0], pa.int32()),
        "num_frames": pa.array([t], pa.int32()), "xyz_world": [world[:, 0].reshape(-1).tolist()],
        "xyz_camera0": [world[:, 0].reshape(-1).tolist()], "visible": [[True, False, True, False]],
        "confidence": pa.array([0.5], pa.float32()),
    })  # fmt: skip
    got = decode_tracks(table)
    assert (got.spans.start.tolist(), got.spans.length.tolist()) == ([0], [3])
    np.testing.assert_array_equal(got.xyz_world, world)
    assert got.visible[:, 0].tolist() == [True, False, True, False]


def test_bad_spans_name_the_track():
    with pytest.raises(ValueError, match=r"track 1 spans frames 3\.\.5, outside a clip of 5 frames"):
        TrackSpans(5, np.array([0, 3]), np.array([2, 3]))
    with pytest.raises(ValueError, match="span_xyz_world"):
        Tracks3D(np.zeros((1, 2)), np.zeros(1), TrackSpans(5, [0], [2]), np.zeros((3, 3)), np.zeros((2, 3)),
                 np.ones(2, bool), np.ones(1))  # fmt: skip
    assert TRACKS_SCHEMA.field("length").type == pa.int32()
