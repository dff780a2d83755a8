"""Keyframe edges of the pose graph: direct, geometry-guided DIS flow between windows' first frames.

Each window's first frame is its keyframe: its pose inside the window is the identity, so a relative
transform measured between two keyframes carries no within-window chaining error. Unlike chained flow
(overlap edges chain three predicted relative poses) or long 2D tracks (flow-chained tracks drift: on
the 400-frame synthetic clip at 96×128 their median error against the true projection grows from
0.11 px after 1–3 frames to 0.95 px after 16–31 and 4.3 px after 128+ frames, so track edges between
distant windows are biased in proportion to their gap), a direct flow between two keyframes has the
error of one flow field, whatever the time between them.

For a pair of windows (i, j), x_i ≈ M_ij x_j in window-local coordinates:
  1. predicted flow j → i from the current estimate S (world-from-window): keyframe j's surface mapped
     by S_i⁻¹ S_j and projected with keyframe i's K (and i → j likewise); the flows start DIS
     (`cv2.DISOpticalFlow`, preset medium, which refines a given initial flow), so keyframes far apart
     in time or viewpoint are matched where the estimate is roughly right. Where the estimate puts less
     than `_GUIDE_MIN_OVERLAP` of j's pixels inside i's image, DIS starts from zero;
  2. a forward-backward check (|f + b|² < 0.01 (|f|² + |b|²) + 0.5 px²) keeps consistent matches;
  3. keyframe j's surface points vs keyframe i's surface sampled at xy + flow (bilinear, never at a
     flying pixel of either), fitted rigidly (metric windows) or by Umeyama (a relative scale), with
     two trimmed refits (error > 3 × median dropped: moving points, occlusions);
  4. geometric verification: a match is an inlier when its error is below `inlier_tolerance` × its
     depth; the edge is kept when the inliers are at least `min_inliers` of keyframe j's pixels, and it
     is refitted on them (its sigmas are the pose graph's rule, `pose_graph._edge`).
Pairs: "keyframe" edges for window gaps in `gaps` (e.g. 1, 2, 4, 8); "loop" edges (revisits) for
windows further apart whose keyframe thumbnails (32×24 grey, blurred, zero-mean, unit norm) correlate
by at least `loop_min_similarity`: per window the `loop_candidates` most similar earlier keyframes.
Appearance picks the candidates, so a loop is found even where the estimate has drifted away from it;
the geometry (3, 4) decides.

Resolution: at `level` > 0 (`match_level`) the dense DIS flow of step 1 runs on the images at pyramid
level `level` (H / 2^level × W / 2^level, area-resized; the guide from surfaces averaged over 2^level
blocks, `level_maps`), and only the matched points (keyframe j's stride grid of step 3) are then refined
at the windows' resolution by Lucas-Kanade (one level) started from that flow, both ways (the
forward-backward check of step 2 on the refined points). Dense full-resolution DIS (level 0) costs
4^level times the pixels; the sparse refinement keeps the full-resolution accuracy (docs/conventions.md,
clip refinement). Frame poses reuse the clip's own consecutive flows (the correspondence stage's
`FlowResult`) for a frame next to its keyframe instead of a new pair; at `level` > 0 their matched points are
refined by the same sparse Lucas-Kanade (started from the clip's flow) as the other pairs.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from egomono4d.correspondence.consistency import forward_backward_valid
from egomono4d.correspondence.sampling import BilinearTaps, bilinear_taps
from egomono4d.geometry import (
    all_finite,
    denormalize_intrinsics,
    pixel_grid,
    transform_points,
    weighted_procrustes,
    weighted_umeyama,
)
from egomono4d.model.output import WindowOutput

from .pose_graph import PoseGraphEdge, _edge

__all__ = ["KeyframeStats", "frame_poses", "keyframe_edges", "keyframe_images", "level_maps", "loop_candidates",
           "match_level"]

_GUIDE_MIN_OVERLAP = 0.2  # below this predicted in-image share the flow starts from zero
_BLOCK_SPREAD = 0.05  # a pyramid block whose depths spread by more than this (relative) straddles an edge
_THUMB = (32, 24)  # thumbnail width, height for the appearance candidates
_MAX_POINTS = 512  # matches fitted per pair: keyframe j's pixels on a regular stride grid (docs/conventions.md)


@dataclass
class KeyframeStats:
    """Pairs tried and edges kept, by kind ("keyframe" = window gaps, "loop" = revisits by appearance)."""

    keyframe_tried: int = 0
    keyframe_kept: int = 0
    loop_tried: int = 0
    loop_kept: int = 0


def match_level(height: int, width: int, level: int | str, min_height: int) -> int:
    """The pyramid level the refinement matches at: `level` itself (an int, reduced while H or W is not a
    multiple of 2^level), or for "auto" the coarsest level whose height is still >= `min_height`."""
    wanted = 16 if level == "auto" else int(level)
    chosen = 0
    for candidate in range(1, wanted + 1):
        f = 2**candidate
        if height % f or width % f or (level == "auto" and height // f < min_height):
            break
        chosen = candidate
    return chosen


def level_maps(surface: Tensor, flying: Tensor, level: int) -> tuple[Tensor, Tensor]:
    """(surface (H/2^l, W/2^l, 3), flying (H/2^l, W/2^l) bool) at pyramid level l of surface (H, W, 3)
    camera-space points and flying (H, W) bool: points averaged over each 2^l × 2^l block; a block is
    flying when any pixel is, when any point is not finite, or when its z spreads by more than
    `_BLOCK_SPREAD` of its smallest z."""
    if level == 0:
        return surface, flying
    f = 2**level
    if all_finite(surface):  # the common case: no per-pixel finiteness mask, no masked copy
        points, bad = surface.permute(2, 0, 1)[None], flying.to(surface.dtype)[None, None]
    else:
        finite = torch.isfinite(surface).all(-1)
        points = torch.where(finite[..., None], surface, torch.zeros_like(surface)).permute(2, 0, 1)[None]
        bad = (flying | ~finite).to(surface.dtype)[None, None]
    coarse = torch.nn.functional.avg_pool2d(points, f)[0].permute(1, 2, 0)
    z = points[:, 2:3]
    zmax = torch.nn.functional.max_pool2d(z, f)[0, 0]
    zmin = -torch.nn.functional.max_pool2d(-z, f)[0, 0]
    fly = (torch.nn.functional.max_pool2d(bad, f)[0, 0] > 0) | (zmax > zmin * (1 + _BLOCK_SPREAD))
    return coarse.contiguous(), fly


def keyframe_images(frames: np.ndarray, starts: Sequence[int], height: int, width: int) -> list[np.ndarray]:
    """Grey uint8 (height, width) images of the keyframes; frames (T, H', W', 3) uint8 RGB (resized with
    area interpolation when H'×W' is not the windows' resolution)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"refine: frames must have shape (T, H, W, 3), got {frames.shape}")
    out = []
    for s in starts:
        image = np.ascontiguousarray(frames[s])
        if image.dtype != np.uint8:
            image = np.clip(image, 0, 255).astype(np.uint8)
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if gray.shape != (height, width):
            gray = cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA)
        out.append(gray)
    return out


