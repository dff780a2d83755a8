"""Synthetic clip shards for the service tests (rendered with egomono4d.synthetic, cached per session)."""

from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest

from egomono4d.io import Clip, ClipMetadata, ClipShardWriter, GroundTruth

H, W, T = 96, 128, 8


def render(seed: int, T: int = T, H: int = H, W: int = W):
    from egomono4d.synthetic import SceneConfig, render_clip

    cfg = SceneConfig(num_frames=T, height=H, width=W, num_moving_bodies=0, track_grid=6)
    return render_clip(cfg, seed=seed)


def replica_killer(ray_cluster):
    """(on_event, killed): an `on_event` for `run_job` that SIGKILLs the first replica's process at the first clip
    event, once; `killed` holds the pid it killed (empty if no clip event came)."""
    killed: list[int] = []

    def kill_replica(kind, info):
        if kind == "clip" and not killed:
            replica = info["driver"].fleet.replicas[0].actor
            pid = ray_cluster.get(replica.pid.remote())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    return kill_replica, killed


def as_clip(key: str, syn) -> Clip:
    return Clip(
        key,
        syn.frames,
        ClipMetadata(fps=syn.fps, source_video=f"synthetic-{syn.seed}", intrinsics=syn.intrinsics.astype(np.float64)),
        depth=syn.depth,
        ground_truth=GroundTruth(extrinsics=syn.extrinsics, depth=syn.depth, intrinsics=syn.intrinsics),
    )


@pytest.fixture(scope="session")
def synthetic_shards(tmp_path_factory):
    """Factory: `make(num_shards, clips_per_shard) -> (folder, {key: SyntheticClip})`, PNG frames at 96×128, T=8."""
    base = tmp_path_factory.mktemp("synthetic_shards")
    cache: dict = {}

    def make(num_shards: int = 2, clips_per_shard: int = 2, frame_format: str = "png"):
        name = f"s{num_shards}x{clips_per_shard}-{frame_format}"
        if name not in cache:
            folder = base / name
            clips = {}
            for s in range(num_shards):
                with ClipShardWriter(str(folder / f"shard-{s:06d}.tar"), frame_format=frame_format) as w:
                    for c in range(clips_per_shard):
                        key = f"clip{s:03d}_{c:02d}"
                        syn = render(seed=100 * s + c)
                        clips[key] = syn
                        w.write(as_clip(key, syn))
            cache[name] = (folder, clips)
        return cache[name]

    return make


@pytest.fixture(scope="session")
def provided_reference(ray_cluster, synthetic_shards, tmp_path_factory):
    """One fault-free provided-depth job over the 2x2 shards, run once for the session: test_pipeline's
    end-to-end run (it asserts on this output) and test_faults' clean reference for the killed replica
    (the same spec and shards). (spec dict, output folder, its JobSummary, {key: SyntheticClip})."""
    from jobs.spec import load_spec
    from service.runtime import run_job
    from tests.service.test_pipeline import provided_spec

    folder, clips = synthetic_shards(2, 2)
    out_dir = tmp_path_factory.mktemp("provided_reference") / "out"
    spec = provided_spec(f"{folder}/shard-{{000000..000001}}.tar", str(out_dir))
    return spec, out_dir, run_job(load_spec(spec)), clips


@pytest.fixture
def copy_dir(tmp_path):
    def copy(src: Path) -> Path:
        dst = tmp_path / src.name
        shutil.copytree(src, dst)
        return dst

    return copy
