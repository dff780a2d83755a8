"""A small hand-made reconstructed clip (no other package needed) for exporter, viewer and CLI tests."""

from __future__ import annotations

import numpy as np

from egomono4d.correspondence import Tracks3D
from egomono4d.io import ClipResult


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def make_clip(num_frames: int = 5, height: int = 24, width: int = 32, seed: int = 0) -> ClipResult:
    """A camera moving and turning in front of static points and one moving track."""
    rng = np.random.default_rng(seed)
    K = np.array([[30.0, 0, width / 2], [0, 31.0, height / 2], [0, 0, 1]])
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    for t in range(num_frames):
        poses[t, :3, :3] = _rotation(np.array([0.2, 1.0, 0.1]), 0.05 * t)
        poses[t, :3, 3] = [0.05 * t, -0.02 * t, 0.03 * t]
    depths = rng.uniform(1.0, 3.0, (num_frames, height, width)).astype(np.float32)
    dynamic = np.zeros((num_frames, height, width), bool)
    dynamic[:, :8, :8] = True
    flying = np.zeros_like(dynamic)
    flying[:, -2:, :] = True
    static = np.concatenate([rng.uniform(-0.2, 0.2, (12, 2)), rng.uniform(2.0, 3.0, (12, 1))], 1)
    tracks = np.repeat(static[None], num_frames, 0)
    moving = np.zeros((num_frames, 3))
    moving[:, 0], moving[:, 2] = 0.05 * np.arange(num_frames), 2.0
    tracks = np.concatenate([tracks, moving[:, None]], 1)
    visible = np.ones(tracks.shape[:2], bool)
    visible[0, 0] = False
    frames = rng.integers(0, 256, (num_frames, height, width, 3), dtype=np.uint8)
    return ClipResult(
        key="P01-P01_01-0000000",
        depths=depths,
        intrinsics=K,
        extrinsics=poses,
        confidence=rng.uniform(0, 1, depths.shape).astype(np.float32),
        flying=flying,
        dynamic=dynamic,
        frames=frames,
        tracks=Tracks3D.from_dense(np.zeros((tracks.shape[1], 2)), 0, tracks, tracks, visible, np.ones(tracks.shape[1])),
        info={"fps": 10.0},
    )


def write_output_root(root, clips: list[ClipResult], shard_id: str = "clips-000000") -> str:
    """Commit `clips` as one shard of an output root with the io writer (what a job leaves behind)."""
    from egomono4d.commit import ShardOutputWriter
    from egomono4d.io import Tracks3D, clip_row

    writer = ShardOutputWriter(str(root), shard_id, spec_hash="test", depth_units="metric")
    for clip in clips:
        tracks = None
        if clip.tracks_3d is not None:
            n = clip.tracks_3d.shape[1]
            cam0 = np.einsum("ij,tnj->tni", np.linalg.inv(clip.extrinsics[0])[:3, :3], clip.tracks_3d)
            tracks = Tracks3D.from_dense(np.zeros((n, 2)), np.zeros(n, np.int64), clip.tracks_3d, cam0, clip.tracks_visible,
                              np.ones(n))  # fmt: skip
        confidence = clip.confidence if clip.confidence is not None else np.ones_like(clip.depths)
        result = ClipResult(key=clip.key, depths=clip.depths, confidence=confidence, intrinsics=clip.intrinsics,
                            extrinsics=clip.extrinsics, flying=clip.flying, dynamic=clip.dynamic, tracks=tracks)  # fmt: skip
        writer.add_clip(result, clip_row(clip.key, shard_id, "ok", num_frames=clip.num_frames, fps=clip.fps,
                                         depth_units="metric"))  # fmt: skip
    writer.commit()
    return str(root)
