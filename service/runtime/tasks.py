"""The job's Ray tasks: list a shard, prepare a clip (decode [+ correspond]), finish a clip.

Thin wrappers: the work is the stage functions of `service.stages`; these only time them."""

from __future__ import annotations

import time

import ray

from egomono4d.io.shard_codec import SampleRef, list_shard
from service import stages
from service.runtime.metrics import record_latency


@ray.remote(max_retries=2)
def list_task(url: str) -> list[SampleRef]:
    return list_shard(url)


@ray.remote(num_returns=2, max_retries=3)
def prepare_task(spec, shard: str, url: str, ref: SampleRef, correspond: bool):
    """decode (+ correspond on CPU, or with a declared GPU fraction) -> (status, prepared)."""
    t0 = time.perf_counter()
    out = stages.decode_stage(spec, shard, url, ref)
    if correspond:
        out = stages.correspond_stage(spec, out)
    record_latency("prepare", time.perf_counter() - t0)
    if isinstance(out, stages.ClipFailure):
        return {"ok": False, "key": out.key, "reason": out.reason}, None
    return {"ok": True, "key": out.key, "windows": len(out.windows), "frames": out.num_frames}, out


@ray.remote(max_retries=3)
def finish_task(spec, hash_: str, prepared, windows):
    """Stitch one clip -> (ClipResult, row), or its failure row (the replica's ClipFailure, or a clip
    the library cannot reconstruct: it fails alone, with the reason)."""
    t0 = time.perf_counter()
    if isinstance(windows, stages.ClipFailure):
        return stages.failure_row(hash_, windows, spec, shard_id=prepared.shard_id)
    try:
        out = stages.finish_stage(spec, hash_, prepared, windows)
    except Exception as exc:
        failed = stages.clip_failure(prepared.shard_id, prepared.key,
                                     f"reconstruction: {stages.describe_exception(exc)['error']}", prepared.metadata)
        return stages.failure_row(hash_, failed, spec)
    record_latency("finish", time.perf_counter() - t0)
    return out
