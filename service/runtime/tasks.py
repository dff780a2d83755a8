"""The job's Ray tasks: list a shard, prepare a clip (decode [+ correspond]), finish a clip.

Thin wrappers: the work is the job kind's (`service.runtime.kinds`: reconstruct = the stage functions of
`service.reconstruct.stages`, pseudolabel = `service.pseudolabel.kind`); these only time them."""

from __future__ import annotations

import time

import ray

from egomono4d.io import ClipFailure
from egomono4d.io.shard_codec import SampleRef, list_shard
from service.runtime.kinds import get_kind
from service.runtime.metrics import record_latency
from service.runtime.records import Prepared, PrepareFailed


@ray.remote(max_retries=2)
def list_task(url: str) -> list[SampleRef]:
    return list_shard(url)


@ray.remote(num_returns=2, max_retries=3)
def prepare_task(spec, shard: str, url: str, ref: SampleRef, correspond: bool):
    """The kind's prepare (reconstruct: decode + correspond on CPU, or with a declared GPU fraction;
    pseudolabel: decode + flow) -> (`Prepared` | `PrepareFailed`, the prepared clip | None); `Prepared.windows`
    = the units the scheduler batches."""
    t0 = time.perf_counter()
    kind = get_kind(spec)
    out = kind.prepare(spec, shard, url, ref, correspond)
    record_latency("prepare", time.perf_counter() - t0)
    if isinstance(out, ClipFailure):
        return PrepareFailed(out.key, out.reason), None
    return Prepared(out.key, kind.units(out), out.num_frames), out


@ray.remote(max_retries=3)
def finish_task(spec, hash_: str, prepared, out):
    """The kind's finish: one clip -> (result, row), or its failure row (the replica's ClipFailure, or a clip
    the library cannot finish: it fails alone, with the reason)."""
    t0 = time.perf_counter()
    result = get_kind(spec).finish(spec, hash_, prepared, out)
    record_latency("finish", time.perf_counter() - t0)
    return result