def _thumbnails(images: Sequence[np.ndarray]) -> np.ndarray:
    thumbs = []
    for gray in images:
        small = cv2.resize(cv2.GaussianBlur(gray, (0, 0), 2.0), _THUMB, interpolation=cv2.INTER_AREA)
        v = small.astype(np.float64).ravel()
        v -= v.mean()
        thumbs.append(v / max(np.linalg.norm(v), 1e-9))
    return np.stack(thumbs)


def loop_candidates(images: Sequence[np.ndarray], min_gap: int, per_window: int, min_similarity: float
                    ) -> list[tuple[int, int, float]]:
    """(i, j, similarity) pairs with j − i > min_gap: for each keyframe j the `per_window` earlier keyframes
    of highest thumbnail correlation, where that correlation is at least min_similarity."""
    if per_window <= 0 or len(images) <= min_gap + 1:
        return []
    thumbs = _thumbnails(images)
    similarity = thumbs @ thumbs.T
    pairs = []
    for j in range(len(images)):
        earlier = np.arange(0, j - min_gap)
        if earlier.size == 0:
            continue
        scores = similarity[j, earlier]
        for idx in np.argsort(-scores)[:per_window]:
            if scores[idx] >= min_similarity:
                pairs.append((int(earlier[idx]), j, float(scores[idx])))
    return pairs


