"""Particle stochastic NMPC: the sample mean converges to the exact expected reward like 1/sqrt(S),
common random numbers couple the branches, the batched tree equals a plain loop."""

import itertools

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from nmpc_compare import GaussianMixture, MixtureFunction, Reward, StageReward, System, make_controller
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from baselines.particle import ParticleTreeSearch

# ------------------------------------------------------------ a linear-Gaussian case, exactly
F = np.array([[1.0, 0.4], [-0.1, 0.9]])
B = np.array([0.3, 0.5])
Q = np.array([[0.06, 0.01], [0.01, 0.04]])
U = np.array([-1.0, 0.0, 1.0])
TABLE = np.array([0.02, 0.0, -0.01])
G_W = np.array([1.0, -0.5])
G_M = np.array([[0.5, 0.0], [-0.5, 0.5]])
G_C = np.array([[[0.3, 0.05], [0.05, 0.2]], [[0.4, 0.0], [0.0, 0.4]]])
M0 = np.array([0.2, -0.1])
P0 = np.array([[0.2, 0.03], [0.03, 0.1]])
N = 2


def linear_system():
    Fd, Bd = ca.DM(F), ca.DM(B)
    return System(dynamics=lambda x, u: ca.mtimes(Fd, x) + Bd * u, state_dim=2, inputs=U,
                  process_noise=Q, measurement_noise=np.eye(2) * 0.1)


def linear_reward():
    return Reward(StageReward(MixtureFunction(gm_weights=G_W, gm_means=G_M, gm_covs=G_C), input_table=TABLE))


def exact_value(seq):
    """Kalman prediction and the Gaussian-product integral, written out here."""
    def expect(m, P):
        return sum(w * multivariate_normal.pdf(m, mean=mu, cov=P + C) for w, mu, C in zip(G_W, G_M, G_C))
    m, P = M0.copy(), P0.copy()
    total = expect(m, P)
    for i in seq:
        m, P = F @ m + B * U[i], F @ P @ F.T + Q
        total += TABLE[i] + expect(m, P)
    return total


def errors_over_seeds(ctrl, seeds, belief, exact):
    out = []
    for seed in seeds:
        ctrl.reset(seed)
        out.append(ctrl.sequence_values(0, belief) - exact)
    return np.array(out)                                     # (R, |U|, |U|)


@pytest.fixture(scope="module")
def linear_case():
    sysm, rew = linear_system(), linear_reward()
    exact = np.array([[exact_value((i, j)) for j in range(3)] for i in range(3)])
    return sysm, rew, GaussianMixture.gaussian(M0, P0), exact


def test_particle_error_shrinks_like_one_over_sqrt_S(linear_case):
    sysm, rew, belief, exact = linear_case
    sizes = [25, 100, 400, 1600]
    rms = []
    for S in sizes:
        ctrl = ParticleTreeSearch(sysm, rew, horizon=N, n_particles=S)
        err = errors_over_seeds(ctrl, range(200), belief, exact)
        rms.append(np.sqrt(np.mean(err ** 2)))
    slope = np.polyfit(np.log(sizes), np.log(rms), 1)[0]
    ratio = rms[1] / rms[3]                                  # S and 16 S
    print(f"\nRMS error {dict(zip(sizes, np.round(rms, 5)))}; log-log slope {slope:.3f}; "
          f"RMS(100)/RMS(1600) = {ratio:.2f} (1/sqrt(S): 4)")
    # 200 seeds: each RMS has a relative standard error of about 5 %, so the slope of four points
    # spread over log S in [3.2, 7.4] is within about 0.03 of -0.5, the ratio within about 7 % of 4
    assert abs(slope + 0.5) < 0.1
    assert 3.2 < ratio < 5.0


