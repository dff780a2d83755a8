"""Static/dynamic masks: the reference's epipolar fallback, a flow residual against ego-motion,
and the merge with an external hand-object segmenter's masks.

All masks are (T, H, W) bool on each frame's pixels, True = **dynamic** (moves independently of
the camera); `DynamicMasks.static` gives the static mask the losses use. Flying pixels come from
`egomono4d.geometry.flying_pixel_mask` (one implementation for the whole project).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
import torch

from egomono4d import geometry

from .flow_result import FlowResult
from .sampling import pixel_centres

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))  # skimage.morphology.disk(1)


@dataclass
class DynamicMasks:
    """dynamic: (T, H, W) bool; determined: (T,) bool, False where a frame's mask could not be
    estimated (it is then all False = static, and `notes` says why); method: how it was made."""

    dynamic: np.ndarray
    determined: np.ndarray
    method: str
    notes: tuple[str, ...] = field(default=())

    @property
    def static(self) -> np.ndarray:
        """(T, H, W) float32, 1 = static (the reference's static-mask convention)."""
        return (~self.dynamic).astype(np.float32)


def flying_pixel_masks(depth, threshold: float = 0.05) -> np.ndarray:
    """(T, H, W) bool flying pixels of z-depth (T, H, W) (numpy or torch): |∇depth| > threshold.

    A numpy adapter of `egomono4d.geometry.flying_pixel_mask` (the one implementation; reference
    thresholds 0.05 in training, 0.03 in the demo, absolute depth units per pixel).
    """
    tensor = depth if isinstance(depth, torch.Tensor) else torch.from_numpy(np.asarray(depth, dtype=np.float32))
    return geometry.flying_pixel_mask(tensor, threshold).cpu().numpy()


def _open(mask: np.ndarray) -> np.ndarray:
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, _CROSS).astype(bool)


def sampson_error(x1: np.ndarray, x2: np.ndarray, fundamental: np.ndarray) -> np.ndarray:
    """Squared Sampson distance (N,) of correspondences x1 -> x2 (N, 2) under F (x2ᵀ F x1 = 0)."""
    f = np.asarray(fundamental, dtype=np.float64)
    u1, v1, u2, v2 = x1[:, 0], x1[:, 1], x2[:, 0], x2[:, 1]
    # components written out: (N, 3) @ (3, 3) matmuls are ~20× slower in numpy
    a0 = f[0, 0] * u1 + f[0, 1] * v1 + f[0, 2]  # F x1
    a1 = f[1, 0] * u1 + f[1, 1] * v1 + f[1, 2]
    a2 = f[2, 0] * u1 + f[2, 1] * v1 + f[2, 2]
    b0 = f[0, 0] * u2 + f[1, 0] * v2 + f[2, 0]  # Fᵀ x2
    b1 = f[0, 1] * u2 + f[1, 1] * v2 + f[2, 1]
    numerator = np.square(u2 * a0 + v2 * a1 + a2)
    return numerator / np.maximum(a0 * a0 + a1 * a1 + b0 * b0 + b1 * b1, 1e-20)


