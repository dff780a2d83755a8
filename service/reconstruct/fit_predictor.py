"""`FitClipPredictor`: the replica's predictor for `depth.source: fit` (egomono4d.fitting, experimental).

Clip by clip (`per_clip = True`): each of the clip's windows (the spec's `windows`: with `fit`, a
window is one fit problem, e.g. 24 frames overlapping by 4) is fitted to the clip's own flow and 2D
tracks by `egomono4d.fitting.FitPredictor`; the finish stage stitches the windows as for the network.
The fit's figures (residual in pixels, steps, focal) go into the `clips` row (`row_extra["fit_json"]`)
and to the dashboard (`egomono4d_fit_*` metrics); with `irls` the fit's dynamic masks go with the windows
(`ClipWindows.dynamic`; stored by the finish stage when the clip supplies none, `dynamic_source` "fit_irls"). A clip that cannot be fitted raises `FitError`
(the replica turns it into that clip's failure with the reason).
"""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from egomono4d.fitting import FitError, FitPredictor
from egomono4d.geometry import plan_windows
from egomono4d.reconstruction import make_windows, predict_windows
from jobs.spec import ReconstructJob
from service.reconstruct.records import ClipStageError, ClipWindows, checkpoint_hash
from service.runtime.metrics import MetricSpec, metric

__all__ = ["FitClipPredictor"]


# the fit's dashboard metrics, declared once (`service.runtime.metrics.MetricSpec`)
FIT_METRICS: dict[str, MetricSpec] = {m.name: m for m in (
    MetricSpec("egomono4d_fit_step", "gauge", "step of the clip being fitted", ("replica",)),
    MetricSpec("egomono4d_fit_residual_px", "gauge", "induced-flow residual of the fit (px)", ("replica",)),
    MetricSpec("egomono4d_fit_clips", "counter", "clips fitted, by status", ("status",)),
)}


def _record(name: str, value: float, tags: dict) -> None:
    spec = FIT_METRICS[name]
    try:
        m = metric(spec.kind, spec.name, spec.description, spec.tag_keys)
        (m.inc if spec.kind == "counter" else m.set)(value, tags=tags)
    except Exception:  # metrics never break a fit (no Ray in library use, old metrics module, ...)
        pass


class FitClipPredictor:
    """Hosts per-clip fits in a replica (see the module docstring); `setup` = `__init__(spec)`."""

    per_clip = True
    name = "fit"

    def __init__(self, spec: ReconstructJob):
        self.spec = spec
        self.config = spec.depth.fit
        self.device = "cpu"
        self.network = None
        self.checkpoint_hash = "none"
        if self.config.parametrization == "network":
            from egomono4d import model as model_lib  # start-up cost: the network, network fits only

            self.network = model_lib.build_model(self.config.network_preset)
            if self.config.init == "checkpoint":
                model_lib.load_official_state_dict(self.network, spec.model.checkpoint)
                self.checkpoint_hash = checkpoint_hash(spec.model.checkpoint)
            else:
                self.checkpoint_hash = "random-init"
        self.replica = f"fit-{id(self):x}"

    @classmethod
    def plan_windows(cls, spec: ReconstructJob, num_frames: int) -> list[tuple[int, int]]:
        """The fit problems of a clip: the spec's sliding windows (`windows.size`, `windows.overlap`)."""
        return plan_windows(num_frames, spec.windows.size, spec.windows.overlap)

    @staticmethod
    def window_extras(prepared) -> dict:
        """Flow validity (both directions), the clip's 2D tracks, and its pixel K when supplied."""
        extras: dict = {}
        f = prepared.flows
        if f is not None:
            extras["forward_valid"] = np.asarray(f.forward_valid, np.float32)
            extras["backward_valid"] = np.asarray(f.backward_valid, np.float32)
        tracks = prepared.tracks2d
        if tracks is not None:
            extras["track_xy"] = np.asarray(tracks.positions, np.float32)
            extras["track_visible"] = np.asarray(tracks.visible, np.float32)
        if prepared.intrinsics_source == "supplied":
            K = prepared.clip.intrinsics
            if K is None:
                raise ClipStageError(f"{prepared.key}: intrinsics.source='supplied' but the clip has no intrinsics")
            extras["intrinsics_pixels"] = np.broadcast_to(np.asarray(K, np.float32), (prepared.num_frames, 3, 3)).copy()
        return extras

    def predict_clip(self, prepared):
        """Fit every window of `prepared` → `ClipWindows` (its `WindowOutput`, compact, one entry per window) with
        `row_extra`."""
        started = time.perf_counter()
        if prepared.flows is None:
            raise FitError(f"{prepared.key}: depth.source='fit' needs optical flow (flow.name must not be 'none')")
        tags = {"replica": self.replica}

        def progress(step: int, residual: float) -> None:
            _record("egomono4d_fit_step", float(step), tags)
            _record("egomono4d_fit_residual_px", residual, tags)

        fitter = FitPredictor(self.config, network=self.network, progress=progress, key=prepared.key)
        batch = make_windows(
            prepared.clip.frames, prepared.flows.forward, prepared.flows.backward,
            windows=prepared.windows, extras=self.window_extras(prepared),
        )  # fmt: skip
        try:
            out = predict_windows(fitter, batch, windows_per_batch=1)
        except FitError:
            _record("egomono4d_fit_clips", 1.0, {"status": "failed"})
            raise
        _record("egomono4d_fit_clips", 1.0, {"status": "ok"})
        fits = fitter.fits
        sizes = [stop - start for start, stop in prepared.windows]
        summary = {
            "residual_px": round(float(sum(f.residual_px * n for f, n in zip(fits, sizes)) / sum(sizes)), 4),
            "initial_residual_px": round(float(sum(f.initial_residual_px * n for f, n in zip(fits, sizes)) / sum(sizes)), 4),
            "window_residual_px": [round(f.residual_px, 4) for f in fits],
            "steps": int(sum(f.steps for f in fits)),
            "stopped_early": all(f.stopped_early for f in fits),
            "focal_px": [round(f.focal_px, 3) for f in fits],
            "focal_source": fits[0].focal_source,
            "seconds": round(time.perf_counter() - started, 3),
            "chunks": len(fits),
        }
        return ClipWindows(
            output=out.compact(),
            model=self.name,
            checkpoint_hash=self.checkpoint_hash,
            infer_s=time.perf_counter() - started,
            row_extra={"fit_json": json.dumps(summary)},
            # the reweighting's dynamic masks (FitConfig.irls): the finish stage stores them as the clip's
            # dynamic mask when the clip supplies none (clips.dynamic_source "fit_irls")
            dynamic=None if any(f.dynamic is None for f in fits) else np.stack([f.dynamic.numpy() for f in fits]).astype(bool),
        )

    def forward_window(self, videos: torch.Tensor, flows_forward, flows_backward, **extras):
        """Window signature too (library callers): fits each window (`egomono4d.fitting.FitPredictor`)."""
        return FitPredictor(self.config, network=self.network).forward_window(videos, flows_forward, flows_backward, **extras)