def test_particle_estimate_is_unbiased_with_the_stated_standard_error(linear_case):
    sysm, rew, belief, exact = linear_case
    S, R = 400, 200
    ctrl = ParticleTreeSearch(sysm, rew, horizon=N, n_particles=S)
    z = []
    for seed in range(R):
        ctrl.reset(seed)
        returns = ctrl.particle_returns(0, belief)          # (3, 3, S)
        est = returns.mean(axis=-1)
        se = returns.std(axis=-1, ddof=1) / np.sqrt(S)
        z.append(((est - exact) / se).ravel())
    z = np.array(z)                                          # (R, 9)
    # per sequence: mean z ~ N(0, 1/R); mean z^2 ~ chi2_R / R
    assert np.all(np.abs(z.mean(axis=0)) < 4.5 / np.sqrt(R))
    mean_sq = (z ** 2).mean(axis=0)
    assert np.all((mean_sq > 0.65) & (mean_sq < 1.45)), mean_sq


def test_common_random_numbers_couple_the_branches(linear_case):
    sysm, rew, belief, exact = linear_case
    ctrl = ParticleTreeSearch(sysm, rew, horizon=N, n_particles=100)
    err = errors_over_seeds(ctrl, range(100), belief, exact)
    a, b = err[:, 1, 1], err[:, 1, 2]            # neighbouring sequences
    # with independent draws Var(a - b) = Var(a) + Var(b); shared draws make it much smaller
    assert np.var(a - b) < 0.3 * (np.var(a) + np.var(b))
    # and the same seed gives the same estimate
    ctrl.reset(5)
    v1 = ctrl.sequence_values(0, belief)
    ctrl.reset(5)
    np.testing.assert_array_equal(ctrl.sequence_values(0, belief), v1)


def test_robot_particle_estimate_approaches_fine_hybrid_tree():
    # the hybrid tree search with a fine placement is close to exact on the robot at N = 2;
    # the particle estimate with many samples must agree within its standard error plus a
    # small allowance for the placement error of the tree
    sysm, rew = robot_wall_system(), robot_wall_reward()
    belief = GaussianMixture.gaussian([1.5, 0.3], sysm.measurement_noise)
    tree = make_controller("stochastic-tree", sysm, rew, horizon=2, points_per_axis=15, spread=4.0)
    ref = tree.sequence_values(0, belief)
    ctrl = ParticleTreeSearch(sysm, rew, horizon=2, n_particles=40000)
    ctrl.reset(3)
    returns = ctrl.particle_returns(0, belief)
    est = returns.mean(axis=-1)
    se = returns.std(axis=-1, ddof=1) / np.sqrt(returns.shape[-1])
    assert np.all(np.abs(est - ref) < 4 * se + 2e-3), (est - ref, se)


def test_decision_picks_the_best_sample_mean(linear_case):
    sysm, rew, belief, exact = linear_case
    ctrl = ParticleTreeSearch(sysm, rew, horizon=N, n_particles=4000)
    ctrl.reset(1)
    values = ctrl.sequence_values(0, belief)
    ctrl.reset(1)
    choice = ctrl._decide(0, belief)
    best = np.unravel_index(np.argmax(values), values.shape)
    assert choice.input_index == best[0] and choice.diagnostics["sequence"] == list(best)
    assert choice.predicted_value == pytest.approx(values.max(), abs=1e-12)
    # with 4000 particles the chosen sequence's exact value is near the exact optimum
    assert exact[best] >= exact.max() - 4 * choice.diagnostics["value_standard_error"]


# ------------------------------------------------------------ state-dependent noise, any model
def tv_system():
    return System(
        dynamics=lambda x, u, k: ca.vertcat(x[0] + 0.5 * ca.sin(x[1]) + 0.01 * k,
                                            ca.if_else(x[1] > 0, 0.9 * x[1], 0.8 * x[1]) + u),
        state_dim=2, inputs=(-0.3, 0.0, 0.4),
        process_noise=lambda x, u: ca.diag(ca.vertcat(0.05 + 0.02 * x[0] ** 2, 0.01 + 0.05 * u ** 2)),
        measurement_noise=np.diag([0.1, 0.05]), time_variant=True)