def _predicted_flow(m_ij: Tensor, surface_j: Tensor, k_i: Tensor, grid: Tensor) -> tuple[np.ndarray, float]:
    """Flow (H, W, 2) float32 from keyframe j's pixels to where the estimate puts them in keyframe i,
    and the share of j's pixels that land inside i's image in front of it. One (HW × 3)·(3 × 3) product per
    matrix in float64 numpy (`project` ∘ `transform_points` without their per-call tensor overheads: at a
    pyramid level of a few thousand pixels those, not the arithmetic, were the cost)."""
    m = np.asarray(m_ij, np.float64)
    k = np.asarray(k_i, np.float64)
    h, w = grid.shape[:2]
    points = np.asarray(surface_j, np.float64).reshape(-1, 3)
    image = points @ (k @ m[:3, :3]).T + k @ m[:3, 3]  # K (R p + t)
    z = image[:, 2]
    safe = np.where(np.abs(z) < 1e-8, 1e-8, z)
    xy = image[:, :2] / safe[:, None]
    ok = (z > 0) & (xy[:, 0] >= 0) & (xy[:, 0] <= w) & (xy[:, 1] >= 0) & (xy[:, 1] <= h) & np.isfinite(xy).all(-1)
    flow = np.where(ok[:, None], xy - np.asarray(grid, np.float64).reshape(-1, 2), 0.0)
    return np.ascontiguousarray(flow.reshape(h, w, 2), dtype=np.float32), float(ok.mean())


def _guided_dis(dis, m_ab: Tensor, surface_a: Tensor, k_a: Tensor, image_a: np.ndarray, surface_b: Tensor,
                k_b: Tensor, image_b: np.ndarray, grid: Tensor, both: bool = True
                ) -> tuple[np.ndarray, np.ndarray | None]:
    """DIS flow b → a and a → b, (H, W, 2) float32 px each, started from where the estimate m_ab (a's frame
    from b's) puts the pixels; from zero both ways when either predicted in-image share is below
    `_GUIDE_MIN_OVERLAP` (the estimate does not see one image from the other). surface_*: (H, W, 3) points
    in each camera's frame; k_*: (3, 3) pixel intrinsics; image_*: grey (H, W) uint8 (all at one size).
    both=False: only b → a (a → b is None)."""
    guide_ba, share_ba = _predicted_flow(m_ab, surface_b, k_a, grid)
    guide_ab, share_ab = _predicted_flow(torch.linalg.inv(m_ab), surface_a, k_b, grid)
    if min(share_ba, share_ab) < _GUIDE_MIN_OVERLAP:
        guide_ba = guide_ab = None
    return dis.calc(image_b, image_a, guide_ba), dis.calc(image_a, image_b, guide_ab) if both else None


def _stride(h: int, w: int) -> int:
    return max(1, int(np.ceil(np.sqrt(h * w / _MAX_POINTS))))


