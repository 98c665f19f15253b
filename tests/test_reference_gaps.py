"""Reference tests for cases that a mutation audit found unguarded: correlated process noise in the
particle baseline, the DP's grid-mass check from above, the input
reward in the DP's state-known Q-values, and the log-domain shift of signed weighted sums.

Every expected value is computed here, by hand (numpy/scipy), never taken from the code under test.
"""

import casadi as ca
import numpy as np
from scipy.stats import multivariate_normal, norm

from nmpc_compare import GaussianMixture, MixtureFunction, Reward, StageReward, System, kernels
from nmpc_compare.controllers import DynamicProgrammingController
from nmpc_compare.mixtures import expectation
from baselines.particle import ParticleTreeSearch

# ------------------------------------------------ particle NMPC with correlated process noise
# x' = x + [u, 0] + w, one-step horizon: x_1 ~ N(m0 + [u, 0], P0 + Q(u)) exactly, and the
# expected GM reward of a sequence is a Gaussian-product integral.
P_M0 = np.array([0.0, 0.0])
P_P0 = 0.05 * np.eye(2)
P_U = np.array([-1.0, 1.0])
P_TABLE = np.array([0.1, -0.1])
P_REWARD_MEAN = np.array([0.0, 0.8])
P_REWARD_COV = 0.2 * np.eye(2)
P_RHO, P_SCALE = 0.9, 0.5


def _correlated_q(u):
    """Q(u) = s [[1, rho u], [rho u, 1]]: strongly correlated, the sign of the correlation set by u."""
    return P_SCALE * np.array([[1.0, P_RHO * u], [P_RHO * u, 1.0]])


def _particle_reward():
    g = MixtureFunction(gm_weights=[1.0], gm_means=[P_REWARD_MEAN], gm_covs=[P_REWARD_COV])
    return Reward(StageReward(g, input_table=P_TABLE))


def _exact_one_step_values(q_of_u):
    """E{g_0(x_0)} + g^u(u) + E{g_1(x_1)} per u, by the Gaussian-product rule."""
    e0 = multivariate_normal.pdf(P_M0, mean=P_REWARD_MEAN, cov=P_P0 + P_REWARD_COV)
    return np.array([e0 + P_TABLE[i] + multivariate_normal.pdf(P_M0 + np.array([u, 0.0]), mean=P_REWARD_MEAN,
                                                                cov=P_P0 + q_of_u(u) + P_REWARD_COV)
                     for i, u in enumerate(P_U)])


def _assert_particle_values_match(system, q_of_u, seed):
    S = 40_000
    ctrl = ParticleTreeSearch(system, _particle_reward(), horizon=1, n_particles=S)
    ctrl.reset(np.random.default_rng(seed))
    returns = ctrl.particle_returns(0, GaussianMixture.gaussian(P_M0, P_P0))        # (|U|, S)
    est = returns.mean(axis=-1)
    se = returns.std(axis=-1, ddof=1) / np.sqrt(S)
    exact = _exact_one_step_values(q_of_u)
    # the noise drawn with chol(Q)^T instead of chol(Q) has covariance chol^T chol != Q: about 30 se off
    assert np.all(np.abs(est - exact) < 5 * se), ((est - exact) / se)


def test_particle_noise_with_a_constant_correlated_q_has_covariance_q():
    """Guards against the particle baseline drawing constant noise as eps @ chol(Q) (the Cholesky
    factor transposed: covariance chol^T chol, equal to Q only for diagonal Q)."""
    q = _correlated_q(1.0)
    system = System(dynamics=lambda x, u: x + ca.vertcat(u, 0), state_dim=2, inputs=P_U,
                    process_noise=q, measurement_noise=np.eye(2))
    assert system.has_constant_noise
    _assert_particle_values_match(system, lambda u: q, seed=11)


def test_particle_noise_with_an_input_dependent_correlated_q_has_covariance_q():
    """Guards against the einsum of the state/input-dependent noise using chol(Q)^T
    ("busji,sj->busi"), whose noise covariance is chol^T chol instead of Q(x, u)."""
    def q_sym(x, u):
        off = P_SCALE * P_RHO * u
        return ca.vertcat(ca.horzcat(P_SCALE, off), ca.horzcat(off, P_SCALE))
    system = System(dynamics=lambda x, u: x + ca.vertcat(u, 0), state_dim=2, inputs=P_U,
                    process_noise=q_sym, measurement_noise=np.eye(2))
    assert not system.has_constant_noise
    _assert_particle_values_match(system, _correlated_q, seed=12)


