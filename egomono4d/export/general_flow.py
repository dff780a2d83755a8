"""3D flow labels in General Flow's dataset layout (Yuan et al., "General Flow as Foundation
Affordance for Scalable Robot Learning", CoRL 2024; github.com/michaelyuancb/general_flow).

Why not LeRobot: `lerobot` 0.6.x needs Python ≥ 3.12 (this project runs 3.11) and every release
for 3.11 (≤ 0.4.4) pins torch < 2.11 and torchvision, which would replace the project's torch.
General Flow's layout needs nothing but numpy and JSON, and its loader (`KPST_HOI4D_Unit`) reads:

    <root>/metadata.json            {"train": [entry, ...], "val": [...], "test": [...]}
        entry: {"id": int, "index": clip key, "action": str, "object": str, "img": query frame,
                "kpst_part": [], + ours: "frames", "fps", "horizon_seconds", "depth_units",
                "video_id", "narration", "hand_labels"}
    <root>/data/<id>/pcd.npy        (P, 7) float32: x y z (metres, camera frame of the query
                                    frame, OpenCV axes), r g b in [0, 1] (the frame's own colours),
                                    label (0 static, 1 dynamic = manipulated object, 2 hand)
    <root>/data/<id>/kpst_traj.npy  (Q, S, 3) float32: Q query points, S positions each (the
                                    query frame first), same camera frame
    <root>/data/<id>/kpst_part_id.npy (Q, 1) float32: the label under each query point
    <root>/data/<id>/kpst_visible.npy (Q, S) bool (ours; General Flow's labels are all visible)

What General Flow's loader does with it (and what this export is shaped for): it crops every
point cloud to a ±0.4 m box around the MEAN query start, voxel-downsamples it (2 cm) to a fixed
number of points (2048), removes hand points (label 2) at evaluation, samples queries per part
label, and conditions on CLIP(`action + ' ' + object`). Hence:

- queries: the tracks starting on the acting hand and the manipulated object (the output's
  dynamic mask, and the hand mask where the clip has one: `clip.extra["hand_mask"]` (T, H, W)
  bool) — background tracks would put the box centre in empty space;
- action / object: the clip's annotation (verb / noun, from the `clips` table), else the config's;
  a clip with neither is refused (General Flow would train on a blank instruction);
- split: train / val / test **by video** (`video_splits`, else a stable hash of the video id);
- horizon: `steps` positions over `horizon_seconds` (General Flow: 4 over 1.5 s), in frames
  from the clip's fps; a clip shorter than the horizon is refused;
- units: metres; an output whose depth is up to scale is refused unless `allow_up_to_scale`
  (then `depth_units: "up_to_scale"` says so in every entry);
- colours: the frames' own (input shards, `--frames`); without them refused unless
  `colors="depth"` (a colour map of depth, flagged as such in the entry).

One sample per clip, observed at `query_frame`, or one every `query_every_seconds` while the horizon
fits. Each call appends its samples to `metadata.json` (the next free ids), so exporting a whole
output clip by clip builds one dataset.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from egomono4d.export.colors import clip_colors
from egomono4d.io.clip_result import ClipResult

METADATA_FILE = "metadata.json"
SPLITS = ("train", "val", "test")
STATIC, DYNAMIC, HAND = 0.0, 1.0, 2.0


@dataclass
class GeneralFlowExportConfig:
    """General Flow dataset layout (see the module docstring).

    steps: positions per trajectory (General Flow's HOI4D labels: 4, the query frame first);
    horizon_seconds: time the trajectory spans after the query frame (1.5 s); None = to the clip's end;
    query_frame: the observation frame (point cloud and trajectory start);
    query_every_seconds: also a sample every this many seconds after it while the horizon fits (None: one);
    queries: "dynamic" (tracks starting on the hand / manipulated object) or "visible" (every visible track);
    stride: pixel stride of the point cloud before voxelization; voxel_size: metres (None: no downsampling);
    split: "auto" (by video: `video_splits`, else a stable hash of the video id) or a fixed list;
    split_fractions: train / val / test shares of the hash split;
    action / object: override the annotation's verb / noun (General Flow's "open" / "Drawer");
    colors: "frames" (refuse without real colours) or "depth" (a depth colour map, flagged);
    allow_up_to_scale: export an up-to-scale output (flagged) instead of refusing it.
    """

    name: Literal["general-flow"] = "general-flow"
    steps: int = 4
    horizon_seconds: float | None = 1.5
    query_frame: int = 0
    query_every_seconds: float | None = None
    queries: Literal["dynamic", "visible"] = "dynamic"
    stride: int = 1
    voxel_size: float | None = 0.02
    split: Literal["auto", "train", "val", "test"] = "auto"
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    video_splits: dict[str, str] = field(default_factory=dict)
    action: str = ""
    object: str = ""
    colors: Literal["frames", "depth"] = "frames"
    allow_up_to_scale: bool = False


def camera_frame_tracks(clip: ClipResult, frame: int, frames) -> tuple[np.ndarray, np.ndarray]:
    """((S, N, 3) the clip's world-frame tracks at `frames` (S,) in the camera frame of `frame`
    (x_cam = R^T (x - c)), NaN outside a track's span; (S, N) bool visible), gathered from the spans."""
    c2w = clip.extrinsics[frame]
    world, visible = clip.tracks_at(frames)
    return (world - c2w[:3, 3]) @ c2w[:3, :3], visible


def hash_split(video_id: str, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)) -> str:
    """A video's split from a stable hash of its id (same on every run and machine)."""
    bucket = int(hashlib.sha256(video_id.encode("utf-8")).hexdigest()[:8], 16) / 0xFFFFFFFF
    if bucket < fractions[0]:
        return "train"
    return "val" if bucket < fractions[0] + fractions[1] else "test"


