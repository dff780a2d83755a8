"""Training data: clips + their pseudo-labels → the training `WindowBatch` `egomono4d.losses.losses_on_batch` takes.

Pipeline per sample (`TrainingData.sample`), all randomness from `sampling.plan_sample` (a pure function
of seed, epoch and the sample's epoch-global index):
1. load the clip's frames (uint8, at the labels' resolution) and labels (`ClipSource`);
2. cut two sub-clips (`SamplePlan.frame_indices`), colour-jitter each, time-reverse / flip both
   (`augment.augment_pair`);
3. on the augmented frames: bidirectional flow (`egomono4d.correspondence`: DIS on CPU, or GMFlow on the
   configured device), the reference's photometric masks (1 − max_c |I_src − I_tgt(p + flow)|)^8 — the
   definition of `loss_parity.npz`'s `flows_*_mask` — and 35×35 tracks queried at frame 0 (the project's
   flow-chain tracker on those flows; grid at pixel positions linspace(0, W−1, 35) × linspace(0, H−1, 35),
   as the reference's CoTracker grid and the fixture);
4. rows 2k, 2k+1 of the batch = the two sub-clips of sample k, stacked straight into the model's input type
   (`collate` → `egomono4d.reconstruction.WindowBatch` with its `WindowTargets`); prior points =
   unproject(prior depth, prior K normalized) at the pixel centres.

Sources: `InMemorySource` (clips and labels as arrays: tests, notebooks) and `ShardSource` (webdataset clip
shards at any fsspec URL + the side-car labels of a `kind: pseudolabel` job, `egomono4d.pseudolabel.LabelStore`).
A clip that cannot be loaded, whose labels are missing or do not fit, or whose flow fails is *skipped*:
its (key, reason) is returned with the batch and the slot is refilled by the next clip of the epoch's
order (deterministically, so a rerun skips and refills identically).

`Prefetcher` runs `batch()` for the next steps in background threads (OpenCV and NumPy release the GIL)
and records how long the consumer waited for each batch (`wait_s`), so the trainer can report the data
loader's share of step time.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np
import torch

from ..correspondence import (
    FlowConfig,
    FlowResult,
    TrackConfig,
    get_flow_provider,
    get_track_provider,
    query_grid,
)
from ..correspondence.tracks import DEFAULT_TRACK_GRID
from ..geometry import unproject
from ..io.clip import GroundTruth
from ..reconstruction.windows import WindowBatch, WindowTargets
from .augment import SubClip, augment_pair
from .sampling import (
    SamplePlan,
    SamplingConfig,
    epoch_permutation,
    global_indices,
    plan_sample,
    steps_per_epoch,
)


@dataclass
class TrainDataConfig:
    """The training data section: sampling, flow, tracks, prefetching.

    sampling:      sub-clips, intervals and augmentation (`SamplingConfig`)
    flow:          online flow (`FlowConfig`: "dis" on CPU, or "gmflow" with weights and a device)
    tracker:       the 2D tracker (`TrackConfig`; "flow_chain" chains the flows computed above): its
                   `grid_size` × `grid_size` tracks (35, the reference) are queried at frame 0 on the
                   `linspace` layout of `egomono4d.correspondence.query_grid` (the one track-grid rule)
    prefetch:      batches prepared ahead of the consumer (0 = none, `batch()` runs in the caller)
    workers:       threads preparing batches
    max_attempts:  clips tried for one sample slot before the batch fails (a failed clip is skipped and
                   the slot refilled by the next clip in the epoch's order)
    clip_cache:    decoded clips kept in memory (a clip is decoded once for its nearby samples)
    """

    name: Literal["clips"] = "clips"
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    tracker: TrackConfig = field(default_factory=lambda: TrackConfig(name="flow_chain", grid_size=DEFAULT_TRACK_GRID))
    prefetch: int = 2
    workers: int = 1
    max_attempts: int = 8
    clip_cache: int = 4

    def __post_init__(self) -> None:
        if self.tracker.grid_size < 1:
            raise ValueError(f"data.tracker.grid_size must be >= 1, got {self.tracker.grid_size}")
        if self.prefetch < 0 or self.workers < 1 or self.max_attempts < 1 or self.clip_cache < 0:
            raise ValueError(
                "data: prefetch >= 0, workers >= 1, max_attempts >= 1 and clip_cache >= 0 required, got "
                f"{self.prefetch}, {self.workers}, {self.max_attempts}, {self.clip_cache}"
            )


# ------------------------------------------------------------------------------------------------ sources


@dataclass
class PseudoLabelledClip:
    """One clip's frames and pseudo-labels at the labels' resolution (T frames, H×W).

    frames: (T, H, W, 3) uint8 RGB; prior_depth (T, H, W) z-depth (float16/32); prior_intrinsics (T, 3, 3)
    **normalized**; non_flying, static (T, H, W) bool or {0, 1} (static: 1 = not moving by itself);
    ground_truth: optional `egomono4d.io.GroundTruth` at the labels' resolution (pixel K; synthetic clips,
    RGB-D rigs with poses) — never used by the losses, only by validation's metrics.
    """

    key: str
    frames: np.ndarray
    prior_depth: np.ndarray
    prior_intrinsics: np.ndarray
    non_flying: np.ndarray
    static: np.ndarray
    ground_truth: GroundTruth | None = None

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def validate(self) -> PseudoLabelledClip:
        """Raise ValueError naming the array when shapes disagree or values are unusable."""
        if self.frames.ndim != 4 or self.frames.shape[-1] != 3 or self.frames.dtype != np.uint8:
            raise ValueError(f"{self.key}: frames must be (T, H, W, 3) uint8, got {self.frames.shape} {self.frames.dtype}")
        t, h, w = self.frames.shape[:3]
        for name, shape in (
            ("prior_depth", (t, h, w)),
            ("prior_intrinsics", (t, 3, 3)),
            ("non_flying", (t, h, w)),
            ("static", (t, h, w)),
        ):
            got = tuple(np.shape(getattr(self, name)))
            if got != shape:
                raise ValueError(f"{self.key}: pseudo-label {name} has shape {got}, the frames need {shape}")
        if not np.isfinite(self.prior_intrinsics).all() or (self.prior_intrinsics[:, 0, 0] <= 0).any():
            raise ValueError(f"{self.key}: prior_intrinsics must be finite with positive focal lengths")
        if not np.isfinite(np.asarray(self.prior_depth, dtype=np.float32)).all():
            raise ValueError(f"{self.key}: prior_depth contains NaN or infinite values")
        if self.ground_truth is not None:
            self.ground_truth.validate(self.key, t, h, w)
        return self


class ClipSource(Protocol):
    """Clips by index: `keys` (fixed order) and `load(key) -> PseudoLabelledClip` (raises with a reason on failure)."""

    keys: list[str]

    def load(self, key: str) -> PseudoLabelledClip: ...


class InMemorySource:
    """Clips and labels held as arrays (tests, notebooks): `InMemorySource([PseudoLabelledClip, ...])`."""

    def __init__(self, clips: list[PseudoLabelledClip]) -> None:
        self._clips = {c.key: c for c in clips}
        if len(self._clips) != len(clips):
            raise ValueError("InMemorySource: clip keys must be unique")
        self.keys = [c.key for c in clips]

    def load(self, key: str) -> PseudoLabelledClip:
        return self._clips[key].validate()


class ShardSource:
    """Clip shards (webdataset tars, any fsspec URL) + the side-car labels of a pseudo-label job.

    Only clips with committed labels are listed (`keys`); the others are in `excluded` with the reason
    (labelling failed, or no labels). Frames are decoded to the labels' resolution with the labels'
    resize mode (`Preprocessing.to_resolution`).
    """

    def __init__(self, shards: list[str], labels_url: str, limits=None) -> None:
        from ..io import ClipLimits, list_shard
        from ..pseudolabel import LabelStore

        self.limits = limits or ClipLimits()
        self.store = LabelStore(labels_url)
        self._refs: dict[str, tuple[str, object]] = {}
        self.excluded: dict[str, str] = {}
        self.keys = []
        for url in shards:
            for ref in list_shard(url, self.limits):
                if ref.key in self._refs:
                    raise ValueError(f"clip key {ref.key!r} appears in two shards ({self._refs[ref.key][0]}, {url})")
                self._refs[ref.key] = (url, ref)
                if ref.key in self.store:
                    self.keys.append(ref.key)
                else:
                    reason = self.store.failed.get(ref.key, "no pseudo-labels for this clip")
                    self.excluded[ref.key] = f"labels: {reason}"

    def load(self, key: str) -> PseudoLabelledClip:
        from ..io import load_sample
        from ..io.preprocess import Preprocessing

        labels = self.store.get(key)
        info = labels.info
        out_hw = (int(info["height"]), int(info["width"]))
        mode = info.get("resize", "crop")
        url, ref = self._refs[key]
        clip = load_sample(url, ref, self.limits, resize=lambda hw: Preprocessing.to_resolution(hw, out_hw, mode))
        if clip.num_frames != labels.num_frames:
            raise ValueError(f"{key}: the clip has {clip.num_frames} frames, its pseudo-labels {labels.num_frames}")
        return PseudoLabelledClip(
            key, clip.frames, labels.prior_depth, labels.prior_intrinsics, labels.non_flying, labels.static,
            ground_truth=_ground_truth(clip, out_hw, mode),
        ).validate()


def _ground_truth(clip, out_hw: tuple[int, int], mode: str) -> GroundTruth | None:
    """The clip's `{key}.gt.npz` (native resolution) brought to the labels' resolution like its frames:
    depth nearest-neighbour resized + cropped, pixel intrinsics (T, 3, 3) resized/cropped."""
    from ..io.preprocess import Preprocessing

    gt = clip.ground_truth
    if gt is None or (gt.depth is None and gt.extrinsics is None):
        return None
    native = tuple(clip.native_hw or clip.frames.shape[1:3])
    pre = Preprocessing.to_resolution(native, out_hw, mode)
    t = clip.num_frames
    depth = None if gt.depth is None else np.stack([pre.depth(np.asarray(d, np.float32)) for d in gt.depth])
    K = None
    if gt.intrinsics is not None:
        k = np.asarray(gt.intrinsics, np.float64)
        k = np.broadcast_to(k, (t, 3, 3)) if k.ndim == 2 else k
        K = pre.intrinsics(np.ascontiguousarray(k), native)
    E = None if gt.extrinsics is None else np.asarray(gt.extrinsics, np.float64)
    return GroundTruth(extrinsics=E, depth=depth, intrinsics=K)


# ------------------------------------------------------------------------------------------------ samples


def cut_subclip(clip: PseudoLabelledClip, indices: tuple[int, ...]) -> SubClip:
    """The frames `indices` of a clip as a `SubClip` (float32 labels)."""
    idx = np.asarray(indices, dtype=np.int64)
    return SubClip(
        frames=np.ascontiguousarray(clip.frames[idx]),
        prior_depth=np.asarray(clip.prior_depth[idx], dtype=np.float32),
        prior_intrinsics=np.asarray(clip.prior_intrinsics[idx], dtype=np.float32),
        non_flying=np.asarray(clip.non_flying[idx], dtype=np.float32),
        static=np.asarray(clip.static[idx], dtype=np.float32),
        indices=idx,
    )


class Correspondences:
    """Flows (+ photometric masks) and frame-0 tracks of augmented sub-clips (built once per worker)."""

    def __init__(self, cfg: TrainDataConfig) -> None:
        self.cfg = cfg
        self._flow = get_flow_provider(cfg.flow)
        self._tracker = get_track_provider(replace(cfg.tracker, flow=cfg.flow))
        self._lock = threading.Lock()  # DIS objects and GMFlow are not shared across threads safely

    def __call__(self, clip: SubClip) -> SubClip:
        _, h, w = clip.shape
        with self._lock:
            flows: FlowResult = self._flow.compute(clip.frames)
        tracks = self._tracker.track(
            clip.frames, queries=query_grid(h, w, self.cfg.tracker.grid_size, layout="linspace"), query_frames=0,
            flows=flows,
        )
        return replace(clip, flows=flows, tracks=tracks)


def _prior_points(clip: SubClip) -> np.ndarray:
    """(F, H, W, 3) float32 camera-space points of the prior: unproject(prior depth, normalized prior K)."""
    depth = torch.from_numpy(np.ascontiguousarray(clip.prior_depth, dtype=np.float32))
    K = torch.from_numpy(np.ascontiguousarray(clip.prior_intrinsics, dtype=np.float32))
    return unproject(depth, K, normalized=True).numpy().astype(np.float32)


def collate(samples: list[tuple[SubClip, SubClip]]) -> WindowBatch:
    """Samples (pairs of sub-clips with flows and tracks) → the training `WindowBatch` (the model's input type,
    with `targets`); sample k fills rows 2k and 2k+1 (camera-consistency pairs). float32 CPU tensors (videos in
    [0, 1], flows and tracks normalized by (W, H)), `track_visibility` bool."""
    if not samples:
        raise ValueError("collate: no samples")
    clips = [clip for pair in samples for clip in pair]
    if any(c.flows is None or c.tracks is None for c in clips):
        raise ValueError("collate: a sub-clip has no flows/tracks (run Correspondences first)")
    shapes = {c.shape for c in clips}
    if len(shapes) != 1:
        raise ValueError(f"collate: sub-clips differ in shape {sorted(shapes)}; batch clips of one resolution")
    n_tracks = {c.tracks.spans.num_tracks for c in clips}
    if len(n_tracks) != 1:
        raise ValueError(f"collate: sub-clips have different track counts {sorted(n_tracks)}")
    frames, h, w = clips[0].shape
    size = np.array([w, h], dtype=np.float32)

    def stack(per_clip) -> torch.Tensor:
        return torch.from_numpy(np.stack([per_clip(c) for c in clips]))

    return WindowBatch(
        windows=[(0, frames)] * len(clips),
        videos=stack(lambda c: np.ascontiguousarray(c.frames.transpose(0, 3, 1, 2), dtype=np.float32) / np.float32(255.0)),
        flows_forward=stack(lambda c: (c.flows.forward / size).astype(np.float32)),
        flows_backward=stack(lambda c: (c.flows.backward / size).astype(np.float32)),
        targets=WindowTargets(
            flows_forward_mask=stack(lambda c: c.flows.forward_photometric.astype(np.float32)),
            flows_backward_mask=stack(lambda c: c.flows.backward_photometric.astype(np.float32)),
            prior_points=stack(_prior_points),
            non_flying=stack(lambda c: c.non_flying.astype(np.float32)),
            static_masks=stack(lambda c: c.static.astype(np.float32)),
            track_xy=stack(lambda c: (c.tracks.positions / size).astype(np.float32)),
            track_visibility=stack(lambda c: c.tracks.visible.astype(bool)),
        ),
    )


# ------------------------------------------------------------------------------------------------ dataset


class TrainingData:
    """The training set: `batch(seed, epoch, rank, world_size, step, batch_size) -> (batch, skipped)`.

    `TrainingData(cfg, shards=[...], labels_url=...)` over shards, or `TrainingData(cfg, source=...)`.
    `batch` is the training `WindowBatch` (`collate`) with 2·batch_size rows; `skipped` lists the (key, reason)
    of clips that failed while filling it. Deterministic: the same
    arguments give the same batch (and the same skips) in any process.
    """

    def __init__(
        self,
        cfg: TrainDataConfig | None = None,
        shards: list[str] | None = None,
        labels_url: str | None = None,
        *,
        source: ClipSource | None = None,
    ) -> None:
        self.cfg = cfg or TrainDataConfig()
        if source is None:
            if not shards or labels_url is None:
                raise ValueError("TrainingData needs shards and labels_url, or a source")
            source = ShardSource(list(shards), labels_url)
        self.source = source
        self.excluded: dict[str, str] = dict(getattr(source, "excluded", {}))
        self._correspondences = Correspondences(self.cfg)
        self._cache: OrderedDict[str, PseudoLabelledClip] = OrderedDict()
        self._failed: dict[str, str] = {}
        self._lock = threading.Lock()

    @property
    def num_clips(self) -> int:
        return len(self.source.keys)

    def steps_per_epoch(self, world_size: int, batch_size: int) -> int:
        return steps_per_epoch(self.num_clips, world_size, batch_size)

    def _load(self, key: str) -> PseudoLabelledClip:
        with self._lock:
            if key in self._failed:
                raise ValueError(self._failed[key])
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        try:
            clip = self.source.load(key)
        except Exception as exc:
            reason = f"{type(exc).__name__}: {exc}"
            with self._lock:
                self._failed[key] = reason
            raise
        with self._lock:
            if self.cfg.clip_cache > 0:
                self._cache[key] = clip
                while len(self._cache) > self.cfg.clip_cache:
                    self._cache.popitem(last=False)
        return clip

    def ground_truth(self, clip_index: int) -> GroundTruth | None:
        """The ground truth of clip `clip_index` (None when it has none or cannot be loaded)."""
        try:
            return self._load(self.source.keys[clip_index]).ground_truth
        except Exception:  # a clip that fails to load is skipped by `sample` with its reason
            return None

    def build(self, clip: PseudoLabelledClip, plan: SamplePlan) -> tuple[SubClip, SubClip]:
        """The two sub-clips of one planned sample (augmented, with flows and tracks): rows 2k, 2k+1 of a batch."""
        subs = tuple(cut_subclip(clip, idx) for idx in plan.frame_indices)
        subs = augment_pair(subs, plan.jitter, plan.reverse, plan.flip)
        return self._correspondences(subs[0]), self._correspondences(subs[1])

    def sample(
        self, seed: int, epoch: int, global_index: int
    ) -> tuple[tuple[SubClip, SubClip], SamplePlan, list[tuple[str, str]]]:
        """The sub-clip pair of the epoch-global sample `global_index`, its plan, and the clips skipped on the way."""
        n = self.num_clips
        if n == 0:
            raise ValueError("training data: no clips with pseudo-labels")
        order = epoch_permutation(seed, epoch, n)
        skipped: list[tuple[str, str]] = []
        for attempt in range(min(self.cfg.max_attempts, n)):
            clip_index = int(order[(global_index + attempt) % n])
            key = self.source.keys[clip_index]
            try:
                clip = self._load(key)
                plan = plan_sample(self.cfg.sampling, seed, epoch, global_index, clip_index, clip.num_frames, attempt)
                return self.build(clip, plan), plan, skipped
            except Exception as exc:  # one bad clip never fails the run: skip it with its reason
                reason = self._failed.get(key) or f"{type(exc).__name__}: {exc}"
                with self._lock:
                    self._failed.setdefault(key, reason)
                skipped.append((key, reason))
        raise RuntimeError(
            f"training data: {len(skipped)} clips in a row failed for sample {global_index} of epoch {epoch}: "
            + "; ".join(f"{k}: {r}" for k, r in skipped)
        )

    def batch(
        self, seed: int, epoch: int, rank: int, world_size: int, step: int, batch_size: int
    ) -> tuple[WindowBatch, list[tuple[str, str]]]:
        """The batch of (rank, step): batch_size samples → 2·batch_size rows; and the skipped clips."""
        samples, skipped = [], []
        for g in global_indices(rank, world_size, step, batch_size):
            pair, _, skips = self.sample(seed, epoch, g)
            samples.append(pair)
            skipped.extend(skips)
        return collate(samples), skipped


class Prefetcher:
    """Iterate `(step, batch, skipped)` for steps [start_step, stop_step) of one epoch, prepared ahead.

    `cfg.prefetch` batches are in flight on `cfg.workers` threads; `wait_s` holds, per yielded batch, the
    seconds the consumer waited for it (0 when it was ready), `total_wait_s` their sum. Call `close()`
    (or use it as a context manager) to stop early.
    """

    def __init__(
        self,
        data: TrainingData,
        *,
        seed: int,
        epoch: int,
        rank: int,
        world_size: int,
        batch_size: int,
        start_step: int = 0,
        stop_step: int | None = None,
    ) -> None:
        self.data = data
        self.args = (seed, epoch, rank, world_size)
        self.batch_size = batch_size
        self.start = start_step
        self.stop = data.steps_per_epoch(world_size, batch_size) if stop_step is None else stop_step
        self.wait_s: list[float] = []
        self._pool = ThreadPoolExecutor(max_workers=data.cfg.workers, thread_name_prefix="egomono4d-data")
        self._futures: OrderedDict[int, Future] = OrderedDict()
        self._next = start_step

    @property
    def total_wait_s(self) -> float:
        return float(sum(self.wait_s))

    def _submit(self) -> None:
        while self._next < self.stop and len(self._futures) < max(1, self.data.cfg.prefetch):
            step = self._next
            self._futures[step] = self._pool.submit(self.data.batch, *self.args, step, self.batch_size)
            self._next += 1

    def __iter__(self) -> Iterator[tuple[int, WindowBatch, list[tuple[str, str]]]]:
        if self.data.cfg.prefetch == 0:  # no read-ahead: the consumer waits for every batch in full
            for step in range(self.start, self.stop):
                began = time.perf_counter()
                batch, skipped = self.data.batch(*self.args, step, self.batch_size)
                self.wait_s.append(time.perf_counter() - began)
                yield step, batch, skipped
            return
        try:
            self._submit()
            while self._futures:
                step, future = self._futures.popitem(last=False)
                began = time.perf_counter()
                batch, skipped = future.result()
                self.wait_s.append(time.perf_counter() - began)
                self._submit()
                yield step, batch, skipped
        finally:
            self.close()

    def close(self) -> None:
        for future in self._futures.values():
            future.cancel()
        self._futures.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
