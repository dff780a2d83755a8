"""Job kinds: what differs between a reconstruct job and a pseudo-label job, said once.

The runtime (`service.runtime`: Ray-free scheduler, driver, replicas, committers, the sink's lease,
manifests, quarantine, retries, clip-level isolation, resume, metrics) is shared by every kind; a kind
says only

    spec type        `ReconstructJob` | `PseudoLabelJob` (its `kind:` field picks it: `get_kind(spec)`)
    identity         `spec_hash(spec)`, `provenance(spec)` (job.json, every manifest)
    prepare          one sample -> a prepared clip (decode [+ flow on CPU]) or its `ClipFailure`, in a CPU task;
                     `units(prepared)` is what the scheduler batches (windows | frames), up to `scheduler_batch`
    worker           built once per replica (`build_worker(spec)`): `process(list[prepared]) -> list[out | ClipFailure]`
                     (reconstruct: windows -> `CompactWindows`; pseudolabel: prior [+ flow on GPU] -> `PriorOutput`)
    finish           (prepared, out) -> (result, row) or a failure row, in a CPU task
                     (reconstruct: `ClipResult` + `clips` row; pseudolabel: `PseudoLabels` + {"key", "status"})
    writer           `open_writer(sink, shard_id, ...)` with add_clip / add_failure / commit / abort
                     (reconstruct: the Parquet `ShardOutputWriter`; pseudolabel: the side-car `LabelShardWriter`,
                     both committed by the sink's `ShardAttempt` protocol, manifest last)
    metrics          the names of its clip/shard counters and their extra tags

A new kind is one subclass + one registry entry (flowmap style: `name: Literal`, `KINDS`, `get_kind`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from egomono4d.io import ClipFailure


class JobKind:
    """The per-kind part of a job (see the module doc). Subclasses set `name` and `spec_type`."""

    name: ClassVar[str]
    spec_type: ClassVar[type]
    # DriverMetrics attribute -> (metric name, description, tag keys); absent: the runtime's default
    metric_names: ClassVar[dict[str, tuple[str, str, tuple[str, ...]]]] = {}

    def spec_hash(self, spec) -> str:
        raise NotImplementedError

    def provenance(self, spec) -> dict:
        raise NotImplementedError

    def scheduler_batch(self, spec) -> int:
        """`SchedulerConfig.batch_windows`: units (`units(prepared)`) gathered into one replica call."""
        raise NotImplementedError

    def prepare(self, spec, shard_id: str, url: str, ref, correspond: bool):
        raise NotImplementedError

    def units(self, prepared) -> int:
        raise NotImplementedError

    def build_worker(self, spec):
        raise NotImplementedError

    def finish(self, spec, hash_: str, prepared, out):
        raise NotImplementedError

    def failure_row(self, hash_: str, failed: ClipFailure, spec, shard_id: str | None = None) -> dict:
        raise NotImplementedError

    def writer_options(self, spec) -> dict:
        """Small, picklable arguments the committer passes to `open_writer` (besides sink/shard/url/fingerprint)."""
        return {}

    def open_writer(self, sink, shard_id: str, *, input_url: str, fingerprint: str, **options):
        raise NotImplementedError

    def num_frames(self, result) -> int:
        raise NotImplementedError

    def metric_tags(self, spec) -> dict[str, str]:
        return {}


# ----------------------------------------------------------------------------- reconstruct


class ReconstructKind(JobKind):
    """`kind: reconstruct`: windows -> network (replica) -> stitched `ClipResult` -> Parquet tables."""

    name: ClassVar[Literal["reconstruct"]] = "reconstruct"

    @property
    def spec_type(self):  # type: ignore[override]
        from jobs.spec import ReconstructJob

        return ReconstructJob

    def spec_hash(self, spec) -> str:
        from jobs.spec import spec_hash

        return spec_hash(spec)

    def provenance(self, spec) -> dict:
        from jobs.spec import provenance

        return provenance(spec)

    def scheduler_batch(self, spec) -> int:
        return spec.model.batch_windows

    def prepare(self, spec, shard_id, url, ref, correspond):
        from service import stages

        out = stages.decode_stage(spec, shard_id, url, ref)
        return stages.correspond_stage(spec, out) if correspond else out

    def units(self, prepared) -> int:
        return len(prepared.windows)

    def build_worker(self, spec):
        from service.runtime.replica import ReconstructWorker

        return ReconstructWorker(spec)

    def finish(self, spec, hash_, prepared, out):
        from service import stages

        if isinstance(out, ClipFailure):
            return stages.failure_row(hash_, out, spec, shard_id=prepared.shard_id)
        try:
            return stages.finish_stage(spec, hash_, prepared, out)
        except Exception as exc:
            failed = stages.clip_failure(prepared.shard_id, prepared.key,
                                         f"reconstruction: {stages.describe_exception(exc)['error']}", prepared.metadata)
            return stages.failure_row(hash_, failed, spec)

    def failure_row(self, hash_, failed, spec, shard_id=None) -> dict:
        from service import stages

        return stages.failure_row(hash_, failed, spec, shard_id=shard_id)

    def writer_options(self, spec) -> dict:
        return {"depth_units": spec.depth_units, "include_points": spec.products.points}

    def open_writer(self, sink, shard_id, *, input_url, fingerprint, **options):
        return sink.shard_writer(shard_id, input_url=input_url, fingerprint=fingerprint, **options)

    def num_frames(self, result) -> int:
        return int(result.depths.shape[0])


# ----------------------------------------------------------------------------- pseudolabel


@dataclass
class PreparedLabelClip:
    """One clip at the label resolution H×W, ready for the prior.

    frames (T, H, W, 3) uint8; depth (T, H, W) float32 metres | None (the clip's own, `provided` prior);
    K_pixels (3, 3) pixel intrinsics at H×W | None; dynamic (T, H, W) bool | None (supplied
    `{key}.dynamic.npy`, True = dynamic); flows: `FlowResult` (pixels) | None; native_hw: stored size."""

    shard_id: str
    key: str
    frames: np.ndarray
    native_hw: tuple[int, int]
    depth: np.ndarray | None = None
    K_pixels: np.ndarray | None = None
    dynamic: np.ndarray | None = None
    flows: Any = None
    metadata: Any = None
    timings: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])


@dataclass
class PriorOutput:
    """The replica's answer for one clip: depth (T, H, W) float32 z-depth, intrinsics (T, 3, 3) normalized;
    flows when the flow ran on the replica (`flow.device: cuda`)."""

    depth: np.ndarray
    intrinsics: np.ndarray
    prior: str
    flows: Any = None
    prior_s: float = 0.0


def _pseudolabel_row(key: str, status: str, error: str | None = None) -> dict:
    return {"key": key, "status": status, "error": error}


class PseudoLabelKind(JobKind):
    """`kind: pseudolabel`: decode (+ flow) -> prior on a replica -> masks -> side-car label tar."""

    name: ClassVar[Literal["pseudolabel"]] = "pseudolabel"
    metric_names: ClassVar[dict] = {
        "clips": ("egomono4d_pseudolabel_clips", "pseudo-labelled clips", ("status", "job")),
        "shards": ("egomono4d_pseudolabel_shards", "pseudo-label shards", ("status", "job")),
    }

    @property
    def spec_type(self):  # type: ignore[override]
        from jobs.pseudolabel import PseudoLabelJob

        return PseudoLabelJob

    def spec_hash(self, spec) -> str:
        from jobs.pseudolabel import pseudolabel_hash

        return pseudolabel_hash(spec)

    def provenance(self, spec) -> dict:
        from jobs.pseudolabel import pseudolabel_provenance

        return pseudolabel_provenance(spec)

    def scheduler_batch(self, spec) -> int:
        return spec.prior.batch_frames  # frames of several clips per prior forward

    def metric_tags(self, spec) -> dict[str, str]:
        return {"job": spec.name}

    @staticmethod
    def flow(spec):
        """The shared flow builder (`service.stages.flow_provider`): GMFlow from `flow.weights`, else from
        `model.checkpoint` (a released checkpoint), exactly as a reconstruct job builds it."""
        from service.stages import flow_provider

        return flow_provider(spec.flow, spec.model.checkpoint)

    def prepare(self, spec, shard_id, url, ref, correspond):
        """Decode straight to the label resolution (sizes checked from headers first); `provided` needs the
        clip's depth and intrinsics (a clip without them fails here, before any replica work)."""
        from egomono4d.io import ClipValidationError
        from egomono4d.io.preprocess import Preprocessing
        from egomono4d.io.shard_codec import load_sample
        from service.stages import limits_of

        t0 = time.perf_counter()
        r = spec.resolution
        try:
            clip = load_sample(url, ref, limits_of(spec),
                               resize=lambda hw: Preprocessing.to_resolution(hw, (r.height, r.width), r.resize))
        except (ClipValidationError, ValueError) as exc:
            return ClipFailure.from_exception(ref.key, exc, stage="decode", shard_id=shard_id)
        key = clip.key
        if spec.prior.source == "provided":
            problem = None
            if clip.depth is None:
                problem = f"{key}: prior.source='provided' but the clip has no {key}.depth.npy"
            elif clip.intrinsics is None:
                problem = f"{key}: prior.source='provided' but {key}.json has no intrinsics"
            if problem:
                return ClipFailure(key, f"labels: {problem}", shard_id=shard_id, metadata=clip.metadata, stage="decode")
        prepared = PreparedLabelClip(
            shard_id=shard_id, key=key, frames=clip.frames, native_hw=tuple(clip.native_hw or clip.frames.shape[1:3]),
            depth=clip.depth if spec.prior.source == "provided" else None, K_pixels=clip.intrinsics,
            dynamic=clip.dynamic, metadata=clip.metadata, timings={"decode_s": time.perf_counter() - t0},
        )  # fmt: skip
        if correspond:
            return self.correspond(spec, prepared)
        return prepared

    def correspond(self, spec, prepared: PreparedLabelClip):
        if spec.static.method != "epipolar" or spec.flow.name == "none":
            return prepared
        t0 = time.perf_counter()
        try:
            prepared.flows = self.flow(spec).compute(prepared.frames)
        except ValueError as exc:
            return ClipFailure.from_exception(prepared.key, exc, stage="correspond", shard_id=prepared.shard_id,
                                              metadata=prepared.metadata)
        prepared.timings["flow_s"] = time.perf_counter() - t0
        return prepared

    def units(self, prepared) -> int:
        return prepared.num_frames

    def build_worker(self, spec):
        from service.runtime.replica import PriorWorker

        return PriorWorker(spec, self)

    def finish(self, spec, hash_, prepared, out):
        """prior + flow -> `PseudoLabels` (non-flying, static) and its row; any error: the clip's failure row."""
        from egomono4d.pseudolabel import make_labels
        from service import stages

        if isinstance(out, ClipFailure):
            return self.failure_row(hash_, out, spec, shard_id=prepared.shard_id)
        t0 = time.perf_counter()
        flows = prepared.flows if prepared.flows is not None else out.flows
        try:
            labels = make_labels(prepared.frames, out.depth, out.intrinsics, flows, prepared.dynamic,
                                 key=prepared.key, config=spec.static)
        except Exception as exc:
            reason = f"labels: {stages.describe_exception(exc)['error']}"
            return _pseudolabel_row(prepared.key, "failed", ClipFailure(prepared.key, reason).reason)
        labels.info.update(
            resize=spec.resolution.resize, native_height=int(prepared.native_hw[0]),
            native_width=int(prepared.native_hw[1]), prior=out.prior, supplied_dynamic=prepared.dynamic is not None,
            timings={**prepared.timings, "prior_s": out.prior_s, "masks_s": time.perf_counter() - t0},
        )  # fmt: skip
        return labels, _pseudolabel_row(prepared.key, "ok")

    def failure_row(self, hash_, failed, spec, shard_id=None) -> dict:
        return _pseudolabel_row(failed.key, "failed", failed.reason)

    def open_writer(self, sink, shard_id, *, input_url, fingerprint, **options):
        from egomono4d.pseudolabel import LabelShardWriter

        return LabelShardWriter(sink.root, shard_id, spec_hash=sink.spec_hash, input_url=input_url,
                                fingerprint=fingerprint, sink=sink)

    def num_frames(self, result) -> int:
        return result.num_frames


KINDS: dict[str, JobKind] = {k.name: k for k in (ReconstructKind(), PseudoLabelKind())}


def kind_named(name: str) -> JobKind:
    try:
        return KINDS[name]
    except KeyError:
        raise ValueError(f"unknown job kind {name!r}; expected one of {sorted(KINDS)}") from None


def get_kind(spec) -> JobKind:
    """The kind of a spec (its `kind` field; a spec without one is a reconstruct spec)."""
    kind = kind_named(getattr(spec, "kind", "reconstruct"))
    if not isinstance(spec, kind.spec_type):
        raise TypeError(f"spec of kind {kind.name!r} is a {type(spec).__name__}, expected {kind.spec_type.__name__}")
    return kind
