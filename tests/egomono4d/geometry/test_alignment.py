import pytest
import torch

from egomono4d.geometry import make_transform, transform_points, weighted_procrustes, weighted_umeyama
from tests.tolerances import F64_ATOL, F64_SHORT

from .helpers import random_rotation


def _problem(*batch, n=50, seed=0, scale=None):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(*batch, n, 3, generator=g, dtype=torch.float64)
    R = random_rotation(*batch, generator=g)
    t = torch.randn(*batch, 3, generator=g, dtype=torch.float64)
    s = None if scale is None else torch.full(batch, scale, dtype=torch.float64)
    T = make_transform(R, t, s)
    w = torch.rand(*batch, n, generator=g, dtype=torch.float64) + 0.1
    return src, transform_points(T, src), w, R, t


def _is_rotation(R, atol=F64_ATOL):
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    return torch.allclose(R.transpose(-1, -2) @ R, eye, atol=atol) and bool(
        (torch.linalg.det(R) > 0.999).all()
    )


def test_procrustes_recovers_known_se3_batched():
    src, dst, w, R, t = _problem(4, 3, seed=1)
    fit = weighted_procrustes(src, dst, w)
    assert fit.matrix.shape == (4, 3, 4, 4) and fit.valid.shape == (4, 3) and fit.valid.all()
    assert (fit.rotation - R).abs().max() < 1e-5 and (fit.translation - t).abs().max() < 1e-5
    assert (fit.rotation - R).abs().max() < F64_SHORT  # float64 is far better than the 1e-5 contract
    assert torch.allclose(fit.matrix[..., :3, :3], fit.rotation) and torch.allclose(fit.matrix[..., :3, 3], fit.translation)


def test_umeyama_recovers_known_sim3():
    src, dst, w, R, t = _problem(5, seed=2, scale=2.7)
    fit = weighted_umeyama(src, dst, w)
    assert fit.valid.all()
    assert (fit.scale - 2.7).abs().max() < F64_SHORT
    assert (fit.rotation - R).abs().max() < F64_SHORT and (fit.translation - t).abs().max() < F64_SHORT
    assert torch.allclose(transform_points(fit.matrix, src), dst, atol=F64_SHORT)


def test_float32_accuracy_and_uniform_weights():
    src, dst, _, R, _t = _problem(3, seed=3)
    fit = weighted_procrustes(src.float(), dst.float())
    assert fit.rotation.dtype == torch.float32
    assert (fit.rotation.double() - R).abs().max() < 1e-5


def test_weights_select_inliers():
    src, dst, w, R, _t = _problem(n=60, seed=4)
    corrupted = dst.clone()
    corrupted[:10] += 5.0
    w = w.clone()
    w[:10] = 0
    fit = weighted_procrustes(src, corrupted, w)
    assert (fit.rotation - R).abs().max() < F64_SHORT and fit.valid
    unweighted = weighted_procrustes(src, corrupted)
    assert (unweighted.rotation - R).abs().max() > 1e-3


def test_broadcasting_shared_source():
    src, dst, w, _, _ = _problem(n=30, seed=5)
    dst_batch = torch.stack([dst, dst + 1.0])  # (2, N, 3) against src (N, 3)
    fit = weighted_procrustes(src, dst_batch, w)
    assert fit.rotation.shape == (2, 3, 3)
    assert torch.allclose(fit.translation[1] - fit.translation[0], torch.ones(3, dtype=torch.float64))


def test_reflection_is_not_returned():
    g = torch.Generator().manual_seed(6)
    src = torch.randn(40, 3, generator=g, dtype=torch.float64)
    dst = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # mirror image
    fit = weighted_procrustes(src, dst)
    assert _is_rotation(fit.rotation)