def test_state_dependent_noise_matches_a_loop_over_particles():
    # the batched tree against a plain loop over sequences and particles with the same draws
    sysm = tv_system()
    g = MixtureFunction(gm_weights=[1.0, -0.3], gm_means=[[0.5, 0.0], [0.0, 0.2]],
                        gm_covs=[np.eye(2), np.eye(2) * 0.5])
    rew = Reward(g)
    S, H, k = 20, 2, 3
    ctrl = ParticleTreeSearch(sysm, rew, horizon=H, n_particles=S)
    belief = GaussianMixture.gaussian([0.4, 0.1], np.diag([0.1, 0.05]))
    ctrl.reset(9)
    got = ctrl.particle_returns(k, belief)
    rng = np.random.default_rng(9)
    x0 = belief.sample(S, rng)
    eps = rng.standard_normal((H, S, 2))
    def pdf(x):
        return sum(w * multivariate_normal.pdf(x, mean=m, cov=c) for w, m, c in zip(g.gm_weights, g.gm_means, g.gm_covs))
    for seq in np.ndindex(3, 3):
        for s in range(S):
            x, total = x0[s], pdf(x0[s])
            for n, i in enumerate(seq):
                u = sysm.inputs[i]
                a = np.array([x[0] + 0.5 * np.sin(x[1]) + 0.01 * (k + n),
                              (0.9 if x[1] > 0 else 0.8) * x[1] + u[0]])
                q = np.diag([0.05 + 0.02 * x[0] ** 2, 0.01 + 0.05 * u[0] ** 2])
                x = a + np.linalg.cholesky(q) @ eps[n, s]
                total += pdf(x)
            assert abs(got[seq + (s,)] - total) < 1e-12


def _gm_by_hand(w, m, c):
    """x -> sum_j w_j N(x; m_j, c_j), with scipy, at one point."""
    return lambda x: sum(wj * multivariate_normal.pdf(x, mean=mj, cov=cj) for wj, mj, cj in zip(w, m, c))


def test_model_with_an_operation_outside_the_numpy_replay():
    """erfinv has no numpy replay: such a model is evaluated by CasADi itself, in a batch. The
    particle returns equal a plain loop over the same particles and noise (drawn from the
    controller's generator) that calls a CasADi function of the same expression point by point."""
    from nmpc_compare.examples.robot_wall import REWARD_COVS, REWARD_MEANS, REWARD_WEIGHTS
    from scipy.special import erfinv

    sysm = System(dynamics=lambda x, u: ca.vertcat(x[0] + ca.erfinv(0.5 * ca.tanh(x[1])), x[1] + u),
                  state_dim=2, inputs=(-0.2, 0.0, 0.2), process_noise=np.diag([0.25, 0.0025]),
                  measurement_noise=np.diag([0.25, 0.0025]))
    assert sysm._fns["np"]["a"] is None                  # no replay: the batched CasADi path
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u")
    a_fn = ca.Function("a", [xs, us], [ca.vertcat(xs[0] + ca.erfinv(0.5 * ca.tanh(xs[1])), xs[1] + us)])

    def a(x, u):
        return np.asarray(a_fn(x, u)).ravel()

    # the batch of that path against the function point by point, and against scipy's erfinv
    # (CasADi's is good to about 1e-12)
    X = np.random.default_rng(1).normal([2.0, 0.1], [1.0, 0.8], size=(30, 2))
    batch = sysm.mean_next(X[:, None, :], sysm.inputs[None, :, :])                    # (30, 3, 2)
    np.testing.assert_array_equal(batch, [[a(x, u[0]) for u in sysm.inputs] for x in X])
    np.testing.assert_allclose(batch[..., 0], np.repeat((X[:, 0] + erfinv(0.5 * np.tanh(X[:, 1])))[:, None], 3, axis=1),
                               rtol=0, atol=1e-10)

    S, H, y = 50, 2, np.array([2.0, 0.1])
    ctrl = ParticleTreeSearch(sysm, robot_wall_reward(), horizon=H, n_particles=S)
    ctrl.reset(0)
    d = ctrl.step(0, y)
    assert 0 <= d.input_index < 3 and np.isfinite(d.predicted_value)
    belief = GaussianMixture.gaussian(y, sysm.measurement_noise)     # the step's belief, N(y, R)
    ctrl.reset(0)
    got = ctrl.particle_returns(0, belief)                           # the same draws as the step's
    rng = np.random.default_rng(0)
    x0 = belief.sample(S, rng)
    eps = rng.standard_normal((H, S, 2))
    g = _gm_by_hand(REWARD_WEIGHTS, REWARD_MEANS, REWARD_COVS)
    want = np.zeros((3, 3, S))
    for seq in np.ndindex(3, 3):
        for s in range(S):
            x, total = x0[s], g(x0[s])
            for n, i in enumerate(seq):
                x = a(x, sysm.inputs[i, 0]) + np.array([0.5, 0.05]) * eps[n, s]
                total += g(x)
            want[seq + (s,)] = total
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    # and the step chose the first input of the best sequence by these returns
    means = want.mean(axis=-1)
    assert d.input_index == np.unravel_index(np.argmax(means), means.shape)[0]
    assert d.predicted_value == pytest.approx(means.max(), rel=1e-12)


