"""Closed-form hybrid prediction against exact and Monte Carlo references.

(a) linear-Gaussian: against the exact Kalman prediction (no Monte Carlo needed);
(b) the robot-wall system: against exact moments of the true nonlinear system (derived
    below, independently of the package) and against a Monte Carlo simulation with 10^6
    samples written in plain numpy;
(c) a time-variant and a state-dependent-noise system against Monte Carlo;
(d) the fixed grid's aliasing check.

Monte Carlo tolerances are N_SE = 5 standard errors, estimated from the same samples, plus
the known approximation error of the 5 x 5 placement stated next to each test.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from nmpc_compare import FixedGrid, GaussianMixture, HybridTransition, OnlinePlacement, System, expectation
from nmpc_compare.examples import robot_wall

N_MC = 10**6
N_SE = 5.0


# ------------------------------------------------------------------------------ helpers
def mc_moments(x: np.ndarray):
    """Sample mean and covariance with their standard errors (entrywise)."""
    mean = x.mean(axis=0)
    dev = x - mean
    prods = dev[:, :, None] * dev[:, None, :]
    cov = prods.mean(axis=0)
    se_mean = x.std(axis=0, ddof=1) / np.sqrt(len(x))
    se_cov = prods.std(axis=0, ddof=1) / np.sqrt(len(x))
    return mean, cov, se_mean, se_cov


def rel_cov_error(cov, ref):
    """Covariance error relative to the reference's standard deviations: (C - R)_ij / sqrt(R_ii R_jj)."""
    s = np.sqrt(np.diag(ref))
    return (cov - ref) / np.outer(s, s)


def reward_numpy(x: np.ndarray) -> np.ndarray:
    """The robot-wall reward by the textbook formula, component by component (not the package's kernels)."""
    out = np.zeros(len(x))
    for w, m, c in zip(robot_wall.REWARD_WEIGHTS, robot_wall.REWARD_MEANS, robot_wall.REWARD_COVS):
        diff = x - m
        maha = np.einsum("ni,ij,nj->n", diff, np.linalg.inv(c), diff)
        out += w * np.exp(-0.5 * maha) / np.sqrt(np.linalg.det(2 * np.pi * c))
    return out


def test_reward_reference_agrees_with_scipy():
    x = np.random.default_rng(0).uniform([-1.0, -1.0], [7.0, 1.0], size=(200, 2))
    ref = sum(w * multivariate_normal(m, c).pdf(x) for w, m, c in
              zip(robot_wall.REWARD_WEIGHTS, robot_wall.REWARD_MEANS, robot_wall.REWARD_COVS))
    np.testing.assert_allclose(reward_numpy(x), ref, rtol=1e-10, atol=1e-15)


# ====================================================== (a) linear-Gaussian: Kalman oracle
A_LIN = np.array([[1.0, 0.3], [-0.2, 0.9]])
B_LIN = np.array([[0.0], [0.5]])
Q_LIN = np.array([[0.04, 0.01], [0.01, 0.09]])
M0 = np.array([0.5, -1.0])
P0 = np.array([[0.8, 0.3], [0.3, 0.5]])


def linear_system() -> System:
    a, b = ca.DM(A_LIN), ca.DM(B_LIN)
    return System(dynamics=lambda x, u: ca.mtimes(a, x) + ca.mtimes(b, u), state_dim=2,
                  inputs=[-1.0, 0.0, 1.0], process_noise=Q_LIN, measurement_noise=np.eye(2))


def balanced_spread(n: int) -> float:
    """c = sqrt(pi (n - 1)): truncation exp(-c^2/2) equals aliasing exp(-2 pi^2 / h^2), h = 2c/(n-1)."""
    return float(np.sqrt(np.pi * (n - 1)))


def grid_variance(n: int, c: float) -> float:
    """Variance of the normalised 1-D grid sum_i N(t_i) t_i^2 / sum_i N(t_i), t_i = linspace(-c, c, n)."""
    t = np.linspace(-c, c, n)
    w = np.exp(-0.5 * t**2)
    return float((w * t**2).sum() / w.sum())


