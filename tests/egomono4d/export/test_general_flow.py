"""General Flow export, read back the way General Flow's loader reads its dataset (metadata.json
+ data/<id>/{pcd,kpst_traj,kpst_part_id}.npy, np.load and json only), checked by hand-derived
geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egomono4d.export import get_exporter, make_export_config
from tests.egomono4d.export.sample_clip import make_clip


def _read_general_flow(root, split="train"):
    """An independent reader of the documented layout (General Flow's KPST_HOI4D_Unit does the same)."""
    metadata = json.loads((root / "metadata.json").read_text())[split]
    samples = []
    for meta in metadata:
        folder = root / "data" / str(meta["id"])
        spcd = np.load(folder / "pcd.npy")
        samples.append({
            "meta": meta, "coord": spcd[:, :3], "feat": spcd[:, 3:6], "label": spcd[:, 6],
            "traj": np.load(folder / "kpst_traj.npy"), "part": np.load(folder / "kpst_part_id.npy").reshape(-1),
            "visible": np.load(folder / "kpst_visible.npy"),
        })  # fmt: skip
    return samples


def test_general_flow_layout_read_back(tmp_path):
    first, second = make_clip(num_frames=7, seed=0), make_clip(num_frames=7, seed=1)
    second.key = "kitchen/P02"
    # the pre-issue-21 sampling, asked for explicitly (the defaults now query the hand / object, voxelize
    # at 2 cm and span 1.5 s; tests/egomono4d/export/test_general_flow_loader.py covers those)
    exporter = get_exporter(
        make_export_config("general-flow", steps=4, stride=1, action="open", object="Drawer", queries="visible",
                           voxel_size=None, horizon_seconds=None, split="train")
    )
    exporter(first, tmp_path)
    exporter(second, tmp_path)
    samples = _read_general_flow(tmp_path)
    assert [s["meta"]["index"] for s in samples] == [first.key, second.key]
    assert [s["meta"]["id"] for s in samples] == [0, 1]
    clip, sample = first, samples[0]
    assert sample["meta"]["frames"] == [0, 2, 4, 6] and sample["meta"]["action"] == "open"

    # the point cloud: every pixel kept (stride 1) that is valid, in camera-0 coordinates
    valid = clip.valid_mask()[0]
    assert sample["coord"].shape == (valid.sum(), 3) and sample["coord"].dtype == np.float32
    np.testing.assert_allclose(np.sort(sample["coord"][:, 2]), np.sort(clip.depths[0][valid]), rtol=1e-6)
    K = clip.intrinsics[0]
    rows, cols = np.nonzero(valid)
    uv = sample["coord"] @ K.T
    np.testing.assert_allclose(uv[:, 0] / uv[:, 2], cols + 0.5, atol=1e-3)  # pixel centres
    np.testing.assert_allclose(uv[:, 1] / uv[:, 2], rows + 0.5, atol=1e-3)
    np.testing.assert_allclose(sample["feat"], clip.frames[0][valid] / 255.0, atol=1e-6)
    np.testing.assert_array_equal(sample["label"], clip.dynamic[0][valid].astype(np.float32))

    # the trajectories: tracks visible at frame 0 (track 0 is not), by hand in camera 0
    assert sample["traj"].shape == (12, 4, 3)
    R, c = clip.extrinsics[0, :3, :3], clip.extrinsics[0, :3, 3]
    expected = np.stack([(clip.tracks_3d[f, 1:] - c) @ R for f in (0, 2, 4, 6)], axis=1)
    np.testing.assert_allclose(sample["traj"], expected, atol=1e-5)
    static = sample["traj"][:11]  # world-fixed points stay fixed in camera 0
    np.testing.assert_allclose(static - static[:, :1], 0, atol=1e-5)
    moving = sample["traj"][11]
    assert np.linalg.norm(moving[-1] - moving[0]) == pytest.approx(0.05 * 6, rel=1e-5)
    assert sample["visible"].shape == (12, 4) and sample["visible"].all()
    # General Flow's own step preprocessing works on it: per-step displacement (Q, S-1, 3)
    steps = sample["traj"][:, 1:] - sample["traj"][:, :-1]
    assert steps.shape == (12, 3, 3) and np.all(np.isfinite(steps))


def test_general_flow_refuses_what_it_cannot_write(tmp_path):
    clip = make_clip()
    exporter = get_exporter(
        make_export_config("general-flow", action="open", object="drawer", horizon_seconds=None, queries="visible")
    )
    exporter(clip, tmp_path)
    with pytest.raises(ValueError, match="already in"):
        exporter(clip, tmp_path)
    clip.tracks = None
    clip.key = "other"
    with pytest.raises(ValueError, match="needs 3D tracks"):
        exporter(clip, tmp_path)
    with pytest.raises(ValueError, match="query_frame 4 must leave frames"):
        get_exporter(make_export_config("general-flow", query_frame=4, action="open"))(make_clip(), tmp_path / "x")


def test_export_command_writes_general_flow_from_an_output_root(tmp_path):
    from service.cli.main import main
    from tests.egomono4d.export.sample_clip import write_output_root

    clips = [make_clip(seed=0), make_clip(seed=1)]
    clips[1].key = "kitchen/P01_02-000"
    root = write_output_root(tmp_path / "out", clips)
    # no annotation, no frames in this output: say so (the defaults would refuse both, by name)
    assert main(["export", root, "--format", "general-flow", "--out", str(tmp_path / "refused")]) == 1
    assert main(["export", root, "--format", "general-flow", "--out", str(tmp_path / "gf"), "--action", "open",
                 "--object", "drawer", "--depth-colors", "--queries", "visible", "--split", "train",
                 "--horizon-seconds", "0.4"]) == 0  # fmt: skip
    samples = _read_general_flow(tmp_path / "gf")
    assert sorted(s["meta"]["index"] for s in samples) == sorted(c.key for c in clips)
    for sample in samples:
        clip = next(c for c in clips if c.key == sample["meta"]["index"])
        R, c = clip.extrinsics[0, :3, :3], clip.extrinsics[0, :3, 3]
        frames = sample["meta"]["frames"]
        expected = np.stack([(clip.tracks_3d[f, 1:] - c) @ R for f in frames], axis=1)
        np.testing.assert_allclose(sample["traj"], expected, atol=1e-5)  # float32 Parquet round trip
