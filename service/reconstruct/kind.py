"""The `kind: reconstruct` job kind (`service.runtime.kinds.JobKind`): windows -> network (replica) ->
stitched `ClipResult` -> Parquet tables. The stages themselves are `service.reconstruct.stages`.

The spec, the stages and the model are imported when first used: a committer loads this kind only to open
its writer and count frames, and so starts without torch, OpenCV's flow or the model (a test holds it)."""

from __future__ import annotations

from typing import ClassVar, Literal

from egomono4d.io import ClipFailure
from service.runtime.errors import describe_exception
from service.runtime.kinds import JobKind


def _spec():
    import jobs.spec  # the spec's configs live beside their torch code (flow, tracks, refinement)

    return jobs.spec


def _stages():
    from service.reconstruct import stages  # torch, OpenCV, the refinement: CPU tasks and replicas only

    return stages


class ReconstructKind(JobKind):
    """`kind: reconstruct`: windows -> network (replica) -> stitched `ClipResult` -> Parquet tables."""

    name: ClassVar[Literal["reconstruct"]] = "reconstruct"

    @property
    def spec_type(self) -> type:
        return _spec().ReconstructJob

    def spec_hash(self, spec) -> str:
        return _spec().spec_hash(spec)

    def provenance(self, spec) -> dict:
        return _spec().provenance(spec)

    def scheduler_batch(self, spec) -> int:
        return spec.model.batch_windows

    def prepare(self, spec, shard_id, url, ref, correspond):
        stages = _stages()
        out = stages.decode_stage(spec, shard_id, url, ref)
        return stages.correspond_stage(spec, out) if correspond else out

    def units(self, prepared) -> int:
        return len(prepared.windows)

    def build_worker(self, spec):
        from service.reconstruct.worker import ReconstructWorker  # the model loads in the replica only

        return ReconstructWorker(spec)

    def finish(self, spec, hash_, prepared, out):
        stages = _stages()
        if isinstance(out, ClipFailure):
            return stages.failure_row(hash_, out, spec, shard_id=prepared.shard_id)
        try:
            return stages.finish_stage(spec, hash_, prepared, out)
        except Exception as exc:
            failed = stages.clip_failure(prepared.shard_id, prepared.key,
                                         f"reconstruction: {describe_exception(exc)['error']}", prepared.clip.metadata,
                                         stage="finish")
            return stages.failure_row(hash_, failed, spec)

    def failure_row(self, hash_, failed, spec, shard_id=None) -> dict:
        return _stages().failure_row(hash_, failed, spec, shard_id=shard_id)

    def writer_options(self, spec) -> dict:
        return {"depth_units": spec.depth_units, "include_points": spec.products.points}

    def open_writer(self, sink, shard_id, *, input_url, fingerprint, **options):
        return sink.shard_writer(shard_id, input_url=input_url, fingerprint=fingerprint, **options)

    def num_frames(self, result) -> int:
        return int(result.depths.shape[0])
