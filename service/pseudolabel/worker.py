"""The pseudolabel kind's replica work (`PriorWorker`, built once per `ModelReplica`): the depth prior, and
the flow when it runs on the replica's GPU."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np

from egomono4d.io import ClipFailure
from egomono4d.pseudolabel import get_prior
from service.pseudolabel.records import PriorOutput
from service.runtime.errors import describe_exception
from service.runtime.kinds import correspond_on_replica


class PriorWorker:
    """The pseudolabel kind's replica work: the depth + intrinsics prior (`egomono4d.pseudolabel.get_prior`:
    UniDepth V2 loaded once, on the replica's GPU or CPU, or `provided`), and the flow when it runs on the
    replica's GPU (`flow.device: cuda`). Frames of all clips of a call go through the prior together,
    `prior.batch_frames` per forward; when that batched call fails, each clip is run alone, so a bad clip
    fails alone (`ClipFailure` with its reason) and the others of the call succeed."""

    def __init__(self, spec, kind):
        self.spec, self.kind = spec, kind
        self.prior = get_prior(spec.prior)
        self.correspond = correspond_on_replica(spec)
        self.lock = threading.Lock()  # one accelerator: forwards of concurrent calls never interleave
        self.busy_s = 0.0

    def _predict(self, clips: list) -> list:
        """One prior pass over the frames of `clips` (same resolution) -> one PriorOutput per clip."""
        t0 = time.perf_counter()
        if self.prior.name == "provided" or len(clips) == 1:
            outs = [self.prior.predict(c.clip.frames, c.clip.depth, c.clip.intrinsics, key=c.key) for c in clips]
        else:
            depth, K = self.prior.predict(np.concatenate([c.clip.frames for c in clips]), key="+".join(c.key for c in clips))
            bounds = np.cumsum([0] + [c.num_frames for c in clips])
            outs = [(depth[a:b], K[a:b]) for a, b in itertools.pairwise(bounds)]
        dt = (time.perf_counter() - t0) / max(1, len(clips))
        return [PriorOutput(d, k, self.prior.name, prior_s=dt) for d, k in outs]

    def process(self, clips: list) -> list:
        failed: dict[int, object] = {}
        if self.correspond:
            for i, c in enumerate(clips):
                out = self.kind.correspond(self.spec, c)
                if isinstance(out, ClipFailure):
                    failed[i] = out
        ok = [c for i, c in enumerate(clips) if i not in failed]
        t0 = time.perf_counter()
        with self.lock:
            try:
                results = self._predict(ok) if ok else []
            except Exception:
                results = []
                for c in ok:
                    try:
                        results.extend(self._predict([c]))
                    except Exception as exc:
                        results.append(ClipFailure(c.key, f"prior: {describe_exception(exc)['error']}",
                                                   shard_id=c.shard_id, metadata=c.clip.metadata))
            self.busy_s += time.perf_counter() - t0
        it = iter(results)
        out = []
        for i, c in enumerate(clips):
            r = failed[i] if i in failed else next(it)
            if self.correspond and not isinstance(r, ClipFailure):
                r.flows, c.flows = c.flows, None  # shipped with the prior's answer, not back in the clip
            out.append(r)
        return out
