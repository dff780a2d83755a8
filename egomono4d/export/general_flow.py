"""3D flow labels in General Flow's dataset layout (Yuan et al., "General Flow as Foundation
Affordance for Scalable Robot Learning", CoRL 2024; github.com/michaelyuancb/general_flow).

Why not LeRobot: `lerobot` 0.6.x needs Python ≥ 3.12 (this project runs 3.11) and every release
for 3.11 (≤ 0.4.4) pins torch < 2.11 and torchvision, which would replace the project's torch.
General Flow's layout needs nothing but numpy and JSON, and its loader (`KPST_HOI4D_Unit`) reads:

    <root>/metadata.json            {"train": [entry, ...], "val": [...], "test": [...]}
        entry: {"id": int, "index": clip key, "action": str, "object": str, "img": query frame,
                "kpst_part": [], + ours: "frames": [trajectory frame indices], "fps", "depth_units"}
    <root>/data/<id>/pcd.npy        (P, 7) float32: x y z (metres, camera frame of the query
                                    frame, OpenCV axes), r g b in [0, 1], label (1 = dynamic
                                    pixel, 0 = static)
    <root>/data/<id>/kpst_traj.npy  (Q, S, 3) float32: Q query points, S positions each (the
                                    query frame first), same camera frame
    <root>/data/<id>/kpst_part_id.npy (Q, 1) float32: the label under each query point
    <root>/data/<id>/kpst_visible.npy (Q, S) bool (ours; General Flow's labels are all visible)

One sample per clip: queries are the 3D tracks visible (and finite) at the query frame; the
trajectory samples `steps` frames evenly from the query frame to the clip's last frame.
Each call appends its sample to `metadata.json` (the next free id), so exporting a whole output
clip by clip builds one dataset.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from egomono4d.export.clip import ReconstructedClip

METADATA_FILE = "metadata.json"


@dataclass
class GeneralFlowExportConfig:
    """General Flow dataset layout (see the module docstring).

    steps: positions per trajectory (General Flow's HOI4D labels use 4: `traj_len` 3 + the start);
    query_frame: the observation frame (point cloud and trajectory start);
    stride: pixel stride of the point cloud; split: which list of metadata.json gets the sample;
    action / object: the text General Flow conditions on ("open" / "Drawer").
    """

    name: Literal["general-flow"] = "general-flow"
    steps: int = 4
    query_frame: int = 0
    stride: int = 2
    split: Literal["train", "val", "test"] = "train"
    action: str = ""
    object: str = ""


def camera_frame_tracks(clip: ReconstructedClip, frame: int) -> np.ndarray:
    """(T, N, 3) the clip's world-frame tracks in the camera frame of `frame` (x_cam = R^T (x - c))."""
    c2w = clip.extrinsics[frame]
    return (clip.tracks_3d - c2w[:3, 3]) @ c2w[:3, :3]


def export_general_flow(cfg: GeneralFlowExportConfig, clip: ReconstructedClip, directory: Path) -> list[Path]:
    from egomono4d.export.exporters import _colors

    if cfg.steps < 2 or cfg.stride < 1:
        raise ValueError(
            f"general-flow export: steps must be ≥ 2 and stride ≥ 1, got {cfg.steps}, {cfg.stride}"
        )
    q = cfg.query_frame
    if not 0 <= q < clip.num_frames - 1:
        raise ValueError(
            f"clip {clip.key!r}: query_frame {q} must leave frames after it (clip has {clip.num_frames})"
        )
    if clip.tracks_3d is None:
        raise ValueError(f"clip {clip.key!r}: general-flow export needs 3D tracks, which the output lacks")
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    meta_path = root / METADATA_FILE
    metadata = (
        json.loads(meta_path.read_text()) if meta_path.is_file() else {"train": [], "val": [], "test": []}
    )
    ids = [entry["id"] for split in metadata.values() for entry in split]
    if any(entry["index"] == clip.key for entry in metadata[cfg.split]):
        raise ValueError(f"general-flow export: clip {clip.key!r} is already in {meta_path} ({cfg.split})")
    sample_id = max(ids, default=-1) + 1
    folder = root / "data" / str(sample_id)
    folder.mkdir(parents=True, exist_ok=True)

    # the observation: a point cloud in the query frame's camera
    import torch

    from egomono4d.geometry import unproject

    cam = unproject(torch.from_numpy(clip.depths[q].astype(np.float64)), torch.from_numpy(clip.intrinsics[q]),
                    normalized=False).numpy()  # fmt: skip
    keep = np.zeros_like(clip.valid_mask()[q])
    keep[:: cfg.stride, :: cfg.stride] = clip.valid_mask()[q][:: cfg.stride, :: cfg.stride]
    dynamic = clip.dynamic[q] if clip.dynamic is not None else np.zeros(keep.shape, bool)
    rgb = _colors(clip)[q].astype(np.float32) / 255.0
    pcd = np.concatenate([cam[keep], rgb[keep], dynamic[keep, None].astype(np.float32)], axis=1).astype(
        np.float32
    )

    # the labels: tracks visible at the query frame, at `steps` frames from it to the end
    frames = np.unique(np.round(np.linspace(q, clip.num_frames - 1, cfg.steps)).astype(int))
    tracks = camera_frame_tracks(clip, q)[frames]  # (S, N, 3)
    queries = clip.tracks_visible[q] & np.isfinite(tracks).all(axis=(0, 2))
    traj = tracks[:, queries].transpose(1, 0, 2).astype(np.float32)  # (Q, S, 3)
    xy = clip.projected_tracks_2d()[q, queries]
    col = np.clip(np.floor(xy[:, 0]).astype(int), 0, clip.width - 1)
    row = np.clip(np.floor(xy[:, 1]).astype(int), 0, clip.height - 1)
    part = dynamic[row, col].astype(np.float32)[:, None]
    visible = clip.tracks_visible[frames][:, queries].T

    written = []
    for name, array in (("pcd.npy", pcd), ("kpst_traj.npy", traj), ("kpst_part_id.npy", part),
                        ("kpst_visible.npy", visible)):  # fmt: skip
        np.save(folder / name, array)
        written.append(folder / name)
    metadata[cfg.split].append({
        "id": sample_id, "index": clip.key, "action": cfg.action, "object": cfg.object, "img": q,
        "kpst_part": [], "frames": frames.tolist(), "fps": clip.fps,
        "depth_units": "metric" if clip.metric else "up_to_scale",
    })  # fmt: skip
    tmp = meta_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(metadata, indent=1, ensure_ascii=False))
    tmp.replace(meta_path)
    return [*written, meta_path]
