"""`flow_residual_px`: how well a reconstruction's ego-motion explains an observed optical flow (pixels).

For stored outputs (z-depth, pixel K, camera-to-world poses) and a `FlowResult` of the same frames:
the rigid flow the camera motion induces (`egomono4d.correspondence.rigid_flow`) against the observed
forward and backward flow, end-point error averaged over the pixels where both are valid (forward-
backward consistent flow, depth in front of the other camera). The same figure `fit_clip` reports as
`residual_px`, recomputable from any output (network, provided depth, fit) — moving objects raise it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["flow_residual_px"]


def flow_residual_px(depths, intrinsics_pixels, extrinsics, flows) -> tuple[float, list[float]]:
    """(mean, per pair (T-1)) induced-vs-observed flow end-point error in pixels; NaN where nothing is valid.

    depths (T, H, W); intrinsics_pixels (3, 3) or (T, 3, 3); extrinsics (T, 4, 4) camera-to-world;
    flows: `FlowResult` (pixels, with `forward_valid` / `backward_valid`) at H×W."""
    from egomono4d.correspondence import rigid_flow

    forward, backward, fvalid, bvalid = rigid_flow(depths, intrinsics_pixels, extrinsics)
    fv = fvalid & np.asarray(flows.forward_valid, bool)
    bv = bvalid & np.asarray(flows.backward_valid, bool)
    ef = np.linalg.norm(forward - flows.forward, axis=-1)
    eb = np.linalg.norm(backward - flows.backward, axis=-1)
    per_pair = []
    for t in range(ef.shape[0]):
        n = fv[t].sum() + bv[t].sum()
        per_pair.append(float((ef[t][fv[t]].sum() + eb[t][bv[t]].sum()) / n) if n else float("nan"))
    total = fv.sum() + bv.sum()
    mean = float((ef[fv].sum() + eb[bv].sum()) / total) if total else float("nan")
    return mean, per_pair
