"""Each exporter: write, read the files back, compare to the clip they came from."""

from __future__ import annotations

import numpy as np
import pytest

from egomono4d.export import (
    get_exporter,
    make_export_config,
    quaternion_to_rotation,
    read_colmap_text,
    read_depth_png,
    read_ply,
    read_tum,
    rotation_to_quaternion,
)
from egomono4d.export.exporters import ply_selection
from egomono4d.io import ClipResult
from tests.tolerances import F64_ATOL, F64_SHORT


def test_quaternion_round_trip_and_sign():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    R = quaternion_to_rotation(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=F64_SHORT)
    np.testing.assert_allclose(rotation_to_quaternion(R), q, atol=F64_SHORT)
    # 180° turns (trace = -1) take the non-w branches
    for axis in np.eye(3):
        Rpi = 2 * np.outer(axis, axis) - np.eye(3)
        np.testing.assert_allclose(quaternion_to_rotation(rotation_to_quaternion(Rpi)), Rpi, atol=F64_SHORT)


def test_tum_round_trip(clip, tmp_path):
    (path,) = get_exporter(make_export_config("tum"))(clip, tmp_path)
    times, poses = read_tum(path)
    np.testing.assert_allclose(times, np.arange(clip.num_frames) / 10.0, atol=1e-6)
    np.testing.assert_allclose(poses, clip.extrinsics, atol=1e-7)
    first = path.read_text().splitlines()[2].split()  # frame 1: t x y z qx qy qz qw
    assert len(first) == 8
    np.testing.assert_allclose([float(v) for v in first[1:4]], clip.extrinsics[1, :3, 3], atol=1e-8)