def _dense_matches(flow_ji: np.ndarray, flow_ij: np.ndarray, grid: Tensor) -> tuple[Tensor, Tensor]:
    """(xy (N, 2) px in image i of keyframe j's stride-grid pixels, consistent (N,) bool) from dense flows
    j → i and i → j at the windows' resolution (forward-backward check, `forward_backward_valid`)."""
    h, w = grid.shape[:2]
    stride = _stride(h, w)
    consistent = torch.from_numpy(forward_backward_valid(flow_ji, flow_ij, alpha=0.01, beta=0.5)[::stride, ::stride])
    xy = grid[::stride, ::stride] + torch.from_numpy(flow_ji[::stride, ::stride]).to(grid.dtype)
    return xy.reshape(-1, 2), consistent.reshape(-1)


# 9×9 windows, 10 iterations: at 288×384 the same RGB-D ATE as 13×13 / 20 iterations (2.44e-5 of the extent
# on the 24-frame clip) at 0.6 of its cost; at the full resolution only (no coarser LK level, also from a
# coarse flow: the same ATE on the development clips at 96×128 to 288×384, ~0.6 of the cost; docs/conventions.md)
_LK = dict(winSize=(9, 9), maxLevel=0, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.01),
           flags=cv2.OPTFLOW_USE_INITIAL_FLOW)


