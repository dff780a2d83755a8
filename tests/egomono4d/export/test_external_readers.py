"""Exports read by the tools that consume them: pycolmap (COLMAP's own camera model, projection
and bundle adjustment) and plyfile; export folder names that never collide."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egomono4d.export import get_exporter, make_export_config
from egomono4d.export.exporters import INDEX_FILE, folder_name
from tests.egomono4d.export.sample_clip import make_clip
from tests.tolerances import F64_ATOL, F64_SHORT

pycolmap = pytest.importorskip("pycolmap", reason="pycolmap is in the `test` extra")


def _export_colmap(clip, tmp_path):
    written = get_exporter(make_export_config("colmap", write_images=False))(clip, tmp_path)
    return pycolmap.Reconstruction(str(written[0].parent))


def _our_projection(clip, frame: int, point: np.ndarray) -> np.ndarray:
    """Hand-written pinhole projection in our convention (camera-to-world pose, pixel K)."""
    w2c = np.linalg.inv(clip.extrinsics[frame])
    cam = w2c[:3, :3] @ point + w2c[:3, 3]
    return clip.intrinsics[frame][:2, :2] @ (cam[:2] / cam[2]) + clip.intrinsics[frame][:2, 2]


def test_pycolmap_projects_every_point_onto_its_observations_and_ours(tmp_path):
    clip = make_clip()
    rec = _export_colmap(clip, tmp_path)
    assert (rec.num_images(), rec.num_points3D()) == (clip.num_frames, 12)
    compared = 0
    for image in rec.images.values():
        frame = int(image.name.split(".")[0])
        camera = rec.cameras[image.camera_id]
        assert camera.model == pycolmap.CameraModelId.PINHOLE
        assert (camera.width, camera.height) == (clip.width, clip.height)
        for obs in image.points2D:
            if not obs.has_point3D():
                continue
            xyz = rec.points3D[obs.point3D_id].xyz
            theirs = camera.img_from_cam(image.cam_from_world() * xyz)  # COLMAP's model and pose
            np.testing.assert_allclose(theirs, obs.xy, atol=1e-3)
            np.testing.assert_allclose(theirs, _our_projection(clip, frame, xyz), atol=1e-3)
            compared += 1
    assert compared == int(clip.tracks_visible[:, :12].sum())  # every observation of every static track


def test_pycolmap_image_centre_is_the_principal_point(tmp_path):
    """COLMAP's pixel convention (first pixel centre at 0.5): a point on the optical axis of a
    camera with cx = W/2, cy = H/2 lands on the image's geometric centre (W/2, H/2), not 0.5 px off."""
    clip = make_clip()
    rec = _export_colmap(clip, tmp_path)
    image = rec.find_image_with_name("00002.png")
    camera = rec.cameras[image.camera_id]
    c2w = clip.extrinsics[2]
    on_axis = c2w[:3, :3] @ np.array([0.0, 0.0, 2.5]) + c2w[:3, 3]
    np.testing.assert_allclose(camera.img_from_cam(image.cam_from_world() * on_axis),
                               [clip.width / 2, clip.height / 2], atol=F64_ATOL)  # fmt: skip
    # and COLMAP's ray through the image centre is the optical axis
    np.testing.assert_allclose(
        camera.cam_from_img(np.array([clip.width / 2, clip.height / 2])), [0, 0], atol=F64_SHORT
    )


def _ba(rec, constant_poses: bool = False):
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    ids = sorted(rec.reg_frame_ids())
    if constant_poses:
        for frame_id in ids:
            config.set_constant_rig_from_world_pose(frame_id)
    else:
        for frame_id in ids[:2]:  # fix the gauge: first two poses
            config.set_constant_rig_from_world_pose(frame_id)
    for camera_id in rec.cameras:
        config.set_constant_cam_intrinsics(camera_id)
    options = pycolmap.BundleAdjustmentOptions()
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)
    return adjuster.solve()