def kalman_errors(n: int, c: float, u: float = 1.0, rule: str = "grid"):
    tr = HybridTransition(linear_system(), OnlinePlacement(points_per_axis=n, spread=c, rule=rule))
    pred = tr.predict(GaussianMixture.gaussian(M0, P0), [u])
    m_k = A_LIN @ M0 + B_LIN[:, 0] * u
    p_k = A_LIN @ P0 @ A_LIN.T + Q_LIN
    mean_err = np.linalg.norm(pred.density.mean() - m_k)
    cov_err = np.linalg.norm(pred.density.cov() - p_k) / np.linalg.norm(p_k)
    return pred, mean_err, cov_err


def test_linear_prediction_converges_to_kalman():
    """Cov error (relative Frobenius) falls with L = n^2 when the spread grows as sqrt(pi (n-1)).

    Measured: 0.33, 3.1e-2, 2.0e-3, 1.2e-4 for n = 3, 5, 7, 9. (With a fixed spread the error
    stops at the truncation error of +-c: see docs/hybrid_densities.md.)
    """
    errors = []
    for n in (3, 5, 7, 9):
        pred, mean_err, cov_err = kalman_errors(n, balanced_spread(n))
        assert mean_err < 1e-12            # symmetric grid: the mean of a linear map is exact
        assert pred.density.n_components == n**2
        errors.append(cov_err)
    assert all(later < 0.25 * earlier for earlier, later in zip(errors, errors[1:])), errors
    assert errors[-1] < 5e-4, errors


@pytest.mark.parametrize("n, c", [(3, 2.5), (5, 2.5), (5, 3.0), (7, balanced_spread(7))])
def test_linear_prediction_equals_kalman_with_grid_covariance(n, c):
    """Exactly A (g P0) A^T + Q, g the 1-D grid variance computed here independently."""
    pred, _, _ = kalman_errors(n, c)
    g = grid_variance(n, c)
    np.testing.assert_allclose(pred.density.cov(), g * A_LIN @ P0 @ A_LIN.T + Q_LIN, rtol=1e-10)


@pytest.mark.parametrize("n", [2, 3, 5, 7])
def test_gauss_hermite_linear_prediction_is_exactly_kalman(n):
    """n Gauss-Hermite nodes per axis integrate polynomials of degree 2n - 1: mean and covariance
    of a linear map are exact (the Kalman prediction), and no mass is lost."""
    pred, mean_err, cov_err = kalman_errors(n, 2.5, rule="gauss-hermite")
    assert pred.density.n_components == n ** 2
    assert mean_err < 1e-12 and cov_err < 1e-12
    assert abs(pred.lost_mass) < 1e-12


def test_grid_placement_is_close_to_kalman_at_L25():
    """5 x 5 grid at +-2.5 std: the grid variance is 0.988 of the true one; stated tolerance 1.5 %."""
    pred, mean_err, cov_err = kalman_errors(5, OnlinePlacement().spread)
    assert pred.density.n_components == 25
    assert mean_err < 1e-12
    assert cov_err < 0.015
    assert abs(pred.lost_mass) < 0.01


def test_linear_two_steps_from_a_mixture_prior_close_to_kalman():
    """Two steps (the second from a 25-component GM) against the exact Kalman moments.

    The second step places its 5 x 5 grid over a mixture of narrow components (each of
    covariance Q), so the error grows: measured 3.7 % (relative Frobenius); tolerance 4.5 %.
    """
    tr = HybridTransition(linear_system())
    d = GaussianMixture.gaussian(M0, P0)
    m, p = M0, P0
    for u in (1.0, -1.0):
        pred = tr.predict(d, [u])
        d = pred.density
        m = A_LIN @ m + B_LIN[:, 0] * u
        p = A_LIN @ p @ A_LIN.T + Q_LIN
    assert np.linalg.norm(d.mean() - m) < 1e-3 * np.sqrt(np.trace(p))
    assert np.linalg.norm(d.cov() - p) / np.linalg.norm(p) < 0.045


