"""The `kind: pseudolabel` job: clip shards → side-car label shards, on the service runtime.

There is no pseudo-label driver of its own any more: the job runs through `service.runtime.run_job`
like a reconstruction, with the pseudolabel job kind (`service.pseudolabel.kind.PseudoLabelKind`):

    prepare   (CPU task)  one sample → `PreparedClip` (`service.runtime.records`) at the label resolution (+ flow on CPU)
    replica   (actor)     the prior, built once: UniDepth V2 on the replica's GPU/CPU, frames of several clips
                          per forward (`prior.batch_frames`), or `provided` (+ flow when it runs on CUDA)
    finish    (CPU task)  non-flying + static masks → `PseudoLabels`
    commit    (committer) the side-car tar through the sink (`LabelShardWriter` on `ShardAttempt`, manifest last)

So the lease, manifests with fingerprints and provenance, resume (committed shards skipped), clip-level
failures (a clip that cannot be decoded or labelled fails alone, its reason in the manifest's
`clips_failed`), retries with backoff, quarantine (`<root>/quarantine/<shard>.json`), `summary.json` and
the dashboard metrics (`egomono4d_pseudolabel_{clips,shards}` with tag `job`, and the runtime's frames,
fps, queue and replica gauges) are the reconstruction's.
"""

from __future__ import annotations

from jobs.pseudolabel import PseudoLabelJob
from service.runtime.driver import run_job


def run_pseudolabel_job(spec: PseudoLabelJob, *, progress: bool = True, on_event=None, warm_pool=None,
                        poll_s: float = 0.05):
    """Run (or resume) a pseudo-label job on the connected Ray cluster; returns its `JobSummary`
    (also `<root>/summary.json`). Raises `SpecChangedError` / `JobError` (one line) when it cannot run."""
    if not isinstance(spec, PseudoLabelJob):
        raise TypeError(f"run_pseudolabel_job needs a PseudoLabelJob, got {type(spec).__name__}")
    return run_job(spec, progress=progress, on_event=on_event, warm_pool=warm_pool, poll_s=poll_s)
