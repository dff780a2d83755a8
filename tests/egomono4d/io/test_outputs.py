"""The Parquet output format: round trip through open_output, commit protocol, third-party readers."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.commit import ShardOutputWriter
from egomono4d.io import ClipResult, Tracks3D, clip_row, open_output
from egomono4d.io.outputs import SCHEMA_VERSION, TRACKS_SCHEMA
from tests.tolerances import F64_ATOL


def make_result(key: str, T: int = 4, H: int = 12, W: int = 16, N: int = 5) -> ClipResult:
    rng = np.random.default_rng(len(key))
    ext = np.tile(np.eye(4), (T, 1, 1))
    ext[:, 0, 3] = np.arange(T) * 0.1
    K = np.tile(np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]]), (T, 1, 1))
    tracks = Tracks3D.from_dense(
        query_points=rng.uniform(0, 10, (N, 2)).astype(np.float32),
        query_frame=np.zeros(N, np.int64),
        xyz_world=rng.normal(size=(T, N, 3)).astype(np.float32),
        xyz_camera0=rng.normal(size=(T, N, 3)).astype(np.float32),
        visible=rng.uniform(size=(T, N)) > 0.3,
        confidence=rng.uniform(size=N).astype(np.float32),
    )
    return ClipResult(
        key=key,
        depths=rng.uniform(0.5, 4, (T, H, W)).astype(np.float32),
        confidence=rng.uniform(0, 1, (T, H, W)).astype(np.float32),
        intrinsics=K,
        extrinsics=ext,
        flying=rng.uniform(size=(T, H, W)) > 0.8,
        dynamic=rng.uniform(size=(T, H, W)) > 0.5,
        world_points=rng.normal(size=(T, H, W, 3)).astype(np.float32),
        tracks=tracks,
    )


def write_shard(root, shard, keys, failed=(), points=True):
    w = ShardOutputWriter(str(root), shard, spec_hash="abc123", depth_units="metric", include_points=points)
    results = {}
    for k in keys:
        r = make_result(k)
        results[k] = r
        w.add_clip(r, clip_row(k, shard, "ok", num_frames=4, fps=10.0, window_start=[0], window_stop=[4]))
    for k in failed:
        w.add_failure(clip_row(k, shard, "failed", error="undecodable image"))
    w.commit()
    return results


def test_round_trip_open_output(tmp_path):
    results = write_shard(tmp_path, "s0", ["a", "b"], failed=["c"])
    write_shard(tmp_path, "s1", ["d"])
    out = open_output(str(tmp_path))
    assert out.keys() == ["a", "b", "d"] and out.failed_keys() == ["c"]
    a = out.clip("a")
    ref = results["a"]
    np.testing.assert_allclose(a.depths, ref.depths, rtol=1e-3)
    np.testing.assert_allclose(a.confidence, ref.confidence, atol=1 / 255)
    np.testing.assert_array_equal(a.flying, ref.flying)
    np.testing.assert_array_equal(a.dynamic, ref.dynamic)
    np.testing.assert_allclose(a.extrinsics, ref.extrinsics)
    np.testing.assert_allclose(a.intrinsics, ref.intrinsics)
    np.testing.assert_allclose(a.world_points, ref.world_points, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(a.tracks.xyz_world, ref.tracks.xyz_world)
    np.testing.assert_array_equal(a.tracks.visible, ref.tracks.visible)
    assert a.info["status"] == "ok" and a.info["spec_hash"] is None
    meta = out.metadata("frames")
    assert meta["egomono4d.schema_version"] == SCHEMA_VERSION
    assert meta["egomono4d.depth_units"] == "metric" and "camera-to-world" in meta["egomono4d.conventions"]
    with pytest.raises(KeyError, match="not found"):
        out.clip("zzz")


def test_uncommitted_shard_is_invisible(tmp_path):
    write_shard(tmp_path, "s0", ["a"])
    w = ShardOutputWriter(str(tmp_path), "s1", spec_hash="abc123", depth_units="metric")
    w.add_clip(make_result("b"), clip_row("b", "s1", "ok"))
    # never committed (driver died): no manifest, not visible
    out = open_output(str(tmp_path))
    assert out.keys() == ["a"]
    with pytest.raises(ValueError, match="added twice"):
        w.add_clip(make_result("b"), clip_row("b", "s1", "ok"))
    w.abort()
    assert not list((tmp_path / "_staging").iterdir())


def test_third_party_readers(tmp_path):
    write_shard(tmp_path, "s0", ["a", "b"], failed=["c"], points=False)
    duckdb = pytest.importorskip("duckdb")
    pd = pytest.importorskip("pandas")
    pl = pytest.importorskip("polars")
    con = duckdb.connect()
    frames_glob = str(tmp_path / "frames" / "*.parquet")
    n = con.execute(f"SELECT count(*) FROM read_parquet('{frames_glob}') WHERE clip_key = 'a'").fetchall()[0][0]
    assert n == 4
    e = con.execute(f"SELECT extrinsics FROM read_parquet('{frames_glob}') ORDER BY clip_key, frame_index").fetchall()
    assert len(e) == 8 and len(e[1][0]) == 16 and abs(e[1][0][3] - 0.1) < F64_ATOL
    df = pd.read_parquet(tmp_path / "clips" / "s0.parquet")
    assert sorted(df["clip_key"]) == ["a", "b", "c"]
    assert set(df.loc[df.clip_key == "c", "status"]) == {"failed"}
    tr = pl.read_parquet(tmp_path / "tracks3d" / "s0.parquet").sort(["clip_key", "track_index"])
    # schema 1.5: each track over its span only, from its first to its last visible frame (numpy on the dense mask)
    ref = make_result("a").tracks.visible  # (T, N) the dense visibility written
    seen = [np.flatnonzero(ref[:, n]) for n in range(ref.shape[1])]
    a = tr.filter(pl.col("clip_key") == "a")
    assert a["start_frame"].to_list() == [int(s[0]) for s in seen]
    assert a["length"].to_list() == [int(s[-1] - s[0] + 1) for s in seen]
    assert a["xyz_world"].list.len().to_list() == [3 * int(s[-1] - s[0] + 1) for s in seen]
    assert tr.height == 10 and set(tr["num_frames"].to_list()) == {4}


def test_bytes_per_frame_at_model_resolution(tmp_path):
    """Without points, one 288×384 frame (smooth depth) stays under the issue's 0.35 MB goal."""
    T, H, W = 4, 288, 384
    yy, xx = np.mgrid[0:H, 0:W]
    r = make_result("a", T=T, H=H, W=W)
    r.depths = np.broadcast_to(1.0 + 0.002 * xx + 0.001 * yy, (T, H, W)).astype(np.float32)
    r.confidence = np.broadcast_to(np.clip(0.5 + 0.001 * xx, 0, 1), (T, H, W)).astype(np.float32)
    r.flying = np.zeros((T, H, W), bool)
    r.dynamic = np.zeros((T, H, W), bool)
    w = ShardOutputWriter(str(tmp_path), "s", spec_hash="x", depth_units="up_to_scale")
    w.add_clip(r, clip_row("a", "s", "ok"))
    m = w.commit()
    assert m["bytes"]["frames"] / T < 0.35e6