# ------------------------------------------------------------ interface
def _vector_input_case():
    sysm = System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.3 * u[0], 0.8 * x[1] + 0.4 * u[1]), state_dim=2,
                  inputs=[[-1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 1.0]], process_noise=np.eye(2) * 0.02,
                  measurement_noise=np.eye(2) * 0.1)
    table = np.array([0.05, 0.0, -0.03, 0.02])
    g = MixtureFunction(gm_weights=[1.0], gm_means=[[0.8, 0.3]], gm_covs=[np.eye(2) * 0.3])
    belief = GaussianMixture([0.3, 0.7], [[0.0, 0.0], [1.0, 0.5]], [np.eye(2) * 0.1, np.eye(2) * 0.2])
    return sysm, Reward(StageReward(g, input_table=table)), table, belief


def test_vector_inputs_and_mixture_beliefs():
    """Two-component inputs and a two-component belief: the batched tree equals a plain loop
    over sequences and particles with the same draws (the belief's particles, then the noise)."""
    sysm, reward, table, belief = _vector_input_case()
    S, H = 64, 2
    ctrl = ParticleTreeSearch(sysm, reward, horizon=H, n_particles=S)
    ctrl.reset(0)
    assert ctrl.sequence_values(0, belief).shape == (4, 4)
    ctrl.reset(0)
    got = ctrl.particle_returns(0, belief)
    assert got.shape == (4, 4, 64)
    rng = np.random.default_rng(0)
    x0 = belief.sample(S, rng)
    eps = rng.standard_normal((H, S, 2))
    g = _gm_by_hand([1.0], [[0.8, 0.3]], [np.eye(2) * 0.3])
    for seq in np.ndindex(4, 4):
        for s in range(S):
            x, total = x0[s], g(x0[s])
            for n, i in enumerate(seq):
                u = sysm.inputs[i]
                x = np.array([x[0] + 0.3 * u[0], 0.8 * x[1] + 0.4 * u[1]]) + np.sqrt(0.02) * eps[n, s]
                total += table[i] + g(x)
            assert abs(got[seq + (s,)] - total) < 1e-12, (seq, s)


