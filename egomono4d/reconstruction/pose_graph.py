"""A global pose graph over a clip's windows: Sim(3) (or, for metric windows, SE(3)) nodes and edges.

Nodes: one world-from-window transform S_k per window (x_world = S_k x_k, where x_k are the window's
frame-0 coordinates; window 0 is fixed at the identity). Edges: measured relative transforms
M_ij with x_i = M_ij x_j, fitted by weighted Umeyama (Procrustes when the scale is fixed) from
  * "overlap" edges: ALL frames shared by neighbouring windows (the window's points
    `T_window(f) · surfaces(f)` on those frames, weighted by both confidences and 1 − flying);
  * "track" edges: static 2D tracks visible at the first frames of windows i and j (|i − j| ≤ max_gap,
    neighbours included): each window's frame-0 surface sampled at the track positions (never at a
    flying pixel). Frame 0 of a window carries no pose error of its own (its pose is the identity), so
    these edges tie windows without the within-window pose drift. Two trimmed refits (points with
    error > 3 × the median are dropped) reject moving points.
Each edge gets diagonal sigmas (rotation [rad] ×3, translation [world units] ×3, log-scale):
σ_t = max(rms residual, 1e-3 · spread) · sqrt(max(1, 50 / n)), σ_R = σ_s = σ_t / spread, where
spread is the RMS distance of the edge's points from their centroid and n the number of points.

Solve: minimize Σ_e ρ(‖Log(M_ij⁻¹ S_i⁻¹ S_j) / σ‖²) with a Huber ρ on each edge's whitened norm, by
Levenberg–Marquardt in GTSAM (`BetweenFactorSimilarity3` / `BetweenFactorPose3`, a prior fixing
window 0) or, where GTSAM is not installed, by `scipy.optimize.least_squares` (trust region, sparse
Jacobian) on the same objective (each edge's residual rescaled by sqrt(ρ(n²)) / n). The initial
value is the greedy chain of the overlap edges — what sequential stitching does.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egomono4d.geometry import sample_bilinear, transform_points, weighted_procrustes, weighted_umeyama
from egomono4d.model.output import WindowOutput

__all__ = [
    "PoseGraphEdge",
    "PoseGraphResult",
    "edge_residuals",
    "overlap_edges",
    "resolve_solver",
    "solve_pose_graph",
    "track_edges",
]

_KEEP_POINTS = 400  # correspondences kept per edge to measure residuals before/after
_OVERLAP_POINTS = 1024  # pixels per shared frame an overlap edge is fitted on (a regular stride grid)


@dataclass
class PoseGraphEdge:
    """x_i ≈ measurement · x_j. measurement (4, 4) float64 Sim(3); sigma (7,) rotation, translation,
    log-scale; points_i / points_j (n, 3) a sample of the correspondences (window-local coordinates)."""

    i: int
    j: int
    measurement: np.ndarray
    sigma: np.ndarray
    kind: str
    num_points: int
    points_i: np.ndarray
    points_j: np.ndarray


@dataclass
class PoseGraphResult:
    """sims (K, 4, 4) world-from-window; solver "gtsam" | "scipy"; cost before/after (robust,
    whitened); iterations of the solver."""

    sims: np.ndarray
    solver: str
    cost_before: float
    cost_after: float
    iterations: int


def resolve_solver(name: str) -> str:
    """"auto" → "gtsam" when importable, else "scipy"; a named solver must be importable (clear error)."""
    have = {n: importlib.util.find_spec(n) is not None for n in ("gtsam", "scipy")}
    if name == "auto":
        for candidate in ("gtsam", "scipy"):
            if have[candidate]:
                return candidate
        raise RuntimeError(
            "refine: no pose-graph solver installed (neither gtsam nor scipy); "
            "install the extra: pip install 'egomono4d[refine]', or set refine.enabled: false"
        )
    if name not in have:
        raise ValueError(f"refine.solver={name!r}: choose 'auto', 'gtsam' or 'scipy'")
    if not have[name]:
        raise RuntimeError(f"refine.solver={name!r} but {name} is not installed: pip install 'egomono4d[refine]'")
    return name


# ----------------------------------------------------------------------------- edges


def _fit(src: Tensor, dst: Tensor, weight: Tensor, fixed_scale: bool):
    fitter = weighted_procrustes if fixed_scale else weighted_umeyama
    fit = fitter(src, dst, weight)
    if not bool(fit.valid):
        fit = fitter(src, dst, (weight > 0).to(src.dtype) if (weight > 0).sum() >= 3 else torch.ones_like(weight))
    return fit


def _edge(i: int, j: int, kind: str, src: Tensor, dst: Tensor, weight: Tensor, fixed_scale: bool,
          trim_rounds: int = 0, fit=None) -> PoseGraphEdge | None:
    """Fit x_i (dst) ≈ M x_j (src) and wrap it as an edge (None when the fit stays degenerate). fit: the
    fitter's result on exactly these float64 inputs when the caller has it already (e.g. batched), else None."""
    src, dst, weight = src.to(torch.float64), dst.to(torch.float64), weight.to(torch.float64)
    fit = _fit(src, dst, weight, fixed_scale) if fit is None or not bool(fit.valid) else fit
    for _ in range(trim_rounds):
        err = torch.linalg.norm(transform_points(fit.matrix, src) - dst, dim=-1)
        used = weight > 0
        if used.sum() < 3:
            break
        bound = 3.0 * err[used].median().clamp_min(1e-12)
        weight = torch.where(err <= bound, weight, torch.zeros_like(weight))
        fit = _fit(src, dst, weight, fixed_scale)
    if not bool(fit.valid):
        return None
    used = weight > 0
    n = int(used.sum())
    w = weight[used] / weight[used].sum()
    err2 = ((transform_points(fit.matrix, src[used]) - dst[used]) ** 2).sum(-1)
    rms = float(torch.sqrt((w * err2).sum()))
    centroid = (w[:, None] * dst[used]).sum(0)
    spread = float(torch.sqrt((w * ((dst[used] - centroid) ** 2).sum(-1)).sum()))
    if not spread > 0:
        return None
    sigma_t = max(rms, 1e-3 * spread) * np.sqrt(max(1.0, 50.0 / n))
    sigma = np.array([sigma_t / spread] * 3 + [sigma_t] * 3 + [sigma_t / spread])
    keep = used.nonzero().squeeze(-1)
    if keep.numel() > _KEEP_POINTS:
        keep = keep[torch.linspace(0, keep.numel() - 1, _KEEP_POINTS).long()]
    return PoseGraphEdge(
        i, j, fit.matrix.numpy().astype(np.float64), sigma, kind, n, dst[keep].numpy(), src[keep].numpy()
    )