def test_an_output_written_before_schema_1_5_still_opens(tmp_path):
    """A committed shard whose tracks3d file is in the dense layout of schema <= 1.4 (written here by hand with
    pyarrow: num_frames positions per track, NaN where unseen): open_output gives the same tracks back."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    results = write_shard(tmp_path, "s0", ["a", "b"])
    manifest = json.loads((tmp_path / "manifests" / "s0.json").read_text())
    rows = []
    for key in ("a", "b"):
        tr = results[key].tracks
        T, N = tr.visible.shape
        world, cam0, visible = tr.xyz_world, tr.xyz_camera0, tr.visible  # dense (T, N) views: the old layout
        for n in range(N):
            rows.append({"clip_key": key, "track_index": n, "query_x": float(tr.query_points[n, 0]),
                         "query_y": float(tr.query_points[n, 1]), "query_frame": 0, "start_frame": int(tr.start_frame[n]),
                         "num_frames": T, "xyz_world": world[:, n].reshape(-1).tolist(),
                         "xyz_camera0": cam0[:, n].reshape(-1).tolist(), "visible": visible[:, n].tolist(),
                         "confidence": float(tr.confidence[n])})  # fmt: skip
    old = pa.schema([f for f in pa.schema(TRACKS_SCHEMA) if f.name != "length"])
    pq.write_table(pa.Table.from_pylist(rows, schema=old), tmp_path / manifest["files"]["tracks3d"])
    out = open_output(str(tmp_path))
    for key in ("a", "b"):
        got, ref = out.clip(key).tracks, results[key].tracks
        np.testing.assert_array_equal(got.xyz_world, ref.xyz_world)
        np.testing.assert_array_equal(got.xyz_camera0, ref.xyz_camera0)
        np.testing.assert_array_equal(got.visible, ref.visible)
        np.testing.assert_array_equal(got.spans.length, ref.spans.length)
    assert out.table("tracks3d").column("length").null_count == 10  # the raw table: no spans stored


def test_the_writer_refuses_a_clip_without_confidence_or_flying_by_name(tmp_path):
    """The stored clip type lets an exporter's hand-made clip omit confidence and flying; the frames table
    cannot: the writer names the clip and the missing arrays instead of writing zeros."""
    from egomono4d.io.outputs import frames_batch

    clip = ClipResult(key="no-conf", depths=np.ones((2, 3, 4)), intrinsics=np.eye(3), extrinsics=np.tile(np.eye(4), (2, 1, 1)))
    assert clip.intrinsics.shape == (2, 3, 3)  # one K repeated over the frames
    with pytest.raises(ValueError, match=r"'no-conf'.*confidence and flying"):
        frames_batch(clip)
    with pytest.raises(ValueError, match=r"'no-conf'.*tracks_2d given without 3D tracks"):
        ClipResult(key="no-conf", depths=np.ones((2, 3, 4)), intrinsics=np.eye(3),
                   extrinsics=np.tile(np.eye(4), (2, 1, 1)), tracks_2d=np.zeros((2, 5, 2)))
    with pytest.raises(TypeError):  # keyword-only: a positional call cannot mix up confidence and intrinsics
        ClipResult("c", np.ones((2, 3, 4)), np.eye(3), np.tile(np.eye(4), (2, 1, 1)))


def test_frame_columns_are_each_frames_bytes_and_float16_range_is_checked_with_nan_and_inf():
    """The binary columns are built over the clip's own buffer (no per-frame bytes): each row must still be the
    frame's row-major bytes, as `tobytes()` gives them; the float16 range check refuses ±inf and 7e4 and lets NaN
    (an unseen pixel) through."""
    import pyarrow as pa

    from egomono4d.io.outputs import _frame_bytes, frames_batch
    from egomono4d.io.validate import ClipValidationError, check_float16_range

    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 5.0, (3, 4, 5)).astype(np.float32)
    column = _frame_bytes(depth.astype("<f2"))
    assert column.type == pa.binary() and column.to_pylist() == [depth[t].astype("<f2").tobytes() for t in range(3)]
    assert _frame_bytes(np.zeros((0, 4, 5), np.uint8)).to_pylist() == []
    clip = ClipResult(key="k", depths=depth, confidence=np.full((3, 4, 5), 0.5, np.float32),
                      intrinsics=np.broadcast_to(np.eye(3), (3, 3, 3)), extrinsics=np.broadcast_to(np.eye(4), (3, 4, 4)),
                      flying=np.zeros((3, 4, 5), bool), world_points=rng.normal(size=(3, 4, 5, 3)).astype(np.float32))  # fmt: skip
    batch = frames_batch(clip, include_points=True)
    assert batch.schema.field("depth").type == pa.binary()
    assert batch.column("points").to_pylist()[2] == clip.world_points[2].astype("<f2").tobytes()
    assert frames_batch(clip).column("points").null_count == 3
    check_float16_range("depth", "k", np.array([1.0, np.nan, 6.5e4], np.float32))  # NaN and the float16 max pass
    for bad in (np.inf, -np.inf, 7e4, -7e4):
        with pytest.raises(ClipValidationError, match="beyond float16 range"):
            check_float16_range("depth", "k", np.array([1.0, bad], np.float32))