def test_vector_inputs_and_mixture_beliefs_converge_to_the_exact_value():
    """The same case against its exact value: the system is linear, so each belief component
    predicts by the Kalman equations, and the expected GM reward is a Gaussian-product integral
    (weighted by the components' weights); the sample means are within 5 standard errors."""
    sysm, reward, table, belief = _vector_input_case()
    F, Bm, Qm = np.diag([1.0, 0.8]), np.diag([0.3, 0.4]), np.eye(2) * 0.02
    weights, means, covs = [0.3, 0.7], np.array([[0.0, 0.0], [1.0, 0.5]]), [np.eye(2) * 0.1, np.eye(2) * 0.2]

    def expect(m, P):
        return multivariate_normal.pdf(m, mean=[0.8, 0.3], cov=P + np.eye(2) * 0.3)

    S = 20_000
    ctrl = ParticleTreeSearch(sysm, reward, horizon=2, n_particles=S)
    ctrl.reset(np.random.default_rng(21))
    returns = ctrl.particle_returns(0, belief)
    for seq in np.ndindex(4, 4):
        exact = sum(table[i] for i in seq)
        for w, m, P in zip(weights, means, covs):
            total = expect(m, P)
            for i in seq:
                m, P = F @ m + Bm @ sysm.inputs[i], F @ P @ F.T + Qm
                total += expect(m, P)
            exact += w * total
        se = returns[seq].std(ddof=1) / np.sqrt(S)
        assert abs(returns[seq].mean() - exact) < 5 * se, (seq, returns[seq].mean(), exact, se)


def test_bad_settings_are_refused():
    sysm = robot_wall_system()
    dm = MixtureFunction(gm_weights=[1.0], gm_means=[[1.0, 0.0]], gm_covs=[np.eye(2)],
                         dm_weights=[0.5], dm_points=[[1.0, 0.0]])
    with pytest.raises(ValueError, match="Dirac-mixture part in the stage-0 reward"):
        make_controller("particle", sysm, Reward(dm))
    make_controller("particle", sysm, Reward(robot_wall_reward().terminal, terminal=dm))   # later: fine
    with pytest.raises(ValueError, match="n_particles"):
        make_controller("particle", sysm, robot_wall_reward(), n_particles=0)
    with pytest.raises(TypeError, match="n_particles"):
        make_controller("particle", sysm, robot_wall_reward(), n_particles=10.5)
    # a time-variant reward's stages are each some plan's g_0: only its terminal may be a Dirac mixture
    from nmpc_compare import TimeVariantReward
    with pytest.raises(ValueError, match="with a TimeVariantReward every stage is the g_0 of some plan, so only "
                                         "its terminal reward may have one$"):
        make_controller("particle", sysm, TimeVariantReward(lambda k: StageReward(dm)))


def test_the_public_value_methods_check_their_arguments():
    """An audit: a belief of the wrong dimension gave 'cannot reshape array', a plain array an
    AttributeError, and k = -1 was accepted (step() refused all three)."""
    ctrl = ParticleTreeSearch(linear_system(), linear_reward(), horizon=N, n_particles=50)
    ctrl.reset(0)
    good = GaussianMixture.gaussian(M0, P0)
    for method in (ctrl.sequence_values, ctrl.particle_returns):
        with pytest.raises(ValueError, match=r"^belief is a density over 1 dimension\(s\), but the system's state has 2"):
            method(0, GaussianMixture.gaussian([0.0], [[1.0]]))
        with pytest.raises(TypeError, match=r"^belief must be a GaussianMixture, got ndarray"):
            method(0, M0)
        for k in (-1, 1.5, True):
            with pytest.raises(ValueError, match=r"^k must be a non-negative integer time step, got "):
                method(k, good)
    det = make_controller("deterministic", linear_system(), linear_reward(), horizon=N)
    with pytest.raises(ValueError, match=r"^x0 must have shape \(2,\), got \(3,\)"):
        det.sequence_values(0, np.zeros(3))
    with pytest.raises(ValueError, match=r"^k must be a non-negative integer time step, got -1"):
        det.sequence_values(-1, M0)
    with pytest.raises(TypeError, match=r"^x0 must be a state \(2,\), .* got a GaussianMixture: give its mean, "
                                        r"belief.mean\(\)"):
        det.sequence_values(0, good)


