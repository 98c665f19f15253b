"""Mixtures and the closed-form expectation E_f{g}, checked against independent implementations.

Oracles: Monte Carlo with 10^6 samples (tolerance 5 standard errors, estimated from the same
samples), direct evaluation with ``scipy.stats.multivariate_normal``, and sample moments.
Random mixtures are drawn from a numpy Generator seeded by hypothesis, in 1-3 dimensions
with full covariances.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from nmpc_compare import DiracMixture, GaussianMixture, MixtureFunction, expectation

N_MC = 10**6
N_SE = 5.0          # tolerance in Monte Carlo standard errors

SETTINGS = settings(max_examples=15, deadline=None, derandomize=True)


# ----------------------------------------------------------------------------- helpers
def random_cov(rng: np.random.Generator, d: int, scale: float) -> np.ndarray:
    """A full SPD covariance with eigenvalues in scale * [0.2, 1.5] and a random rotation."""
    q, _ = np.linalg.qr(rng.standard_normal((d, d)))
    evals = scale * rng.uniform(0.2, 1.5, size=d)
    c = (q * evals) @ q.T
    return 0.5 * (c + c.T)


def random_gm_density(rng, d: int, n: int) -> GaussianMixture:
    w = rng.uniform(0.2, 1.0, size=n)
    means = rng.uniform(-1.5, 1.5, size=(n, d))
    covs = np.stack([random_cov(rng, d, 0.5) for _ in range(n)])
    return GaussianMixture(w / w.sum(), means, covs)


def random_gm_function(rng, d: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed weights (at least one of each sign when n >= 2), means, full covariances."""
    v = rng.uniform(0.3, 2.0, size=n) * rng.choice([-1.0, 1.0], size=n)
    if n >= 2:
        v[0], v[1] = abs(v[0]), -abs(v[1])
    means = rng.uniform(-2.0, 2.0, size=(n, d))
    covs = np.stack([random_cov(rng, d, 0.8) for _ in range(n)])
    return v, means, covs


def sample_gm(density: GaussianMixture, n: int, rng) -> np.ndarray:
    """Samples drawn independently of GaussianMixture.sample (per-component scipy draws)."""
    counts = rng.multinomial(n, density.weights)
    parts = [multivariate_normal(density.means[i], density.covs[i]).rvs(size=c, random_state=rng)
             .reshape(c, density.dim) for i, c in enumerate(counts) if c]
    return np.concatenate(parts)


def scipy_gm_value(weights, means, covs, x) -> np.ndarray:
    """sum_j w_j N(x; m_j, C_j) with scipy, one component at a time."""
    return sum(w * multivariate_normal(m, c).pdf(x).reshape(len(x)) for w, m, c in zip(weights, means, covs))


def numpy_gm_value(weights, means, covs, x) -> np.ndarray:
    """sum_j w_j N(x; m_j, C_j) by the textbook formula with an explicit inverse (fast for 10^6 points)."""
    out = np.zeros(len(x))
    for w, m, c in zip(weights, means, covs):
        diff = x - m
        maha = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(c), diff)
        out += w * np.exp(-0.5 * maha) / np.sqrt(np.linalg.det(2 * np.pi * c))
    return out


def test_numpy_reference_agrees_with_scipy():
    rng = np.random.default_rng(3)
    v, n, dcov = random_gm_function(rng, 3, 3)
    x = rng.uniform(-3, 3, size=(100, 3))
    np.testing.assert_allclose(numpy_gm_value(v, n, dcov, x), scipy_gm_value(v, n, dcov, x), rtol=1e-10)


def mc_expectation(density, v, n, dcov, rng):
    """Monte Carlo estimate of E_f{sum_j v_j N(x; n_j, D_j)} and its standard error."""
    x = sample_gm(density, N_MC, rng)
    g = numpy_gm_value(v, n, dcov, x)
    return g.mean(), g.std(ddof=1) / np.sqrt(N_MC)


def direct_dm_expectation(density: GaussianMixture, v, p) -> float:
    """E_f{sum_j v_j delta(x - p_j)} = sum_j v_j f(p_j), with f evaluated by scipy."""
    return float(v @ scipy_gm_value(density.weights, density.means, density.covs, p))


