"""Synthetic training shards: ray-cast clips (egomono4d.synthetic) whose `{key}.depth.npy` is the renderer's
exact depth DEGRADED like a monocular prior (`egomono4d.pseudolabel.degrade_depth`), the exact depth,
poses and intrinsics kept in `{key}.gt.npz` for evaluation. Used by `egomono4d bench train` and the tests.

`split="train"|"heldout"` draws each clip's room, layout, K and motion from that split's ranges
(`egomono4d.synthetic.draw_scene_config`; held-out ranges are never used for training clips);
`frame_scale_aligned=True` multiplies each frame of the degraded depth by median(exact / degraded) of
that frame (the per-frame scale a per-frame alignment removes; a baseline, it reads the exact depth).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth
from egomono4d.pseudolabel import degrade_depth
from egomono4d.synthetic import SceneConfig, draw_scene_config, render_clip


def write_synthetic_shard(path: str | Path, seeds: list[int], *, num_frames: int = 12, height: int = 96,
                          width: int = 128, degrade: bool = True, prefix: str = "syn", split: str | None = None,
                          frame_scale_aligned: bool = False) -> list[str]:
    """Render one clip per seed into a shard at `path`; returns the keys. Degradation seed = clip seed."""
    keys = []
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with ClipShardWriter(str(path), frame_format="png") as writer:
        for seed in seeds:
            config = SceneConfig(num_frames=num_frames, height=height, width=width, track_grid=8)
            if split is not None:
                config = draw_scene_config(config, split, seed)
            clip = render_clip(config, seed)
            K = np.asarray(clip.intrinsics, np.float64)
            depth = clip.depth.astype(np.float32)
            prior = degrade_depth(depth, seed) if degrade else depth
            if frame_scale_aligned:
                ratio = np.median((depth / prior).reshape(len(depth), -1), axis=1).astype(np.float32)
                prior = prior * ratio[:, None, None]
            key = f"{prefix}-{seed:04d}"
            extra = {"synthetic_seed": seed, "depth": "degraded" if degrade else "exact"}
            if split is not None:
                extra["scene_split"] = split
            if frame_scale_aligned:
                extra["depth"] = "degraded, frame-scale aligned"
            writer.write(Clip(
                key=key, frames=clip.frames,
                metadata=ClipMetadata(fps=float(clip.fps), source_video=f"egomono4d.synthetic seed {seed}",
                                      intrinsics=K, extra=extra),
                depth=prior,
                ground_truth=GroundTruth(extrinsics=clip.extrinsics.astype(np.float64), depth=depth, intrinsics=K),
            ))  # fmt: skip
            keys.append(key)
    return keys