def test_moment_matched_placement_is_exactly_kalman_over_steps_from_a_mixture_with_narrow_noise():
    """rule="moment-matched": each mixture is replaced by its moment-matched Gaussian before it
    is predicted, on whose Gauss-Hermite nodes a linear map is exact; so from a two-component
    prior (whose moments start the Kalman recursion) every step's moments are the Kalman
    prediction's, to rounding, even with process noise Q_LIN / 400 (standard deviations 20
    times smaller than the model's, far narrower than the belief), where the default's second
    step samples a comb of narrow components."""
    q = Q_LIN / 400.0
    a, b = ca.DM(A_LIN), ca.DM(B_LIN)
    system = System(dynamics=lambda x, u: ca.mtimes(a, x) + ca.mtimes(b, u), state_dim=2,
                    inputs=[-1.0, 0.0, 1.0], process_noise=q, measurement_noise=np.eye(2))
    prior = GaussianMixture([0.4, 0.6], [M0 - 0.5, M0 + 0.4], [P0, 0.5 * P0])
    tr = HybridTransition(system, OnlinePlacement(rule="moment-matched"))
    d, m, p = prior, prior.mean(), prior.cov()
    for u in (1.0, -1.0, 0.0):
        pred = tr.predict(d, [u])
        d = pred.density
        m, p = A_LIN @ m + B_LIN[:, 0] * u, A_LIN @ p @ A_LIN.T + q
        np.testing.assert_allclose(d.mean(), m, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(d.cov(), p, rtol=1e-10)
        assert abs(pred.lost_mass) < 1e-12
    default = HybridTransition(system).predict(HybridTransition(system).predict(prior, [1.0]).density, [-1.0])
    two = A_LIN @ (A_LIN @ prior.cov() @ A_LIN.T + q) @ A_LIN.T + q
    # the default places its nodes on the mixture and samples it: 40 % off (relative Frobenius
    # norm) after two steps here, measured; the moment-matched rule is the other computation
    assert np.linalg.norm(default.density.cov() - two) / np.linalg.norm(two) > 0.2


def test_moment_matched_placement_keeps_the_spread_of_a_vehicle_with_narrow_noise():
    """The new-user review's unicycle: from N([0.5, 0.5, 0.75], diag(0.04, 0.04, 0.01)) with
    process noise std (0.05, 0.05, 0.02), three steps at speed 1, against Monte Carlo of the
    true system in plain numpy. The default's standard deviations collapsed to (0.088, 0.087,
    0.061) against (0.241, 0.245, 0.106); the moment-matched ones stay within 1 %."""
    dt, q = 0.5, np.diag([0.05, 0.05, 0.02]) ** 2
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + dt * u[0] * ca.cos(x[2]), x[1] + dt * u[0] * ca.sin(x[2]),
                                                     x[2] + dt * u[1]), state_dim=3,
                    inputs=[[0.0, 0.0], [1.0, 0.0]], process_noise=q, measurement_noise=np.eye(3))
    m0, p0 = np.array([0.5, 0.5, 0.75]), np.diag([0.04, 0.04, 0.01])
    rng = np.random.default_rng(4)
    x = rng.multivariate_normal(m0, p0, 200_000)
    for _ in range(3):
        x = np.column_stack([x[:, 0] + dt * np.cos(x[:, 2]), x[:, 1] + dt * np.sin(x[:, 2]), x[:, 2]])
        x = x + rng.normal(size=x.shape) * np.sqrt(np.diag(q))
    tr = HybridTransition(system, OnlinePlacement(rule="moment-matched"))
    d = GaussianMixture.gaussian(m0, p0)
    for _ in range(3):
        d = tr.predict(d, [1.0, 0.0]).density
    np.testing.assert_allclose(np.sqrt(np.diag(d.cov())), x.std(axis=0), rtol=0.01)
    np.testing.assert_allclose(d.mean(), x.mean(axis=0), atol=0.005)