case = st.tuples(st.integers(0, 2**32 - 1), st.integers(1, 3), st.integers(1, 3), st.integers(1, 4))


# ------------------------------------------------------------- E_f{g} against oracles
@SETTINGS
@given(case)
def test_expectation_gm_function_matches_monte_carlo(params):
    seed, d, n_f, n_g = params
    rng = np.random.default_rng(seed)
    density = random_gm_density(rng, d, n_f)
    v, n, dcov = random_gm_function(rng, d, n_g)
    g = MixtureFunction(gm_weights=v, gm_means=n, gm_covs=dcov)
    closed = expectation(density, g)
    mc, se = mc_expectation(density, v, n, dcov, rng)
    assert abs(closed - mc) <= N_SE * se + 1e-12, (closed, mc, se)


@SETTINGS
@given(case)
def test_expectation_dm_function_matches_direct_evaluation(params):
    seed, d, n_f, n_g = params
    rng = np.random.default_rng(seed)
    density = random_gm_density(rng, d, n_f)
    v = rng.uniform(-2.0, 2.0, size=n_g)
    p = rng.uniform(-2.5, 2.5, size=(n_g, d))
    closed = expectation(density, MixtureFunction(dm_weights=v, dm_points=p))
    direct = direct_dm_expectation(density, v, p)
    assert closed == pytest.approx(direct, rel=1e-10, abs=1e-13)


@SETTINGS
@given(case)
def test_expectation_mixed_function_matches_monte_carlo_plus_direct(params):
    seed, d, n_f, n_g = params
    rng = np.random.default_rng(seed)
    density = random_gm_density(rng, d, n_f)
    v, n, dcov = random_gm_function(rng, d, n_g)
    u = rng.uniform(-2.0, 2.0, size=n_g + 1)
    p = rng.uniform(-2.5, 2.5, size=(n_g + 1, d))
    g = MixtureFunction(gm_weights=v, gm_means=n, gm_covs=dcov, dm_weights=u, dm_points=p)
    closed = expectation(density, g)
    mc, se = mc_expectation(density, v, n, dcov, rng)
    reference = mc + direct_dm_expectation(density, u, p)
    assert abs(closed - reference) <= N_SE * se + 1e-12, (closed, reference, se)
    # the sum of the two parts' expectations, each computed alone (linearity)
    gm_only = expectation(density, MixtureFunction(gm_weights=v, gm_means=n, gm_covs=dcov))
    dm_only = expectation(density, MixtureFunction(dm_weights=u, dm_points=p))
    assert closed == pytest.approx(gm_only + dm_only, rel=1e-12, abs=1e-14)


@SETTINGS
@given(case)
def test_expectation_under_dirac_density_is_weighted_function_value(params):
    seed, d, n_f, n_g = params
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.1, 1.0, size=n_f + 1)
    pts = rng.uniform(-2.0, 2.0, size=(n_f + 1, d))
    density = DiracMixture(w / w.sum(), pts)
    v, n, dcov = random_gm_function(rng, d, n_g)
    closed = expectation(density, MixtureFunction(gm_weights=v, gm_means=n, gm_covs=dcov))
    direct = float(density.weights @ scipy_gm_value(v, n, dcov, pts))
    assert closed == pytest.approx(direct, rel=1e-10, abs=1e-13)


def test_expectation_of_a_density_against_itself_is_its_squared_norm():
    """E_f{f} for f = N(m, C): N(m; m, 2C) = (4 pi)^{-d/2} det(C)^{-1/2}; exact formula."""
    c = np.array([[0.7, 0.3, 0.1], [0.3, 0.5, -0.2], [0.1, -0.2, 0.9]])
    f = GaussianMixture.gaussian([0.2, -1.0, 3.0], c)
    expected = (4 * np.pi) ** -1.5 / np.sqrt(np.linalg.det(c))
    assert expectation(f, f) == pytest.approx(expected, rel=1e-12)


