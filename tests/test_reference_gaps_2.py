"""Reference tests for further cases that a mutation audit found unguarded: the true system's
noise for one state, time-variant noise in the EKF and UKF estimators and the EKF NMPC objective, the DP's
cache of expected stage rewards, sub-normalised weights in the expectation's fast path, the
report's win rate with ties, and the tree search's largest lost mass.

Every expected value is computed here, by hand (numpy/scipy), never taken from the code under test.
"""

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from nmpc_compare import (FixedGrid, GaussianMixture, HybridTransition, MixtureFunction, OnlinePlacement,
                          Reward, StageReward, System, expectation)
from nmpc_compare.controllers import StochasticTreeSearch
from nmpc_compare.controllers.dp import build_value_function
from nmpc_compare.kalman import EKFEstimator, UKFEstimator
from baselines.ekf_nmpc import EKFIpoptNMPC

# a linear system with correlated, time-variant process noise Q_k = (1 + k) Q0
L_F = np.array([[1.0, 0.3], [-0.2, 0.9]])
L_B = np.array([0.5, 1.0])
L_Q0 = np.array([[0.2, 0.05], [0.05, 0.1]])
L_R = np.array([[0.3, 0.0], [0.0, 0.2]])
L_U = [-1.0, 0.0, 1.0]


def _linear_time_variant_system():
    Fd, Bd, Qd = ca.DM(L_F), ca.DM(L_B), ca.DM(L_Q0)
    return System(dynamics=lambda x, u: ca.mtimes(Fd, x) + Bd * u, state_dim=2, inputs=L_U,
                  process_noise=lambda x, u, k: Qd * (1 + k), measurement_noise=L_R, time_variant=True)


# ------------------------------------------------ SY1: simulate_step for one state, correlated Q
def test_simulate_step_of_one_state_has_noise_covariance_q():
    """Guards against ``System.simulate_step`` drawing the noise of a single state (eps of shape
    (d,)) as chol(Q)^T eps, whose covariance chol^T chol differs from a correlated Q."""
    Q = 0.5 * np.array([[1.0, 0.9], [0.9, 1.0]])
    F = np.array([[0.9, 0.2], [0.0, 1.1]])
    Fd = ca.DM(F)
    system = System(dynamics=lambda x, u: ca.mtimes(Fd, x) + ca.vertcat(u, 0), state_dim=2, inputs=[-1.0, 1.0],
                    process_noise=Q, measurement_noise=np.eye(2))
    x, u = np.array([0.3, -0.2]), np.array([1.0])
    mean = F @ x + np.array([1.0, 0.0])
    # exact: for any orthonormal basis e_i, sum_i (x'(e_i) - mean)(x'(e_i) - mean)^T = chol chol^T = Q
    basis = np.linalg.qr(np.random.default_rng(1).normal(size=(2, 2)))[0]
    dev = np.array([system.simulate_step(x, u, 0, e) - mean for e in basis.T])
    np.testing.assert_allclose(dev.T @ dev, Q, rtol=1e-10, atol=1e-12)
    # Monte Carlo, one call per draw: the sample covariance against Q, entry by entry
    S = 4000
    eps = np.random.default_rng(21).standard_normal((S, 2))
    dev = np.array([system.simulate_step(x, u, 0, e) for e in eps]) - mean
    assert np.all(np.abs(dev.mean(axis=0)) < 5 * np.sqrt(np.diag(Q) / S)), dev.mean(axis=0)
    for i in range(2):
        for j in range(2):
            prod = dev[:, i] * dev[:, j]
            se = prod.std(ddof=1) / np.sqrt(S)
            # chol^T chol = [[0.905, 0.195], [0.195, 0.095]] vs Q = [[0.5, 0.45], [0.45, 0.5]]: >= 25 se off
            assert abs(prod.mean() - Q[i, j]) < 5 * se, (i, j, prod.mean(), Q[i, j], se)