# ------------------------------------------------ DP grid mass: falls back above 2 - min_grid_mass
def test_dp_falls_back_exactly_when_the_grid_mass_is_off_one_from_either_side():
    """Guards against the DP's grid-mass check losing its upper bound (a grid too coarse for the
    noise over-counts a prediction centred on a node: mass above 2 - min_grid_mass) or testing the
    wrong input's mass against each bound."""
    h, q, r = 1.0, 0.41 ** 2, 1e-10             # spacing 2.44 noise std: aliasing of about +-0.07
    U = np.array([0.0, 0.125])                  # masses an eighth of the aliasing's period apart
    system = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=U, process_noise=[[q]],
                    measurement_noise=[[r]])
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.3]], gm_covs=[[[1.0]]]))
    lo, hi, count = -6.0, 6.0, 13
    nodes = np.linspace(lo, hi, count)
    min_mass = 0.95
    dp = DynamicProgrammingController(system, reward, horizon=2, grid=([lo], [hi], [count]),
                                      min_grid_mass=min_mass)

    def grid_mass(mean):
        # the exact prediction N(y + u, q + r) of the belief N(y, r), on the grid's quadrature
        return h * float(np.sum(norm.pdf(nodes, loc=mean, scale=np.sqrt(q + r))))

    kinds = set()
    for y in np.linspace(-0.5, 0.5, 41):
        masses = [grid_mass(y + u) for u in U]
        low, high = min(masses), max(masses)
        # keep clear of the thresholds: no decision rests on the quadrature's last digits
        if min(abs(low - min_mass), abs(high - (2 - min_mass))) < 0.01:
            continue
        too_low, too_high = low < min_mass, high > 2 - min_mass
        kinds.add((too_low, too_high))
        dp.reset(0)
        d = dp.step(0, np.array([y]))
        assert d.fell_back == (too_low or too_high), (y, masses, d.fallback_reason)
        np.testing.assert_allclose(d.diagnostics["grid_mass"], masses, atol=1e-6)
        if d.fell_back:
            assert "too coarse" in d.fallback_reason, d.fallback_reason
    # the sweep met every case: mass only too high, only too low, and close to 1 for both inputs
    assert {(False, True), (True, False), (False, False)} <= kinds, kinds


# ------------------------------------------------ DP state-known Q-values include g^u
def test_dp_state_values_include_the_input_reward():
    """Guards against ``state_values`` dropping the input reward g_0^u(u): for N = 1,
    Q(x, u) = g_0^x(x) + g_0^u(u) + E{g_N(x') | x, u}, closed form for a GM under N(a(x, u), Q)."""
    U = np.array([-0.5, 0.0, 0.5])
    table = np.array([0.3, -0.2, 0.05])
    Q = np.array([[0.1, 0.02], [0.02, 0.05]])
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.8 * ca.sin(x[1]), 0.9 * x[1] + u),
                    state_dim=2, inputs=U, process_noise=Q, measurement_noise=0.1 * np.eye(2))
    stage_w, stage_m, stage_c = np.array([1.0, -0.4]), np.array([[1.0, 0.0], [0.0, 0.5]]), \
        np.array([np.eye(2) * 0.5, np.eye(2) * 0.3])
    term_w, term_m, term_c = np.array([0.7, 0.6]), np.array([[1.5, 0.2], [-0.5, -0.3]]), \
        np.array([[[0.4, 0.1], [0.1, 0.3]], np.eye(2) * 0.6])
    reward = Reward(StageReward(MixtureFunction(gm_weights=stage_w, gm_means=stage_m, gm_covs=stage_c),
                                input_table=table),
                    terminal=MixtureFunction(gm_weights=term_w, gm_means=term_m, gm_covs=term_c))
    dp = DynamicProgrammingController(system, reward, horizon=1, grid=([-3.0, -2.0], [3.0, 2.0], [13, 9]))
    xs = np.array([[0.2, 0.1], [1.0, -0.4], [-0.7, 0.6]])
    got = dp.state_values(xs, n=0, k=0)
    want = np.zeros((len(xs), len(U)))
    for b, x in enumerate(xs):
        now = sum(w * multivariate_normal.pdf(x, mean=m, cov=c) for w, m, c in zip(stage_w, stage_m, stage_c))
        for i, u in enumerate(U):
            a = np.array([x[0] + 0.8 * np.sin(x[1]), 0.9 * x[1] + u])
            nxt = sum(w * multivariate_normal.pdf(a, mean=m, cov=c + Q) for w, m, c in zip(term_w, term_m, term_c))
            want[b, i] = now + table[i] + nxt
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


# ------------------------------------------------ signed weighted sums far from every component
def test_signed_gm_far_from_its_components_keeps_the_log_domain_shift():
    """Guards against signed_weighted_sum_exp dropping its max shift: a heavy component whose log
    kernel is about -800 (exp underflows to 0 alone) next to a light negative one at about -690
    must give the analytic sum, positive and finite, not the light component's negative value."""
    weights = np.array([-1.0, 1e300])
    means = np.array([[37.0, 0.0], [0.0, 40.0]])
    covs = np.array([np.eye(2), np.eye(2)])
    x = np.zeros((1, 2))
    logk = np.array([multivariate_normal.logpdf(x[0], mean=m, cov=c) for m, c in zip(means, covs)])
    assert -700 < logk[0] < -680 and -810 < logk[1] < -790 and np.exp(logk[1]) == 0.0
    want = np.exp(np.log(weights[1]) + logk[1]) - np.exp(logk[0])        # about 4e-49: finite, > 0
    got = kernels.gm_pdf(weights, means, covs, x)
    assert np.isfinite(got[0]) and got[0] > 0
    np.testing.assert_allclose(got, [want], rtol=1e-9)
    # E_f{g} for a two-component density (distinct covariances: the pairwise kernel sum)
    f = GaussianMixture([0.5, 0.5], np.zeros((2, 2)), [0.5 * np.eye(2), 0.25 * np.eye(2)])
    g = MixtureFunction(gm_weights=weights, gm_means=means, gm_covs=0.5 * covs)
    log_terms = np.array([[np.log(0.5) + multivariate_normal.logpdf(f.means[i], mean=means[j], cov=f.covs[i] + g.gm_covs[j])
                           for j in range(2)] for i in range(2)])
    want_e = np.sum(np.exp(np.log(weights[1]) + log_terms[:, 1])) - np.sum(np.exp(log_terms[:, 0]))
    assert want_e > 0 and np.isfinite(want_e)
    np.testing.assert_allclose(expectation(f, g), want_e, rtol=1e-9)