def overlap_edges(
    outputs: Sequence[WindowOutput],
    windows: Sequence[tuple[int, int]],
    flying: Sequence[Tensor],
    *,
    fixed_scale: bool = False,
) -> list[PoseGraphEdge | None]:
    """One edge per neighbouring pair (k-1, k) from all its shared frames (None where even the uniform fit on the
    finite shared pixels is degenerate).

    outputs: one WindowOutput (batch 1) per window; flying: (F, H, W) bool per window. The shared frames'
    pixels are taken on a regular stride grid of at most `_OVERLAP_POINTS` pixels per frame (every pixel
    below that): the fit is over the same surfaces, its cost no longer grows with the resolution."""
    edges: list[PoseGraphEdge | None] = []
    height, width = outputs[0].depths.shape[-2:]
    step = max(1, int(np.ceil(np.sqrt(height * width / _OVERLAP_POINTS))))
    grid = (slice(None, None, step), slice(None, None, step))
    for k in range(1, len(windows)):
        (s0, e0), (s1, _) = windows[k - 1], windows[k]
        a, b = outputs[k - 1], outputs[k]
        prev_local = slice(s1 - s0, e0 - s0)
        this_local = slice(0, e0 - s1)
        dst = transform_points(a.extrinsics[0, prev_local].to(torch.float64),
                               a.frame_surfaces(prev_local, pixels=grid).to(torch.float64)).reshape(-1, 3)
        src = transform_points(b.extrinsics[0, this_local].to(torch.float64),
                               b.frame_surfaces(this_local, pixels=grid).to(torch.float64)).reshape(-1, 3)
        conf_a = torch.cat([torch.ones_like(a.depths[0, :1]), a.weights[0]])[prev_local][:, grid[0], grid[1]]
        conf_b = torch.cat([torch.ones_like(b.depths[0, :1]), b.weights[0]])[this_local][:, grid[0], grid[1]]
        fly = flying[k - 1][prev_local][:, grid[0], grid[1]] | flying[k][this_local][:, grid[0], grid[1]]
        weight = (conf_a * conf_b * ~fly).reshape(-1).to(dst.dtype)
        finite = torch.isfinite(src).all(-1) & torch.isfinite(dst).all(-1) & torch.isfinite(weight)
        weight = torch.where(finite, weight, torch.zeros_like(weight))
        src = torch.where(finite[:, None], src, torch.zeros_like(src))
        dst = torch.where(finite[:, None], dst, torch.zeros_like(dst))
        edge = _edge(k - 1, k, "overlap", src, dst, weight, fixed_scale)
        if edge is None:
            # as stitch_windows: where the confidence / flying weights leave the fit degenerate (fewer than 3
            # weighted pixels), every finite shared pixel is still a correspondence: fitted with uniform weights
            edge = _edge(k - 1, k, "overlap", src, dst, finite.to(dst.dtype), fixed_scale)
        edges.append(edge)
    return edges