def test_matches_reference_formulation():
    """Reference align_rigid: weights/(Σw+1e-8) centroids, C = (q_c·w)ᵀ p_c, U diag(1,1,sign) Vᵀ."""
    src, dst, w, _, _ = _problem(2, n=100, seed=7)
    dst = dst + 0.05 * torch.randn(dst.shape, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    wn = w / (w.sum(-1, keepdim=True) + 1e-8)
    p_bar, q_bar = (wn[..., None] * src).sum(-2), (wn[..., None] * dst).sum(-2)
    cov = ((dst - q_bar[..., None, :]) * w[..., None]).transpose(-1, -2) @ (src - p_bar[..., None, :])
    u, _, vt = torch.linalg.svd(cov)
    d = torch.ones(2, 3, dtype=torch.float64)
    d[:, 2] = (torch.linalg.det(u) * torch.linalg.det(vt)).sign()
    R_ref = (u * d[:, None, :]) @ vt
    t_ref = q_bar - torch.einsum("bij,bj->bi", R_ref, p_bar)
    fit = weighted_procrustes(src, dst, w)
    assert (fit.rotation - R_ref).abs().max() < 1e-6 and (fit.translation - t_ref).abs().max() < 1e-6


def test_gradcheck_procrustes_and_umeyama():
    g = torch.Generator().manual_seed(9)
    src = torch.randn(8, 3, generator=g, dtype=torch.float64) * torch.tensor([3.0, 2.0, 1.0], dtype=torch.float64)
    dst = src @ random_rotation(generator=g).T + 0.1 * torch.randn(8, 3, generator=g, dtype=torch.float64)
    w = torch.rand(8, generator=g, dtype=torch.float64) + 0.5
    inputs = (src.requires_grad_(True), dst.requires_grad_(True), w.requires_grad_(True))
    assert torch.autograd.gradcheck(lambda a, b, c: weighted_procrustes(a, b, c).matrix, inputs)
    assert torch.autograd.gradcheck(lambda a, b, c: weighted_umeyama(a, b, c).matrix, inputs)


def _assert_identity_fallback(fit, n_batch=None):
    assert not fit.valid.any()
    assert torch.isfinite(fit.matrix).all()
    assert torch.allclose(fit.rotation, torch.eye(3, dtype=fit.rotation.dtype).expand_as(fit.rotation))


@pytest.mark.parametrize("fitter", [weighted_procrustes, weighted_umeyama])
def test_degenerate_all_zero_weights_and_too_few_points(fitter):
    src, dst, w, _, _ = _problem(n=10, seed=10)
    fit = fitter(src, dst, torch.zeros_like(w))
    _assert_identity_fallback(fit)
    assert torch.equal(fit.translation, torch.zeros(3, dtype=torch.float64))
    two = fitter(src[:2], dst[:2])
    _assert_identity_fallback(two)
    w2 = torch.zeros_like(w)
    w2[:2] = 1  # only two weighted points among ten
    _assert_identity_fallback(fitter(src, dst, w2))
    if fitter is weighted_umeyama:
        assert fit.scale == 1 and two.scale == 1


@pytest.mark.parametrize("fitter", [weighted_procrustes, weighted_umeyama])
def test_degenerate_collinear_points(fitter):
    g = torch.Generator().manual_seed(11)
    direction = torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64)
    src = torch.linspace(-1, 1, 12, dtype=torch.float64)[:, None] * direction
    R = random_rotation(generator=g)
    dst = src @ R.T + torch.tensor([0.3, 0.0, 1.0], dtype=torch.float64)
    fit = fitter(src, dst)
    assert not fit.valid
    assert torch.isfinite(fit.matrix).all() and _is_rotation(fit.rotation)
    # the line itself is still mapped correctly
    assert torch.allclose(transform_points(fit.matrix, src), dst, atol=F64_ATOL)
    src.requires_grad_(True)
    fitter(src, dst).matrix.sum().backward()
    assert torch.isfinite(src.grad).all()


@pytest.mark.parametrize("fitter", [weighted_procrustes, weighted_umeyama])
def test_degenerate_coincident_points(fitter):
    src = torch.ones(6, 3, dtype=torch.float64)
    dst = torch.full((6, 3), 3.0, dtype=torch.float64)
    fit = fitter(src, dst)
    assert not fit.valid
    assert torch.equal(fit.rotation, torch.eye(3, dtype=torch.float64))
    assert torch.allclose(fit.translation, torch.full((3,), 2.0, dtype=torch.float64))


@pytest.mark.parametrize("fitter", [weighted_procrustes, weighted_umeyama])
def test_non_finite_points_get_zero_weight(fitter):
    src, dst, w, R, _t = _problem(n=40, seed=12, scale=1.0)
    src, dst = src.clone(), dst.clone()
    src[3, 1] = float("nan")
    dst[5, 0] = float("inf")
    w = w.clone()
    w[7] = float("nan")
    fit = fitter(src, dst, w)
    assert fit.valid and torch.isfinite(fit.matrix).all()
    assert (fit.rotation - R).abs().max() < F64_SHORT
    all_bad = fitter(torch.full_like(src, float("nan")), dst, w)
    _assert_identity_fallback(all_bad)


