"""The pipeline's stage functions (plain Python; `service.runtime` runs them as Ray tasks/actors).

decode:     shard bytes of one sample -> validated `Clip` -> frames/depth/K at model resolution
correspond: frames -> bidirectional flow (+ 2D tracks)               (egomono4d.correspondence)
infer:      windows of several clips -> each clip's `WindowOutput`, compact (service.reconstruct.predictors, in a replica)
finish:     window outputs -> stitched clip, 3D tracks -> `ClipResult` (egomono4d.reconstruction)
Stages are thin adapters: no geometry or model code lives here.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from egomono4d.correspondence import flow_residual_dynamic_masks, lift_tracks_to_3d, merge_segmenter_masks
from egomono4d.io import ClipFailure, ClipResult, ClipValidationError, Tracks3D, clip_row
from egomono4d.io.clip import ClipMetadata
from egomono4d.io.preprocess import Preprocessing
from egomono4d.io.shard_codec import SampleRef, load_sample
from egomono4d.reconstruction import StitchConfig, WindowBatch, make_windows, predict_windows, refine_clip
from jobs.spec import ReconstructJob
from service.reconstruct.predictors import plan_windows_for
from service.reconstruct.records import ClipStageError, ClipWindows
from service.runtime.errors import describe_exception
from service.runtime.kinds import limits_of
from service.runtime.providers import flow_provider, track_provider
from service.runtime.records import PreparedClip


def clip_failure(shard_id: str, key: str, reason: str, metadata: ClipMetadata | None = None, *,
                 stage: str = "decode") -> ClipFailure:  # fmt: skip
    """The one clip-failure type (`egomono4d.io.ClipFailure`) with the shard, metadata and stage a failure row
    needs."""
    return ClipFailure(key, reason, shard_id=shard_id, metadata=metadata, stage=stage)


# ----------------------------------------------------------------------------- decode


def _preprocessing(spec: ReconstructJob, native_hw: tuple[int, int]):
    """`egomono4d.io.preprocess.Preprocessing` for the spec's `resolution` (one implementation)."""
    try:
        return Preprocessing.to_resolution(
            native_hw, (spec.resolution.height, spec.resolution.width), spec.resolution.resize
        )
    except ValueError as exc:
        raise ClipStageError(f"resolution: {exc}") from exc


def decode_stage(spec: ReconstructJob, shard_id: str, url: str, ref: SampleRef) -> PreparedClip | ClipFailure:
    """Read + validate one sample, decoded straight to model resolution (`egomono4d.io.load_sample`
    with `resize=`: sizes are checked from headers before anything is allocated). Bad input ->
    `ClipFailure` with the reason (every decoder error is the clip's own failure)."""
    t0 = time.perf_counter()
    try:
        clip = load_sample(url, ref, limits_of(spec), resize=lambda hw: _preprocessing(spec, hw),
                           depth_required=spec.depth.source == "provided")
    except (ClipValidationError, ClipStageError) as exc:
        return ClipFailure.from_exception(ref.key, exc, stage="decode", shard_id=shard_id)
    try:
        # clip.intrinsics: pixel K at model resolution (None: the clip's JSON has none)
        if clip.intrinsics is None and spec.intrinsics.source == "supplied":
            raise ClipStageError(f"intrinsics.source='supplied' but {clip.key}.json has no intrinsics")
        windows = plan_windows_for(spec, clip.num_frames)
    except (ClipStageError, ValueError) as exc:
        return clip_failure(shard_id, ref.key, str(exc), clip.metadata)
    # the clip travels as decoded, less what the job does not read: the ground truth, and the depth of an
    # RGB-D clip whose depth the job predicts
    depth = clip.depth if spec.depth.source == "provided" else None
    return PreparedClip(
        shard_id=shard_id,
        clip=dataclasses.replace(clip, depth=depth, ground_truth=None),
        windows=windows,
        intrinsics_source=spec.intrinsics.source,
        timings={"decode_s": time.perf_counter() - t0},
    )


