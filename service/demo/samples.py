"""The demo's sample shards: synthetic RGB-D clips with ground truth, and real frames from ../shared/data.

Both are cached: a rerun of the demo reuses shards whose inputs and settings did not change.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]


def shared_data_dir() -> Path | None:
    """`$EGOMONO4D_SHARED/data`, else `../shared/data` next to the repository; None when absent."""
    base = (
        Path(os.environ["EGOMONO4D_SHARED"])
        if os.environ.get("EGOMONO4D_SHARED")
        else REPO_ROOT.parent / "shared"
    )
    data = base / "data"
    return data if data.is_dir() and any(p.is_dir() for p in data.iterdir()) else None


@dataclass(frozen=True)
class SyntheticSamples:
    """The synthetic clips the demo renders: `num_clips` scenes (seeds 0..n-1) of `num_frames` frames."""

    num_clips: int = 2
    num_frames: int = 16
    height: int = 192
    width: int = 256
    track_grid: int = 20


def build_synthetic_shard(directory: Path, samples: SyntheticSamples, log=print) -> tuple[Path, dict]:
    """Render the synthetic clips into `<directory>/synthetic-000000.tar` (RGB-D + gt.npz); cached by settings.

    Returns the shard path and {key: SyntheticClip summary} (scene extent, dynamic fraction).
    """
    from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth
    from egomono4d.synthetic import SceneConfig, render_clip

    directory.mkdir(parents=True, exist_ok=True)
    shard = directory / "synthetic-000000.tar"
    stamp = directory / "synthetic-000000.json"
    digest = hashlib.sha256(json.dumps(asdict(samples), sort_keys=True).encode()).hexdigest()[:16]
    if shard.exists() and stamp.exists() and json.loads(stamp.read_text()).get("digest") == digest:
        log(f"  synthetic shard up to date: {shard}")
        return shard, json.loads(stamp.read_text())["clips"]
    info = {}
    with ClipShardWriter(str(shard), frame_format="png") as writer:
        for seed in range(samples.num_clips):
            config = SceneConfig(num_frames=samples.num_frames, height=samples.height, width=samples.width,
                                 track_grid=samples.track_grid)  # fmt: skip
            clip = render_clip(config, seed)
            key = f"synthetic-room-{seed:03d}"
            K = np.asarray(clip.intrinsics, np.float64)
            writer.write(
                Clip(
                    key=key,
                    frames=clip.frames,
                    metadata=ClipMetadata(
                        fps=float(clip.fps),
                        source_video=f"egomono4d.synthetic seed {seed}",
                        intrinsics=K,
                        extra={"synthetic_seed": seed},
                    ),
                    depth=clip.depth.astype(np.float32),
                    ground_truth=GroundTruth(
                        extrinsics=clip.extrinsics.astype(np.float64),
                        depth=clip.depth.astype(np.float32),
                        intrinsics=K,
                    ),
                )
            )
            info[key] = {"seed": seed, "scene_extent_m": float(clip.scene_extent),
                         "dynamic_fraction": float(clip.dynamic_mask.mean())}  # fmt: skip
            log(f"  rendered {key}: {samples.num_frames} frames {samples.width}x{samples.height}, "
                f"scene extent {clip.scene_extent:.2f} m")  # fmt: skip
    stamp.write_text(json.dumps({"digest": digest, "clips": info}, indent=1))
    return shard, info


def build_real_shards(directory: Path, data: Path, clip_length: int = 16, log=print):
    """Real frames (Epic-Kitchens / HOI4D examples) → clip shards with the reference preprocessing (Ray tasks)."""
    from service.ingest import IngestConfig, discover, make_shards

    sequences, problems = discover([data])
    config = IngestConfig(clip_length=clip_length, clips_per_shard=64, shard_prefix="clips")
    return make_shards(sequences, config, str(directory), executor="ray", problems=problems,
                       log=lambda msg: log("  " + msg.strip()))  # fmt: skip