# ------------------------------------------------ KF4, KF8: the filters with time-variant process noise
@pytest.mark.parametrize("estimator", [EKFEstimator, UKFEstimator])
def test_the_filters_use_the_process_noise_of_the_current_time_step(estimator):
    """Guards against the EKF's and the UKF's prediction taking Q_0 instead of Q_k (process_cov at
    time 0): on a linear system with Q_k = (1 + k) Q0 each must equal the exact Kalman filter."""
    system = _linear_time_variant_system()
    filt = estimator(system)
    filt.reset(np.random.default_rng(0))
    ys = np.random.default_rng(3).normal(size=(4, 2))
    us = [1.0, -1.0, 0.0]
    # the exact Kalman filter, by hand: N(y_0, R) at k = 0 (uninformative prior), then predict/update
    m, P = ys[0].copy(), L_R.copy()
    filt.update(0, ys[0])
    for k in range(3):
        filt.applied(k, us[k])
        m, P = L_F @ m + L_B * us[k], L_F @ P @ L_F.T + (1 + k) * L_Q0
        gain = P @ np.linalg.inv(P + L_R)
        m, P = m + gain @ (ys[k + 1] - m), (np.eye(2) - gain) @ P
        belief = filt.update(k + 1, ys[k + 1])
        np.testing.assert_allclose(belief.covs[0], P, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(belief.means[0], m, rtol=1e-9, atol=1e-12)


# ------------------------------------------------ F14: EKF NMPC objective with Q_{k+n}
def test_ekf_nmpc_objective_uses_the_process_noise_of_each_horizon_step():
    """Guards against the EKF NMPC's CasADi objective taking Q_k at every step of the horizon
    instead of Q_{k+n}: on a linear system its objective is exact, sum over the stages of
    E{g_n} under N(m_n, P_n) (Gaussian-product rule) plus the input table."""
    system = _linear_time_variant_system()
    g_mean, g_cov = np.array([0.5, -0.3]), np.array([[0.4, 0.1], [0.1, 0.3]])
    t_mean, t_cov = np.array([1.0, 0.5]), np.array([[0.6, -0.1], [-0.1, 0.5]])
    table = np.array([-0.05, 0.0, -0.02])
    stage = StageReward(MixtureFunction(gm_weights=[1.5], gm_means=[g_mean], gm_covs=[g_cov]), input_table=table)
    reward = Reward(stage, terminal=MixtureFunction(gm_weights=[2.0], gm_means=[t_mean], gm_covs=[t_cov]))
    N, k = 3, 2
    ctrl = EKFIpoptNMPC(system, reward, horizon=N)
    m0, P0 = np.array([0.2, -0.4]), np.array([[0.3, 0.05], [0.05, 0.2]])
    for idx in ([0, 2, 1], [2, 2, 0], [1, 0, 2]):
        m, P = m0.copy(), P0.copy()
        want = 1.5 * multivariate_normal.pdf(m, mean=g_mean, cov=P + g_cov)        # E{g_0^x}
        for n, i in enumerate(idx):
            m, P = L_F @ m + L_B * L_U[i], L_F @ P @ L_F.T + (1 + k + n) * L_Q0
            want += table[i]
            if n + 1 < N:
                want += 1.5 * multivariate_normal.pdf(m, mean=g_mean, cov=P + g_cov)
            else:
                want += 2.0 * multivariate_normal.pdf(m, mean=t_mean, cov=P + t_cov)
        np.testing.assert_allclose(ctrl.objective(k, m0, P0, np.array(idx)), want, rtol=1e-9)


# ------------------------------------------------ DP23: expected stage rewards cached per stage
def test_dp_markov_chain_build_uses_each_stages_own_reward():
    """Guards against the DP build's Markov-chain path caching E{g_{n+1}^x} under one key for all
    stages (so that a stage-dependent reward reuses a later stage's expectation): the value
    function's grid parts against a DP recursion written out here on the same grid."""
    U = np.array([-0.5, 0.0, 0.5])
    q = 0.2 ** 2
    system = System(dynamics=lambda x, u: 0.8 * x + 0.3 * ca.sin(x) + u, state_dim=1, inputs=U,
                    process_noise=[[q]], measurement_noise=[[0.01]])
    # (weight, mean, variance) of one Gaussian per stage reward, all different, and input tables
    parts = [(1.0, -1.0, 0.5), (1.0, 1.2, 0.3), (0.8, -0.6, 0.4), (1.3, 1.5, 0.2)]
    tables = [np.array([-0.1, 0.0, -0.1]), np.array([0.0, 0.05, -0.02]),
              np.array([-0.03, 0.0, 0.04]), np.array([0.02, -0.01, 0.0])]
    term = (1.0, 0.4, 0.6)
    N = 4
    stages = [StageReward(MixtureFunction(gm_weights=[w], gm_means=[[mu]], gm_covs=[[[v]]]), input_table=t)
              for (w, mu, v), t in zip(parts, tables)]
    reward = Reward(stages, terminal=MixtureFunction(gm_weights=[term[0]], gm_means=[[term[1]]],
                                                     gm_covs=[[[term[2]]]]))
    lo, hi, G = -3.0, 3.0, 41
    vf = build_value_function(system, reward, N, FixedGrid.box([lo], [hi], [G]))
    mu = np.linspace(lo, hi, G)
    h = (hi - lo) / (G - 1)
    a = np.array([[0.8 * x + 0.3 * np.sin(x) + u for u in U] for x in mu])          # (G, |U|)

    def expected_gaussian(w, c, v):            # E{w N(x'; c, v)} for x' ~ N(a(mu_i, u), q)
        return w * norm.pdf(a, loc=c, scale=np.sqrt(v + q))

    z = expected_gaussian(*term)                                       # stage N - 1: E{g_N}
    best = {}
    for n in range(N - 1, 0, -1):
        best[n] = np.max(tables[n][None, :] + z, axis=1)               # (G,)
        # J_n = g_n + sum_j h best_n[j] delta(x - mu_j); z for stage n - 1: E{J_n(x')}
        z = np.zeros((G, len(U)))
        for i in range(G):
            for b in range(len(U)):
                z[i, b] = parts[n][0] * norm.pdf(a[i, b], loc=parts[n][1], scale=np.sqrt(parts[n][2] + q)) + \
                    sum(h * best[n][j] * norm.pdf(mu[j], loc=a[i, b], scale=np.sqrt(q)) for j in range(G))
    for n in range(1, N):
        J = vf.stages[n - 1]
        np.testing.assert_allclose(J.dm_points[:, 0], mu, rtol=0, atol=1e-12)
        np.testing.assert_allclose(J.dm_weights, h * best[n], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(J.gm_means[:, 0], [parts[n][1]], rtol=1e-12)


# ------------------------------------------------ MX4: no renormalisation in the fast path
def test_expectation_fast_path_keeps_the_weights_as_given():
    """Guards against the shared-covariance fast path of ``expect_under_gm``/``expectation``
    renormalising the weights (which would hide mass missing from them): E_f{g} is linear in f's
    weights, sum_i w_i sum_j v_j N(m_i; n_j, C + D_j), for weights summing to less than 1 too.
    (The package's own callers pass normalised weights; this pins the documented formula.)"""
    C = np.array([[0.3, 0.1], [0.1, 0.2]])
    w = np.array([0.2, 0.35, 0.15])                                   # sum 0.7: 30 % of the mass lost
    means = np.array([[0.0, 0.5], [1.0, -0.2], [-0.4, 0.3]])
    g = MixtureFunction(gm_weights=[1.0, -0.5], gm_means=[[0.2, 0.1], [0.8, -0.5]],
                        gm_covs=[np.eye(2) * 0.4, [[0.5, -0.1], [-0.1, 0.3]]],
                        dm_weights=[0.3], dm_points=[[0.1, 0.2]])
    want = sum(wi * (sum(v * multivariate_normal.pdf(mi, mean=nj, cov=C + D)
                         for v, nj, D in zip(g.gm_weights, g.gm_means, g.gm_covs))
                     + sum(u * multivariate_normal.pdf(p, mean=mi, cov=C) for u, p in zip(g.dm_weights, g.dm_points)))
               for wi, mi in zip(w, means))
    covs = np.broadcast_to(C, (3, 2, 2))                              # one shared covariance: the fast path
    f = GaussianMixture(w, means, covs, validate=False)
    np.testing.assert_allclose(expectation(f, g), want, rtol=1e-10)
    np.testing.assert_allclose(g.expect_under_gm(w, means, covs), want, rtol=1e-10)
    # the normalised density gives want / 0.7: the lost 30 % must show
    np.testing.assert_allclose(expectation(GaussianMixture(w / w.sum(), means, covs), g), want / 0.7, rtol=1e-10)


# ------------------------------------------------ R2: summary.json's win rate counts ties as not won
def test_summary_win_rate_is_wins_over_paired_runs_with_ties_not_won():
    """Guards against summary.json's ``win_rate`` being wins / (wins + losses) instead of wins over
    all paired runs (ties count as not winning): 3 wins, 2 ties and 1 loss in 6 runs is 0.5."""
    from nmpc_compare.study import study_statistics, summary_dict
    from nmpc_compare.study.store import RunRecord

    def record(label, run, rewards):
        T = len(rewards)
        return RunRecord(label=label, key=label, name=label, settings={}, run=run, status="ok", error=None,
                         traceback=None, steps_done=T, states=np.zeros((T + 1, 2)), inputs=np.zeros((T, 1)),
                         input_indices=np.zeros(T, int), measurements=np.zeros((T, 2)),
                         rewards=np.asarray(rewards, float), step_times=np.full(T, 0.001),
                         predicted_values=np.zeros(T), fell_back=np.zeros(T, bool),
                         fallback_reasons=[None] * T, diagnostics=[None] * T)

    base = [0.5, 0.4, 0.6, 0.5, 0.45, 0.55]
    a = [0.7, 0.5, 0.8, 0.5, 0.45, 0.3]                  # win, win, win, tie, tie, loss
    b = [0.5, 0.4, 0.6, 0.5, 0.45, 0.6]                  # five ties, one win
    records = {"base": [record("base", r, [v] * 3) for r, v in enumerate(base)],
               "a": [record("a", r, [v] * 3) for r, v in enumerate(a)],
               "b": [record("b", r, [v] * 3) for r, v in enumerate(b)]}
    definition = {"experiment": "x", "runs": 6, "steps": 3, "seed": 0, "baseline": "base"}
    summary = summary_dict(definition, study_statistics(records, "base"))["controllers"]
    wins_a = sum(x > y for x, y in zip(a, base))
    wins_b = sum(x > y for x, y in zip(b, base))
    assert (wins_a, wins_b) == (3, 1)
    assert summary["a"]["win_rate"] == wins_a / 6
    assert summary["b"]["win_rate"] == wins_b / 6
    assert summary["base"]["win_rate"] == 0.0


# ------------------------------------------------ TS7: the tree search's largest lost mass
class _GivenBelief:
    """An estimator whose belief is a given GaussianMixture at every update."""

    def __init__(self, belief):
        self._belief = belief

    def reset(self, rng=None):
        pass

    def update(self, k, y):
        return self._belief

    def applied(self, k, u):
        pass


def test_tree_search_reports_the_largest_lost_mass_over_its_nodes():
    """Guards against the tree search's ``max_abs_lost_mass`` taking the minimum (over the nodes of a
    level or over the levels): it must be the largest |lost mass| of the hybrid predictions of every
    node of the tree, recomputed here node by node with ``HybridTransition.predict``."""
    U = np.array([-1.0, 0.0, 1.0])
    system = System(dynamics=lambda x, u: x + 0.6 * u * ca.sin(2 * x), state_dim=1, inputs=U,
                    process_noise=[[0.05]], measurement_noise=[[0.1]])
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.5]], gm_covs=[[[0.5]]]))
    belief = GaussianMixture([0.6, 0.4], [[-0.8], [0.9]], [[[0.05]], [[0.1]]])
    N = 3
    ctrl = StochasticTreeSearch(system, reward, horizon=N, estimator=_GivenBelief(belief))
    ctrl.reset(np.random.default_rng(0))
    got = ctrl.step(0, np.array([0.0])).diagnostics["max_abs_lost_mass"]
    transition = HybridTransition(system, OnlinePlacement(5, 2.5, "gauss-hermite"))
    level, per_level = [belief], []
    for n in range(N):
        preds = [transition.predict(f, u, n) for f in level for u in U]
        per_level.append(np.abs([p.lost_mass for p in preds]))
        level = [p.density for p in preds]
    lost = np.concatenate(per_level)
    # the test means something: the lost masses differ between the nodes, and the largest one lies
    # at a level whose nodes do not all share it
    assert lost.max() > 2 * lost.min() and lost.max() > 1e-3
    deepest = max(range(N), key=lambda n: per_level[n].max())
    assert per_level[deepest].min() < per_level[deepest].max() - 1e-6
    np.testing.assert_allclose(got, lost.max(), rtol=1e-9)