def test_degenerate_batch_elements_do_not_poison_gradients():
    src, dst, w, _, _ = _problem(2, n=10, seed=13)
    w = w.clone()
    w[1] = 0  # second element underdetermined
    src.requires_grad_(True)
    fit = weighted_procrustes(src, dst, w)
    assert fit.valid.tolist() == [True, False]
    fit.matrix.sum().backward()
    assert torch.isfinite(src.grad).all() and src.grad[0].abs().sum() > 0


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="src must have shape"):
        weighted_procrustes(torch.zeros(4, 2), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="same number of points"):
        weighted_umeyama(torch.zeros(4, 3), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="weights must have shape"):
        weighted_procrustes(torch.zeros(4, 3), torch.zeros(4, 3), torch.ones(3))


def test_low_precision_inputs_are_fitted_in_float32():
    src, dst, w, R, _ = _problem(n=40, seed=14)
    fit = weighted_procrustes(src.to(torch.bfloat16), dst.to(torch.bfloat16), w.to(torch.bfloat16))
    assert fit.rotation.dtype == torch.float32 and fit.valid
    assert (fit.rotation.double() - R).abs().max() < 5e-2  # bfloat16 has ~3 significant digits
    sim = weighted_umeyama(src.half(), dst.half())
    assert sim.scale.dtype == torch.float32 and torch.isfinite(sim.matrix).all()


def test_all_finite_fast_path_and_exact_fallback():
    from egomono4d.geometry import all_finite

    x = torch.randn(100, 3)
    assert all_finite(x, x.double(), torch.zeros(0), torch.ones(3, dtype=torch.int64))
    for bad in (float("nan"), float("inf"), -float("inf")):
        y = x.clone()
        y[17, 2] = bad
        assert not all_finite(x, y)
    big = torch.full((10,), 3e38)  # finite elements whose float32 sum overflows: the exact test decides
    assert bool(torch.isinf(big.sum())) and all_finite(big)


@pytest.mark.parametrize("fitter", [weighted_procrustes, weighted_umeyama])
def test_fit_far_from_origin_float32_matches_float64(fitter):
    """Points 1000 units from the origin with unit spread: centered sums do not cancel in float32."""
    src, dst, w, R, _ = _problem(seed=7, n=2000)
    src, dst = src + 1000.0, dst - 1000.0
    exact = fitter(src, dst, w)
    single = fitter(src.float(), dst.float(), w.float())
    assert single.valid and exact.valid
    assert (single.rotation.double() - exact.rotation).abs().max() < 1e-4
    assert (single.rotation.double() - R).abs().max() < 1e-4


def test_fit_ignores_far_zero_weight_points_in_float32():
    """Zero-weight points far away (e.g. masked outliers) do not disturb the float32 sums."""
    src, dst, w, R, _ = _problem(seed=8, n=200)
    src[0], dst[0], w[0] = 1e6, -1e6, 0.0
    fit = weighted_procrustes(src.float(), dst.float(), w.float())
    assert fit.valid and (fit.rotation.double() - R).abs().max() < 1e-4


@pytest.mark.parametrize("units", [1e-4, 1.0, 8e3, 1e5])
def test_umeyama_scale_is_judged_relative_to_the_point_sets(units):
    """A fit between point sets in different units is a real fit: src in units 8,000x dst's (a network's depth
    8,000x the prior's: s = 1.25e-4) was flagged degenerate by an absolute zero-scale test, s <= 1e3 * eps
    (1.2e-4 in float32). Recovered s = 1 / units, R and valid in float32 over nine orders of magnitude; a dst
    that is one point (up to float32 rounding of its centroid) is still degenerate (scale 1, rotation I)."""
    src, dst, w, R, _ = _problem(n=60, seed=21)
    fit = weighted_umeyama(units * src.float(), dst.float(), w.float())
    assert bool(fit.valid)
    assert abs(float(fit.scale) * units - 1) < 1e-4
    assert (fit.rotation.double() - R).abs().max() < 1e-4
    collapsed = weighted_umeyama(units * src.float(), torch.full_like(dst.float(), 2.0), w.float())
    assert not bool(collapsed.valid) and float(collapsed.scale) == 1.0
    assert torch.equal(collapsed.rotation, torch.eye(3))
