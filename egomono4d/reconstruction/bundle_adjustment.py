"""Bundle adjustment of a stitched clip over long static tracks (scipy least squares, sparse Jacobian).

Unknowns: every frame's camera-to-world pose but frame 0's (the gauge), as a small update
T_f = T_f⁰ · Exp(δ_f) (rotation vector, translation), one 3D point per track, and — when the
intrinsics were predicted — one focal scale (fx, fy multiplied by exp(φ)). Residuals per observation
(frame f, track n), with the track's pixel position u_fn and the stitched depth d_fn sampled there:
  * reprojection  (π(K, T_f⁻¹ X_n) − u_fn) / σ_px, σ_px = 1 pixel;
  * depth prior   (z(T_f⁻¹ X_n) − d_fn) / (σ_d · d_fn), σ_d = 0.01 — soft: it keeps the scale (metres
    with provided depth, the clip's scale with a network) without freezing the depth;
each with scipy's Huber loss (f_scale 1, i.e. in sigma units). Tracks: those visible in at least
`ba_min_track_frames` frames whose stitched world points agree (spread below 3 × the median spread:
moving points are left out), up to `ba_max_tracks`, picked longest first while a frame they see has
fewer than 80 picked tracks. Observations at flying pixels or invalid depth are not used.

After the solve the frames' poses (and K) are replaced and the world points recomputed from the
stitched depths (`world = T_f · unproject(depth_f, K)`); the depth maps are kept.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from egomono4d.geometry import denormalize_intrinsics, sample_bilinear, transform_points, unproject

from .types import ClipReconstruction, RefineReport

__all__ = ["bundle_adjust"]

_SIGMA_PX = 1.0
_SIGMA_DEPTH = 0.01
_PER_FRAME = 80


def _select_tracks(visible: np.ndarray, world: np.ndarray, min_frames: int, budget: int) -> np.ndarray:
    """Indices of the tracks used (see module docstring)."""
    counts = visible.sum(0)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():  # tracks never visible: all-NaN, unused
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmedian(np.where(visible[..., None], world, np.nan), axis=0)
        spread = np.nanmedian(np.linalg.norm(world - centre[None], axis=-1) * np.where(visible, 1.0, np.nan), axis=0)
    ok = (counts >= min_frames) & np.isfinite(spread)
    if not ok.any():
        return np.zeros(0, np.int64)
    ok &= spread <= 3.0 * np.median(spread[ok]) + 1e-12
    order = np.flatnonzero(ok)[np.argsort(-counts[ok], kind="stable")]
    per_frame = np.zeros(visible.shape[0], np.int64)
    picked = []
    for n in order:
        frames = visible[:, n]
        if (per_frame[frames] < _PER_FRAME).any():
            picked.append(n)
            per_frame[frames] += 1
            if len(picked) >= budget:
                break
    return np.asarray(picked, np.int64)


def bundle_adjust(recon: ClipReconstruction, tracks, *, config, report: RefineReport,
                  estimate_focal: bool = False) -> ClipReconstruction:
    """Refine `recon`'s poses (and focal) by bundle adjustment over `tracks` (a Tracks2D); fills report.ba_*."""
    from scipy.optimize import least_squares
    from scipy.sparse import coo_matrix
    from scipy.spatial.transform import Rotation

    t, h, w = recon.depths.shape
    positions = np.asarray(tracks.positions, np.float64)
    visible = np.asarray(tracks.visible, bool).copy()
    depth = recon.depths.to(torch.float64)
    maps = torch.cat([recon.world_points.to(torch.float64), depth[..., None], recon.flying.to(torch.float64)[..., None]], -1)
    sampled, inside = sample_bilinear(maps, torch.from_numpy(positions))  # (T, N, 5)
    sampled = sampled.numpy()
    usable = visible & inside.numpy() & (sampled[..., 4] == 0) & (sampled[..., 3] > 0) & np.isfinite(sampled).all(-1)
    chosen = _select_tracks(usable, sampled[..., :3], config.ba_min_track_frames, config.ba_max_tracks)
    if chosen.size == 0:
        return recon
    obs_f, obs_k = np.nonzero(usable[:, chosen])
    obs_n = chosen[obs_k]
    uv = positions[obs_f, obs_n]
    d_obs = sampled[obs_f, obs_n, 3]
    x0 = np.stack([np.nanmedian(np.where(usable[:, n, None], sampled[:, n, :3], np.nan), axis=0) for n in chosen])

    c2w0 = recon.extrinsics.to(torch.float64).numpy()
    k_pix = denormalize_intrinsics(recon.intrinsics_normalized.to(torch.float64), h, w).numpy()
    focal = estimate_focal
    num_t, num_x = t - 1, chosen.size
    size_pose = 6 * num_t
    n_params = size_pose + 3 * num_x + (1 if focal else 0)

    def poses(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        delta = params[:size_pose].reshape(num_t, 6)
        rot = np.concatenate([np.eye(3)[None], Rotation.from_rotvec(delta[:, :3]).as_matrix()])
        trans = np.concatenate([np.zeros((1, 3)), delta[:, 3:]])
        r = c2w0[:, :3, :3] @ rot
        tt = np.einsum("fij,fj->fi", c2w0[:, :3, :3], trans) + c2w0[:, :3, 3]
        return r, tt

    def residuals(params: np.ndarray) -> np.ndarray:
        r, tt = poses(params)
        points = params[size_pose : size_pose + 3 * num_x].reshape(num_x, 3)[obs_k]
        cam = np.einsum("nji,nj->ni", r[obs_f], points - tt[obs_f])  # R^T (X - t)
        scale = np.exp(params[-1]) if focal else 1.0
        k = k_pix[obs_f]
        z = cam[:, 2]
        safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
        u = scale * k[:, 0, 0] * cam[:, 0] / safe + k[:, 0, 2]
        v = scale * k[:, 1, 1] * cam[:, 1] / safe + k[:, 1, 2]
        return np.concatenate([(u - uv[:, 0]) / _SIGMA_PX, (v - uv[:, 1]) / _SIGMA_PX, (z - d_obs) / (_SIGMA_DEPTH * d_obs)])

    m = obs_f.size
    rows, cols = [], []
    for block in range(3):
        base = block * m + np.arange(m)
        pose_rows = obs_f > 0
        for c in range(6):
            rows.append(base[pose_rows])
            cols.append((obs_f[pose_rows] - 1) * 6 + c)
        for c in range(3):
            rows.append(base)
            cols.append(size_pose + obs_k * 3 + c)
        if focal and block < 2:
            rows.append(base)
            cols.append(np.full(m, n_params - 1))
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    sparsity = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(3 * m, n_params)).tocsr()
    start = np.concatenate([np.zeros(size_pose), x0.reshape(-1), np.zeros(1 if focal else 0)])
    before = residuals(start)
    solution = least_squares(
        residuals, start, jac_sparsity=sparsity, method="trf", tr_solver="lsmr", loss="huber", f_scale=1.0,
        max_nfev=config.max_iterations, x_scale="jac",
    )
    after = residuals(solution.x)
    report.bundle_adjustment = True
    report.ba_tracks = int(num_x)
    report.ba_observations = int(m)
    report.ba_reprojection_before = float(np.median(np.hypot(before[:m], before[m : 2 * m])) * _SIGMA_PX)
    report.ba_reprojection_after = float(np.median(np.hypot(after[:m], after[m : 2 * m])) * _SIGMA_PX)
    if not (np.isfinite(solution.x).all() and solution.cost <= 0.5 * np.sum(before**2) + 1e-12):
        return recon

    r, tt = poses(solution.x)
    c2w = np.tile(np.eye(4), (t, 1, 1))
    c2w[:, :3, :3], c2w[:, :3, 3] = r, tt
    dtype = recon.depths.dtype
    k_norm = recon.intrinsics_normalized.to(torch.float64).clone()
    if focal:
        k_norm[:, 0, 0] *= float(np.exp(solution.x[-1]))
        k_norm[:, 1, 1] *= float(np.exp(solution.x[-1]))
    extrinsics = torch.from_numpy(c2w)
    cam = unproject(recon.depths.to(torch.float64), k_norm, normalized=True)
    world = transform_points(extrinsics, cam)
    return ClipReconstruction(
        depths=recon.depths,
        intrinsics_normalized=k_norm.to(dtype),
        intrinsics_pixels=denormalize_intrinsics(k_norm, h, w).to(dtype),
        extrinsics=extrinsics.to(dtype),
        confidence=recon.confidence,
        flying=recon.flying,
        world_points=world.to(dtype),
        windows=recon.windows,
        scene_extent=recon.scene_extent,
        refinement=recon.refinement,
    )