@functools.lru_cache(maxsize=16)
def _stride_taps(height: int, width: int, level: int) -> tuple[np.ndarray, BilinearTaps]:
    """(start (N, 2) float32 OpenCV pixel coordinates (centres at integers) of the stride-grid pixels of an
    height × width image, row-major; their bilinear taps in the image at pyramid level `level`): the same for
    every pair of a clip, made once (read-only arrays)."""
    stride = _stride(height, width)
    yy, xx = np.mgrid[0:height:stride, 0:width:stride]
    centres = np.stack([xx, yy], -1).reshape(-1, 2).astype(np.float64) + 0.5
    taps = bilinear_taps(centres / 2**level, height // 2**level, width // 2**level)
    for array in (*vars(taps).values(), centres):
        array.flags.writeable = False
    start = (centres - 0.5).astype(np.float32)
    start.flags.writeable = False
    return start, taps


def _sparse_matches(flow_ji: np.ndarray, level: int, image_i: np.ndarray, image_j: np.ndarray, grid: Tensor
                    ) -> tuple[Tensor, Tensor]:
    """`_dense_matches` from a coarse flow j → i at pyramid level `level`: keyframe j's stride-grid pixels
    (windows' resolution) start at the coarse flow (bilinear, × 2^level) and are refined by
    Lucas-Kanade on the full-resolution grey images j → i, then tracked back i → j; consistent where both
    converge and |forward + backward|² < 0.01 (|forward|² + |backward|²) + 0.5 px²."""
    h, w = grid.shape[:2]
    start, taps = _stride_taps(h, w, level)
    init = taps.gather(np.asarray(flow_ji))  # the coarse flow at the stride pixels (bilinear, edge-clamped)
    inside = taps.inside
    guess = (start + init.astype(np.float32) * 2**level).reshape(-1, 1, 2)
    src = start.reshape(-1, 1, 2)
    fwd, ok_f, _ = cv2.calcOpticalFlowPyrLK(image_j, image_i, src, guess.copy(), **_LK)
    back, ok_b, _ = cv2.calcOpticalFlowPyrLK(image_i, image_j, fwd, src.copy(), **_LK)
    fwd, back = fwd.reshape(-1, 2).astype(np.float64), back.reshape(-1, 2).astype(np.float64)
    f, b = fwd - start, back - fwd
    error = ((f + b) ** 2).sum(-1)
    consistent = (ok_f.reshape(-1) > 0) & (ok_b.reshape(-1) > 0) & (error < 0.01 * ((f**2).sum(-1) + (b**2).sum(-1)) + 0.5)
    consistent &= inside & np.isfinite(fwd).all(-1)
    return torch.from_numpy(fwd + 0.5), torch.from_numpy(consistent)


def _measure_all(pending: Sequence[tuple], min_inliers: float, inlier_tolerance: float
                 ) -> list[PoseGraphEdge | None]:
    """The edges x_i ≈ M x_j of many pairs at once, steps 3, 4 of the module docstring; one entry per pair
    (None where it is not kept). pending: (i, j, kind, xy, consistent, view_i, view_j, fixed_scale) per pair,
    xy (N, 2) px in image i of view j's stride-grid pixels (`_dense_matches` / `_sparse_matches`) and their
    consistency (N,) bool. The fit and its two trimmed refits run batched over the pairs of one fitter (they
    are independent: each pair's own weights, medians and validity, exactly as one at a time); each kept
    pair's edge is then fitted on its inliers (`pose_graph._edge`)."""
    out: list[PoseGraphEdge | None] = [None] * len(pending)
    groups: dict[tuple, list[tuple]] = {}
    for index, (_, _, _, xy, consistent, view_i, view_j, fixed_scale) in enumerate(pending):
        taps = bilinear_taps(xy.numpy(), *view_i.surface.shape[:2])
        sampled = torch.from_numpy(taps.gather(view_i.sample_maps()).astype(np.float64, copy=False))
        inside = torch.from_numpy(taps.inside)
        dst = sampled[:, :3]
        src, fly_src = view_j.stride_points()
        usable = inside & consistent & (sampled[:, 3] == 0) & ~fly_src
        usable &= torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1) & (src[:, 2] > 0) & (dst[:, 2] > 0)
        if int(usable.sum()) < 16:
            continue
        src = torch.where(usable[:, None], src, torch.zeros_like(src))
        dst = torch.where(usable[:, None], dst, torch.ones_like(dst))
        groups.setdefault((bool(fixed_scale), src.shape[0]), []).append((index, src, dst, usable.to(src.dtype)))
    for (fixed_scale, _), members in groups.items():
        fitter = weighted_procrustes if fixed_scale else weighted_umeyama
        index = [m[0] for m in members]
        src, dst, weight = (torch.stack([m[k] for m in members]) for k in (1, 2, 3))  # (B, N, 3), (B, N)
        alive = torch.ones(len(members), dtype=torch.bool)
        fit = fitter(src, dst, weight)
        for _ in range(2):
            alive &= fit.valid
            err = torch.linalg.norm(transform_points(fit.matrix, src) - dst, dim=-1)
            median = torch.where(weight > 0, err, torch.full_like(err, float("nan"))).nanmedian(dim=-1).values
            bound = 3.0 * median.clamp_min(1e-12)
            weight = torch.where(err <= bound[:, None], weight, torch.zeros_like(weight))
            fit = fitter(src, dst, weight)
        alive &= fit.valid
        err = torch.linalg.norm(transform_points(fit.matrix, src) - dst, dim=-1)
        inlier = (weight > 0) & (err < inlier_tolerance * dst[..., 2])
        kept = [b for b in range(len(members)) if bool(alive[b]) and float(inlier[b].sum()) >= min_inliers * src.shape[1]]
        if not kept:
            continue
        on_inliers = fitter(src[kept], dst[kept], inlier[kept].to(src.dtype))  # the edges' own fits, batched
        for n, b in enumerate(kept):
            i, j, kind = pending[index[b]][:3]
            one = type(on_inliers)(*(field[n] for field in on_inliers))
            out[index[b]] = _edge(i, j, kind, src[b], dst[b], inlier[b].to(src.dtype), fixed_scale, fit=one)
    return out


