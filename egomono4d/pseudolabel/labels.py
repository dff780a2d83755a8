"""`make_labels`: one clip's pseudo-labels from its prior and its flow.

- non-flying: 1 − flying, flying = |np.gradient(prior depth)| > `flying_threshold` (reference 0.05,
  absolute depth units per pixel; `egomono4d.geometry.flying_pixel_mask`).
- static: the reference's epipolar rule (`egomono4d.correspondence.epipolar_dynamic_masks`: LMedS
  fundamental matrix per neighbour, squared Sampson error zeroed below its 80 % quantile, dynamic above
  H·W / binary_open_value, binary opening); supplied `{key}.dynamic.npy` masks `prefer` (per frame, the
  supplied mask where it marks any pixel, else the epipolar one — the reference's Epic-Kitchens rule),
  `union`, or `ignore`. method "none": everything static except the supplied masks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class StaticMaskConfig(BaseModel):
    """Static masks (`make_labels(..., config=)`; the pseudo-label spec's `static`): the reference's epipolar
    rule on the `flow` provider's flow (LMedS fundamental matrix per neighbour, squared Sampson error zeroed
    below its `quantile`, dynamic above H·W / `binary_open_value`, binary opening). supplied: how a clip's
    `{key}.dynamic.npy` masks combine with it — `prefer` (the reference on Epic-Kitchens: a frame's supplied
    mask where it marks any pixel, the epipolar mask otherwise), `union`, or `ignore`.
    flying_threshold: |∇ prior depth| above which a pixel is flying (reference: 0.05)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Literal["epipolar", "none"] = "epipolar"
    quantile: float = Field(default=0.8, gt=0.0, lt=1.0)
    binary_open_value: float = Field(default=5000.0, gt=0.0)
    supplied: Literal["prefer", "union", "ignore"] = "prefer"
    flying_threshold: float = Field(default=0.05, gt=0.0)


@dataclass
class PseudoLabels:
    """One clip's labels at the label resolution H×W (T frames).

    prior_depth:      (T, H, W) float16 z-depth of the prior (metres for `provided`)
    prior_intrinsics: (T, 3, 3) float32 **normalized** K (fx/W, fy/H, cx/W, cy/H)
    non_flying:       (T, H, W) bool, True = not a flying pixel of the prior depth
    static:           (T, H, W) bool, True = static (not moving independently of the camera)
    info:             JSON-ready dict (resolution, prior, static_method, notes, ...)
    """

    prior_depth: np.ndarray
    prior_intrinsics: np.ndarray
    non_flying: np.ndarray
    static: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.prior_depth.shape[0])

    def validate(self, key: str = "clip") -> PseudoLabels:
        t, h, w = self.prior_depth.shape
        for name, arr, shape in (
            ("prior_intrinsics", self.prior_intrinsics, (t, 3, 3)),
            ("non_flying", self.non_flying, (t, h, w)),
            ("static", self.static, (t, h, w)),
        ):
            if tuple(arr.shape) != shape:
                raise ValueError(f"{key}: pseudo-label {name} has shape {tuple(arr.shape)}, expected {shape}")
        if not np.isfinite(self.prior_intrinsics).all():
            raise ValueError(f"{key}: pseudo-label prior_intrinsics are not finite")
        return self


def make_labels(
    frames: np.ndarray,
    depth: np.ndarray,
    intrinsics_normalized: np.ndarray,
    flows=None,
    supplied_dynamic: np.ndarray | None = None,
    *,
    static_method: str = "epipolar",
    quantile: float = 0.8,
    binary_open_value: float = 5000.0,
    supplied: str = "prefer",
    flying_threshold: float = 0.05,
    key: str = "clip",
    config: StaticMaskConfig | None = None,
) -> PseudoLabels:
    """frames (T, H, W, 3) uint8; depth (T, H, W) prior z-depth; intrinsics (T, 3, 3) normalized;
    flows: `egomono4d.correspondence.FlowResult` (pixels) for the epipolar rule; supplied_dynamic (T, H, W)
    bool or None (True = dynamic). `config` (a `StaticMaskConfig`) replaces the five mask keywords."""
    if config is not None:
        static_method, quantile, binary_open_value = config.method, config.quantile, config.binary_open_value
        supplied, flying_threshold = config.supplied, config.flying_threshold
    from egomono4d.correspondence.masks import (
        DynamicMasks,
        epipolar_dynamic_masks,
        flying_pixel_masks,
        merge_segmenter_masks,
    )

    t, h, w = frames.shape[:3]
    depth = np.asarray(depth, np.float32)
    if depth.shape != (t, h, w):
        raise ValueError(f"{key}: prior depth {depth.shape} does not match the frames {(t, h, w)}")
    non_flying = ~flying_pixel_masks(depth, flying_threshold)
    if static_method == "epipolar":
        if flows is None:
            raise ValueError(f"{key}: the epipolar static masks need the clip's flow")
        estimated = epipolar_dynamic_masks(flows, quantile=quantile, binary_open_value=binary_open_value)
    elif static_method == "none":
        estimated = DynamicMasks(np.zeros((t, h, w), bool), np.ones(t, bool), "none")
    else:
        raise ValueError(f"unknown static mask method {static_method!r}")
    if supplied_dynamic is not None and supplied != "ignore":
        rule = "prefer_segmenter" if supplied == "prefer" else "union"
        estimated = merge_segmenter_masks(estimated, np.asarray(supplied_dynamic, bool), rule)
    info = {
        "height": h,
        "width": w,
        "num_frames": t,
        "static_method": estimated.method,
        "static_determined": [bool(x) for x in estimated.determined],
        "flying_threshold": flying_threshold,
        "notes": list(estimated.notes),
    }
    return PseudoLabels(
        prior_depth=depth.astype(np.float16),
        prior_intrinsics=np.asarray(intrinsics_normalized, np.float32).reshape(t, 3, 3),
        non_flying=non_flying,
        static=~estimated.dynamic,
        info=info,
    ).validate(key)