def assign_video_splits(video_ids: list[str], fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)) -> dict[str, str]:
    """Every video → a split, all clips of a video in one; with ≥ 3 videos every split gets at least one.
    Videos are ordered by a stable hash of their id, then cut by `fractions`."""
    videos = sorted(set(video_ids), key=lambda v: (hashlib.sha256(v.encode("utf-8")).hexdigest(), v))
    n = len(videos)
    if n < 3:
        return {v: "train" for v in videos}
    n_val = max(1, round(fractions[1] * n))
    n_test = max(1, round(fractions[2] * n))
    n_train = max(1, n - n_val - n_test)
    n_val = n - n_train - n_test
    return {v: "train" if i < n_train else ("val" if i < n_train + n_val else "test") for i, v in enumerate(videos)}


def video_splits_of_output(output_url: str, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)) -> dict[str, str]:
    """`assign_video_splits` over the videos of an output's committed clips (its `clips` table: the
    annotation's `video_id` column where present, else `source_video`, else the clip key)."""
    from egomono4d.io import open_output

    rows = open_output(output_url).table("clips").to_pylist()
    videos = [row.get("video_id") or row.get("source_video") or row["clip_key"] for row in rows
              if row.get("status") == "ok"]  # fmt: skip
    return assign_video_splits(videos, fractions)


def clip_video_id(clip: ClipResult) -> str:
    """The source video of a clip: the annotation's video_id, else the `clips` row's source_video, else the key."""
    info = clip.info
    annotation = clip.extra.get("annotation")
    return (getattr(annotation, "video_id", "") or info.get("video_id") or info.get("source_video") or clip.key)


def clip_text(clip: ClipResult, cfg: GeneralFlowExportConfig) -> tuple[str, str, str]:
    """(action, object, narration) for the clip: the config's overrides, else its annotation's verb / noun."""
    info = clip.info
    annotation = clip.extra.get("annotation")
    verb = getattr(annotation, "verb", "") or info.get("verb") or ""
    noun = getattr(annotation, "noun", "") or info.get("noun") or ""
    narration = getattr(annotation, "narration", "") or info.get("narration") or ""
    return cfg.action or verb, cfg.object or noun, narration


def voxel_downsample(points: np.ndarray, size: float) -> np.ndarray:
    """Indices (sorted) of one point per `size`-metre voxel: the one nearest its voxel's centre."""
    cells = np.floor(points / size).astype(np.int64)
    offset = np.linalg.norm(points - (cells + 0.5) * size, axis=1)
    order = np.lexsort((offset, cells[:, 2], cells[:, 1], cells[:, 0]))
    sorted_cells = cells[order]
    first = np.ones(len(order), bool)
    first[1:] = np.any(sorted_cells[1:] != sorted_cells[:-1], axis=1)
    return np.sort(order[first])


