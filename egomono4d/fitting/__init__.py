"""egomono4d.fitting: per-clip fitting on a clip's own optical flow (FlowMap-style; experimental).

`fit_clip(frames, flows, config=FitConfig(...))` → `FitResult` whose `reconstruction` is the project's
`ClipReconstruction` (so the output writer takes it unchanged) and whose `residual_px` says how well the
induced flow explains the observed flow. `FitPredictor` is the same fit as a `WindowPredictor` (the
service's replicas host it for `depth: {source: fit}`). Without Ray; CPU or GPU.
"""

from .clip import fit_clip
from .config import FitConfig, FitError
from .fit import FitResult, FittedWindow, check_fittable, fit_window
from .predictor import FitPredictor

__all__ = ["FitConfig", "FitError", "FitPredictor", "FitResult", "FittedWindow", "check_fittable", "fit_clip", "fit_window"]
