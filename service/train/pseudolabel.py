"""The `kind: pseudolabel` job: clip shards → side-car label shards, resumable, exactly once per shard.

Stages (plain functions; the library does the work, `egomono4d.pseudolabel`):
    decode    one sample → validated `Clip` → frames / depth / K / supplied masks at the label resolution
    prior     frames → prior depth + normalized K (`provided` or `unidepth`, batched `batch_frames`)
    flow      frames → bidirectional flow (DIS / GMFlow) for the epipolar static masks
    label     → `PseudoLabels` (non-flying, static), info (native size, resize, prior)
The driver runs one Ray task per shard (`resources.cpus_per_decode` CPUs, `gpus_per_replica` GPUs when the
prior runs on CUDA), at most `max_shards_in_flight` at once; a committed shard (manifest present) is skipped,
so rerunning the same spec resumes; a shard whose task fails is retried `retries.max_attempts` times, then
quarantined (`<root>/quarantine/<shard>.json`). A clip that cannot be decoded or labelled fails alone (its
reason in the manifest's `clips_failed`). Progress: a tqdm bar and the `egomono4d_pseudolabel_*` counters.
"""

from __future__ import annotations

import json
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from jobs.pseudolabel import PseudoLabelJob, pseudolabel_hash

_CACHE: dict = {}


class PseudoLabelSpecChanged(RuntimeError):
    """The output root holds labels of a different spec (hash)."""


def _prior(spec: PseudoLabelJob):
    from egomono4d.pseudolabel import get_prior

    key = ("prior", spec.prior.model_dump_json())
    if key not in _CACHE:
        p = spec.prior
        _CACHE[key] = get_prior(p.source, p.weights, p.config, p.device, p.batch_frames)
    return _CACHE[key]


def _flow(spec: PseudoLabelJob):
    from egomono4d.correspondence.flow import FlowConfig, get_flow_provider

    key = ("flow", spec.flow.model_dump_json())
    if key not in _CACHE:
        f = spec.flow
        _CACHE[key] = get_flow_provider(
            FlowConfig(name=f.name, dis_preset=f.dis_preset, weights=f.weights, device=f.device, num_threads=1)
        )
    return _CACHE[key]


@dataclass
class PreparedLabelClip:
    """One clip at the label resolution: frames (T, H, W, 3) uint8; depth (T, H, W) metres | None;
    K_pixels (3, 3) | None; dynamic (T, H, W) bool | None; native (h, w)."""

    key: str
    frames: np.ndarray
    depth: np.ndarray | None
    K_pixels: np.ndarray | None
    dynamic: np.ndarray | None
    native_hw: tuple[int, int]
    timings: dict = field(default_factory=dict)


def decode_stage(spec: PseudoLabelJob, clip) -> PreparedLabelClip:
    from egomono4d.io.preprocess import Preprocessing

    native = (clip.height, clip.width)
    r = spec.resolution
    pre = Preprocessing.to_resolution(native, (r.height, r.width), r.resize)
    frames = np.stack([pre.image(f) for f in clip.frames])
    depth = np.stack([pre.depth(d) for d in clip.depth]) if clip.depth is not None else None
    K = pre.intrinsics(clip.metadata.intrinsics, native) if clip.metadata.intrinsics is not None else None
    dynamic = np.stack([pre.mask(m) for m in clip.dynamic]) if clip.dynamic is not None else None
    return PreparedLabelClip(clip.key, frames, depth, K, dynamic, native)


def label_stage(spec: PseudoLabelJob, prepared: PreparedLabelClip):
    """prior + flow + masks → `PseudoLabels` (raises ValueError / PriorError for a clip that cannot be labelled)."""
    from egomono4d.pseudolabel import make_labels

    t0 = time.perf_counter()
    depth, K_norm = _prior(spec).predict(prepared.frames, prepared.depth, prepared.K_pixels, key=prepared.key)
    t1 = time.perf_counter()
    flows = _flow(spec).compute(prepared.frames) if spec.static.method == "epipolar" else None
    t2 = time.perf_counter()
    s = spec.static
    labels = make_labels(
        prepared.frames, depth, K_norm, flows, prepared.dynamic, static_method=s.method, quantile=s.quantile,
        binary_open_value=s.binary_open_value, supplied=s.supplied, flying_threshold=s.flying_threshold,
        key=prepared.key,
    )
    labels.info.update(
        resize=spec.resolution.resize, native_height=int(prepared.native_hw[0]),
        native_width=int(prepared.native_hw[1]), prior=spec.prior.source,
        supplied_dynamic=prepared.dynamic is not None,
        timings={"prior_s": t1 - t0, "flow_s": t2 - t1, "masks_s": time.perf_counter() - t2},
    )  # fmt: skip
    return labels


def label_shard(spec: PseudoLabelJob, hash_: str, root: str, shard: str, url: str) -> dict:
    """Label every clip of one shard and commit its side-car (manifest last). Returns the manifest."""
    from egomono4d.io import ClipLimits, ClipValidationError
    from egomono4d.io.shard_codec import list_shard, load_sample
    from egomono4d.pseudolabel import LabelShardWriter

    t0 = time.perf_counter()
    refs = list_shard(url)  # ShardFormatError: the shard itself is unreadable
    limits = ClipLimits(**spec.limits.model_dump())
    writer = LabelShardWriter(root, shard, spec_hash=hash_, input_url=url)
    try:
        for ref in refs:
            try:
                clip = load_sample(url, ref, limits)
            except ClipValidationError as exc:
                writer.add_failure(ref.key, f"decode: {exc}")
                continue
            try:
                labels = label_stage(spec, decode_stage(spec, clip))
            except (ValueError, RuntimeError) as exc:  # PriorError is a ValueError; cv2 errors are cv2.error
                writer.add_failure(ref.key, f"labels: {type(exc).__name__}: {exc}")
                continue
            except Exception as exc:
                if type(exc).__module__.startswith("cv2"):
                    writer.add_failure(ref.key, f"labels: {exc}")
                    continue
                raise
            writer.add(ref.key, labels)
        return writer.commit({"wall_s": time.perf_counter() - t0})
    except BaseException:
        writer.abort()
        raise