def export_general_flow(cfg: GeneralFlowExportConfig, clip: ClipResult, directory: Path) -> list[Path]:
    if cfg.steps < 2 or cfg.stride < 1:
        raise ValueError(f"general-flow export: steps must be ≥ 2 and stride ≥ 1, got {cfg.steps}, {cfg.stride}")
    if cfg.horizon_seconds is not None and cfg.horizon_seconds <= 0:
        raise ValueError(f"general-flow export: horizon_seconds must be > 0, got {cfg.horizon_seconds}")
    if cfg.query_every_seconds is not None and (cfg.query_every_seconds <= 0 or cfg.horizon_seconds is None):
        raise ValueError("general-flow export: query_every_seconds needs horizon_seconds and must be > 0, "
                         f"got {cfg.query_every_seconds}")  # fmt: skip
    q = cfg.query_frame
    if not 0 <= q < clip.num_frames - 1:
        raise ValueError(f"clip {clip.key!r}: query_frame {q} must leave frames after it (clip has {clip.num_frames})")
    if clip.tracks is None:
        raise ValueError(f"clip {clip.key!r}: general-flow export needs 3D tracks, which the output lacks")
    if not clip.metric and not cfg.allow_up_to_scale:
        raise ValueError(f"clip {clip.key!r}: its depth is up to scale, General Flow's crop and voxels are in metres; "
                         "reconstruct with metric depth (or pass allow_up_to_scale / --allow-up-to-scale to flag it)")  # fmt: skip
    if clip.frames is None and cfg.colors == "frames":
        raise ValueError(f"clip {clip.key!r}: no RGB frames (pass the input shards with --frames); "
                         "colors='depth' writes a depth colour map instead, flagged in metadata.json")  # fmt: skip
    action, obj, narration = clip_text(clip, cfg)
    if not (action or obj):
        raise ValueError(f"clip {clip.key!r}: no action / object text (the clip has no annotation verb / noun): "
                         "ingest with --dataset, or pass action= / object= (--action / --object)")  # fmt: skip
    span = clip.num_frames - 1 - q if cfg.horizon_seconds is None else round(cfg.horizon_seconds * clip.fps)
    if q + span > clip.num_frames - 1:
        raise ValueError(f"clip {clip.key!r}: {clip.num_frames} frames at {clip.fps:g} fps from query frame {q} "
                         f"are shorter than the horizon {cfg.horizon_seconds:g} s ({span} frames)")  # fmt: skip
    if cfg.query_every_seconds is None:
        query_frames = [q]
    else:
        every = max(1, round(cfg.query_every_seconds * clip.fps))
        query_frames = list(range(q, clip.num_frames - span, every))
    video = clip_video_id(clip)
    split = cfg.split if cfg.split != "auto" else (cfg.video_splits.get(video) or hash_split(video, cfg.split_fractions))

    samples, skipped = [], []
    for frame in query_frames:
        try:
            samples.append(_sample(cfg, clip, frame, span))
        except ValueError as error:
            if len(query_frames) == 1:
                raise
            skipped.append(str(error))
    if not samples:
        raise ValueError(f"clip {clip.key!r}: no query frame gives a sample ({skipped[0]})")

    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    meta_path = root / METADATA_FILE
    metadata = json.loads(meta_path.read_text()) if meta_path.is_file() else {s: [] for s in SPLITS}
    for s in SPLITS:
        metadata.setdefault(s, [])
    if any(entry["index"] == clip.key for s in SPLITS for entry in metadata[s]):
        raise ValueError(f"general-flow export: clip {clip.key!r} is already in {meta_path}")
    next_id = max((entry["id"] for s in SPLITS for entry in metadata[s]), default=-1) + 1
    written = []
    for sample_id, (arrays, frames) in enumerate(samples, start=next_id):
        folder = root / "data" / str(sample_id)
        folder.mkdir(parents=True, exist_ok=True)
        for name, array in arrays.items():
            np.save(folder / name, array)
            written.append(folder / name)
        metadata[split].append({
            "id": sample_id, "index": clip.key, "action": action, "object": obj, "img": int(frames[0]), "kpst_part": [],
            "frames": frames.tolist(), "fps": clip.fps,
            "horizon_seconds": float((frames[-1] - frames[0]) / clip.fps), "steps": len(frames),
            "depth_units": "metric" if clip.metric else "up_to_scale", "video_id": video, "narration": narration,
            "hand_labels": clip.extra.get("hand_mask") is not None,
            "colors": "frames" if clip.frames is not None else "depth", "voxel_size": cfg.voxel_size,
        })  # fmt: skip
    tmp = meta_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(metadata, indent=1, ensure_ascii=False))
    tmp.replace(meta_path)
    return [*written, meta_path]


