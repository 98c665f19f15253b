"""The compiled kernel sums against scipy densities, summed point by point."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal as mvn

from nmpc_compare import kernels


def _brute_grid(axes, weights, var, means):
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    dens = np.array([[mvn(m, np.diag(var)).pdf(p) for p in pts] for m in means])     # (B, G)
    return dens @ weights


@pytest.mark.parametrize("sizes", [[17], [9, 13], [5, 6, 7]])
def test_separable_grid_sum_equals_the_pointwise_sum(sizes):
    rng = np.random.default_rng(len(sizes))
    d = len(sizes)
    axes = [np.linspace(-2.0, 1.0 + a, n) for a, n in enumerate(sizes)]
    var = rng.uniform(0.02, 0.3, d)
    weights = rng.normal(size=(int(np.prod(sizes)), 2))
    # inside, near the edges, beyond them within reach, and far away (no kernel left)
    means = np.concatenate([rng.uniform(-2.5, 2.5, (30, d)), [[-2.0 - 0.5] * d, [30.0] * d]])
    kern = kernels.SeparableGridKernel(axes, weights, np.diag(var))
    got = kern(means)
    want = _brute_grid(axes, weights, var, means)
    scale = np.abs(weights).sum() * mvn(np.zeros(d), np.diag(var)).pdf(np.zeros(d))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * scale)
    assert np.all(got[-1] == 0.0)
    np.testing.assert_allclose(kern.reference(means), want, rtol=0, atol=1e-13 * scale)


def test_separable_grid_sum_with_one_weight_column_and_a_non_uniform_axis():
    rng = np.random.default_rng(3)
    axes = [np.array([-1.0, -0.2, 0.1, 0.9, 2.0]), np.linspace(0, 1, 4)]
    var = np.array([0.4, 0.05])
    w = rng.normal(size=(20, 1))
    means = rng.uniform(-1, 2, (12, 2))
    kern = kernels.SeparableGridKernel(axes, w, np.diag(var))
    scale = np.abs(w).sum() * mvn(np.zeros(2), np.diag(var)).pdf(np.zeros(2))
    assert not kern._uniform                      # takes the numpy form
    np.testing.assert_allclose(kern(means), _brute_grid(axes, w, var, means), rtol=0, atol=1e-13 * scale)
    axes[0] = np.linspace(-1, 2, 5)
    kern = kernels.SeparableGridKernel(axes, w, np.diag(var))
    assert kern._uniform
    np.testing.assert_allclose(kern(means), _brute_grid(axes, w, var, means), rtol=0, atol=1e-13 * scale)


@pytest.mark.parametrize("d", [1, 2, 3, 5])
def test_gm_evaluator_equals_scipy_including_far_from_every_component(d):
    rng = np.random.default_rng(d)
    M = 7
    means = rng.normal(size=(M, d))
    a = rng.normal(size=(M, d, d))
    covs = a @ np.swapaxes(a, 1, 2) + 0.2 * np.eye(d)
    w = rng.normal(size=M)
    ev = kernels.GMEvaluator(w, means, covs)
    pts = rng.normal(size=(4, 5, d)) * 2
    want = sum(w[j] * mvn(means[j], covs[j]).pdf(pts.reshape(-1, d)) for j in range(M)).reshape(4, 5)
    np.testing.assert_allclose(ev(pts), want, rtol=1e-10, atol=1e-14)
    # far out (densities around 1e-100 and below): the shifted sum keeps its relative precision
    v = np.ones(d) / np.sqrt(d)
    curv = min(v @ np.linalg.solve(c, v) for c in covs)
    far = means[0] + np.sqrt(2 * np.array([50.0, 100.0, 200.0, 300.0]) / curv)[:, None] * v
    logs = np.array([[mvn(means[j], covs[j]).logpdf(p) for j in range(M)] for p in far])   # (6, M)
    top = logs.max(axis=1)
    want = np.exp(top) * (np.exp(logs - top[:, None]) @ w)
    assert np.all(np.abs(want) > 0) and np.all(np.abs(want) < 1e-15)
    np.testing.assert_allclose(ev(far), want, rtol=1e-9)


@pytest.mark.parametrize("sizes", [[17], [9, 13], [5, 6, 7]])
def test_a_separable_grid_sum_with_a_diagonal_covariance_per_mean_equals_the_pointwise_sum(sizes):
    """Noise that varies with x, u or k: each mean has its own diagonal covariance; the sum
    still factorises over the axes (compiled, windowed) and must equal the pointwise one."""
    rng = np.random.default_rng(10 + len(sizes))
    d = len(sizes)
    axes = [np.linspace(-2.0, 1.0 + a, n) for a, n in enumerate(sizes)]
    weights = rng.normal(size=(int(np.prod(sizes)), 2))
    means = np.concatenate([rng.uniform(-2.5, 2.5, (30, d)), [[-2.5] * d, [30.0] * d, [np.nan] * d]])
    variances = rng.uniform(0.02, 0.4, means.shape)
    kern = kernels.SeparableGridKernel(axes, weights, None)
    got = kern.with_variances(means, variances)
    want = np.array([_brute_grid(axes, weights, v, [m])[0] for m, v in zip(means[:-1], variances[:-1])])
    scale = np.abs(weights).sum() * mvn(np.zeros(d), np.diag(variances.min(axis=0))).pdf(np.zeros(d))
    np.testing.assert_allclose(got[:-1], want, rtol=0, atol=1e-13 * scale)
    assert np.all(got[-2] == 0.0) and np.all(np.isnan(got[-1]))
    np.testing.assert_allclose(kern.reference(means[:-1], variances[:-1]), want, rtol=0, atol=1e-13 * scale)
    # one variance for all means is the plain kernel's sum
    same = np.broadcast_to(variances[0], means.shape)
    plain = kernels.SeparableGridKernel(axes, weights, np.diag(variances[0]))
    np.testing.assert_allclose(kern.with_variances(means[:-1], same[:-1]), plain(means[:-1]), rtol=1e-12, atol=0)
    with pytest.raises(TypeError, match="with_variances"):
        kern(means)


def _planar_cov(rng, thin=False):
    q, _ = np.linalg.qr(rng.standard_normal((2, 2)))
    c = (q * (rng.uniform(1e-6, 1e-4, 2) if thin else rng.uniform(0.05, 2.0, 2))) @ q.T
    return 0.5 * (c + c.T)


@pytest.mark.parametrize("shared", [False, True])
def test_the_fused_planar_level_kernel_is_numpys_composition_to_the_bit_and_scipys_density(shared):
    """The tree levels' log sum_k w_k N(p_l; m_k, C_k) in the plane is one compiled pass; it must
    give numpy's composition bit for bit (the study's results do not depend on which ran) and
    scipy's mixture density. Zero weights, thin covariances and far points included."""
    rng = np.random.default_rng(3 + shared)
    B, K, L = 7, 5, 9
    points = rng.normal(size=(B, L, 2)) * 2.0
    points[0, 0] = [40.0, -40.0]                       # no density left: -inf
    means = rng.normal(size=(B, K, 2))
    w = rng.dirichlet(np.ones(K), size=B)
    w[1, 2] = 0.0
    if shared:                                         # constant process noise, broadcast
        covs = np.broadcast_to(_planar_cov(rng), (B, K, 2, 2))
    else:
        covs = np.stack([[_planar_cov(rng, thin=(b == 2)) for _ in range(K)] for b in range(B)])
    with np.errstate(divide="ignore"):
        log_w = np.log(w)
        composed = kernels.log_weighted_sum_exp(kernels.log_normal_pairwise(points, means, covs),
                                                log_w[..., :, None], axis=-2)
    fused = kernels.log_weighted_pairwise(points, means, covs, log_w)
    np.testing.assert_array_equal(fused, composed)
    for b in range(B):
        dens = sum(w[b, k] * mvn(means[b, k], covs[b, k]).pdf(points[b]) for k in range(K))
        finite = dens > 1e-280
        np.testing.assert_allclose(np.exp(fused[b][finite]), dens[finite], rtol=1e-9)
        assert np.all(np.exp(fused[b][~finite]) <= 1e-280)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")   # (what the test is about)