# ---------------------------------------------------------------- pointwise evaluation
@SETTINGS
@given(case)
def test_pdf_logpdf_and_function_values_match_scipy(params):
    seed, d, n_f, n_g = params
    rng = np.random.default_rng(seed)
    density = random_gm_density(rng, d, n_f)
    x = rng.uniform(-4.0, 4.0, size=(50, d))
    ref = scipy_gm_value(density.weights, density.means, density.covs, x)
    np.testing.assert_allclose(density.pdf(x), ref, rtol=1e-10, atol=0)
    ref_log = logsumexp([np.log(w) + multivariate_normal(m, c).logpdf(x).reshape(len(x))
                         for w, m, c in zip(density.weights, density.means, density.covs)], axis=0)
    np.testing.assert_allclose(density.logpdf(x), ref_log, rtol=1e-10, atol=1e-10)
    v, n, dcov = random_gm_function(rng, d, n_g)
    g = MixtureFunction(gm_weights=v, gm_means=n, gm_covs=dcov)
    np.testing.assert_allclose(g(x), scipy_gm_value(v, n, dcov, x), rtol=1e-9, atol=1e-14)
    # one point (d,) gives one value
    assert density.pdf(x[0]).shape == (1,)


# ----------------------------------------------------------------------------- moments
@SETTINGS
@given(st.tuples(st.integers(0, 2**32 - 1), st.integers(1, 3), st.integers(1, 4)))
def test_moments_match_sample_moments(params):
    seed, d, n_f = params
    rng = np.random.default_rng(seed)
    density = random_gm_density(rng, d, n_f)
    x = density.sample(N_MC, rng)        # also checks GaussianMixture.sample
    assert x.shape == (N_MC, d)
    mean = density.mean()
    cov = density.cov()
    se_mean = x.std(axis=0, ddof=1) / np.sqrt(N_MC)
    assert np.all(np.abs(mean - x.mean(axis=0)) <= N_SE * se_mean)
    dev = x - mean                               # the true mean, so that dev products are unbiased
    prods = dev[:, :, None] * dev[:, None, :]
    se_cov = prods.std(axis=0, ddof=1) / np.sqrt(N_MC)
    assert np.all(np.abs(cov - prods.mean(axis=0)) <= N_SE * se_cov)
    np.testing.assert_allclose(cov, cov.T, rtol=0, atol=1e-15)


def test_dirac_mixture_moments():
    pts = np.array([[0.0, 1.0], [2.0, -1.0], [4.0, 3.0]])
    w = np.array([0.5, 0.25, 0.25])
    dm = DiracMixture(w, pts)
    np.testing.assert_allclose(dm.mean(), [1.5, 1.0], rtol=1e-14)
    np.testing.assert_allclose(dm.cov(), np.cov(pts.T, aweights=w, bias=True), rtol=1e-12)


# ------------------------------------------------------------------ log-domain robustness
def test_logpdf_far_from_every_component_is_finite_and_correct():
    """Between two components 200 apart, every kernel underflows to 0 in the naive form."""
    gm = GaussianMixture([0.3, 0.7], [[0.0], [200.0]], [[[1.0]], [[1.0]]])
    x = np.array([[100.0], [60.0], [-50.0]])
    with np.errstate(under="ignore", divide="ignore"):
        naive = np.log(0.3 * np.exp(-0.5 * x[:, 0] ** 2) + 0.7 * np.exp(-0.5 * (x[:, 0] - 200) ** 2))
    assert np.all(np.isinf(naive))           # the problem is real
    ref = logsumexp([np.log(0.3) + multivariate_normal(0.0, 1.0).logpdf(x[:, 0]),
                     np.log(0.7) + multivariate_normal(200.0, 1.0).logpdf(x[:, 0])], axis=0)
    out = gm.logpdf(x)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, ref, rtol=1e-12)