class _View:
    """One image's inputs to the matching — key, surface (H, W, 3) camera-space points (the windows' dtype),
    flying (H, W) bool, normalized K (3, 3), grey image (H, W) uint8, all at the windows' resolution — and what
    is derived from them, computed once however many pairs the image is in: its maps at the pyramid level
    (`level_maps`, area-resized image), its stride-grid points and its bilinear sampling maps. Full-resolution
    maps stay in the windows' dtype; what is fitted (the sampled and stride-grid points, the coarse maps) is
    float64."""

    def __init__(self, key: int, surface: Tensor, flying: Tensor, k_normalized: Tensor, image: np.ndarray):
        self.key, self.surface, self.flying, self.k_normalized, self.image = key, surface, flying, k_normalized, image
        self._level: tuple | None = None
        self._points: tuple[Tensor, Tensor] | None = None
        self._maps: np.ndarray | None = None

    def at_level(self, pyramid: _Pyramid) -> tuple[Tensor, np.ndarray]:
        """(surface (h, w, 3) float64, grey image (h, w)) at the pyramid's level (level 0: the inputs)."""
        if self._level is None:
            if pyramid.level == 0:
                self._level = (self.surface.to(torch.float64), self.image)
            else:
                image = cv2.resize(self.image, (pyramid.width, pyramid.height), interpolation=cv2.INTER_AREA)
                self._level = (level_maps(self.surface, self.flying, pyramid.level)[0].to(torch.float64), image)
        return self._level

    def stride_points(self) -> tuple[Tensor, Tensor]:
        """(points (N, 3) float64, flying (N,)) of the surface's stride-grid pixels (`_stride`), row-major."""
        if self._points is None:
            h, w = self.flying.shape
            stride = _stride(h, w)
            self._points = (self.surface[::stride, ::stride].reshape(-1, 3).to(torch.float64),
                            self.flying[::stride, ::stride].reshape(-1))
        return self._points

    def sample_maps(self) -> np.ndarray:
        """(H, W, 4) numpy in the surface's dtype: the surface and the flying flag (0/1), for bilinear sampling."""
        if self._maps is None:
            surface = self.surface.numpy()
            self._maps = np.concatenate([surface, self.flying.numpy()[..., None].astype(surface.dtype)], axis=-1)
        return self._maps


class _Pyramid:
    """The matching level's size, pixel grid and intrinsics rule (level 0: the windows' resolution)."""

    def __init__(self, level: int, height: int, width: int):
        self.level = level
        self.height, self.width = height // 2**level, width // 2**level
        self.grid = pixel_grid(self.height, self.width, normalized=False, dtype=torch.float64)

    def intrinsics(self, k_normalized: Tensor) -> Tensor:
        return denormalize_intrinsics(k_normalized.to(torch.float64), self.height, self.width)


def _match(dis, pyramid: _Pyramid, m_ij: Tensor, a: _View, b: _View, grid: Tensor) -> tuple[Tensor, Tensor]:
    """(xy, consistent) of b's stride-grid pixels in a (`_measure`'s input) from guided DIS, dense at level 0,
    else coarse at the pyramid level + sparse full-resolution refinement; m_ij: a's frame from b's."""
    (surface_a, image_a), (surface_b, image_b) = a.at_level(pyramid), b.at_level(pyramid)
    if pyramid.level == 0:
        flow_ba, flow_ab = _guided_dis(dis, m_ij, surface_a, pyramid.intrinsics(a.k_normalized), image_a, surface_b,
                                       pyramid.intrinsics(b.k_normalized), image_b, grid)
        return _dense_matches(flow_ba, flow_ab, grid)
    flow_ba, _ = _guided_dis(dis, m_ij, surface_a, pyramid.intrinsics(a.k_normalized), image_a, surface_b,
                             pyramid.intrinsics(b.k_normalized), image_b, pyramid.grid, both=False)
    return _sparse_matches(flow_ba, pyramid.level, a.image, b.image, grid)