@pytest.mark.parametrize("d", [1, 2, 3])
def test_kernels_are_zero_where_every_squared_distance_overflows(d):
    """At 1e160 the squared distance to every component overflows to inf: the density is 0
    (scipy's too), not NaN from exp(-inf - (-inf)) of the max shift."""
    rng = np.random.default_rng(10 + d)
    means = rng.normal(size=(3, d))
    covs = np.stack([np.eye(d) * s for s in (0.5, 1.0, 2.0)])
    w = np.array([1.0, -0.4, 0.7])
    far = np.vstack([np.full(d, 1e160), np.zeros(d)])
    want = sum(w[j] * mvn(means[j], covs[j]).pdf(far) for j in range(3))
    assert want[0] == 0.0 and want[1] != 0.0
    ev = kernels.GMEvaluator(w, means, covs)
    np.testing.assert_allclose(ev(far), want, rtol=1e-12, atol=0)
    np.testing.assert_allclose(ev.reference(far), want, rtol=1e-12, atol=0)
    # the Dirac points' kernel under one shared covariance: sum_i v_i N(m; p_i, C)
    shared = kernels.SharedCovarianceKernel(means, w[:, None], covs[1])
    np.testing.assert_allclose(shared(far)[:, 0], sum(w[j] * mvn(means[j], covs[1]).pdf(far) for j in range(3)),
                               rtol=1e-12, atol=0)
    np.testing.assert_allclose(kernels.gm_pdf(w, means, covs, far), want, rtol=1e-12, atol=0)