def track_edges(
    outputs: Sequence[WindowOutput],
    windows: Sequence[tuple[int, int]],
    flying: Sequence[Tensor],
    positions: np.ndarray,
    visible: np.ndarray,
    *,
    max_gap: int = 8,
    min_points: int = 16,
    fixed_scale: bool = False,
) -> list[PoseGraphEdge]:
    """Edges between windows i < j ≤ i + max_gap from tracks visible at both windows' first frames.

    positions (T, N, 2) pixels, visible (T, N) bool (a `Tracks2D`'s arrays, model resolution)."""
    starts = [s for s, _ in windows]
    samples, valid = [], []
    for k, start in enumerate(starts):
        out = outputs[k]
        surface = out.frame_surfaces(0).to(torch.float64)  # window frame 0: pose = identity
        maps = torch.cat([surface, flying[k][0].to(torch.float64)[..., None]], dim=-1)
        xy = torch.from_numpy(np.asarray(positions[start], np.float64))
        sampled, inside = sample_bilinear(maps, xy)
        ok = inside & (sampled[..., 3] == 0) & torch.isfinite(sampled[..., :3]).all(-1)
        ok &= torch.from_numpy(np.asarray(visible[start], bool)) & (sampled[..., 2] > 0)
        samples.append(torch.where(ok[:, None], sampled[..., :3], torch.zeros_like(sampled[..., :3])))
        valid.append(ok)
    edges = []
    for i in range(len(starts)):
        for j in range(i + 1, min(len(starts), i + max_gap + 1)):
            common = valid[i] & valid[j]
            if int(common.sum()) < min_points:
                continue
            edge = _edge(i, j, "track", samples[j], samples[i], common.to(torch.float64), fixed_scale, trim_rounds=2)
            if edge is not None and edge.num_points >= min_points:
                edges.append(edge)
    return edges


# ----------------------------------------------------------------------------- Sim(3) algebra (numpy)


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotation).as_rotvec()