def test_tiny_expectation_keeps_relative_precision():
    """E = N(0; 40, 2) ~ 1e-175 and a signed difference of two such kernels stay accurate."""
    f = GaussianMixture.gaussian([0.0], [[1.0]])
    g = MixtureFunction(gm_weights=[1.0, -0.5], gm_means=[[40.0], [40.5]], gm_covs=[[[1.0]], [[1.0]]])
    expected = (multivariate_normal(40.0, 2.0).pdf(0.0) - 0.5 * multivariate_normal(40.5, 2.0).pdf(0.0))
    assert expected > 0 and expected < 1e-170
    assert expectation(f, g) == pytest.approx(expected, rel=1e-10)
    # 3-D, full covariance, far off: against the exact log kernel
    c = np.array([[1.0, 0.4, 0.0], [0.4, 2.0, 0.3], [0.0, 0.3, 0.5]])
    f3 = GaussianMixture.gaussian([0.0, 0.0, 0.0], c)
    g3 = MixtureFunction(gm_weights=[2.0], gm_means=[[40.0, -30.0, 10.0]], gm_covs=[c])
    log_expected = np.log(2.0) + multivariate_normal([40.0, -30.0, 10.0], 2 * c).logpdf([0.0, 0.0, 0.0])
    assert log_expected < -800                 # exp underflows to 0 in float64
    assert np.isfinite(log_expected)
    # the value itself underflows, so the closed form returns 0, not NaN or a wrong sign
    assert expectation(f3, g3) == 0.0


# --------------------------------------------------------------------- refusals, immutability
def test_dirac_density_against_dirac_function_is_refused():
    dm = DiracMixture([0.5, 0.5], [[0.0], [1.0]])
    g = MixtureFunction(dm_weights=[1.0], dm_points=[[0.5]])
    with pytest.raises(ValueError, match="delta times delta"):
        expectation(dm, g)
    with pytest.raises(ValueError, match="delta times delta"):
        expectation(dm, DiracMixture([1.0], [[0.5]]))
    mixed = g + MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])
    with pytest.raises(ValueError, match="delta times delta"):
        expectation(dm, mixed)


def test_mixtures_are_immutable_and_operations_return_new_objects():
    gm = GaussianMixture([1.0], [[0.0, 0.0]], [np.eye(2)])
    with pytest.raises(ValueError):
        gm.means[0, 0] = 5.0
    with pytest.raises(AttributeError):
        gm.weights = np.ones(1)
    g = gm.as_function(2.0)
    h = g.scaled(-1.0)
    assert h is not g and g.gm_weights[0] == 2.0 and h.gm_weights[0] == -2.0
    s = g + h
    assert s.n_gm == 2 and g.n_gm == 1
    np.testing.assert_allclose(s([[0.3, -0.2]]), 0.0, atol=1e-15)


# ------------------------------------------------- what the docstrings promise (review L3, L5)
def test_a_mixture_function_without_components_gets_one_message_whatever_is_given():
    tries = [dict(), dict(dim=2), dict(gm_weights=[], gm_means=np.zeros((0, 2)), gm_covs=np.zeros((0, 2, 2))),
             dict(dm_weights=[], dm_points=np.zeros((0, 1)), dim=1)]
    messages = set()
    for kwargs in tries:
        with pytest.raises(ValueError) as err:
            MixtureFunction(**kwargs)
        messages.add(str(err.value))
    assert len(messages) == 1          # MixtureFunction() used to suggest dim, which dim=2 then refused
    (message,) = messages
    assert "at least one component" in message and "dim alone is not enough" in message
    assert "gm_weights, gm_means, gm_covs" in message and "dm_weights, dm_points" in message
    # what the message asks for is accepted: one component of either part
    assert MixtureFunction(dm_weights=[-1.0], dm_points=[[0.0, 1.0]], dim=2).n_dm == 1
    assert MixtureFunction(gm_weights=[2.0], gm_means=[[0.0, 1.0]], gm_covs=[np.eye(2)]).n_gm == 1


def test_density_weight_tolerance_is_the_documented_one():
    from nmpc_compare import mixtures
    import re
    documented = re.search(r"sum to 1 within\s+([0-9.e+-]+)", GaussianMixture.__doc__)
    assert documented and float(documented.group(1)) == mixtures._WEIGHT_SUM_TOL    # the docstring's number
    means, covs = np.zeros((3, 1)), np.ones((3, 1, 1))
    inside = 1.0 - 0.9 * mixtures._WEIGHT_SUM_TOL
    GaussianMixture([inside / 3] * 3, means, covs)            # accepted as given
    with pytest.raises(ValueError, match="must sum to 1, got 0.9999999"):
        GaussianMixture([0.3333333] * 3, means, covs)
    with pytest.raises(ValueError, match="must be non-negative"):
        GaussianMixture([1.2, -0.2], np.zeros((2, 1)), np.ones((2, 1, 1)))