def epipolar_dynamic_masks(
    flows: FlowResult,
    *,
    quantile: float = 0.8,
    binary_open_value: float = 5000.0,
    fit_points: int = 5000,
    min_motion_px: float = 0.05,
    estimator: Literal["lmeds", "ransac"] = "lmeds",
    ransac_threshold_px: float = 0.5,
    seed: int = 0,
) -> DynamicMasks:
    """The reference's epipolar fallback (its `get_epipolar_error_masks`), per frame t:

    for each neighbour (t-1 via backward[t-1], t+1 via forward[t]; both live on frame t's pixels)
    fit a fundamental matrix by LMedS to the flow correspondences in [-1, 1] coordinates, take
    the squared Sampson error × ((H + W) / 2)², the maximum over neighbours, zero it below its
    `quantile` (0.8), and call dynamic what exceeds H·W / `binary_open_value` (5000 for
    Epic-Kitchens in the reference), followed by a binary opening with a 3×3 cross.

    Deliberate differences: the forward neighbour uses the forward flow (the reference reads the
    backward flow of the next pair there), and F is fitted on up to `fit_points` forward-backward
    valid pixels (the reference: all pixels) — far faster and not fooled by occlusions.
    `estimator="ransac"` (threshold `ransac_threshold_px` pixels) is offered because LMedS is
    unstable when the static flow is nearly noise-free and the baseline small (measured in the bench).
    A frame is undetermined (all static, with a note) when it has no neighbour, too few valid
    correspondences, the camera (almost) does not move (median flow < `min_motion_px`: F is then
    degenerate), or LMedS finds no F.
    """
    t, h, w = flows.num_frames, flows.height, flows.width
    dynamic = np.zeros((t, h, w), bool)
    determined = np.zeros(t, bool)
    notes: list[str] = []
    if t < 2:
        return DynamicMasks(dynamic, determined, "epipolar", (f"clip has {t} frame(s): no neighbours for the epipolar test",))
    rng = np.random.default_rng(seed)
    scale = np.array([2.0 / w, 2.0 / h])
    x1_all = (pixel_centres(h, w).reshape(-1, 2) * scale - 1.0).astype(np.float64)
    fac = (h + w) / 2
    threshold = h * w / binary_open_value
    for frame in range(t):
        neighbours = []
        if frame > 0:
            neighbours.append((flows.backward[frame - 1], flows.backward_valid[frame - 1]))
        if frame < t - 1:
            neighbours.append((flows.forward[frame], flows.forward_valid[frame]))
        errors, reasons = [], []
        for flow, valid in neighbours:
            flow_n = flow.reshape(-1, 2).astype(np.float64) * scale
            x2_all = x1_all + flow_n
            index = np.flatnonzero(valid.reshape(-1))
            if index.size < 16:
                reasons.append(f"{index.size} valid correspondences")
                continue
            moving = flow.reshape(-1, 2)[index]
            if np.median(np.abs(moving[:, 0]) + np.abs(moving[:, 1])) < min_motion_px:
                reasons.append("no camera motion (degenerate fundamental matrix)")
                continue
            if index.size > fit_points:
                index = rng.choice(index, fit_points, replace=False)
            if estimator == "ransac":
                fundamental, _ = cv2.findFundamentalMat(
                    x1_all[index], x2_all[index], cv2.FM_RANSAC, ransac_threshold_px * 2.0 / max(h, w), 0.999
                )
            else:
                fundamental, _ = cv2.findFundamentalMat(x1_all[index], x2_all[index], cv2.FM_LMEDS)
            if fundamental is None or fundamental.shape[0] < 3:
                reasons.append("LMedS found no fundamental matrix")
                continue
            errors.append(sampson_error(x1_all, x2_all, fundamental[:3]).reshape(h, w) * fac**2)
        if not errors:
            notes.append(f"frame {frame}: epipolar mask undetermined ({'; '.join(reasons)})")
            continue
        error = errors[0] if len(errors) == 1 else np.maximum(errors[0], errors[1])
        error = np.where(error <= np.quantile(error, quantile), 0.0, error)
        dynamic[frame] = _open(error > threshold)
        determined[frame] = True
    return DynamicMasks(dynamic, determined, "epipolar", tuple(notes))


_RIGID_CHUNK_POINTS = 1 << 20  # pixels per pass of rigid_flow (a few frames at a time, bounded temporaries)