# ----------------------------------------------------------------------------- correspond


def _flow_provider(spec: ReconstructJob):
    return flow_provider(spec.flow, spec.model.checkpoint)


def _track_provider(spec: ReconstructJob):
    return track_provider(spec.tracks.config())


def correspond_stage(spec: ReconstructJob, prepared: PreparedClip | ClipFailure) -> PreparedClip | ClipFailure:
    """Flow (and 2D tracks) of one clip at model resolution."""
    if isinstance(prepared, ClipFailure) or spec.flow.name == "none":
        return prepared
    t0 = time.perf_counter()
    try:
        prepared.flows = _flow_provider(spec).compute(prepared.clip.frames)
        if spec.tracks.enabled and spec.products.tracks3d:
            if spec.tracks.query_frame >= prepared.num_frames:
                raise ClipStageError(
                    f"tracks.query_frame={spec.tracks.query_frame} but the clip has {prepared.num_frames} frames"
                )
            prepared.tracks2d = _track_provider(spec).track(prepared.clip.frames, flows=prepared.flows)
    except (ClipStageError, ValueError) as exc:
        return clip_failure(prepared.shard_id, prepared.key, f"correspondence: {exc}", prepared.clip.metadata,
                            stage="correspond")
    prepared.timings["correspond_s"] = time.perf_counter() - t0
    return prepared


# ----------------------------------------------------------------------------- infer (inside a replica)


def window_batch(prepared: PreparedClip, predictor):
    """The clip's `WindowBatch` (egomono4d.reconstruction.make_windows) with the extras the predictor
    asks for (`predictor.window_extras(prepared)`: each predictor builds its own)."""
    T, H, W = prepared.clip.frames.shape[:3]
    f = prepared.flows
    if f is None:
        zeros = np.zeros((T - 1, H, W, 2), np.float32)
        fwd, bwd = zeros, zeros
    else:
        fwd, bwd = f.forward, f.backward
    extras = predictor.window_extras(prepared)
    return make_windows(prepared.clip.frames, fwd, bwd, windows=prepared.windows, extras=extras)


def _group_key(clip: PreparedClip, predictor) -> tuple:
    """Clips whose windows can share a forward: same window length and the same extras."""
    extras = predictor.window_extras(clip)
    return (clip.windows[0][1] - clip.windows[0][0], tuple(sorted(extras)) if extras else ())


def infer_clips(predictor, clips: list[PreparedClip], batch_windows: int) -> list[ClipWindows]:
    """Run all windows of `clips` through `predictor`, `batch_windows` windows per forward, mixing
    clips (`egomono4d.reconstruction.predict_windows`). Clips with different window lengths
    (clips shorter than a window) or different extras go in separate forwards. Raises on any
    failure (see `infer_isolated` for the per-clip version)."""
    t0 = time.perf_counter()
    device = getattr(predictor, "device", None)
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(clips):
        groups.setdefault(_group_key(c, predictor), []).append(i)
    per_clip: dict[int, object] = {}
    for members in groups.values():
        batches = [window_batch(clips[i], predictor) for i in members]
        # compacted part by part: the clips' full-precision outputs are never all held at once
        out = predict_windows(predictor, WindowBatch.concatenate(batches), windows_per_batch=batch_windows, device=device,
                              compact=True)
        first = 0
        for i, b in zip(members, batches):
            # already the shipped form (`WindowOutput.compact`); a clip sharing the forward with others gets its
            # own storage (a view would pickle the whole batch), a clip alone is the output itself (no copy)
            per_clip[i] = out if len(members) == 1 else out.select(slice(first, first + len(b))).compact()
            first += len(b)
    elapsed = time.perf_counter() - t0
    total = max(1, sum(len(c.windows) for c in clips))
    return [
        ClipWindows(
            output=per_clip[i],  # what ships to the finish stage
            model=predictor.name,
            checkpoint_hash=predictor.checkpoint_hash,
            infer_s=elapsed * len(c.windows) / total,
        )
        for i, c in enumerate(clips)
    ]


