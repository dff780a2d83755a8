"""Training data: sampling is a pure function of (seed, epoch, rank, step); batches follow the losses'
contract; online flows and masks reproduce the loss-parity fixture; bad clips are skipped with a reason."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from egomono4d.correspondence import query_grid
from egomono4d.geometry import unproject
from egomono4d.losses import batch_tensors, check_batch
from egomono4d.training.data import (
    InMemorySource,
    Prefetcher,
    PseudoLabelledClip,
    TrainDataConfig,
    TrainingData,
    collate,
)
from egomono4d.training.sampling import (
    SamplingConfig,
    epoch_permutation,
    global_indices,
    plan_sample,
    steps_per_epoch,
    subclip_indices,
)

H, W = 32, 48


def _synthetic_clip(key, seed, frames=12):
    rng = np.random.default_rng(seed)
    import cv2

    tex = cv2.resize(rng.uniform(0, 255, (12, 16, 3)).astype(np.float32), (W + 40, H + 8), interpolation=cv2.INTER_CUBIC)
    video = np.stack([tex[4:4 + H, 2 * t:2 * t + W] for t in range(frames)]).clip(0, 255).astype(np.uint8)
    depth = np.full((frames, H, W), 2.0, np.float32) + rng.uniform(0, 0.1)
    K = np.tile(np.array([[0.9, 0, 0.5], [0, 1.3, 0.5], [0, 0, 1]], np.float32), (frames, 1, 1))
    ones = np.ones((frames, H, W), bool)
    return PseudoLabelledClip(key, video, depth, K, ones, ones.copy())


def _data(n=6, **sampling):
    cfg = TrainDataConfig(sampling=SamplingConfig(**sampling), prefetch=2)
    return TrainingData(cfg, source=InMemorySource([_synthetic_clip(f"clip{i}", i) for i in range(n)]))


def test_sampling_is_a_pure_function_and_ranks_partition_the_epoch():
    cfg = SamplingConfig()
    a = plan_sample(cfg, seed=3, epoch=1, global_index=5, clip_index=2, num_frames=40)
    b = plan_sample(cfg, seed=3, epoch=1, global_index=5, clip_index=2, num_frames=40)
    assert a == b
    assert a != plan_sample(cfg, seed=3, epoch=2, global_index=5, clip_index=2, num_frames=40)
    np.testing.assert_array_equal(epoch_permutation(1, 0, 10), epoch_permutation(1, 0, 10))
    assert sorted(epoch_permutation(1, 0, 10)) == list(range(10))
    # 2 ranks x batch 3 x 2 steps: disjoint, covering the first 12 global indices
    seen = [g for step in range(2) for rank in range(2) for g in global_indices(rank, 2, step, 3)]
    assert sorted(seen) == list(range(12))
    assert steps_per_epoch(13, 2, 3) == 2


def test_subclip_intervals_and_span():
    rng = np.random.default_rng(0)
    intervals = set()
    for _ in range(300):
        idx = subclip_indices(rng, 20, 4, 4)
        steps = np.diff(idx)
        assert len(set(steps)) == 1 and 1 <= steps[0] <= 4 and idx[0] >= 0 and idx[-1] <= 19
        intervals.add(int(steps[0]))
    assert intervals == {1, 2, 3, 4}
    assert subclip_indices(rng, 7, 4, 4) in {(0, 2, 4, 6), (0, 1, 2, 3), (1, 2, 3, 4), (2, 3, 4, 5), (3, 4, 5, 6)}
    assert subclip_indices(rng, 2, 4, 4) == (0, 1, 1, 1)  # too short: the last frame repeats (reference)
    plan = plan_sample(SamplingConfig(span=20), 0, 0, 0, 0, num_frames=100)
    frames = [i for sub in plan.frame_indices for i in sub]
    assert max(frames) - min(frames) < 20  # both sub-clips inside one 20-frame segment
    flips = [plan_sample(SamplingConfig(), 0, 0, g, 0, 40) for g in range(600)]
    assert 0.25 < np.mean([p.flip for p in flips]) < 0.42 and 0.25 < np.mean([p.reverse for p in flips]) < 0.42


def test_batches_follow_the_loss_contract_and_are_deterministic():
    data = _data()
    batch, skipped = data.batch(seed=7, epoch=0, rank=1, world_size=2, step=0, batch_size=2)
    assert skipped == []
    assert check_batch(batch) == (4, 4, H, W, 35 * 35)
    assert batch.videos.dtype == torch.float32 and batch.targets.track_visibility.dtype == torch.bool
    assert float(batch.videos.min()) >= 0 and float(batch.videos.max()) <= 1
    again, _ = _data().batch(seed=7, epoch=0, rank=1, world_size=2, step=0, batch_size=2)  # a fresh process' view
    for key, value in batch_tensors(batch).items():
        assert torch.equal(value, batch_tensors(again)[key]), key
    other, _ = data.batch(seed=7, epoch=0, rank=0, world_size=2, step=0, batch_size=2)
    assert not torch.equal(batch.videos, other.videos)


def test_resumed_iteration_sees_the_same_batches():
    data = _data(n=8)
    with Prefetcher(data, seed=1, epoch=0, rank=0, world_size=1, batch_size=2) as loader:
        full = {step: batch for step, batch, _ in loader}
    assert sorted(full) == [0, 1, 2, 3]
    assert len(loader.wait_s) == 4 and loader.total_wait_s >= 0
    resumed = {step: batch for step, batch, _ in Prefetcher(_data(n=8), seed=1, epoch=0, rank=0, world_size=1,
                                                            batch_size=2, start_step=2)}  # fmt: skip
    assert sorted(resumed) == [2, 3]
    for step in (2, 3):
        for key, value in batch_tensors(full[step]).items():
            assert torch.equal(value, batch_tensors(resumed[step])[key])


def _rows(pair):
    """The two batch rows of one sample (its sub-clips through `collate`), each field as numpy."""
    fields = batch_tensors(collate([pair]))
    return [{k: v[r].numpy() for k, v in fields.items()} for r in (0, 1)]


def test_sub_clips_are_independent_and_augmented_together():
    data = _data(n=1, p_flip=1.0, p_reverse=0.0, jitter=0.0)
    clip = data.source.load("clip0")
    pair, plan, _ = data.sample(seed=0, epoch=0, global_index=0)
    row_a, row_b = _rows(pair)
    assert plan.flip
    for row, idx in zip((row_a, row_b), plan.frame_indices):
        expected = clip.frames[list(idx)][:, :, ::-1].transpose(0, 3, 1, 2) / np.float32(255)
        np.testing.assert_array_equal(row["videos"], expected.astype(np.float32))
        # prior points: the mirrored scene in the mirrored camera (cx -> 1 - cx): x -> -x, pixels mirrored
        depth = torch.from_numpy(clip.prior_depth[list(idx)].astype(np.float32))
        points = unproject(depth, torch.from_numpy(clip.prior_intrinsics[list(idx)]), normalized=True).numpy()
        np.testing.assert_allclose(row["prior_points"], points[:, :, ::-1] * np.array([-1, 1, 1], np.float32),
                                   rtol=1e-5, atol=1e-6)  # fmt: skip


def test_bad_clips_are_skipped_with_their_reason():
    clips = [_synthetic_clip(f"clip{i}", i) for i in range(4)]
    clips[1] = replace(clips[1], static=clips[1].static[:, :5])  # labels that do not fit the frames
    clips[2] = replace(clips[2], frames=clips[2].frames[:, :8, :8])  # too small for DIS (and mismatched)
    data = TrainingData(TrainDataConfig(), source=InMemorySource(clips))
    batch, skipped = data.batch(seed=0, epoch=0, rank=0, world_size=1, step=0, batch_size=4)
    assert batch.videos.shape[0] == 8  # every slot refilled
    reasons = dict(skipped)
    assert {"clip1", "clip2"} <= set(reasons)
    assert "static" in reasons["clip1"]
    broken = [replace(c, prior_intrinsics=c.prior_intrinsics * np.nan) for c in clips]
    with pytest.raises(RuntimeError, match="prior_intrinsics"):
        TrainingData(TrainDataConfig(), source=InMemorySource(broken)).batch(0, 0, 0, 1, 0, 1)


def test_online_flows_and_masks_reproduce_the_parity_fixture(parity_dir):
    fixture = np.load(parity_dir / "loss_parity.npz")
    videos = fixture["videos"][0]  # (4, 3, 144, 192) k/255
    frames = np.rint(videos.transpose(0, 2, 3, 1) * 255).astype(np.uint8)
    h, w = frames.shape[1:3]
    depth = fixture["prior_points"][0, ..., 2]
    K = np.tile(np.array([[0.8, 0, 0.5], [0, 0.8 * 192 / 144, 0.5], [0, 0, 1]], np.float32), (4, 1, 1))
    clip = PseudoLabelledClip("fixture", frames, depth, K, fixture["non_flying"][0], fixture["static_masks"][0])
    cfg = TrainDataConfig(sampling=SamplingConfig(span=None, p_flip=0, p_reverse=0, jitter=0))
    data = TrainingData(cfg, source=InMemorySource([clip]))
    pair, plan, _ = data.sample(seed=0, epoch=0, global_index=0)
    row, _ = _rows(pair)
    assert plan.frame_indices[0] == (0, 1, 2, 3)
    np.testing.assert_array_equal(row["videos"], videos)
    # DIS medium on the grey uint8 frames, normalized by (W, H): the fixture's flows exactly
    np.testing.assert_array_equal(row["flows_forward"], fixture["flows_forward"][0])
    np.testing.assert_array_equal(row["flows_backward"], fixture["flows_backward"][0])
    # the reference's photometric masks (the fixture used torch grid_sample)
    np.testing.assert_allclose(row["flows_forward_mask"], fixture["flows_forward_mask"][0], atol=1e-3)
    np.testing.assert_allclose(row["flows_backward_mask"], fixture["flows_backward_mask"][0], atol=1e-3)
    # prior points = the reference dataset's unproject of the depth with the normalized K
    np.testing.assert_allclose(row["prior_points"], fixture["prior_points"][0], rtol=1e-5, atol=1e-6)
    # the track grid is the fixture's frame-0 grid
    np.testing.assert_allclose(row["track_xy"][0], fixture["track_xy"][0, 0], atol=1e-6)
    np.testing.assert_allclose(query_grid(h, w, layout="linspace")[:, 0] / w, fixture["track_xy"][0, 0, :, 0], atol=1e-6)
    assert row["track_visibility"][0].all()


def test_shard_source_reads_clip_shards_and_side_car_labels(tmp_path):
    from egomono4d.io import Clip, ClipMetadata, ClipShardWriter
    from egomono4d.pseudolabel import LabelShardWriter, PseudoLabels

    clips = [_synthetic_clip(f"clip{i}", i, frames=8) for i in range(3)]
    shard = str(tmp_path / "shards" / "train-000000.tar")
    with ClipShardWriter(shard, frame_format="png") as writer:  # lossless: frames compare exactly
        for c in clips:
            writer.write(Clip(c.key, c.frames, ClipMetadata(fps=10.0)))
        writer.write(Clip("unlabelled", clips[0].frames, ClipMetadata(fps=10.0)))
    labels_root = (tmp_path / "labels").as_uri()  # any fsspec URL
    labels = LabelShardWriter(labels_root, "train-000000", spec_hash="test", input_url=shard)
    info = {"height": H, "width": W, "resize": "crop", "native_height": H, "native_width": W}
    for c in clips[:2]:
        labels.add(c.key, PseudoLabels(c.prior_depth.astype(np.float16), c.prior_intrinsics, c.non_flying,
                                       c.static, dict(info, num_frames=8)))  # fmt: skip
    labels.add_failure("clip2", "prior: no depth")
    labels.commit()

    data = TrainingData(TrainDataConfig(sampling=SamplingConfig(p_flip=0, p_reverse=0, jitter=0)), [shard], labels_root)
    assert data.source.keys == ["clip0", "clip1"] and data.num_clips == 2
    assert "no depth" in data.excluded["clip2"] and "no pseudo-labels" in data.excluded["unlabelled"]
    loaded = data.source.load("clip1")
    np.testing.assert_array_equal(loaded.frames, clips[1].frames)
    batch, skipped = data.batch(seed=0, epoch=0, rank=0, world_size=1, step=0, batch_size=2)
    assert skipped == [] and check_batch(batch)[0] == 4
