"""Pose graph over windows: a known graph with injected noise (and an outlier edge) is recovered by both
solvers; GTSAM and scipy agree; metric graphs keep scale 1; solver errors are clear."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from egomono4d.reconstruction import pose_graph
from egomono4d.reconstruction.pose_graph import PoseGraphEdge, chain_initial, resolve_solver, solve_pose_graph
from tests.tolerances import F64_ATOL

pytest.importorskip("gtsam")


def _sim(rng, s_sigma, r_sigma, t_sigma, fixed):
    """[[s R, t], [0, 1]] built by hand (independent of the module's helpers)."""
    m = np.eye(4)
    s = 1.0 if fixed else float(np.exp(rng.normal(0, s_sigma)))
    m[:3, :3] = s * Rotation.from_rotvec(rng.normal(0, r_sigma, 3)).as_matrix()
    m[:3, 3] = rng.normal(0, t_sigma, 3)
    return m


def _problem(num: int, fixed: bool, seed: int = 0):
    rng = np.random.default_rng(seed)
    truth = [np.eye(4)]
    for _ in range(num - 1):
        truth.append(truth[-1] @ _sim(rng, 0.1, 0.2, 0.5, fixed))
    truth = np.stack(truth)
    edges = []
    sigma = np.full(7, 0.01)
    for i in range(num):
        for j in range(i + 1, min(num, i + 4)):
            noise = _sim(rng, 0.005, 0.005, 0.005, fixed)
            if (i, j) == (3, 4):
                noise = _sim(rng, 0.3, 0.3, 1.0, fixed)  # a gross outlier on a chain edge
            measured = np.linalg.inv(truth[i]) @ truth[j] @ noise
            kind = "overlap" if j == i + 1 else "track"
            edges.append(PoseGraphEdge(i, j, measured, sigma, kind, 100, np.zeros((0, 3)), np.zeros((0, 3))))
    return truth, edges


def _position_error(sims, truth):
    return float(np.linalg.norm(sims[:, :3, 3] - truth[:, :3, 3], axis=1).max())


@pytest.mark.parametrize("fixed", [False, True])
def test_noisy_graph_recovered_by_gtsam_and_scipy(fixed):
    truth, edges = _problem(10, fixed)
    chain = chain_initial(10, [e for e in edges if e.kind == "overlap"])
    chain_error = _position_error(chain, truth)
    results = {name: solve_pose_graph(10, edges, fixed_scale=fixed, solver=name) for name in ("gtsam", "scipy")}
    for name, result in results.items():
        assert result.solver == name
        error = _position_error(result.sims, truth)
        # the outlier makes the greedy chain wrong by metres; the robust graph stays within centimetres
        assert chain_error > 0.5 and error < 0.05 * chain_error, (name, chain_error, error)
        assert result.cost_after < result.cost_before
        np.testing.assert_allclose(result.sims[0], np.eye(4), atol=1e-6)
        if fixed:
            np.testing.assert_allclose(np.linalg.det(result.sims[:, :3, :3]), 1.0, atol=F64_ATOL)
    # the two solvers minimise nearly the same objective (GTSAM's Sim(3) Logmap couples the translation
    # part with rotation and scale; scipy's residual uses the plain translation): answers agree within the
    # edges' own noise (5 mm per edge, positions of metres)
    diff = _position_error(results["gtsam"].sims, results["scipy"].sims)
    assert diff < 0.01, diff


def test_graph_without_edges_or_nodes_is_the_initial_value():
    result = solve_pose_graph(1, [], solver="gtsam")
    np.testing.assert_array_equal(result.sims, np.eye(4)[None])


def test_solver_errors(monkeypatch):
    with pytest.raises(ValueError, match=r"refine\.solver='ceres'"):
        resolve_solver("ceres")
    real = pose_graph.importlib.util.find_spec
    monkeypatch.setattr(pose_graph.importlib.util, "find_spec", lambda n: None if n == "gtsam" else real(n))
    assert resolve_solver("auto") == "scipy"
    with pytest.raises(RuntimeError, match=r"gtsam is not installed: pip install 'egomono4d\[refine\]'"):
        resolve_solver("gtsam")
    monkeypatch.setattr(pose_graph.importlib.util, "find_spec", lambda n: None)
    with pytest.raises(RuntimeError, match="no pose-graph solver installed"):
        resolve_solver("auto")
    _, edges = _problem(3, False)
    bad = PoseGraphEdge(0, 5, np.eye(4), np.ones(7), "track", 10, np.zeros((0, 3)), np.zeros((0, 3)))
    monkeypatch.setattr(pose_graph.importlib.util, "find_spec", real)
    with pytest.raises(ValueError, match=r"edge \(0, 5\) is not between two of the 3 nodes"):
        solve_pose_graph(3, [*edges, bad], solver="gtsam")
