"""The General Flow export read back with General Flow's own dataset logic, written here independently
(KPST_HOI4D_Unit: metadata.json[split] -> data/<id>/{pcd,kpst_traj,kpst_part_id}.npy; a ±0.4 m box
around the MEAN query start; 2 cm voxels to at most 2048 points; hand points (label 2) removed at
evaluation; queries sampled per part label in `test`; the text action + ' ' + object): every split
loads non-empty samples carrying their clip's instruction, in metres, with the frames' own colours."""

from __future__ import annotations

import json

import numpy as np
import pytest

from egomono4d.correspondence import Tracks3D
from egomono4d.export import get_exporter, make_export_config
from egomono4d.export.general_flow import assign_video_splits, voxel_downsample
from egomono4d.io import ClipResult
from egomono4d.io.annotation import Annotation

UNIT_R, VOXEL, VOXEL_MAX, N_QUERY = 0.4, 0.02, 2048, 64
H, W, FPS, T = 60, 80, 10.0, 20


def _scene_clip(video: str, verb: str, noun: str, seed: int) -> ClipResult:
    """A static camera over a back wall at 2.5 m; a hand (labelled by a hand mask) holds an object at
    0.6 m that moves 1 cm per frame to the right; tracks on the wall, the object and the hand."""
    rng = np.random.default_rng(seed)
    K = np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]])
    depths = np.full((T, H, W), 2.5, np.float32)
    dynamic = np.zeros((T, H, W), bool)
    hand = np.zeros((T, H, W), bool)
    for t in range(T):
        c = 30 + t  # the object's columns shift with it (about 1.2 px per cm at 0.6 m)
        depths[t, 20:40, c : c + 14] = 0.6
        dynamic[t, 20:40, c : c + 14] = True
        hand[t, 40:52, c : c + 10] = True
        depths[t, 40:52, c : c + 10] = 0.62
    pixels = [(70.5, 8.5), (60.5, 8.5)] + [(c + 0.5, r + 0.5) for r, c in ((25, 33), (30, 36), (35, 40))] + [
        (34.5, 45.5)]  # wall, wall, 3 on the object, 1 on the hand  # fmt: skip
    z = [2.5, 2.5, 0.6, 0.6, 0.6, 0.62]
    start = np.array([[(u - W / 2) * d / 70.0, (v - H / 2) * d / 70.0, d] for (u, v), d in zip(pixels, z)])
    tracks = np.repeat(start[None], T, 0)
    tracks[:, 2:, 0] += 0.01 * np.arange(T)[:, None]  # object and hand move right
    frames = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
    annotation = Annotation("epic-kitchens-100", f"{video}_3", video, 101, 120, verb=verb, noun=noun,
                            narration=f"{verb} the {noun}")  # fmt: skip
    return ClipResult(key=f"{video}-000000100-{video}_3", depths=depths, intrinsics=K,
                             extrinsics=np.tile(np.eye(4), (T, 1, 1)), dynamic=dynamic, frames=frames,
                             tracks=Tracks3D.from_dense(np.zeros((len(z), 2)), 0, tracks, tracks, np.ones((T, len(z)), bool), np.ones(len(z))),
                             info={"fps": FPS}, extra={"annotation": annotation, "hand_mask": hand})  # fmt: skip


def _general_flow_load(root, split):
    """General Flow's reading logic, independently: one dict per sample as its __getitem__ would see."""
    metadata = json.loads((root / "metadata.json").read_text(encoding="utf-8"))[split]
    out = []
    for meta in metadata:
        folder = root / "data" / str(meta["id"])
        spcd = np.load(folder / "pcd.npy")
        traj = np.load(folder / "kpst_traj.npy")
        part = np.load(folder / "kpst_part_id.npy").reshape(-1)
        coord, feat, label = spcd[:, :3], spcd[:, 3:6], spcd[:, 6]
        center = traj[:, 0, :].mean(0)
        box = np.all((coord > center - UNIT_R) & (coord < center + UNIT_R), axis=1)
        coord, feat, label = coord[box], feat[box], label[box]
        if len(coord) == 0:
            raise ValueError(f"sample {meta['id']}: empty crop")  # where General Flow's crop_pc fails
        cells = np.floor(coord / VOXEL).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        coord, feat, label = coord[np.sort(first)], feat[np.sort(first)], label[np.sort(first)]
        if len(coord) > VOXEL_MAX:
            nearest = np.argsort(np.linalg.norm(coord - center, axis=1))[:VOXEL_MAX]
            coord, feat, label = coord[nearest], feat[nearest], label[nearest]
        hand = label == 2
        kept = coord[~hand]  # evaluation without the hand
        classes = np.unique(part)  # test-split query sampling: per part label (divides by their count)
        per_class = N_QUERY // len(classes)
        out.append({"meta": meta, "points": kept, "all_points": coord, "labels": label, "feat": feat, "traj": traj,
                    "part": part, "per_class": per_class, "text": meta["action"] + " " + meta["object"]})  # fmt: skip
    return out