# ===================================================== (b) robot-wall: exact moments and MC
def robot_exact_moments(y, r, inputs, q=(0.5**2, 0.05**2), vt=robot_wall.VT):
    """Exact mean and covariance of the true robot-wall state after each input, from N(y, diag r).

    alpha stays Gaussian; x_k = x_0 + vT sum_j sin(alpha_j) + noise, and with
    E sin(a) = sin(mu) e^{-s^2/2}, E cos(z) = cos(mu_z) e^{-v_z/2}, Stein's lemma for
    Cov(sin alpha_j, alpha_k) = Cov(alpha_j, alpha_k) E cos(alpha_j).
    """
    mu = [y[1]]
    s2 = [r[1]]
    for u in inputs:
        mu.append(mu[-1] + u)
        s2.append(s2[-1] + q[1])
    mu, s2 = np.array(mu), np.array(s2)
    out = []
    for k in range(1, len(inputs) + 1):
        j = np.arange(k)
        e_sin = np.sin(mu[j]) * np.exp(-0.5 * s2[j])
        a, b = np.meshgrid(j, j, indexing="ij")
        c_ab = s2[np.minimum(a, b)]
        e_ss = 0.5 * (np.cos(mu[a] - mu[b]) * np.exp(-0.5 * (s2[a] + s2[b] - 2 * c_ab))
                      - np.cos(mu[a] + mu[b]) * np.exp(-0.5 * (s2[a] + s2[b] + 2 * c_ab)))
        var_x = r[0] + k * q[0] + vt**2 * (e_ss - np.outer(e_sin, e_sin)).sum()
        cov_xa = vt * (s2[j] * np.cos(mu[j]) * np.exp(-0.5 * s2[j])).sum()
        out.append((np.array([y[0] + vt * e_sin.sum(), mu[k]]),
                    np.array([[var_x, cov_xa], [cov_xa, s2[k]]])))
    return out


def robot_monte_carlo(y, r, inputs, rng, n=N_MC):
    """Samples of the true robot-wall state after each input (plain numpy, not the package)."""
    x = np.column_stack([rng.normal(y[0], np.sqrt(r[0]), n), rng.normal(y[1], np.sqrt(r[1]), n)])
    out = []
    for u in inputs:
        x = np.column_stack([x[:, 0] + robot_wall.VT * np.sin(x[:, 1]) + 0.5 * rng.standard_normal(n),
                             x[:, 1] + u + 0.05 * rng.standard_normal(n)])
        out.append(x)
    return out


GRID5 = OnlinePlacement(5, 2.5, rule="grid")
GH5 = OnlinePlacement(5, rule="gauss-hermite")
# Known approximation error of the 5 x 5 placements after k = 1..4 steps, from the exact
# moments. Grid (c = 2.5), measured: -0.59 %, -1.22 %, -2.79 %, -5.71 % on the x variance;
# -0.59 %, -1.20 %, -2.57 %, -4.99 % on the alpha variance. Gauss-Hermite (the default),
# measured: 0.00 %, -0.27 %, -1.37 %, -3.01 % (x); 0.00 %, -0.26 %, -1.17 %, -2.51 % (alpha).
# Bounds rounded up:
COV_BOUND = {GRID5: (0.0065, 0.0135, 0.030, 0.060), GH5: (5e-4, 0.004, 0.016, 0.033)}
# The mean is nearly exact (measured |error| <= 1.6e-4 in x, 2.1e-5 in alpha; Gauss-Hermite
# 1.2e-4 and 3.9e-5):
MEAN_BOUND = (3e-4, 3e-5)
MEAN_BOUND_GH = (3e-4, 6e-5)
# Expected reward (the reward of robot_wall.py as of this test; re-measure if it changes):
# the error follows the covariance shrinkage and depends on where the density sits on the
# reward. Measured (2e6 samples, SE 1-2e-4) for steps 1..4:
#   from (3, 0.3), u = -0.2:   -0.00001, +0.00002, +0.00052, +0.00218
#   from (1, 0), mixed inputs: +0.00046, +0.00126, +0.00351, +0.00865
#   with 9 x 9 points, c = 3.5: |error| <= 3.3e-4 in both cases.
REWARD_BOUND = {(3.0, 0.3): (5e-4, 5e-4, 1e-3, 3e-3), (1.0, 0.0): (1e-3, 2e-3, 5e-3, 1.2e-2)}
# Lost mass (1 - sum_i omega_i f(mu_i)); negative when the points over-count. Measured
# at (3, 0.3) with u = -0.2: grid 0.0018, -0.0008, -0.034, -0.123; Gauss-Hermite 0 (exact for
# the single Gaussian), -0.007, -0.079, -0.233:
LOST_BOUND = {GRID5: (0.005, 0.005, 0.05, 0.15), GH5: (1e-12, 0.01, 0.1, 0.3)}