def test_shapes_of_moments_and_densities_are_the_documented_ones():
    gm = GaussianMixture([0.25, 0.75], [[0.0, 0.0, 1.0], [2.0, 0.0, -1.0]], [np.eye(3), 2 * np.eye(3)])
    assert (gm.dim, gm.n_components) == (3, 2)
    assert gm.mean().shape == (3,) and gm.cov().shape == (3, 3)
    np.testing.assert_allclose(gm.mean(), [1.5, 0.0, -0.5])
    dev = gm.means - gm.mean()
    np.testing.assert_allclose(gm.cov(), 0.25 * np.eye(3) + 1.5 * np.eye(3) + (gm.weights[:, None] * dev).T @ dev)
    one, batch = np.array([0.5, 0.1, 0.0]), np.array([[0.5, 0.1, 0.0], [3.0, -1.0, 2.0]])
    assert gm.pdf(one).shape == (1,) and gm.logpdf(one).shape == (1,)
    assert gm.pdf(batch).shape == (2,) and gm.logpdf(batch).shape == (2,)
    np.testing.assert_allclose(gm.pdf(one), gm.pdf(batch)[:1])
    np.testing.assert_allclose(gm.logpdf(batch), np.log(gm.pdf(batch)))


@pytest.mark.parametrize("s", [1e-4, 1e-6, 1e-7])
def test_thin_kernel_between_far_dirac_points_keeps_its_digits(s):
    """A differential audit: with one shared covariance (a one-component belief, a tree level
    under constant Q) the Dirac kernels came from the expanded quadratic form, which cancels
    when the points lie many kernel widths apart (6.7e-2 relative error at s = 1e-7 with
    points 10 apart). Oracle: scipy's density of the one point in reach, and the same density
    written as two halves (the per-component path)."""
    pts = np.array([[0.0, 0.0], [10.0, 10.0], [-10.0, 10.0]])
    g = MixtureFunction(dm_weights=np.ones(3), dm_points=pts)
    m, C = np.array([0.3 * s, -0.2 * s]), np.eye(2) * s * s
    exact = multivariate_normal(m, C).pdf(pts[0])       # the others are ~1e5 widths away and more
    one = expectation(GaussianMixture.gaussian(m, C), g)
    halves = expectation(GaussianMixture([0.5, 0.5], [m, m], [C, C]), g)
    assert one == pytest.approx(exact, rel=1e-12)
    assert halves == pytest.approx(exact, rel=1e-12)


def test_an_unvalidated_mixture_function_of_one_part_takes_its_dimension_from_the_arrays():
    # MixtureFunction(validate=False) of only a GM or only a DM part failed (np.zeros((0, None)))
    mvn = multivariate_normal
    means, covs = np.array([[0.5, -1.0]]), np.array([[[2.0, 0.3], [0.3, 0.5]]])
    x = np.array([[0.0, 0.0], [1.0, -1.5]])
    gm = MixtureFunction(gm_weights=np.array([-0.7]), gm_means=means, gm_covs=covs, validate=False)
    assert (gm.dim, gm.n_gm, gm.n_dm) == (2, 1, 0)
    np.testing.assert_allclose(gm.evaluate_gm(x), -0.7 * mvn(means[0], covs[0]).pdf(x), rtol=1e-12)
    dm = MixtureFunction(dm_weights=np.array([1.0, 2.0]), dm_points=x, validate=False)
    assert (dm.dim, dm.n_gm, dm.n_dm) == (2, 0, 2)
    belief = GaussianMixture(np.array([1.0]), means, covs)
    # E{sum_j v_j delta(x - p_j)} under N(m, C) = sum_j v_j N(p_j; m, C)
    np.testing.assert_allclose(expectation(belief, dm), mvn(means[0], covs[0]).pdf(x) @ [1.0, 2.0], rtol=1e-12)
