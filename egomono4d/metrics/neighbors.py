"""Exact nearest-neighbour distances between 3D point sets (the one NN function of the metrics).

Two exact backends:
  * ``kdtree``: scipy's ``cKDTree`` (fast path, used by ``auto`` when scipy is importable);
  * ``torch``: an exact uniform-grid search that never forms an N×M matrix. Points are bucketed
    into cubic cells of size h (sorted cell keys + searchsorted); each query measures the points
    of the 27 cells around it. A distance d < h is certified exact (any closer point would lie in
    those cells); uncertified queries are retried with 4× larger cells and, if few remain, by a
    chunked direct search.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

Backend = Literal["auto", "kdtree", "torch"]

_QUERY_CHUNK = 2048
_BRUTE_CHUNK = 256
_SAMPLE_QUERIES = 256
_BRUTE_FORCE_PAIRS = 2e7  # below this many (query, point) pairs the direct search is used
_OFFSETS = torch.stack(torch.meshgrid(*(torch.arange(-1, 2),) * 3, indexing="ij"), dim=-1).reshape(27, 3)


def _kdtree_available() -> bool:
    try:
        import scipy.spatial  # noqa: F401
    except ImportError:  # pragma: no cover - scipy is optional
        return False
    return True


def _as_points(name: str, x: Tensor | np.ndarray) -> Tensor:
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, Tensor) else x).detach().to("cpu", torch.float64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains non-finite coordinates (mask them out before the metric)")
    return t


def _brute_nearest(queries: Tensor, points: Tensor) -> Tensor:
    """Exact, (chunk × M) tiles at a time; for the few queries the grid search could not certify."""
    out = torch.empty(queries.shape[0], dtype=torch.float64)
    for start in range(0, queries.shape[0], _BRUTE_CHUNK):
        q = queries[start : start + _BRUTE_CHUNK]
        best = torch.full((q.shape[0],), float("inf"), dtype=torch.float64)
        for p_start in range(0, points.shape[0], 16384):
            tile = torch.cdist(
                q, points[p_start : p_start + 16384], compute_mode="donot_use_mm_for_euclid_dist"
            )
            best = torch.minimum(best, tile.min(1).values)
        out[start : start + q.shape[0]] = best
    return out


def _grid_nearest(queries: Tensor, points: Tensor, cell: float) -> tuple[Tensor, Tensor]:
    """Nearest distances via a uniform grid of `cell`-sized voxels, searching the 3×3×3 cells around
    each query's cell. Returns (distance (N,), certified (N,)): a distance is certified when it is
    below the distance from the query to the outside of the searched block (≥ cell), which proves
    that no closer point exists elsewhere."""
    low = torch.minimum(queries.min(0).values, points.min(0).values) - cell
    dims = ((torch.maximum(queries.max(0).values, points.max(0).values) - low) / cell).floor().long() + 3
    stride = torch.tensor([dims[1] * dims[2], dims[2], 1])
    p_keys, order = torch.sort((((points - low) / cell).floor().long() * stride).sum(-1))
    p_sorted = points[order]
    cells, counts = torch.unique_consecutive(p_keys, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    q_scaled = (queries - low) / cell
    q_cells = q_scaled.floor()
    # how far the searched 3×3×3 block reaches beyond each query in every direction
    reach = cell * (1.0 + torch.minimum(q_scaled - q_cells, 1.0 - (q_scaled - q_cells)).amin(1))
    q_cells = q_cells.long()
    q_order = torch.argsort((q_cells * stride).sum(-1))  # neighbouring queries together
    best_sq = torch.full((queries.shape[0],), float("inf"), dtype=torch.float64)
    offsets = (_OFFSETS * stride).sum(-1)
    for start in range(0, queries.shape[0], _QUERY_CHUNK):
        chunk = q_order[start : start + _QUERY_CHUNK]
        keys = ((q_cells[chunk] * stride).sum(-1)[:, None] + offsets[None]).reshape(-1)  # (nq * 27,)
        slot = torch.searchsorted(cells, keys).clamp_max(cells.numel() - 1)
        count = torch.where(cells[slot] == keys, counts[slot], 0)
        total = int(count.sum())
        if total == 0:
            continue
        owner = torch.repeat_interleave(torch.arange(keys.shape[0]), count)
        first = torch.repeat_interleave(starts[slot] - (torch.cumsum(count, 0) - count), count)
        point_index = first + torch.arange(total)
        query_index = owner // 27
        d2 = (queries[chunk][query_index] - p_sorted[point_index]).square().sum(1)
        chunk_best = torch.full((chunk.shape[0],), float("inf"), dtype=torch.float64)
        chunk_best.scatter_reduce_(0, query_index, d2, reduce="amin")
        best_sq[chunk] = chunk_best
    best = best_sq.sqrt()
    return best, best < reach * (1.0 - 1e-9)


def _torch_nearest(queries: Tensor, points: Tensor) -> Tensor:
    both_low = torch.minimum(queries.min(0).values, points.min(0).values)
    both_high = torch.maximum(queries.max(0).values, points.max(0).values)
    diagonal = float((both_high - both_low).norm())
    if diagonal == 0.0:
        return torch.zeros(queries.shape[0], dtype=torch.float64)
    # cell: at least ~ the point spacing of a surface sampled by M points, and about the 75th
    # percentile of the NN distance of a few sampled queries (found directly); it grows 4× for
    # queries a pass could not certify
    cell = max(0.4 * diagonal / max(points.shape[0], 1) ** 0.5, diagonal * 1e-6)
    if queries.shape[0] > 4 * _SAMPLE_QUERIES:
        sample = queries[torch.linspace(0, queries.shape[0] - 1, _SAMPLE_QUERIES).long()]
        cell = max(cell, float(torch.quantile(_brute_nearest(sample, points), 0.75)))
    out = torch.empty(queries.shape[0], dtype=torch.float64)
    todo = torch.arange(queries.shape[0])
    while todo.numel() and cell < diagonal and todo.numel() * points.shape[0] > _BRUTE_FORCE_PAIRS:
        distance, certified = _grid_nearest(queries[todo], points, cell)
        out[todo[certified]] = distance[certified]
        todo = todo[~certified]
        cell *= 4.0
    if todo.numel():
        out[todo] = _brute_nearest(queries[todo], points)
    return out


def nearest_neighbor_distances(
    queries: Tensor | np.ndarray,
    points: Tensor | np.ndarray,
    *,
    backend: Backend = "auto",
    workers: int = -1,
) -> Tensor:
    """Euclidean distance (N,) float64 from each query (N, 3) to its nearest neighbour in points (M, 3).

    Exact for every backend. `backend`: 'kdtree' (scipy cKDTree; `workers` threads, -1 = all
    cores), 'torch' (block-pruned exact search, no N×M matrix), 'auto' = kdtree if scipy is
    importable else torch. Units are those of the inputs (metres in the metrics).
    """
    q = _as_points("queries", queries)
    p = _as_points("points", points)
    if p.shape[0] == 0:
        raise ValueError("points is empty: no nearest neighbour exists")
    if q.shape[0] == 0:
        return torch.zeros(0, dtype=torch.float64)
    if backend == "auto":
        backend = "kdtree" if _kdtree_available() else "torch"
    if backend == "kdtree":
        from scipy.spatial import cKDTree

        distance, _ = cKDTree(p.numpy()).query(q.numpy(), k=1, workers=workers)
        return torch.from_numpy(np.asarray(distance, dtype=np.float64))
    if backend == "torch":
        return _torch_nearest(q, p)
    raise ValueError(f"backend={backend!r}: expected 'auto', 'kdtree' or 'torch'")