ROBOT_CASES = [
    ((3.0, 0.3), (-0.2, -0.2, -0.2, -0.2)),     # the maintainer's case
    ((1.0, 0.0), (0.2, 0.0, -0.2, 0.0)),         # at the reward's peak, mixed inputs
    ((0.5, -0.6), (0.2, 0.2, 0.2, 0.2)),         # close to the wall, turning away
]


def robot_predictions(y, inputs, placement=None):
    system = robot_wall.robot_wall_system()
    tr = HybridTransition(system, placement)
    d = GaussianMixture.gaussian(y, system.measurement_noise)
    out = []
    for u in inputs:
        pred = tr.predict(d, [u])
        d = pred.density
        out.append(pred)
    return out


@pytest.mark.parametrize("placement", [GRID5, GH5], ids=["grid", "gauss-hermite"])
@pytest.mark.parametrize("y, inputs", ROBOT_CASES)
def test_robot_moments_match_exact_moments(y, inputs, placement):
    r = np.square(robot_wall.MEASUREMENT_STD)
    exact = robot_exact_moments(np.array(y), r, inputs)
    for k, (pred, (m, c)) in enumerate(zip(robot_predictions(y, inputs, placement), exact)):
        err_m = np.abs(pred.density.mean() - m)
        assert np.all(err_m <= (MEAN_BOUND if placement is GRID5 else MEAN_BOUND_GH)), (k + 1, err_m)
        rel = rel_cov_error(pred.density.cov(), c)
        assert np.all(np.abs(np.diag(rel)) <= COV_BOUND[placement][k]), (k + 1, rel)
        assert abs(rel[0, 1]) <= COV_BOUND[placement][k], (k + 1, rel)
        if placement is GRID5:
            assert np.all(np.diag(rel) < 0)      # the truncated grid shrinks the covariance
        assert abs(pred.lost_mass) <= LOST_BOUND[placement][k], (k + 1, pred.lost_mass)
    if placement is GH5:       # better than the grid at every step
        grid = robot_predictions(y, inputs, GRID5)
        for k, (a, b, (m, c)) in enumerate(zip(robot_predictions(y, inputs, GH5), grid, exact)):
            assert np.all(np.abs(np.diag(rel_cov_error(a.density.cov(), c)))
                          < np.abs(np.diag(rel_cov_error(b.density.cov(), c)))), k + 1


@pytest.mark.parametrize("placement", [GRID5, GH5], ids=["grid", "gauss-hermite"])
@pytest.mark.parametrize("y, inputs", ROBOT_CASES[:2])
def test_robot_prediction_matches_monte_carlo(y, inputs, placement, record_property):
    rng = np.random.default_rng(20240601)
    r = np.square(robot_wall.MEASUREMENT_STD)
    reward = robot_wall.robot_wall_state_reward()
    samples = robot_monte_carlo(y, r, inputs, rng)
    exact = robot_exact_moments(np.array(y), r, inputs)
    report = []
    for k, (pred, x, (m_ex, c_ex)) in enumerate(zip(robot_predictions(y, inputs, placement), samples, exact)):
        mean, cov, se_mean, se_cov = mc_moments(x)
        # the Monte Carlo oracle itself agrees with the exact moments
        assert np.all(np.abs(mean - m_ex) <= N_SE * se_mean)
        assert np.all(np.abs(cov - c_ex) <= N_SE * se_cov)
        # closed form vs Monte Carlo: MC error plus the known approximation error
        d = pred.density
        assert np.all(np.abs(d.mean() - mean) <= N_SE * se_mean + (MEAN_BOUND if placement is GRID5 else MEAN_BOUND_GH))
        scale = np.outer(np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov)))
        rel = (d.cov() - cov) / scale
        assert np.all(np.abs(rel) <= N_SE * se_cov / scale + COV_BOUND[placement][k]), (k + 1, rel)
        g = reward_numpy(x)
        g_mc, g_se = g.mean(), g.std(ddof=1) / np.sqrt(len(g))
        g_cf = expectation(d, reward)
        assert abs(g_cf - g_mc) <= N_SE * g_se + REWARD_BOUND[y][k], (k + 1, g_cf, g_mc, g_se)
        report.append((k + 1, np.diag(rel).round(4).tolist(), round(float(g_cf - g_mc), 6),
                       round(float(pred.lost_mass), 4)))     # (plain floats: a report pytest-xdist can send)
    record_property("robot_mc_report", report)
    print(f"robot-wall from {y}, inputs {inputs}: (step, rel. var error, reward error, lost mass)", report)