def infer_isolated(predictor, clips: list[PreparedClip], batch_windows: int) -> list[ClipWindows | ClipFailure]:
    """`infer_clips` with clip-level isolation: when the batched call fails, each clip is run alone,
    so a bad clip fails alone (a `ClipFailure` with its reason) and the rest of the batch succeeds.
    A predictor with `per_clip = True` (`predict_clip(prepared) -> ClipWindows`) is called clip by clip."""
    if getattr(predictor, "per_clip", False):
        return [_one(lambda c=c: predictor.predict_clip(c), c) for c in clips]
    try:
        return list(infer_clips(predictor, clips, batch_windows))
    except Exception:
        if len(clips) == 1:
            return [_one(lambda: infer_clips(predictor, clips, batch_windows)[0], clips[0])]
    return [_one(lambda c=c: infer_clips(predictor, [c], batch_windows)[0], c) for c in clips]


def _one(fn, prepared: PreparedClip):
    try:
        return fn()
    except Exception as exc:
        return clip_failure(prepared.shard_id, prepared.key, f"inference: {describe_exception(exc)['error']}",
                            prepared.clip.metadata, stage="infer")


# ----------------------------------------------------------------------------- finish


def finish_stage(
    spec: ReconstructJob, spec_hash: str, prepared: PreparedClip, windows: ClipWindows
) -> tuple[ClipResult, dict]:
    """Stitch the windows of one clip (the replica's `WindowOutput`, handed to `refine_clip` as it came), lift
    its tracks to 3D; returns (`ClipResult`, `clips` row)."""
    t0 = time.perf_counter()
    clip = prepared.clip
    if windows.flows is not None and prepared.flows is None:  # correspondence ran on the replica
        prepared.flows, prepared.tracks2d = windows.flows, windows.tracks2d
    recon = refine_clip(  # one camera, global pose graph (+ bundle adjustment); spec.refine.enabled=False: stitching
        windows.output,  # as shipped: the stitching brings each window's float16 weights to float32 (exact)
        prepared.windows,
        tracks=prepared.tracks2d,
        frames=clip.frames,  # keyframe / loop / frame-pose edges (direct DIS flow between frames)
        config=spec.refine,
        stitch=StitchConfig(fly_threshold=spec.products.flying_threshold, fixed_scale=spec.depth.source == "provided"),
        num_frames=prepared.num_frames,
        flows=prepared.flows,  # frame poses next to a keyframe reuse the correspondence stage's flows
    )
    H, W = clip.height, clip.width
    result = recon.to_numpy(prepared.key)  # the stored form; tracks and dynamic masks are added from it
    if prepared.tracks2d is not None:
        result.tracks = lift_tracks(prepared, result.world_points, result.extrinsics, result.depths, result.flying)
    result.dynamic, dynamic_source = dynamic_masks(prepared, result.depths, result.intrinsics, result.extrinsics,
                                                   fitted=windows_dynamic(windows, prepared.windows, prepared.num_frames))  # fmt: skip
    if not spec.products.points:
        # not stored (`products.points`), read by nothing after the lifting: the result travels to the committer
        # without them (12 of its 22 bytes per pixel per frame); `ClipResult.world_point_cloud()` unprojects
        result.world_points = None
    timings = dict(prepared.timings, infer_s=windows.infer_s, finish_s=time.perf_counter() - t0)
    win = recon.windows
    row = clip_row(
        prepared.key,
        prepared.shard_id,
        "ok",
        num_frames=prepared.num_frames,
        height=H,
        width=W,
        fps=clip.metadata.fps,
        source_video=clip.metadata.source_video,
        start_frame=clip.metadata.start_frame,
        annotation=clip.metadata.annotation,
        depth_source=spec.depth.source,
        depth_units=spec.depth_units,
        intrinsics_source=windows.output.intrinsics_source,
        dynamic_source=dynamic_source,
        window_start=[int(s) for s, _ in prepared.windows],
        window_stop=[int(e) for _, e in prepared.windows],
        window_sim3=[w.matrix().reshape(16).tolist() for w in win],
        window_residual=[float(w.residual) for w in win],
        window_drift=[bool(w.drift) for w in win],
        model=windows.model,
        checkpoint_hash=windows.checkpoint_hash,
        spec_hash=spec_hash,
        timings_json=json.dumps({k: round(v, 4) for k, v in timings.items()}),
        refine_json=None if recon.refinement is None else json.dumps(recon.refinement.to_dict()),
        **windows.row_extra,
    )
    return result, row