def test_pycolmap_bundle_adjustment_leaves_a_noise_free_model_in_place(tmp_path):
    clip = make_clip()
    rec = _export_colmap(clip, tmp_path)
    before_points = {pid: p.xyz.copy() for pid, p in rec.points3D.items()}
    before_poses = {iid: im.cam_from_world().matrix().copy() for iid, im in rec.images.items()}
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-3
    summary = _ba(rec)
    assert summary.is_solution_usable()
    assert summary.termination_type == pycolmap.BundleAdjustmentTerminationType.CONVERGENCE
    for pid, xyz in before_points.items():
        np.testing.assert_allclose(rec.points3D[pid].xyz, xyz, atol=1e-6)
    for iid, pose in before_poses.items():
        np.testing.assert_allclose(rec.images[iid].cam_from_world().matrix(), pose, atol=1e-6)
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-3


def test_pycolmap_bundle_adjustment_pulls_perturbed_points_back(tmp_path):
    """Points moved by ~1 cm return to the exported tracks' positions when BA refines them
    against the exported observations with the exported cameras held fixed."""
    clip = make_clip()
    rec = _export_colmap(clip, tmp_path)
    truth = {pid: p.xyz.copy() for pid, p in rec.points3D.items()}
    rng = np.random.default_rng(0)
    for pid in truth:
        rec.points3D[pid].xyz = truth[pid] + rng.normal(scale=0.01, size=3)
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() > 0.05
    assert _ba(rec, constant_poses=True).is_solution_usable()
    for pid, xyz in truth.items():
        np.testing.assert_allclose(rec.points3D[pid].xyz, xyz, atol=1e-5)


def test_ply_read_by_plyfile(tmp_path):
    plyfile = pytest.importorskip("plyfile", reason="plyfile is in the `test` extra")
    clip = make_clip()
    written = get_exporter(make_export_config("ply", merged_stride=1))(clip, tmp_path)
    points, keep = clip.world_point_cloud(), clip.valid_mask()
    for frame in (0, 3):
        vertex = plyfile.PlyData.read(str(written[frame]))["vertex"]
        xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1)
        np.testing.assert_allclose(xyz, points[frame][keep[frame]], atol=1e-6)
        rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1)
        np.testing.assert_array_equal(rgb, clip.frames[frame][keep[frame]])
        assert vertex["x"].dtype == np.float32 and vertex["red"].dtype == np.uint8
    merged = plyfile.PlyData.read(str(written[-1]))
    assert merged["vertex"].count == int(keep.sum())
    np.testing.assert_array_equal(
        np.bincount(np.asarray(merged["vertex"]["frame"]).astype(int)), keep.sum((1, 2))
    )


@pytest.mark.parametrize(
    "pair",
    [("a/b", "a_b"), ("a/b", "a%2Fb"), ("a.b", "a%2Eb"), ("..", "%2E."), ("x~y", "x%7Ey"), ("", "~empty"),
     ("A B", "A_B"), ("k" * 300 + "1", "k" * 300 + "2"), ("é", "%C3%A9")],
)  # fmt: skip
def test_folder_names_never_collide(pair):
    a, b = pair
    assert folder_name(a) != folder_name(b)
    for key in pair:
        name = folder_name(key)
        assert "/" not in name and name not in (".", "..", "") and len(name.encode()) <= 200


def test_folder_names_are_injective_over_random_keys():
    rng = np.random.default_rng(3)
    alphabet = list("ab_/.%~-2FE é")
    keys = {"".join(rng.choice(alphabet, size=rng.integers(0, 7))) for _ in range(5000)}
    names = {folder_name(k) for k in keys}
    assert len(names) == len(keys)


def test_two_keys_that_used_to_fold_get_two_folders_and_an_index(tmp_path):
    exporter = get_exporter(make_export_config("tum"))
    first, second = make_clip(), make_clip(seed=1)
    first.key, second.key = "kitchen/P01", "kitchen_P01"
    (a,) = exporter(first, tmp_path)
    (b,) = exporter(second, tmp_path)
    assert a != b and a.is_file() and b.is_file()
    index = json.loads((tmp_path / INDEX_FILE).read_text())
    assert index == {"kitchen%2FP01": "kitchen/P01", "kitchen_P01": "kitchen_P01"}
    assert a.name == "kitchen%2FP01.tum.txt"