def test_robot_reward_error_shrinks_with_a_finer_placement():
    """From the reward's peak the 5 x 5 error nears 1e-2 after 4 steps; 9 x 9 at c = 3.5 stays < 1e-3."""
    y, inputs = ROBOT_CASES[1]
    rng = np.random.default_rng(99)
    reward = robot_wall.robot_wall_state_reward()
    samples = robot_monte_carlo(y, np.square(robot_wall.MEASUREMENT_STD), inputs, rng)
    for k, (pred, x) in enumerate(zip(robot_predictions(y, inputs, OnlinePlacement(9, 3.5, rule="grid")), samples)):
        g = reward_numpy(x)
        err = expectation(pred.density, reward) - g.mean()
        assert abs(err) <= N_SE * g.std(ddof=1) / np.sqrt(len(g)) + 1e-3, (k + 1, err)
        assert abs(pred.lost_mass) < 0.005


def test_robot_prediction_for_every_input_at_once():
    """predict_all gives, for each u, the same as predict(u), and the inputs differ as they should."""
    system = robot_wall.robot_wall_system()
    tr = HybridTransition(system)
    d = GaussianMixture.gaussian([2.0, 0.1], system.measurement_noise)
    preds = tr.predict_all(d)
    assert len(preds) == 3
    for u, p in zip(system.inputs[:, 0], preds):
        q = tr.predict(d, [u])
        np.testing.assert_allclose(q.density.means, p.density.means, rtol=1e-14)
        # the alpha mean moves by u exactly (alpha' = alpha + u is linear)
        assert p.density.mean()[1] == pytest.approx(0.1 + u, abs=1e-12)


# ===================================== (c) time-variant and state-dependent-noise systems
def tv_dynamics(x, u, k):
    return ca.vertcat(x[0] + 0.8 * ca.sin(x[1] + 0.6 * k), 0.9 * x[1] + u)


def tv_numpy(x, u, k):
    return np.column_stack([x[:, 0] + 0.8 * np.sin(x[:, 1] + 0.6 * k), 0.9 * x[:, 1] + u])


TV_Q = np.diag([0.1, 0.02])


def sdn_noise(x, u):
    """Noise growing with |x0| and with the input's magnitude."""
    return ca.diag(ca.vertcat(0.05 + 0.1 * x[0] ** 2, 0.01 + 0.2 * u**2))


def sdn_dynamics(x, u):
    return ca.vertcat(x[0] + 0.3 * x[1], 0.8 * x[1] + 0.5 * ca.sin(x[0]) + u)


def sdn_numpy(x, u):
    mean = np.column_stack([x[:, 0] + 0.3 * x[:, 1], 0.8 * x[:, 1] + 0.5 * np.sin(x[:, 0]) + u])
    std = np.column_stack([np.sqrt(0.05 + 0.1 * x[:, 0] ** 2), np.full(len(x), np.sqrt(0.01 + 0.2 * u**2))])
    return mean, std


PRIOR_MEAN = np.array([0.4, 0.2])
PRIOR_COV = np.array([[0.09, 0.02], [0.02, 0.06]])
DEFAULT = GRID5
FINE = OnlinePlacement(points_per_axis=9, spread=3.5, rule="grid")

