"""Window predictors the replica actors host: the network, the RGB-D (provided depth) path, a stand-in.

Every predictor has the model's `forward_window(videos (B,F,3,H,W) in [0,1], flows_forward,
flows_backward (B,F-1,H,W,2) normalized, **extras) -> WindowOutput` (docs/conventions.md: depths (B,F,H,W),
intrinsics **normalized**, extrinsics camera-to-world with each window's frame 0 = identity, weights
(B,F-1,H,W) in (0,1)). A clip's supplied camera reaches every predictor under one name and convention:
the extra `intrinsics_pixels`, **pixel** K (B,F,3,3) at the window's H×W (`window_extras`); a predictor
that needs it normalized converts with `egomono4d.geometry.normalize_intrinsics`.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch

from egomono4d.geometry import normalize_intrinsics, plan_windows, unproject
from egomono4d.model.output import WindowOutput
from egomono4d.reconstruction import ProvidedDepthPredictor
from jobs.spec import ReconstructJob
from service.reconstruct.fit_predictor import FitClipPredictor
from service.reconstruct.records import ClipStageError, checkpoint_hash


class StandInPredictor:
    """Fixed latency per window, no CPU work worth the name: fronto-parallel planes at 1 m,
    identity poses, the supplied (`intrinsics_pixels` extra) or a 60°-FOV camera, confidence 0.5.
    For pipeline tests and the pipeline benchmark (an accelerator's stand-in).
    `forward_window` has the model's signature (egomono4d.reconstruction.WindowPredictor)."""

    name = "stand_in"
    checkpoint_hash = "none"

    def __init__(self, latency_s: float):
        self.latency_s = float(latency_s)

    @staticmethod
    def window_extras(prepared) -> dict | None:
        """The clip's pixel K (T, 3, 3) as `intrinsics_pixels` when it has one."""
        K = prepared.clip.intrinsics
        if K is None:
            return None
        return {"intrinsics_pixels": np.broadcast_to(K, (prepared.num_frames, 3, 3)).astype(np.float32)}

    def forward_window(self, videos: torch.Tensor, flows_forward, flows_backward, **extras) -> WindowOutput:
        start = time.perf_counter()
        B, F, _, H, W = videos.shape
        K_pix = extras.get("intrinsics_pixels")
        if K_pix is not None:
            K = normalize_intrinsics(K_pix.to(torch.float32), H, W)
        else:
            f = 0.5 * W / float(np.tan(np.radians(30.0)))
            K = torch.tensor([[f / W, 0, 0.5], [0, f / H, 0.5], [0, 0, 1.0]]).expand(B, F, 3, 3).clone()
        depths = torch.ones(1).expand(B, F, H, W)  # views: no per-pixel work, like an accelerator's output
        ones_surface = unproject(torch.ones(1, 1, H, W), K[:1, :1], normalized=True)
        out = WindowOutput(
            depths=depths,
            surfaces=ones_surface.expand(B, F, H, W, 3),
            intrinsics=K,
            extrinsics=torch.eye(4).expand(B, F, 4, 4).clone(),
            weights=torch.full((1,), 0.5).expand(B, F - 1, H, W),
            intrinsics_source="predicted" if K_pix is None else "supplied",
        )
        remaining = self.latency_s * B - (time.perf_counter() - start)
        if remaining > 0:
            time.sleep(remaining)  # the "accelerator" is busy; this process uses no CPU meanwhile
        return out


class SerializedPredictor:
    """Wraps a predictor so that concurrent callers (replica threads) run `forward_window` one at
    a time (one accelerator), while their host-side preparation overlaps."""

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.checkpoint_hash = inner.checkpoint_hash
        self.device = getattr(inner, "device", None)
        self.window_extras = getattr(inner, "window_extras", lambda prepared: None)
        self.per_clip = getattr(inner, "per_clip", False)
        if self.per_clip:
            self.predict_clip = inner.predict_clip
        self._lock = threading.Lock()
        self.busy_s = 0.0  # seconds spent inside forward_window

    def forward_window(self, *args, **kwargs) -> WindowOutput:
        with self._lock:
            t0 = time.perf_counter()
            try:
                return self.inner.forward_window(*args, **kwargs)
            finally:
                self.busy_s += time.perf_counter() - t0


def _resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("model.device='cuda' but this replica sees no CUDA device (check gpus_per_replica)")
    return device


class NetworkPredictor:
    """The EgoMono4D network (`egomono4d.model.build_model(preset)`), weights loaded once."""

    def __init__(self, spec: ReconstructJob):
        from egomono4d import model as model_lib  # start-up cost: the network, in replicas only

        self.device = _resolve_device(spec.model.device)
        self.dtype = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}[spec.model.dtype]
        net = model_lib.build_model(spec.model.preset)
        if spec.model.checkpoint:
            model_lib.load_official_state_dict(net, spec.model.checkpoint)
            self.checkpoint_hash = checkpoint_hash(spec.model.checkpoint)
        elif spec.model.allow_random_weights:
            self.checkpoint_hash = "random-init"
        else:  # the spec refuses this too; a replica never serves a network with random weights by accident
            raise ValueError("model.checkpoint is not set and model.allow_random_weights is false")
        self.net = net.to(self.device).eval()
        self.name = f"egomono4d-{spec.model.preset}"

    @staticmethod
    def window_extras(prepared) -> dict | None:
        """`intrinsics_pixels` = the clip's pixel K (T, 3, 3, float64) when `prepared.intrinsics_source ==
        "supplied"` (the network normalizes it and uses it for unprojection and poses); else none."""
        if prepared.intrinsics_source != "supplied":
            return None
        if prepared.clip.intrinsics is None:
            raise ClipStageError(f"{prepared.key}: intrinsics.source='supplied' but the clip has no intrinsics")
        K = torch.as_tensor(np.asarray(prepared.clip.intrinsics, np.float64))
        return {"intrinsics_pixels": K.expand(prepared.num_frames, 3, 3).contiguous()}

    @torch.inference_mode()
    def forward_window(self, videos, flows_forward, flows_backward, intrinsics_pixels=None, **_extras) -> WindowOutput:
        """`intrinsics_pixels`: optional pixel K (B, F, 3, 3) or (B, 3, 3) — the clip's supplied camera,
        used instead of the predicted one for unprojection and poses (`intrinsics_source="supplied"`)."""
        autocast = torch.autocast(
            device_type=self.device.split(":")[0], dtype=self.dtype, enabled=self.dtype != torch.float32
        )
        with autocast:
            out = self.net.forward_window(videos, flows_forward, flows_backward, intrinsics_pixels=intrinsics_pixels)
        return out.to(device="cpu", dtype=torch.float32)