def keyframe_edges(
    outputs: Sequence[WindowOutput],
    windows: Sequence[tuple[int, int]],
    flying: Sequence[Tensor],
    images: Sequence[np.ndarray],
    estimate: np.ndarray,
    *,
    gaps: Sequence[int] = (1, 2, 4, 8),
    loop_closure: bool = True,
    loop_candidates_per_window: int = 2,
    loop_min_similarity: float = 0.8,
    min_inliers: float = 0.3,
    inlier_tolerance: float = 0.02,
    fixed_scale: bool = False,
    pairs: Sequence[tuple[int, int]] | None = None,
    level: int = 0,
    views: dict | None = None,
) -> tuple[list[PoseGraphEdge], KeyframeStats]:
    """Keyframe and loop edges (module docstring) and what was tried.

    outputs: one float64 WindowOutput (batch 1) per window; flying: (F, H, W) bool per window; images:
    grey keyframe images (`keyframe_images`, the windows' resolution); estimate (K, 4, 4) world-from-window
    Sim(3)s (the greedy chain or a solved graph) that guides the flow. pairs: only these (i, j) pairs, all
    "loop" beyond max(gaps) (default: the gaps and the appearance candidates). level: the pyramid level of
    the dense flow (module docstring, resolution). views: a cache of the keyframes' matching inputs (their maps
    at the level, stride-grid points, sampling maps), keyed by (window, level), shared by calls on the same
    outputs, flying masks and images (`refine_clip` passes one to its keyframe, loop and frame-pose steps).
    """
    num = len(windows)
    height, width = outputs[0].depths.shape[-2:]
    grid = pixel_grid(height, width, normalized=False, dtype=torch.float64)
    pyramid = _Pyramid(level, height, width)
    stats = KeyframeStats()
    max_gap = max(gaps) if gaps else 0
    if pairs is None:
        todo = [(i, i + g) for g in sorted(set(gaps)) for i in range(num - g)]
        if loop_closure:
            todo += [(i, j) for i, j, _ in loop_candidates(images, max_gap, loop_candidates_per_window,
                                                             loop_min_similarity)]
    else:
        todo = list(pairs)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    views = {} if views is None else views
    keys = {}
    for k in sorted({w for pair in todo for w in pair}):
        if (k, level) not in views:
            views[(k, level)] = _View(k, outputs[k].frame_surfaces(0), flying[k][0], outputs[k].intrinsics[0, 0], images[k])
        keys[k] = views[(k, level)]
    pending = []
    for i, j in todo:
        kind = "keyframe" if j - i <= max_gap else "loop"
        m_ij = torch.from_numpy(np.linalg.solve(estimate[i], estimate[j]))
        xy, consistent = _match(dis, pyramid, m_ij, keys[i], keys[j], grid)
        pending.append((i, j, kind, xy, consistent, keys[i], keys[j], fixed_scale))
    edges = []
    for (_, _, kind, *_), edge in zip(pending, _measure_all(pending, min_inliers, inlier_tolerance)):
        if kind == "keyframe":
            stats.keyframe_tried += 1
            stats.keyframe_kept += edge is not None
        else:
            stats.loop_tried += 1
            stats.loop_kept += edge is not None
        if edge is not None:
            edges.append(edge)
    return edges, stats