# Known approximation errors (vs 2e6 MC samples) for steps 1, 2. Covariance entries relative
# to the standard deviations, mean errors in standard deviations. The second step starts
# from a 25-component GM of narrow components, where 5 x 5 points at +-2.5 std alias:
#   time-variant, 5 x 5:  cov -0.9 %, -1.5 %;  mean <= 0.2 %
#   state noise,  5 x 5:  cov -0.6 %, -4.9 %;  mean 0.1 %, -3.1 %
#   both,         9 x 9:  cov <= 0.2 %, 0.3 %;  mean <= 0.2 %
#   time-variant, Gauss-Hermite 5 x 5: cov -0.16 %, -0.36 %; mean <= 0.12 %
#   state noise,  Gauss-Hermite 5 x 5: cov -0.31 %, -3.7 %; mean 0.1 %, -4.9 % (the second step
#                 from a mixture of narrow components is where the grid does better on the mean)
BOUNDS = {
    ("tv", DEFAULT): dict(cov=(0.012, 0.02), mean=(0.003, 0.003)),
    ("sdn", DEFAULT): dict(cov=(0.01, 0.06), mean=(0.003, 0.04)),
    ("tv", FINE): dict(cov=(0.003, 0.004), mean=(0.003, 0.003)),
    ("sdn", FINE): dict(cov=(0.003, 0.004), mean=(0.003, 0.003)),
    ("tv", GH5): dict(cov=(0.003, 0.006), mean=(0.003, 0.003)),
    ("sdn", GH5): dict(cov=(0.005, 0.045), mean=(0.003, 0.06)),
}


def check_against_mc(preds, samples, bounds):
    """True if every step's mean and covariance agree with the samples (5 SE + known error)."""
    for k, (pred, x) in enumerate(zip(preds, samples)):
        mean, cov, se_mean, se_cov = mc_moments(x)
        d = pred.density
        sd = np.sqrt(np.diag(cov))
        scale = np.outer(sd, sd)
        mean_ok = np.all(np.abs(d.mean() - mean) <= N_SE * se_mean + bounds["mean"][k] * sd)
        cov_ok = np.all(np.abs(d.cov() - cov) <= N_SE * se_cov + bounds["cov"][k] * scale)
        if not (mean_ok and cov_ok):
            return False, (k + 1, (d.mean() - mean) / sd, (d.cov() - cov) / scale)
    return True, None


def tv_samples(rng, k0, inputs):
    x = rng.multivariate_normal(PRIOR_MEAN, PRIOR_COV, size=N_MC)
    out = []
    for j, u in enumerate(inputs):
        x = tv_numpy(x, u, k0 + j) + rng.standard_normal(x.shape) * np.sqrt(np.diag(TV_Q))
        out.append(x)
    return out


def predictions(tr, inputs, k_start=0):
    d, out = GaussianMixture.gaussian(PRIOR_MEAN, PRIOR_COV), []
    for j, u in enumerate(inputs):
        out.append(tr.predict(d, [u], k=k_start + j))
        d = out[-1].density
    return out


@pytest.mark.parametrize("placement", [DEFAULT, FINE, GH5], ids=["5x5", "9x9", "gauss-hermite"])
def test_time_variant_system_matches_monte_carlo(placement):
    system = System(dynamics=tv_dynamics, state_dim=2, inputs=[-0.5, 0.0, 0.5], process_noise=TV_Q,
                    measurement_noise=np.eye(2), time_variant=True)
    tr = HybridTransition(system, placement)
    k0, inputs = 3, (0.5, -0.5)
    samples = tv_samples(np.random.default_rng(7), k0, inputs)
    ok, info = check_against_mc(predictions(tr, inputs, k0), samples, BOUNDS["tv", placement])
    assert ok, info
    # the check can fail: predicting with the wrong time index is detected
    ok_wrong, _ = check_against_mc(predictions(tr, inputs, 0), samples, BOUNDS["tv", placement])
    assert not ok_wrong