class ProvidedDepthWindowPredictor:
    """RGB-D path: `egomono4d.reconstruction.ProvidedDepthPredictor` (poses by weighted Procrustes
    from each clip's own metric depth, supplied intrinsics and flow; extras `depths`,
    `intrinsics_pixels`, `backward_weights`)."""

    name = "provided_depth"
    checkpoint_hash = "none"
    device = "cpu"

    def __init__(self, spec: ReconstructJob):
        self.impl = ProvidedDepthPredictor()

    @staticmethod
    def window_extras(prepared) -> dict:
        """The clip's metric depths, pixel K and flow weights (`ProvidedDepthPredictor.clip_extras`)."""
        f = prepared.flows
        weights = None if f is None else f.backward_valid.astype(np.float32)
        return ProvidedDepthPredictor.clip_extras(prepared.clip.depth, prepared.clip.intrinsics, weights)

    def forward_window(self, videos, flows_forward, flows_backward, **extras) -> WindowOutput:
        return self.impl.forward_window(videos, flows_forward, flows_backward, **extras)


def predictor_type(spec: ReconstructJob) -> type:
    """The predictor class for this spec (one place that maps spec -> predictor)."""
    if spec.depth.source == "fit":
        return FitClipPredictor
    if spec.depth.source == "provided":
        return ProvidedDepthWindowPredictor
    if spec.model.name == "stand_in":
        return StandInPredictor
    return NetworkPredictor


def plan_windows_for(spec: ReconstructJob, num_frames: int) -> list[tuple[int, int]]:
    """The clip's windows: the predictor's own plan (`plan_windows(spec, T)`, e.g. the whole clip for a
    per-clip fit) or the spec's sliding windows."""
    cls = predictor_type(spec)
    if hasattr(cls, "plan_windows"):
        return cls.plan_windows(spec, num_frames)
    return plan_windows(num_frames, spec.windows.size, spec.windows.overlap)


def get_predictor(spec: ReconstructJob):
    """The predictor a replica hosts for this spec: `forward_window` (or `per_clip = True` and
    `predict_clip(prepared) -> ClipWindows`), `window_extras(prepared)`, `name`, `checkpoint_hash`."""
    cls = predictor_type(spec)
    if cls is StandInPredictor:
        return StandInPredictor(spec.model.stand_in_latency_s)
    return cls(spec)
