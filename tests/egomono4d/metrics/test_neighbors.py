"""The exact NN search: kdtree and torch backends agree with brute force, including hard cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egomono4d.metrics import nearest_neighbor_distances
from egomono4d.metrics import neighbors as nn_module
from tests.egomono4d.metrics.helpers import brute_nn
from tests.tolerances import F64_SHORT

BACKENDS = ["torch", "kdtree", "auto"]


def _surface_and_noise(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    # a sampled plane and a sphere (surface-like, as in the metrics) plus a few far-away outliers
    plane = np.c_[rng.uniform(-1, 1, (600, 2)), np.zeros(600)]
    sphere = rng.normal(size=(400, 3))
    sphere = 0.3 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True) + [0.0, 0.0, 0.5]
    points = np.concatenate([plane, sphere])
    queries = points[rng.permutation(len(points))[:700]] + rng.normal(scale=0.01, size=(700, 3))
    queries = np.concatenate([queries, rng.uniform(-5, 5, size=(20, 3))])
    return queries, points


@pytest.mark.parametrize("backend", BACKENDS)
def test_backends_match_brute_force(backend: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if backend == "kdtree":
        pytest.importorskip("scipy")
    monkeypatch.setattr(nn_module, "_BRUTE_FORCE_PAIRS", 0)  # force the grid path on small inputs
    rng = np.random.default_rng(0)
    queries, points = _surface_and_noise(rng)
    got = nearest_neighbor_distances(queries, points, backend=backend)
    assert got.dtype == torch.float64 and got.shape == (len(queries),)
    np.testing.assert_allclose(got.numpy(), brute_nn(queries, points), rtol=0, atol=F64_SHORT)


def test_torch_grid_path_with_duplicates_and_exact_hits(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(nn_module, "_BRUTE_FORCE_PAIRS", 0)
    rng = np.random.default_rng(1)
    points = np.repeat(rng.uniform(size=(50, 3)), 3, axis=0)  # duplicated points
    queries = np.concatenate([points[:20], rng.uniform(-1, 2, size=(30, 3))])
    got = nearest_neighbor_distances(torch.from_numpy(queries).float(), points, backend="torch").numpy()
    assert (got[:20] < 1e-6).all()
    np.testing.assert_allclose(
        got, brute_nn(queries.astype(np.float32).astype(np.float64), points), atol=F64_SHORT
    )


def test_direct_path_and_trivial_inputs() -> None:
    rng = np.random.default_rng(2)
    queries, points = rng.normal(size=(40, 3)), rng.normal(size=(30, 3))
    np.testing.assert_allclose(
        nearest_neighbor_distances(queries, points, backend="torch").numpy(), brute_nn(queries, points)
    )
    one = np.zeros((1, 3))
    assert nearest_neighbor_distances(one, one, backend="torch").item() == 0.0
    assert nearest_neighbor_distances(np.zeros((0, 3)), points).shape == (0,)


def test_rejects_bad_input() -> None:
    good = np.zeros((4, 3))
    with pytest.raises(ValueError, match="points is empty"):
        nearest_neighbor_distances(good, np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"queries must have shape \(N, 3\)"):
        nearest_neighbor_distances(np.zeros((4, 2)), good)
    with pytest.raises(ValueError, match="non-finite"):
        nearest_neighbor_distances(good, np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="backend"):
        nearest_neighbor_distances(good, good, backend="faiss")  # type: ignore[arg-type]


def test_torch_grid_path_with_sampled_cell_size(monkeypatch: pytest.MonkeyPatch) -> None:
    """Enough queries for the cell size to be estimated from a sample (and noise far above the spacing)."""
    monkeypatch.setattr(nn_module, "_BRUTE_FORCE_PAIRS", 0)
    rng = np.random.default_rng(3)
    points = np.c_[rng.uniform(-1, 1, (800, 2)), np.zeros(800)]
    queries = points[rng.integers(0, 800, 2000)] + rng.normal(scale=0.05, size=(2000, 3))
    got = nearest_neighbor_distances(queries, points, backend="torch").numpy()
    np.testing.assert_allclose(got, brute_nn(queries, points), rtol=0, atol=F64_SHORT)