def _sample(cfg: GeneralFlowExportConfig, clip: ClipResult, q: int, span: int) -> tuple[dict, np.ndarray]:
    """({file name: array}, trajectory frames) of the sample observed at frame `q` (ValueError when it has
    no query or its steps repeat frames)."""
    frames = np.unique(np.round(np.linspace(q, q + span, cfg.steps)).astype(int))
    if len(frames) < cfg.steps:
        raise ValueError(f"clip {clip.key!r}: {cfg.steps} steps over {span} frames repeat frames "
                         f"(fps {clip.fps:g}); lower steps or raise horizon_seconds")  # fmt: skip

    # labels of the query frame's pixels: 0 static, 1 dynamic (manipulated object), 2 hand
    H, W = clip.height, clip.width
    dynamic = clip.dynamic[q] if clip.dynamic is not None else np.zeros((H, W), bool)
    hand_mask = clip.extra.get("hand_mask")
    hand = np.asarray(hand_mask[q], bool) if hand_mask is not None else np.zeros((H, W), bool)
    labels = np.where(hand, HAND, np.where(dynamic, DYNAMIC, STATIC)).astype(np.float32)

    # the queries: tracks visible at q, finite along the trajectory, on the hand / object
    tracks, steps_visible = camera_frame_tracks(clip, q, frames)  # (S, N, 3), (S, N); frames[0] == q
    queries = steps_visible[0] & np.isfinite(tracks).all(axis=(0, 2))
    if clip.tracks_2d is not None:
        xy = clip.tracks_2d[q]
    else:  # the tracks at q in q's camera, projected (pixel centres at i + 0.5)
        cam = tracks[0]
        z = np.where(np.abs(cam[:, 2]) < 1e-12, 1e-12, cam[:, 2])
        xy = (cam / z[:, None] @ clip.intrinsics[q].T)[:, :2]
    col = np.clip(np.floor(np.nan_to_num(xy[:, 0])).astype(int), 0, W - 1)
    row = np.clip(np.floor(np.nan_to_num(xy[:, 1])).astype(int), 0, H - 1)
    under = labels[row, col]
    if cfg.queries == "dynamic":
        queries &= under > STATIC
    if not queries.any():
        raise ValueError(f"clip {clip.key!r}: no {'hand / object ' if cfg.queries == 'dynamic' else ''}track is "
                         f"visible at query frame {q}; General Flow needs at least one query")  # fmt: skip
    traj = tracks[:, queries].transpose(1, 0, 2).astype(np.float32)  # (Q, S, 3)
    part = under[queries].astype(np.float32)[:, None]
    visible = steps_visible[:, queries].T

    # the observation: the query frame's point cloud in its camera, voxel-downsampled
    import torch

    from egomono4d.geometry import unproject

    cam = unproject(torch.from_numpy(clip.depths[q].astype(np.float64)), torch.from_numpy(clip.intrinsics[q]),
                    normalized=False).numpy()  # fmt: skip
    keep = np.zeros((H, W), bool)
    keep[:: cfg.stride, :: cfg.stride] = clip.valid_mask()[q][:: cfg.stride, :: cfg.stride]
    rgb = clip_colors(clip)[q].astype(np.float32) / 255.0
    pcd = np.concatenate([cam[keep], rgb[keep], labels[keep, None]], axis=1).astype(np.float32)
    if cfg.voxel_size is not None and len(pcd):
        pcd = pcd[voxel_downsample(pcd[:, :3].astype(np.float64), cfg.voxel_size)]
    arrays = {"pcd.npy": pcd, "kpst_traj.npy": traj, "kpst_part_id.npy": part, "kpst_visible.npy": visible}
    return arrays, frames