@pytest.mark.parametrize("placement", [DEFAULT, FINE, GH5], ids=["5x5", "9x9", "gauss-hermite"])
def test_state_dependent_noise_system_matches_monte_carlo(placement):
    system = System(dynamics=sdn_dynamics, state_dim=2, inputs=[-0.5, 0.0, 0.5], process_noise=sdn_noise,
                    measurement_noise=np.eye(2))
    assert not system.has_constant_noise
    tr = HybridTransition(system, placement)
    rng = np.random.default_rng(11)
    inputs = (0.5, 0.0)
    x = rng.multivariate_normal(PRIOR_MEAN, PRIOR_COV, size=N_MC)
    samples = []
    for u in inputs:
        mean, std = sdn_numpy(x, u)
        x = mean + std * rng.standard_normal(x.shape)
        samples.append(x)
    ok, info = check_against_mc(predictions(tr, inputs), samples, BOUNDS["sdn", placement])
    assert ok, info
    # the check can fail: the same system with Q frozen at the prior mean is detected
    q_at_mean = np.diag([0.05 + 0.1 * PRIOR_MEAN[0] ** 2, 0.01 + 0.2 * 0.5**2])
    frozen = HybridTransition(System(dynamics=sdn_dynamics, state_dim=2, inputs=[-0.5, 0.0, 0.5],
                                     process_noise=q_at_mean, measurement_noise=np.eye(2)), placement)
    ok_frozen, _ = check_against_mc(predictions(frozen, inputs[:1]), samples[:1], BOUNDS["sdn", placement])
    assert not ok_frozen


# ================================================================ (d) fixed grid, aliasing
def test_fixed_grid_box_points_and_weights():
    grid = FixedGrid.box([0.0, -3.0], [6.0, 3.0], [13, 25])
    assert grid.n_points == 13 * 25 and grid.dim == 2
    np.testing.assert_allclose(grid.spacing, [0.5, 0.25])
    np.testing.assert_allclose(grid.weights, 0.125)
    assert {tuple(p) for p in grid.points} == {(x, a) for x in np.linspace(0, 6, 13) for a in np.linspace(-3, 3, 25)}
    # a Gaussian well inside the grid has mass ~1, one far off it has none
    # (std 0.5 = one spacing: aliasing ~1e-8; 6 std to the x edges, 6 std to the alpha edges)
    assert grid.mass(np.array([3.0, 0.0]), np.eye(2) * 0.25) == pytest.approx(1.0, abs=1e-6)
    assert grid.mass(np.array([30.0, 0.0]), np.eye(2) * 0.25) < 1e-100


def poisson_bound(ratio: float) -> float:
    """sup_m |h sum_i N(i h - m; 0, s^2) - 1| <= sum_k 2 exp(-2 pi^2 k^2 s^2 / h^2), ratio = h / s."""
    k = np.arange(1, 6)
    return float(np.sum(2 * np.exp(-2 * np.pi**2 * k**2 / ratio**2)))


@pytest.mark.parametrize("ratio", [1.0, 1.5])
def test_aliasing_small_when_spacing_at_most_1p5_sigma(ratio):
    s = np.array([0.5, 0.05])
    h = ratio * s
    counts = [41, 41]
    grid = FixedGrid.box([0.0, -1.0], [0.0 + 40 * h[0], -1.0 + 40 * h[1]], counts)
    alias = grid.aliasing(np.diag(s**2), rng=np.random.default_rng(0))
    # Poisson-summation bound per axis 2 exp(-2 pi^2 s^2 / h^2); 1.5 sigma -> 3.1e-4 per axis
    per_axis = poisson_bound(ratio)
    assert alias < 0.01
    # plus the truncation beyond the interior margin (4 std) on each side of each axis
    assert alias <= (1 + per_axis) ** 2 - 1 + 4 * norm.sf(4.0)


def test_aliasing_large_when_spacing_3_sigma():
    s = np.array([0.5, 0.05])
    h = 3.0 * s
    grid = FixedGrid.box([0.0, -1.0], [0.0 + 40 * h[0], -1.0 + 40 * h[1]], [41, 41])
    alias = grid.aliasing(np.diag(s**2), rng=np.random.default_rng(0))
    assert alias > 0.05
    # and not beyond the Poisson-summation bound (0.22 per axis)
    per_axis = poisson_bound(3.0)
    assert alias <= (1 + per_axis) ** 2 - 1
