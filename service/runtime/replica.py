"""Model replicas: long-lived actors that hold a job kind's model — the network (reconstruct) or the depth
prior (pseudolabel) — (and, with `flow.device: cuda`, run the clip's correspondence next to it, on the same
GPU) and serve batched calls with clip-level isolation. The kind's worker
(`service.reconstruct.worker.ReconstructWorker`, `service.pseudolabel.worker.PriorWorker`) does the work;
`ModelReplica` is the same actor for every kind."""

from __future__ import annotations

import os
import time

import ray

from service.runtime.kinds import get_kind
from service.runtime.metrics import declared, record_latency


@ray.remote(max_restarts=-1, max_task_retries=0, max_concurrency=2)
class ModelReplica:
    """A long-lived inference actor of any job kind: builds its kind's worker once
    (`service.runtime.kinds.get_kind(spec).build_worker(spec)`: the network's predictor, or the
    pseudo-label prior), then serves `infer(*prepared_clips)` calls.

    Returns one output per clip: the kind's output (`ClipWindows`, `PriorOutput`), or a `ClipFailure`
    for a clip that failed alone (a failed batched call is retried clip by clip). Two calls run at once
    (threads). `max_task_retries=0`: a call to a replica that died fails at once (its clips are retried
    elsewhere by the scheduler) instead of waiting for a restart that may never come."""

    def __init__(self, spec, index: int):
        self.spec = spec
        self.index = index
        self.kind = get_kind(spec)
        self.worker = self.kind.build_worker(spec)
        self.started = time.perf_counter()
        self.busy_s = 0.0
        self.clips = 0

    def pid(self) -> int:
        return os.getpid()

    def where(self) -> dict:
        return {"pid": os.getpid(), "node_id": ray.get_runtime_context().get_node_id()}

    def infer(self, *clips):
        t0 = time.perf_counter()
        out = self.worker.process(list(clips))
        dt = time.perf_counter() - t0
        self.busy_s = self.worker.busy_s
        self.clips += len(clips)
        try:
            record_latency("infer", dt)
            busy = self.busy_s / max(1e-9, time.perf_counter() - self.started)
            declared("egomono4d_replica_busy_fraction").set(busy, tags={"replica": str(self.index)})
        except Exception:
            pass
        return out[0] if len(out) == 1 else tuple(out)

    def stats(self) -> dict:
        return {"busy_s": self.busy_s, "alive_s": time.perf_counter() - self.started, "clips": self.clips}