def _decompose(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(scale (...), rotation (..., 3, 3), translation (..., 3)) of [[s R, t], [0, 1]]."""
    block = matrix[..., :3, :3]
    scale = np.cbrt(np.linalg.det(block))
    return scale, block / scale[..., None, None], matrix[..., :3, 3]


def _compose(scale: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    out = np.zeros((*np.shape(scale), 4, 4))
    out[..., :3, :3] = np.asarray(scale)[..., None, None] * rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def _inverse(matrix: np.ndarray) -> np.ndarray:
    scale, rotation, translation = _decompose(matrix)
    rt = np.swapaxes(rotation, -1, -2)
    return _compose(1.0 / scale, rt, -np.einsum("...ij,...j->...i", rt, translation) / scale[..., None])


def _edge_errors(sims: np.ndarray, edges: Sequence[PoseGraphEdge], fixed_scale: bool) -> np.ndarray:
    """(E, 7 or 6) whitened errors [rotvec, translation, log-scale] / sigma of M⁻¹ S_i⁻¹ S_j."""
    i = np.array([e.i for e in edges])
    j = np.array([e.j for e in edges])
    m_inv = _inverse(np.stack([e.measurement for e in edges]))
    err = m_inv @ _inverse(sims[i]) @ sims[j]
    scale, rotation, translation = _decompose(err)
    parts = [_rotvec(rotation), translation]
    if not fixed_scale:
        parts.append(np.log(scale)[:, None])
    sigma = np.stack([e.sigma for e in edges])[:, : 6 if fixed_scale else 7]
    return np.concatenate(parts, axis=1) / sigma


def _huber_cost(norm2: np.ndarray, k: float) -> np.ndarray:
    norm = np.sqrt(norm2)
    return np.where(norm <= k, norm2, 2 * k * norm - k * k)


def robust_cost(sims: np.ndarray, edges: Sequence[PoseGraphEdge], fixed_scale: bool, huber: float) -> float:
    """Σ_e ρ(‖whitened error‖²) (Huber with threshold `huber`), 0 for no edges."""
    if not edges:
        return 0.0
    errors = _edge_errors(sims, edges, fixed_scale)
    return float(_huber_cost((errors**2).sum(1), huber).sum())


def edge_residuals(sims: np.ndarray, edges: Sequence[PoseGraphEdge]) -> np.ndarray:
    """(E,) RMS world distance ‖S_i x_i − S_j x_j‖ over each edge's kept correspondences."""
    out = []
    for e in edges:
        a = e.points_i @ sims[e.i, :3, :3].T + sims[e.i, :3, 3]
        b = e.points_j @ sims[e.j, :3, :3].T + sims[e.j, :3, 3]
        out.append(float(np.sqrt(((a - b) ** 2).sum(-1).mean())) if len(a) else 0.0)
    return np.asarray(out)


def chain_initial(num_nodes: int, edges: Sequence[PoseGraphEdge | None]) -> np.ndarray:
    """S_0 = I, S_k = S_{k-1} M_{k-1,k} along the overlap edges (identity step where one is missing)."""
    sims = np.repeat(np.eye(4)[None], num_nodes, axis=0)
    by_pair = {(e.i, e.j): e for e in edges if e is not None}
    for k in range(1, num_nodes):
        edge = by_pair.get((k - 1, k))
        sims[k] = sims[k - 1] @ (edge.measurement if edge is not None else np.eye(4))
    return sims


# ----------------------------------------------------------------------------- solvers


def _solve_gtsam(initial: np.ndarray, edges: Sequence[PoseGraphEdge], fixed_scale: bool, huber: float,
                 max_iterations: int) -> tuple[np.ndarray, int]:
    import gtsam

    def to_gtsam(matrix: np.ndarray):
        scale, rotation, translation = _decompose(matrix)
        if fixed_scale:
            return gtsam.Pose3(gtsam.Rot3(rotation), translation)
        return gtsam.Similarity3(gtsam.Rot3(rotation), translation / scale, float(scale))

    def from_gtsam(value) -> np.ndarray:
        if fixed_scale:
            return value.matrix()
        return _compose(np.float64(value.scale()), value.rotation().matrix(), value.translation() * value.scale())

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, matrix in enumerate(initial):
        values.insert(k, to_gtsam(matrix))
    dim = 6 if fixed_scale else 7
    prior_noise = gtsam.noiseModel.Isotropic.Sigma(dim, 1e-9)  # window 0 defines the world frame
    prior = gtsam.PriorFactorPose3 if fixed_scale else gtsam.PriorFactorSimilarity3
    graph.add(prior(0, to_gtsam(initial[0]), prior_noise))
    huber_model = gtsam.noiseModel.mEstimator.Huber.Create(huber)
    for e in edges:
        noise = gtsam.noiseModel.Robust.Create(huber_model, gtsam.noiseModel.Diagonal.Sigmas(e.sigma[:dim]))
        factor = gtsam.BetweenFactorPose3 if fixed_scale else gtsam.BetweenFactorSimilarity3
        graph.add(factor(e.i, e.j, to_gtsam(e.measurement), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    get = result.atPose3 if fixed_scale else result.atSimilarity3
    return np.stack([from_gtsam(get(k)) for k in range(len(initial))]), int(optimizer.iterations())


def _solve_scipy(initial: np.ndarray, edges: Sequence[PoseGraphEdge], fixed_scale: bool, huber: float,
                 max_iterations: int) -> tuple[np.ndarray, int]:
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix
    from scipy.spatial.transform import Rotation

    num = len(initial)
    per = 6 if fixed_scale else 7
    scale0, rot0, trans0 = _decompose(initial)

    def pack() -> np.ndarray:
        parts = [Rotation.from_matrix(rot0[1:]).as_rotvec(), trans0[1:]]
        if not fixed_scale:
            parts.append(np.log(scale0[1:])[:, None])
        return np.concatenate(parts, axis=1).reshape(-1)

    def unpack(x: np.ndarray) -> np.ndarray:
        p = x.reshape(num - 1, per)
        scale = np.ones(num - 1) if fixed_scale else np.exp(p[:, 6])
        sims = _compose(scale, Rotation.from_rotvec(p[:, :3]).as_matrix(), p[:, 3:6])
        return np.concatenate([initial[:1], sims])

    def residuals(x: np.ndarray) -> np.ndarray:
        errors = _edge_errors(unpack(x), edges, fixed_scale)
        norm2 = (errors**2).sum(1)
        factor = np.sqrt(_huber_cost(norm2, huber) / np.maximum(norm2, 1e-300))
        return (errors * np.where(norm2 > 0, factor, 1.0)[:, None]).reshape(-1)

    sparsity = lil_matrix((len(edges) * per, (num - 1) * per), dtype=np.int8)
    for row, e in enumerate(edges):
        for node in (e.i, e.j):
            if node > 0:
                sparsity[row * per : (row + 1) * per, (node - 1) * per : node * per] = 1
    solution = least_squares(
        residuals, pack(), jac_sparsity=sparsity, method="trf", max_nfev=max_iterations * 4,
        xtol=1e-10, ftol=1e-10, gtol=1e-10,
    )
    return unpack(solution.x), int(solution.nfev)


def solve_pose_graph(
    num_nodes: int,
    edges: Sequence[PoseGraphEdge],
    *,
    initial: np.ndarray | None = None,
    fixed_scale: bool = False,
    solver: str = "auto",
    huber: float = 3.0,
    max_iterations: int = 50,
) -> PoseGraphResult:
    """Solve the pose graph (module docstring); node 0 stays at `initial[0]` (default: the overlap chain)."""
    solver = resolve_solver(solver)
    edges = [e for e in edges if e is not None]
    if initial is None:
        initial = chain_initial(num_nodes, [e for e in edges if e.kind == "overlap"])
    initial = np.asarray(initial, np.float64)
    if initial.shape != (num_nodes, 4, 4):
        raise ValueError(f"initial must have shape ({num_nodes}, 4, 4), got {initial.shape}")
    for e in edges:
        if not (0 <= e.i < num_nodes and 0 <= e.j < num_nodes and e.i != e.j):
            raise ValueError(f"pose graph edge ({e.i}, {e.j}) is not between two of the {num_nodes} nodes")
    before = robust_cost(initial, edges, fixed_scale, huber)
    if num_nodes < 2 or not edges:
        return PoseGraphResult(initial.copy(), solver, before, before, 0)
    run = _solve_gtsam if solver == "gtsam" else _solve_scipy
    sims, iterations = run(initial, edges, fixed_scale, huber, max_iterations)
    after = robust_cost(sims, edges, fixed_scale, huber)
    if not (np.isfinite(sims).all() and after <= before * (1 + 1e-9) + 1e-12):
        sims, after = initial.copy(), before  # never worse than the chain
    return PoseGraphResult(sims, solver, before, after, iterations)
