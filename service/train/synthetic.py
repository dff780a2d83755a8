"""Synthetic training shards: ray-cast clips (egomono4d.synthetic) whose `{key}.depth.npy` is the renderer's
exact depth DEGRADED like a monocular prior (`egomono4d.pseudolabel.degrade_depth`), the exact depth,
poses and intrinsics kept in `{key}.gt.npz` for evaluation. Used by `egomono4d bench train` and the tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_synthetic_shard(path: str | Path, seeds: list[int], *, num_frames: int = 12, height: int = 96,
                          width: int = 128, degrade: bool = True, prefix: str = "syn") -> list[str]:
    """Render one clip per seed into a shard at `path`; returns the keys. Degradation seed = clip seed."""
    from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth
    from egomono4d.pseudolabel import degrade_depth
    from egomono4d.synthetic import SceneConfig, render_clip

    keys = []
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with ClipShardWriter(str(path), frame_format="png") as writer:
        for seed in seeds:
            clip = render_clip(SceneConfig(num_frames=num_frames, height=height, width=width, track_grid=8), seed)
            K = np.asarray(clip.intrinsics, np.float64)
            depth = clip.depth.astype(np.float32)
            prior = degrade_depth(depth, seed) if degrade else depth
            key = f"{prefix}-{seed:04d}"
            writer.write(Clip(
                key=key, frames=clip.frames,
                metadata=ClipMetadata(fps=float(clip.fps), source_video=f"egomono4d.synthetic seed {seed}",
                                      intrinsics=K, extra={"synthetic_seed": seed, "depth": "degraded" if degrade
                                                           else "exact"}),
                depth=prior,
                ground_truth=GroundTruth(extrinsics=clip.extrinsics.astype(np.float64), depth=depth, intrinsics=K),
            ))  # fmt: skip
            keys.append(key)
    return keys