@pytest.mark.parametrize("noise", ["constant", "callable"])
def test_dirac_reward_parts_are_rao_blackwellised_to_their_exact_expectation(noise):
    """A Dirac part at stage n >= 1 has no pointwise value; its expectation given the previous
    particle, sum_j v_j N(p_j; a(x, u), Q), has the same mean. On x' = x + u the exact value of
    delta(x_n - p) is N(p; m_0 + sum u, P_0 + n Q)."""
    from scipy import stats

    q, p0, m0 = 0.2, 0.3, 0.1
    sysm = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-0.5, 0.0, 0.5],
                  process_noise=[[q]] if noise == "constant" else (lambda x, u: ca.DM([[q]])),
                  measurement_noise=[[p0]])
    assert sysm.has_constant_noise == (noise == "constant")
    gm = MixtureFunction(gm_weights=[1.0], gm_means=[[0.5]], gm_covs=[[[0.4]]])
    dirac = MixtureFunction(gm_weights=[0.5], gm_means=[[0.0]], gm_covs=[[[1.0]]],
                            dm_weights=[1.0, -0.6], dm_points=[[0.4], [-0.3]])
    reward = Reward([StageReward(gm), StageReward(dirac), StageReward(gm)], terminal=dirac)
    S = 100_000
    ctrl = ParticleTreeSearch(sysm, reward, horizon=3, n_particles=S)
    ctrl.reset(np.random.default_rng(4))
    returns = ctrl.particle_returns(0, GaussianMixture.gaussian([m0], [[p0]]))

    def expect(g, mean, var):
        out = sum(w * stats.norm(mu[0], np.sqrt(c[0][0] + var)).pdf(mean)
                  for w, mu, c in zip(g.gm_weights, g.gm_means, g.gm_covs))
        return out + sum(v * stats.norm(mean, np.sqrt(var)).pdf(pt[0]) for v, pt in zip(g.dm_weights, g.dm_points))

    for seq in itertools.product(range(3), repeat=3):
        mean, var, exact = m0, p0, expect(gm, m0, p0)
        for n, i in enumerate(seq):
            mean, var = mean + sysm.inputs[i, 0], var + q
            exact += expect(dirac if n in (0, 2) else gm, mean, var)
        se = returns[seq].std(ddof=1) / np.sqrt(S)
        assert abs(returns[seq].mean() - exact) < 4.5 * se, (seq, returns[seq].mean(), exact, se)


def _moving_dirac_controller():
    """A time-variant reward whose terminal Dirac point moves with t: one kernel per time."""
    from nmpc_compare import TimeVariantReward

    sysm = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=(-0.5, 0.0, 0.5), process_noise=[[0.1]],
                  measurement_noise=[[0.3]])
    gm = MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])
    terminal = (lambda t: MixtureFunction(gm_weights=[0.1], gm_means=[[0.0]], gm_covs=[[[1.0]]],
                                          dm_weights=[1.0], dm_points=[[1.5 * np.sin(0.7 * t)]]))
    return ParticleTreeSearch(sysm, TimeVariantReward(lambda t: StageReward(gm), terminal=terminal),
                              horizon=2, n_particles=20)