def frame_poses(
    outputs: Sequence[WindowOutput],
    windows: Sequence[tuple[int, int]],
    flying: Sequence[Tensor],
    images: Sequence[np.ndarray | None],
    sims: np.ndarray,
    prior: np.ndarray,
    *,
    min_inliers: float = 0.3,
    inlier_tolerance: float = 0.02,
    fixed_scale: bool = False,
    level: int = 0,
    flows=None,
    only_windows: Sequence[int] | None = None,
    views: dict | None = None,
) -> tuple[np.ndarray, int]:
    """(T, 4, 4) camera-to-world poses of the frames between keyframes, measured against the keyframes
    around them; the number of frames re-posed.

    Frame f of window k (start s_k < f, and f before the next window's start) is matched, like a keyframe
    edge (guided DIS, forward-backward check, trimmed fit, inlier test), to the nearer of keyframe k and
    keyframe k+1 (ties and the last window: keyframe k): its surface (window k's, in window k's units)
    against the keyframe's. A kept match m gives the world pose S_m · M · diag(1/s_k) (the clip depth of
    f is window k's depth times s_k, the scale of S_k), whose rigid part is the frame's pose (one match per
    frame, not one per keyframe around it: the same RGB-D ATE at half the matches, and with windows of 4
    frames every frame is next to its nearer keyframe, so its pair is the clip's own flow; docs/conventions.md).
    Frames without a kept match, and the keyframes, keep `prior` (the poses interpolated between keyframes). images: grey
    (H, W) images of all T frames at the windows' resolution (None for frames not measured); sims (K, 4, 4)
    world-from-window; prior (T, 4, 4). level: the pyramid level of the dense flow (module docstring).
    flows: the clip's consecutive `FlowResult` at the windows' resolution, or None: a frame next to its
    keyframe takes that pair's flows instead of a new match. only_windows: the windows whose frames are
    measured (default all). views: the keyframe-view cache of `keyframe_edges` (the same outputs, flying masks,
    keyframe images and level).
    """
    height, width = outputs[0].depths.shape[-2:]
    grid = pixel_grid(height, width, normalized=False, dtype=torch.float64)
    pyramid = _Pyramid(level, height, width)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    scales = np.cbrt(np.linalg.det(sims[:, :3, :3]))
    poses = np.asarray(prior, np.float64).copy()
    starts = [s for s, _ in windows]
    todo = range(len(windows)) if only_windows is None else sorted(set(only_windows))

    views = {} if views is None else views

    def key(m: int) -> _View:
        if (m, level) not in views:
            s = starts[m]
            views[(m, level)] = _View(m, outputs[m].frame_surfaces(0), flying[m][0], outputs[m].intrinsics[0, 0],
                                      images[s])
        return views[(m, level)]

    pending, owner = [], []  # every (frame, keyframe) match first, then all measured at once
    for k in todo:
        start, stop = windows[k]
        last = starts[k + 1] if k + 1 < len(windows) else stop
        for f in range(start + 1, last):
            local = f - start
            frame = _View(f, outputs[k].frame_surfaces(local), flying[k][local], outputs[k].intrinsics[0, local],
                          images[f])
            to_clip = np.diag([scales[k]] * 3 + [1.0])
            # the nearer keyframe (ties: window k's own): next to a keyframe, the clip's own flow is the pair
            m = k + 1 if k + 1 < len(windows) and starts[k + 1] - f < f - start else k
            keyframe = key(m)
            if flows is not None and abs(f - starts[m]) == 1:  # neighbours: the clip's own flows
                t = min(f, starts[m])
                forward, backward = flows.forward[t], flows.backward[t]
                flow_fm, flow_mf = (backward, forward) if f > starts[m] else (forward, backward)
                if pyramid.level == 0:
                    xy, consistent = _dense_matches(np.asarray(flow_fm, np.float32),
                                                    np.asarray(flow_mf, np.float32), grid)
                else:  # refined like the coarse pairs: sparse LK both ways, started from the clip's flow
                    xy, consistent = _sparse_matches(np.asarray(flow_fm, np.float32), 0, keyframe.image,
                                                     frame.image, grid)
            else:
                guide = np.linalg.solve(sims[m], prior[f] @ to_clip)  # x_m ≈ guide · x_f (window units)
                xy, consistent = _match(dis, pyramid, torch.from_numpy(guide), keyframe, frame, grid)
            pending.append((m, k, "frame", xy, consistent, keyframe, frame, fixed_scale or m == k))
            owner.append(f)
    moved = 0
    for f, (m, k, *_), edge in zip(owner, pending, _measure_all(pending, min_inliers, inlier_tolerance)):
        if edge is None:
            continue
        world = sims[m] @ edge.measurement @ np.diag([1 / scales[k]] * 3 + [1.0])
        s = float(np.cbrt(np.linalg.det(world[:3, :3])))
        u, _, vt = np.linalg.svd(world[:3, :3] / s)
        poses[f, :3, :3], poses[f, :3, 3] = u @ vt, world[:3, 3]
        moved += 1
    return poses, moved