def test_tum_rejects_bad_line(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("0 1 2 3\n")
    with pytest.raises(ValueError, match="8 numbers"):
        read_tum(bad)


def test_depth_png_round_trip_in_millimetres(clip, tmp_path):
    clip.depths[0, 0, 0] = 70.0  # beyond 65.535 m -> 0
    clip.depths[0, 0, 1] = np.nan
    written = get_exporter(make_export_config("depth-png"))(clip, tmp_path)
    pngs = [p for p in written if p.suffix == ".png"]
    assert len(pngs) == clip.num_frames
    for t, path in enumerate(pngs):
        back = read_depth_png(path)
        assert back.shape == (clip.height, clip.width)
        good = np.isfinite(clip.depths[t]) & (clip.depths[t] < 65.5)
        np.testing.assert_allclose(back[good], clip.depths[t][good], atol=0.0005 + 1e-6)
        assert np.all(back[~good] == 0)
    assert read_depth_png(pngs[0])[0, 0] == 0


def test_depth_png_mask_flying(clip, tmp_path):
    written = get_exporter(make_export_config("depth-png", mask_flying=True))(clip, tmp_path)
    back = read_depth_png(written[0])
    assert np.all(back[clip.flying[0]] == 0) and np.all(back[~clip.flying[0]] > 0)


def test_read_depth_png_rejects_8bit(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "x.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="16-bit"):
        read_depth_png(tmp_path / "x.png")


@pytest.mark.parametrize("which", ["all", "static", "dynamic"])
def test_ply_per_frame_and_merged(clip, tmp_path, which):
    points = clip.world_point_cloud()
    cfg = make_export_config("ply", points=which, merged_stride=1)
    written = get_exporter(cfg)(clip, tmp_path)
    assert len(written) == clip.num_frames + 1
    keep = ply_selection(cfg, clip)
    for t in range(clip.num_frames):
        back = read_ply(written[t])
        np.testing.assert_allclose(back["points"], points[t][keep[t]], atol=1e-6)
        np.testing.assert_array_equal(back["colors"], clip.frames[t][keep[t]])
    merged = read_ply(written[-1])
    assert merged["points"].shape[0] == keep.sum()
    np.testing.assert_array_equal(np.bincount(merged["frame"].astype(int)), keep.sum((1, 2)))
    if which == "dynamic":
        assert keep.sum() == clip.num_frames * 8 * 8  # the 8x8 dynamic corner, none flying
    if which == "static":
        assert not (keep & clip.dynamic).any()
    assert not (keep & clip.flying).any()


def test_ply_points_match_depth_geometry(clip, tmp_path):
    """World points from depth: moving them back into the camera gives z = depth at pixel centres."""
    points = clip.world_point_cloud()
    w2c = np.linalg.inv(clip.extrinsics[2])
    cam = points[2] @ w2c[:3, :3].T + w2c[:3, 3]
    np.testing.assert_allclose(cam[..., 2], clip.depths[2], rtol=1e-5)
    K = clip.intrinsics[2]
    u = K[0, 0] * cam[..., 0] / cam[..., 2] + K[0, 2]
    np.testing.assert_allclose(u[0, :3], [0.5, 1.5, 2.5], atol=1e-4)


def test_ply_dynamic_needs_mask(clip, tmp_path):
    clip.dynamic = None
    with pytest.raises(ValueError, match="dynamic mask"):
        get_exporter(make_export_config("ply", points="static"))(clip, tmp_path)


def test_colmap_round_trip(clip, tmp_path):
    written = get_exporter(make_export_config("colmap"))(clip, tmp_path)
    sparse = written[0].parent
    model = read_colmap_text(sparse)
    assert (model.width, model.height) == (clip.width, clip.height)
    assert len(model.intrinsics) == 1  # constant K -> one shared camera
    np.testing.assert_allclose(model.intrinsics[model.image_camera], clip.intrinsics, atol=1e-8)
    np.testing.assert_allclose(model.camera_to_world, clip.extrinsics, atol=1e-8)
    # the file itself is world-to-camera; COLMAP's pixel centres are ours (first at 0.5): cx unshifted
    cam_line = (sparse / "cameras.txt").read_text().splitlines()[1].split()
    assert float(cam_line[6]) == pytest.approx(clip.intrinsics[0, 0, 2])
    image_line = (sparse / "images.txt").read_text().splitlines()[5].split()  # image 2
    w2c = np.linalg.inv(clip.extrinsics[1])
    np.testing.assert_allclose([float(v) for v in image_line[5:8]], w2c[:3, 3], atol=F64_ATOL)
    # points: the 12 static tracks (the moving one is dropped), each seen in >= 2 views
    assert len(model.points) == 12
    np.testing.assert_allclose(model.points, clip.tracks_3d[1, :12], atol=1e-6)
    for p, obs in enumerate(model.observations):
        frames = [f for f, _ in obs]
        assert frames == [f for f in range(clip.num_frames) if clip.tracks_visible[f, p]]
        for f, xy in obs:
            # the observation reprojects the point through the exported camera
            w2c = np.linalg.inv(model.camera_to_world[f])
            cam = w2c[:3, :3] @ model.points[p] + w2c[:3, 3]
            uv = model.intrinsics[0] @ (cam / cam[2])
            np.testing.assert_allclose(xy, uv[:2], atol=1e-5)
    assert len(list((sparse.parent.parent / "images").glob("*.png"))) == clip.num_frames


def test_colmap_without_tracks_writes_cameras_only(clip, tmp_path):
    clip.tracks = None
    written = get_exporter(make_export_config("colmap", write_images=False))(clip, tmp_path)
    model = read_colmap_text(written[0].parent)
    assert len(model.points) == 0 and len(model.camera_to_world) == clip.num_frames


def test_read_colmap_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"points3D\.txt|cameras\.txt"):
        read_colmap_text(tmp_path)


def test_unknown_format_and_option():
    with pytest.raises(ValueError, match="unknown export format 'obj'"):
        make_export_config("obj")
    with pytest.raises(ValueError, match="ply"):
        make_export_config("ply", colour="red")


def test_clip_shape_errors_name_the_array():
    with pytest.raises(ValueError, match="extrinsics must have shape"):
        ClipResult(key="c", depths=np.ones((3, 4, 5)), intrinsics=np.eye(3), extrinsics=np.eye(4)[None])
    with pytest.raises(ValueError, match="intrinsics must have shape"):
        ClipResult(key="c", depths=np.ones((3, 4, 5)), intrinsics=np.eye(4), extrinsics=np.eye(4)[None])


def test_fit_frames_scales_to_cover_and_centre_crops():
    from egomono4d.export import fit_frames

    frames = np.zeros((2, 40, 60, 3), np.uint8)
    frames[:, :, 30:] = 200  # right half bright
    out = fit_frames(frames, 20, 20)  # cover 20x30, crop columns 5..24
    assert out.shape == (2, 20, 20, 3)
    assert out[0, 10, 8, 0] == 0 and out[0, 10, 12, 0] == 200  # the edge at column 15 - 5 = 10
    assert fit_frames(frames, 40, 60) is frames