def _rigid_chunks(depth, intrinsics, extrinsics):
    """The rigid flow of `rigid_flow` a few pairs at a time: yields (direction "forward" | "backward", pairs
    (slice of the T-1 pairs), flow (n, 2, H·W) float32 torch pixels (x row, y row), good (n, H·W) bool torch)."""
    # Per pair one 3×3 map A = K_dst R K_src⁻¹ and offset b = K_dst t (formed in float64 so long camera
    # paths do not lose precision): the target's homogeneous pixel is z · A [u, v, 1] + b, one (3 × 3)·(3 × HW)
    # matmul and one multiply-add per pixel in float32 (pixel error ~1e-4 px at these sizes), a few frames
    # at a time. The pixels are planar (x, y, z rows of H·W): every later pass reads contiguous rows.
    depth_t = torch.as_tensor(np.asarray(depth), dtype=torch.float32)
    k = torch.as_tensor(np.asarray(intrinsics), dtype=torch.float64)
    poses = torch.as_tensor(np.asarray(extrinsics), dtype=torch.float64)
    t, h, w = depth_t.shape
    if k.ndim == 2:
        k = k.expand(t, 3, 3)
    if poses.shape != (t, 4, 4) or k.shape != (t, 3, 3):
        raise ValueError(
            f"rigid_flow: depth {tuple(depth_t.shape)} needs extrinsics (T, 4, 4) and intrinsics (3, 3) or (T, 3, 3), "
            f"got {tuple(poses.shape)} and {tuple(k.shape)}"
        )
    grid = geometry.pixel_grid(h, w, normalized=False, dtype=torch.float32).reshape(h * w, 2).T.contiguous()  # (2, HW)
    homogeneous = torch.cat([grid, torch.ones(1, h * w)], dim=0)  # (3, HW)
    k_inv = torch.linalg.inv(k)
    step = max(1, _RIGID_CHUNK_POINTS // (h * w))
    for direction, src, dst in (("forward", slice(0, t - 1), slice(1, t)), ("backward", slice(1, t), slice(0, t - 1))):
        relative = geometry.relative_pose(poses[dst], poses[src])  # camera src -> camera dst, float64
        linear = (k[dst] @ relative[:, :3, :3] @ k_inv[src]).float()  # (N, 3, 3) A
        offset = (k[dst] @ relative[:, :3, 3:]).float()  # (N, 3, 1) b
        z_src = depth_t[src].reshape(-1, 1, h * w)
        for first in range(0, z_src.shape[0], step):
            c = slice(first, min(first + step, z_src.shape[0]))
            image = torch.addcmul(offset[c], linear[c] @ homogeneous, z_src[c])  # (n, 3, HW)
            z = image[:, 2]
            good = (z > 1e-6) & (z_src[c, 0] > 0)
            xy = image[:, :2].div_(z[:, None])  # in place (the product is ours); meaningless where z <= 1e-6: not good
            good &= torch.isfinite(xy[:, 0]) & torch.isfinite(xy[:, 1])
            yield direction, c, xy.sub_(grid), good


def rigid_flow(depth, intrinsics, extrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The flow the camera motion alone would cause, from z-depth and poses.

    depth (T, H, W) metres; intrinsics (3, 3) or (T, 3, 3) **pixels**; extrinsics (T, 4, 4)
    camera-to-world. Returns (forward, backward) (T-1, H, W, 2) pixels and their validity
    (T-1, H, W) bool (finite depth > 0, in front of the other camera). numpy in, numpy out.
    """
    t, h, w = np.shape(depth)
    flows = {d: np.empty((max(t - 1, 0), h, w, 2), np.float32) for d in ("forward", "backward")}
    oks = {d: np.empty((max(t - 1, 0), h, w), bool) for d in ("forward", "backward")}
    for direction, pairs, flow, good in _rigid_chunks(depth, intrinsics, extrinsics):
        flows[direction][pairs] = flow.transpose(1, 2).reshape(-1, h, w, 2).numpy()
        oks[direction][pairs] = good.reshape(-1, h, w).numpy()
    return flows["forward"], flows["backward"], oks["forward"], oks["backward"]


def flow_residual_dynamic_masks(
    flows: FlowResult,
    depth,
    intrinsics,
    extrinsics,
    *,
    threshold_px: float = 1.0,
    relative: float = 0.1,
    opening: bool = True,
) -> DynamicMasks:
    """Dynamic where the measured flow disagrees with the ego-motion flow (`rigid_flow`).

    A pixel of frame t is dynamic when, in either direction with a forward-backward valid measured
    flow (to t-1 via backward[t-1], to t+1 via forward[t]), |measured − rigid| > threshold_px +
    relative · |rigid|; then a 3×3-cross opening removes specks. depth (T, H, W) z-depth metres,
    intrinsics pixels, extrinsics (T, 4, 4) camera-to-world (ground truth or reconstructed).
    The rigid flow is compared chunk by chunk as it is made (`_rigid_chunks`), never stored.
    """
    t, h, w = flows.num_frames, flows.height, flows.width
    if np.shape(depth) != (t, h, w):
        raise ValueError(f"depth: expected shape {(t, h, w)} to match the flows, got {np.shape(depth)}")
    dynamic = np.zeros((t, h, w), bool)
    determined = np.zeros(t, bool)
    if t < 2:
        return DynamicMasks(dynamic, determined, "flow_residual", (f"clip has {t} frame(s): no flow to compare",))
    measured = {"forward": (flows.forward, flows.forward_valid), "backward": (flows.backward, flows.backward_valid)}
    for direction, pairs, rigid, good in _rigid_chunks(depth, intrinsics, extrinsics):
        flow, valid = measured[direction]
        observed = torch.from_numpy(np.ascontiguousarray(flow[pairs], np.float32)).reshape(-1, h * w, 2)
        bound = (rigid[:, 0] * rigid[:, 0]).addcmul_(rigid[:, 1], rigid[:, 1]).sqrt_().mul_(relative).add_(threshold_px)
        difference = rigid.sub_(observed.transpose(1, 2))  # rigid − measured, in place, planar (n, 2, HW)
        squared = (difference[:, 0] * difference[:, 0]).addcmul_(difference[:, 1], difference[:, 1])
        ok = good & torch.from_numpy(np.ascontiguousarray(valid[pairs], bool)).reshape(good.shape)
        exceeds = (ok & (squared > bound.mul_(bound))).reshape(-1, h, w).numpy()  # |residual| > bound, squared
        if direction == "forward":  # on frames 0..T-2
            dynamic[pairs] |= exceeds
        else:  # on frames 1..T-1
            dynamic[pairs.start + 1 : pairs.stop + 1] |= exceeds
    if opening:
        dynamic = np.stack([_open(m) for m in dynamic])
    determined[:] = True
    return DynamicMasks(dynamic, determined, "flow_residual")


def merge_segmenter_masks(
    estimated: DynamicMasks,
    segmenter,
    rule: Literal["prefer_segmenter", "union"] = "prefer_segmenter",
) -> DynamicMasks:
    """Merge an external hand-object segmenter's masks (T, H, W) bool (True = hands/held objects)
    supplied with the input into estimated dynamic masks.

    rule "prefer_segmenter" (the reference's: EgoHOS masks where hands are found, the epipolar
    fallback otherwise): frame by frame, the segmenter's mask if it marks any pixel, else the
    estimate. rule "union": dynamic wherever either says so. `segmenter=None` returns `estimated`.
    """
    if segmenter is None:
        return estimated
    segmenter = np.asarray(segmenter)
    if segmenter.shape != estimated.dynamic.shape:
        raise ValueError(f"segmenter masks: expected shape {estimated.dynamic.shape}, got {segmenter.shape}")
    if segmenter.dtype != bool:
        raise ValueError(f"segmenter masks: expected dtype bool (True = dynamic), got {segmenter.dtype}")
    if rule == "union":
        return DynamicMasks(estimated.dynamic | segmenter, np.ones_like(estimated.determined), f"{estimated.method}+segmenter")
    if rule != "prefer_segmenter":
        raise ValueError(f"merge rule: expected 'prefer_segmenter' or 'union', got {rule!r}")
    found = segmenter.reshape(segmenter.shape[0], -1).any(axis=1)
    dynamic = np.where(found[:, None, None], segmenter, estimated.dynamic)
    notes = tuple(n for n in estimated.notes if not any(n.startswith(f"frame {i}:") for i in np.flatnonzero(found)))
    return DynamicMasks(dynamic, estimated.determined | found, f"segmenter>{estimated.method}", notes)
