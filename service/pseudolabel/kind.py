"""The `kind: pseudolabel` job kind (`service.runtime.kinds.JobKind`): decode (+ flow) -> prior on a replica
-> masks -> side-car label tar. `prepare` hands the replica a `PreparedClip`, the replica
(`service.pseudolabel.worker.PriorWorker`) answers a `PriorOutput` (`service.pseudolabel.records`)."""

from __future__ import annotations

import dataclasses
import time
from typing import ClassVar, Literal

from egomono4d.io import ClipFailure, ClipValidationError
from egomono4d.io.preprocess import Preprocessing
from egomono4d.io.shard_codec import load_sample
from egomono4d.pseudolabel import LabelShardWriter, make_labels
from service.runtime.errors import describe_exception
from service.runtime.kinds import JobKind, limits_of
from service.runtime.metrics import MetricSpec
from service.runtime.records import PreparedClip


def _spec():
    import jobs.pseudolabel  # the spec imports jobs.spec, whose configs live beside their torch code (flow)

    return jobs.pseudolabel


def _pseudolabel_row(key: str, status: str, error: str | None = None) -> dict:
    return {"key": key, "status": status, "error": error}


class PseudoLabelKind(JobKind):
    """`kind: pseudolabel`: decode (+ flow) -> prior on a replica -> masks -> side-car label tar."""

    name: ClassVar[Literal["pseudolabel"]] = "pseudolabel"
    metric_names: ClassVar[dict[str, MetricSpec]] = {
        "clips": MetricSpec("egomono4d_pseudolabel_clips", "counter", "pseudo-labelled clips", ("status", "job")),
        "shards": MetricSpec("egomono4d_pseudolabel_shards", "counter", "pseudo-label shards", ("status", "job")),
    }

    @property
    def spec_type(self) -> type:
        return _spec().PseudoLabelJob

    def spec_hash(self, spec) -> str:
        return _spec().pseudolabel_hash(spec)

    def provenance(self, spec) -> dict:
        return _spec().pseudolabel_provenance(spec)

    def scheduler_batch(self, spec) -> int:
        return spec.prior.batch_frames  # frames of several clips per prior forward

    def metric_tags(self, spec) -> dict[str, str]:
        return {"job": spec.name}

    @staticmethod
    def flow(spec):
        """The shared flow builder (`service.runtime.providers.flow_provider`): GMFlow from `flow.weights`, else
        from `model.checkpoint` (a released checkpoint), exactly as a reconstruct job builds it."""
        from service.runtime.providers import flow_provider  # torch: not among a committer's imports

        return flow_provider(spec.flow, spec.model.checkpoint)

    def prepare(self, spec, shard_id, url, ref, correspond):
        """Decode straight to the label resolution (sizes checked from headers first); `provided` needs the
        clip's depth and intrinsics (a clip without them fails here, before any replica work)."""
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
        # the clip travels as decoded, less what the job does not read: the ground truth, and the depth unless
        # the prior is the clip's own (`provided`)
        depth = clip.depth if spec.prior.source == "provided" else None
        prepared = PreparedClip(shard_id=shard_id, clip=dataclasses.replace(clip, depth=depth, ground_truth=None),
                                timings={"decode_s": time.perf_counter() - t0})  # fmt: skip
        if correspond:
            return self.correspond(spec, prepared)
        return prepared

    def correspond(self, spec, prepared: PreparedClip):
        if spec.static.method != "epipolar" or spec.flow.name == "none":
            return prepared
        t0 = time.perf_counter()
        try:
            prepared.flows = self.flow(spec).compute(prepared.clip.frames)
        except ValueError as exc:
            return ClipFailure.from_exception(prepared.key, exc, stage="correspond", shard_id=prepared.shard_id,
                                              metadata=prepared.clip.metadata)
        prepared.timings["flow_s"] = time.perf_counter() - t0
        return prepared

    def units(self, prepared) -> int:
        return prepared.num_frames

    def build_worker(self, spec):
        from service.pseudolabel.worker import PriorWorker  # the prior's model loads in the replica only

        return PriorWorker(spec, self)

    def finish(self, spec, hash_, prepared, out):
        """prior + flow -> `PseudoLabels` (non-flying, static) and its row; any error: the clip's failure row."""
        if isinstance(out, ClipFailure):
            return self.failure_row(hash_, out, spec, shard_id=prepared.shard_id)
        t0 = time.perf_counter()
        flows = prepared.flows if prepared.flows is not None else out.flows
        clip = prepared.clip
        try:
            labels = make_labels(clip.frames, out.depth, out.intrinsics, flows, clip.dynamic,
                                 key=prepared.key, config=spec.static)
        except Exception as exc:
            reason = f"labels: {describe_exception(exc)['error']}"
            return _pseudolabel_row(prepared.key, "failed", ClipFailure(prepared.key, reason).reason)
        labels.info.update(
            resize=spec.resolution.resize, native_height=int(clip.native_hw[0]),
            native_width=int(clip.native_hw[1]), prior=out.prior, supplied_dynamic=clip.dynamic is not None,
            timings={**prepared.timings, "prior_s": out.prior_s, "masks_s": time.perf_counter() - t0},
        )  # fmt: skip
        return labels, _pseudolabel_row(prepared.key, "ok")

    def failure_row(self, hash_, failed, spec, shard_id=None) -> dict:
        return _pseudolabel_row(failed.key, "failed", failed.reason)

    def open_writer(self, sink, shard_id, *, input_url, fingerprint, **options):
        return LabelShardWriter(sink.root, shard_id, spec_hash=sink.spec_hash, input_url=input_url,
                                fingerprint=fingerprint, sink=sink)

    def num_frames(self, result) -> int:
        return result.num_frames