def test_a_copied_controller_uses_no_kernel_of_another_times_dirac_points():
    """The Dirac kernels are cached by id(reward function). A copy keeps the original's keys;
    once those functions are freed a new one can get such an id, and was given the kernel of
    another time's Dirac point (a review: 8 of 1800 times after a deepcopy, values off by 0.63)."""
    import copy
    import gc

    from nmpc_compare import kernels

    belief = GaussianMixture.gaussian([0.0], [[0.3]])
    ctrl, fresh = _moving_dirac_controller(), _moving_dirac_controller()
    g, other = ctrl.plan_reward(3).terminal, ctrl.plan_reward(10).terminal
    # what a copy holds once id(g) is reused: another function's kernel under g's id
    ctrl._dirac_kernels[id(g)] = (other, kernels.SharedCovarianceKernel(other.dm_points, other.dm_weights[:, None],
                                                                        ctrl.system.process_noise))
    ctrl.reset(1)
    fresh.reset(1)
    np.testing.assert_allclose(ctrl.sequence_values(3, belief), fresh.sequence_values(3, belief), rtol=1e-12)

    ctrl = _moving_dirac_controller()           # and through a real copy (where CPython reuses the ids)
    ctrl.reset(0)
    for k in range(200):
        ctrl.sequence_values(k, belief)
    clone = copy.deepcopy(ctrl)
    del ctrl
    gc.collect()
    clone.reset(5)
    fresh.reset(5)
    bad = [k for k in range(200, 1200) if not np.allclose(clone.sequence_values(k, belief),
                                                          fresh.sequence_values(k, belief), rtol=1e-12, atol=1e-14)]
    assert bad == [], f"{len(bad)} times with values other than a fresh controller's, first k = {bad[:3]}"


def _dirac_2d(noise):
    q = (lambda x, u: ca.vertcat(ca.horzcat(0.06 + 0.03 * x[1] ** 2, 0.02 * ca.tanh(x[0])),
                                 ca.horzcat(0.02 * ca.tanh(x[0]), 0.03 + 0.02 * u ** 2))) if noise else np.diag([0.06, 0.03])
    sysm = System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.3 * ca.sin(x[1]), 0.9 * x[1] + u), state_dim=2,
                  inputs=(-0.4, 0.0, 0.4), process_noise=q, measurement_noise=np.diag([0.1, 0.05]))
    gm = MixtureFunction(gm_weights=[1.0], gm_means=[[0.5, 0.0]], gm_covs=[np.eye(2) * 0.4])
    dirac = MixtureFunction(gm_weights=[1.0], gm_means=[[0.5, 0.0]], gm_covs=[np.eye(2) * 0.4],
                            dm_weights=[1.0, -0.7, 0.4], dm_points=[[0.5, 0.1], [0.0, -0.2], [0.8, 0.3]])
    return sysm, Reward([StageReward(gm), StageReward(dirac), StageReward(gm)], terminal=dirac)


@pytest.mark.parametrize("case", ["state-dependent noise", "state-dependent noise, Dirac parts",
                                  "constant noise, Dirac parts"])
def test_the_memory_check_does_not_underestimate_a_steps_peak(case, monkeypatch):
    """The exhaustive search's memory check (EXHAUSTIVE_MEMORY_LIMIT) uses the controller's
    estimate of its bytes per sequence; with state-dependent noise or Dirac parts the peak was
    1.3-3x the constant-noise estimate (a review), so a search that passed the check could need
    three times the limit. Peak measured by tracemalloc (numpy's arrays); the limit set just
    below it must refuse the controller."""
    import tracemalloc

    from nmpc_compare import interface

    sysm, reward = _dirac_2d("state-dependent" in case)
    if "Dirac" not in case:
        reward = Reward(reward.stage(0))
    S, horizon = 3000, 3
    ctrl = ParticleTreeSearch(sysm, reward, horizon=horizon, n_particles=S)
    belief = GaussianMixture.gaussian([0.4, 0.1], np.diag([0.1, 0.05]))
    ctrl.reset(0)
    ctrl.particle_returns(0, belief)            # compiled and cached parts first
    tracemalloc.start()
    try:
        ctrl.particle_returns(0, belief)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    monkeypatch.setattr(interface, "EXHAUSTIVE_MEMORY_LIMIT", peak - 1)
    with pytest.raises(ValueError, match=r"^n_particles: particle holds about .* per input sequence with "
                                         r"n_particles \(S = 3000\), .*EXHAUSTIVE_MEMORY_LIMIT|^horizon: particle"):
        ParticleTreeSearch(sysm, reward, horizon=horizon, n_particles=S)