def test_every_split_loads_through_general_flows_logic(tmp_path):
    videos = [f"P0{i}_0{i}" for i in range(1, 7)]
    clips = [_scene_clip(v, "open", "drawer" if i % 2 else "cupboard", i) for i, v in enumerate(videos)]
    splits = assign_video_splits(videos)
    assert set(splits.values()) == {"train", "val", "test"}
    exporter = get_exporter(make_export_config("general-flow", video_splits=splits))
    for clip in clips:
        exporter(clip, tmp_path)
    total = 0
    for split in ("train", "val", "test"):
        samples = _general_flow_load(tmp_path, split)
        assert samples, split
        for sample in samples:
            clip = next(c for c in clips if c.key == sample["meta"]["index"])
            a = clip.extra["annotation"]
            assert sample["text"] == f"{a.verb} {a.noun}" and sample["meta"]["video_id"] == a.video_id
            assert splits[a.video_id] == split
            assert len(sample["points"]) > 40  # the box around the object holds the object (~50 voxels)
            # queries: the object (1) and the hand (2) tracks only, in metres, 4 positions over 1.5 s
            assert sample["traj"].shape == (4, 4, 3) and sorted(sample["part"].tolist()) == [1.0, 1.0, 1.0, 2.0]
            assert sample["meta"]["frames"] == [0, 5, 10, 15] and sample["meta"]["horizon_seconds"] == 1.5
            np.testing.assert_allclose(sample["traj"][:, -1, 0] - sample["traj"][:, 0, 0], 0.15, atol=1e-5)
            assert sample["meta"]["depth_units"] == "metric" and sample["meta"]["hand_labels"] is True
            assert (sample["labels"] == 2).any() and not (sample["points"][:, 2] > 2.0).any()
            # real colours: every kept point's rgb is one of the query frame's pixels
            palette = {tuple(p) for p in (clip.frames[0].reshape(-1, 3) / 255.0).astype(np.float32).tolist()}
            assert all(tuple(f) in palette for f in sample["feat"][:50].tolist())
            total += 1
    assert total == len(clips)
    # what the queries on the hand / object avoid: every visible track (mostly wall) as queries puts the
    # box centre in the empty space between wall and object, and General Flow's crop comes back empty
    every = get_exporter(make_export_config("general-flow", queries="visible", split="train"))
    every(clips[0], tmp_path / "all")
    with pytest.raises(ValueError, match="empty crop"):
        _general_flow_load(tmp_path / "all", "train")


def test_voxel_downsampling_keeps_one_point_per_2cm():
    points = np.array([[0.001, 0, 0], [0.009, 0.01, 0.001], [0.03, 0, 0], [0.031, 0.001, 0.0]])
    kept = voxel_downsample(points, 0.02)
    # nearest each voxel's centre: (0.01, 0.01, 0.01) -> point 1 (0.0091 m away vs 0.0168 for point 0);
    # (0.03, 0.01, 0.01) -> point 3 (0.0135 m vs 0.0141 for point 2)
    assert kept.tolist() == [1, 3]


def test_refusals_name_the_clip(tmp_path):
    clip = _scene_clip("P09_01", "open", "drawer", 0)
    export = lambda c, **o: get_exporter(make_export_config("general-flow", **o))(c, tmp_path / "x")
    clip.info["depth_units"] = "up_to_scale"
    with pytest.raises(ValueError, match=r"up to scale.*allow_up_to_scale"):
        export(clip)
    clip.info["depth_units"], frames, clip.frames = "metric", clip.frames, None
    with pytest.raises(ValueError, match="no RGB frames"):
        export(clip)
    clip.frames = frames
    with pytest.raises(ValueError, match=r"shorter than the horizon 3 s"):
        export(clip, horizon_seconds=3.0)
    clip.extra["annotation"] = None
    with pytest.raises(ValueError, match="no action / object text"):
        export(clip)
    clip.dynamic[:], clip.extra["hand_mask"] = False, None
    with pytest.raises(ValueError, match="no hand / object track"):
        export(clip, action="open", object="drawer")


def test_a_sample_every_query_interval(tmp_path):
    clip = _scene_clip("P07_01", "open", "drawer", 7)
    get_exporter(make_export_config("general-flow", query_every_seconds=0.2, split="val"))(clip, tmp_path)
    samples = _general_flow_load(tmp_path, "val")
    # 20 frames at 10 fps, 1.5 s = 15 frames of horizon: observations at frames 0, 2, 4
    assert [s["meta"]["img"] for s in samples] == [0, 2, 4] and [s["meta"]["id"] for s in samples] == [0, 1, 2]
    for sample in samples:
        q = sample["meta"]["img"]
        assert sample["meta"]["frames"] == [q, q + 5, q + 10, q + 15]
        # each observation's own camera frame: the object's tracks start where they are at frame q
        np.testing.assert_allclose(sample["traj"][:3, 0, 0] - clip.tracks_3d[0, 2:5, 0], 0.01 * q, atol=1e-5)
        assert sample["text"] == "open drawer" and len(sample["points"]) > 40