def windows_dynamic(windows: ClipWindows, plan: list[tuple[int, int]], num_frames: int) -> np.ndarray | None:
    """(T, H, W) bool: the predictor's per-window dynamic masks (`ClipWindows.dynamic`) placed at their
    frames, OR where windows overlap; None when the predictor made none."""
    if windows.dynamic is None:
        return None
    masks = np.asarray(windows.dynamic, bool)
    out = np.zeros((num_frames, *masks.shape[2:]), bool)
    for mask, (start, stop) in zip(masks, plan):
        out[start:stop] |= mask[: stop - start]
    return out


def dynamic_masks(
    prepared: PreparedClip, depths: np.ndarray, K_pixels: np.ndarray, c2w: np.ndarray,
    fitted: np.ndarray | None = None,
) -> tuple[np.ndarray | None, str]:  # fmt: skip
    """(T, H, W) bool dynamic masks of a stitched clip and how they were made (`clips.dynamic_source`).

    Without supplied masks, a predictor's own masks (`fitted` (T, H, W): the per-clip fit's reweighting,
    `windows_dynamic`) are stored as they are: "fit_irls".

    Estimate: the measured flow's residual against the ego-motion flow implied by the stitched
    z-depth (T, H, W), pixel K (T, 3, 3) and camera-to-world poses (T, 4, 4)
    (`egomono4d.correspondence.flow_residual_dynamic_masks`). The clip's supplied
    `{key}.dynamic.npy` masks take precedence frame by frame wherever they mark any pixel
    (`merge_segmenter_masks`, rule "prefer_segmenter"): "supplied>flow_residual". Without flow
    the supplied masks alone ("supplied"), else no mask (None, "none").
    """
    supplied = prepared.clip.dynamic
    if supplied is None and fitted is not None:
        return np.asarray(fitted, bool), "fit_irls"
    if prepared.flows is None:
        return (None, "none") if supplied is None else (np.asarray(supplied, bool), "supplied")
    estimated = flow_residual_dynamic_masks(prepared.flows, depths, K_pixels, c2w)
    if supplied is None:
        return estimated.dynamic, estimated.method
    merged = merge_segmenter_masks(estimated, np.asarray(supplied, bool), rule="prefer_segmenter")
    return merged.dynamic, f"supplied>{estimated.method}"


def lift_tracks(prepared: PreparedClip, world: np.ndarray, c2w: np.ndarray, depths: np.ndarray,
                flying: np.ndarray) -> Tracks3D:
    """2D tracks -> 3D tracks in the world and in the first camera's frame
    (`egomono4d.correspondence.lift_tracks_to_3d`, visibility-aware, never across depth edges)."""
    return lift_tracks_to_3d(prepared.tracks2d, world, c2w, depth=depths, flying=flying)


def failure_row(spec_hash: str, failed: ClipFailure, spec: ReconstructJob, shard_id: str | None = None) -> dict:
    """The `clips` row of a failed clip (status "failed", the reason in `error`)."""
    m = getattr(failed, "metadata", None)
    return clip_row(
        failed.key,
        shard_id if shard_id is not None else getattr(failed, "shard_id", ""),
        "failed",
        error=failed.reason,
        fps=None if m is None else m.fps,
        source_video=None if m is None else m.source_video,
        start_frame=None if m is None else m.start_frame,
        annotation=None if m is None else m.annotation,
        depth_source=spec.depth.source,
        spec_hash=spec_hash,
    )