def _remote_label_shard():
    import ray

    if "remote" not in _CACHE:
        _CACHE["remote"] = ray.remote(max_retries=0)(label_shard)
    return _CACHE["remote"]


@dataclass
class PseudoLabelSummary:
    output: str
    spec_hash: str
    shards_total: int = 0
    shards_skipped: int = 0
    shards_committed: int = 0
    shards_quarantined: int = 0
    shard_retries: int = 0
    clips_ok: int = 0
    clips_failed: int = 0
    frames: int = 0
    wall_s: float = 0.0
    quarantined: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _check_job_file(root: str, spec: PseudoLabelJob, hash_: str) -> None:
    import fsspec

    from egomono4d.io.output_writer import join_url, write_json_atomic

    url = join_url(root, "job.json")
    fs, path = fsspec.core.url_to_fs(url)
    if fs.exists(path):
        with fs.open(path, "rb") as f:
            old = json.loads(f.read())
        if old.get("spec_hash") != hash_:
            raise PseudoLabelSpecChanged(
                f"{root} holds pseudo-labels of another spec (hash {old.get('spec_hash')} vs {hash_}); "
                "use a new output.url"
            )
        return
    write_json_atomic(url, {"kind": "pseudolabel", "spec_hash": hash_, "spec": spec.model_dump(mode="json")})


def run_pseudolabel_job(spec: PseudoLabelJob, *, progress: bool = True, on_event=None) -> PseudoLabelSummary:
    """Run (or resume) a pseudo-label job on the connected Ray cluster; returns its summary."""
    import ray

    from egomono4d.io.output_writer import join_url, read_manifest, write_json_atomic
    from egomono4d.io.shard_codec import ShardFormatError
    from egomono4d.training.metrics import RayMetrics
    from service.shards import list_shards, shard_id

    t0 = time.perf_counter()
    root = spec.output.url.rstrip("/")
    hash_ = pseudolabel_hash(spec)
    _check_job_file(root, spec, hash_)
    summary = PseudoLabelSummary(output=root, spec_hash=hash_)
    metrics = RayMetrics(job=spec.name)
    urls = list_shards(list(spec.inputs.shards))
    summary.shards_total = len(urls)
    pending = []
    for url in urls:
        sid = shard_id(url)
        if read_manifest(root, sid) is not None:
            summary.shards_skipped += 1
            metrics.inc("egomono4d_pseudolabel_shards", status="skipped")
        else:
            pending.append([url, sid, 1])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(urls), initial=summary.shards_skipped, unit="shard", desc="egomono4d pseudolabel")
    r = spec.resources
    gpus = r.gpus_per_replica if (spec.prior.source == "unidepth" and spec.prior.device != "cpu") else 0.0
    task = _remote_label_shard().options(num_cpus=r.cpus_per_decode, num_gpus=gpus)
    spec_ref = ray.put(spec)
    inflight: dict = {}
    try:
        while pending or inflight:
            while pending and len(inflight) < r.max_shards_in_flight:
                url, sid, attempt = pending.pop(0)
                inflight[task.remote(spec_ref, hash_, root, sid, url)] = (url, sid, attempt)
            done, _ = ray.wait(list(inflight), num_returns=1)
            for ref in done:
                url, sid, attempt = inflight.pop(ref)
                try:
                    manifest = ray.get(ref)
                except Exception as exc:
                    cause = exc.as_instanceof_cause() if hasattr(exc, "as_instanceof_cause") else exc
                    retryable = not isinstance(cause, ShardFormatError)
                    if retryable and attempt < spec.retries.max_attempts:
                        summary.shard_retries += 1
                        pending.insert(0, [url, sid, attempt + 1])
                        continue
                    write_json_atomic(join_url(root, "quarantine", f"{sid}.json"), {
                        "shard_id": sid, "input_url": url, "attempts": attempt, "spec_hash": hash_,
                        "error": f"{type(cause).__name__}: {cause}".splitlines()[0][:2000],
                        "traceback": "".join(traceback.format_exception(exc))[-8000:], "time": time.time(),
                    })  # fmt: skip
                    summary.shards_quarantined += 1
                    summary.quarantined.append(url)
                    metrics.inc("egomono4d_pseudolabel_shards", status="quarantined")
                    if on_event:
                        on_event("quarantined", shard=sid)
                else:
                    summary.shards_committed += 1
                    summary.clips_ok += len(manifest["clips_ok"])
                    summary.clips_failed += len(manifest["clips_failed"])
                    summary.frames += manifest["num_frames"]
                    metrics.inc("egomono4d_pseudolabel_shards", status="committed")
                    metrics.inc("egomono4d_pseudolabel_clips", len(manifest["clips_ok"]), status="ok")
                    metrics.inc("egomono4d_pseudolabel_clips", len(manifest["clips_failed"]), status="failed")
                    if on_event:
                        on_event("committed", shard=sid, manifest=manifest)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(clips=summary.clips_ok, failed=summary.clips_failed)
    finally:
        for ref in inflight:
            ray.cancel(ref, force=True)
        if bar is not None:
            bar.close()
    summary.wall_s = time.perf_counter() - t0
    write_json_atomic(join_url(root, "summary.json"), summary.to_dict())
    return summary
