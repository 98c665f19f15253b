"""Tree searches against brute force and against an exactly solvable linear-Gaussian problem."""

import itertools

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from baselines.deterministic import DeterministicTreeSearch
from nmpc_compare import GaussianMixture, MixtureFunction, Reward, StageReward, System, make_controller
from nmpc_compare.controllers import StochasticTreeSearch
from nmpc_compare.estimators import Estimator
from nmpc_compare.examples.robot_wall import (REWARD_COVS, REWARD_MEANS, REWARD_WEIGHTS,
                                              robot_wall_reward, robot_wall_system)
from tests.hybrid_reference import ROBOT_INPUTS, ROBOT_Q, ROBOT_R, reference_tree, robot_dynamics


def reward_np(x):
    """The robot reward, evaluated independently with scipy."""
    return sum(w * multivariate_normal(m, c).pdf(x) for w, m, c in zip(REWARD_WEIGHTS, REWARD_MEANS, REWARD_COVS))


def brute_force_deterministic(x0, horizon, inputs, input_table=None):
    best = (None, -np.inf)
    table = np.zeros(len(inputs)) if input_table is None else input_table
    for seq in itertools.product(range(len(inputs)), repeat=horizon):
        x, total = np.array(x0, float), 0.0
        for i in seq:
            total += reward_np(x) + table[i]
            x = np.array([x[0] + np.sin(x[1]), x[1] + inputs[i]])
        total += reward_np(x)
        if total > best[1]:
            best = (seq, total)
    return best


@pytest.mark.parametrize("x0", [[3.0, 0.3], [0.4, -0.6], [5.5, 0.7], [1.2, 0.05]])
@pytest.mark.parametrize("horizon", [1, 3])
def test_deterministic_tree_equals_brute_force(x0, horizon):
    system, reward = robot_wall_system(), robot_wall_reward()
    ctrl = DeterministicTreeSearch(system, reward, horizon=horizon)
    ctrl.reset(0)
    d = ctrl.step(0, np.array(x0))
    seq, value = brute_force_deterministic(x0, horizon, [-0.2, 0.0, 0.2])
    assert d.input_index == seq[0]
    assert d.predicted_value == pytest.approx(value, rel=1e-10, abs=1e-12)


def test_deterministic_tree_honours_input_reward():
    system = robot_wall_system()
    table = np.array([-0.05, 0.0, -0.05])           # turning costs
    reward = Reward(StageReward(robot_wall_reward().terminal, table))
    ctrl = DeterministicTreeSearch(system, reward, horizon=3)
    ctrl.reset(0)
    d = ctrl.step(0, np.array([2.5, 0.25]))
    seq, value = brute_force_deterministic([2.5, 0.25], 3, [-0.2, 0.0, 0.2], table)
    assert (d.input_index, d.predicted_value) == (seq[0], pytest.approx(value, rel=1e-10))


def linear_problem(process_std=0.3):
    """x' = A x + B u + w in 2-D with U = {-0.5, 0, 0.5}, and a single-Gaussian reward."""
    A = np.array([[1.0, 0.3], [0.0, 0.9]])
    B = np.array([0.0, 1.0])
    Q = np.diag([process_std ** 2, (0.5 * process_std) ** 2])
    system = System(dynamics=lambda x, u: ca.mtimes(ca.DM(A), x) + ca.DM(B) * u, state_dim=2,
                    inputs=[-0.5, 0.0, 0.5], process_noise=Q, measurement_noise=np.diag([0.2, 0.1]) ** 2)
    centre, D = np.array([2.0, 0.0]), np.diag([0.6, 0.4]) ** 2
    g = MixtureFunction(gm_weights=[1.0], gm_means=[centre], gm_covs=[D])
    return system, Reward(g), (A, B, Q, centre, D)


def exact_sequence_values(params, m0, P0, inputs, horizon):
    """Exact E{sum_n g(x_n)} for every sequence: Kalman predictions and the Gaussian product rule."""
    A, B, Q, centre, D = params
    out = np.empty((len(inputs),) * horizon)
    for seq in itertools.product(range(len(inputs)), repeat=horizon):
        m, P = np.array(m0, float), np.array(P0, float)
        total = multivariate_normal(centre, P + D).pdf(m)
        for i in seq:
            m, P = A @ m + B * inputs[i], A @ P @ A.T + Q
            total += multivariate_normal(centre, P + D).pdf(m)
        out[seq] = total
    return out


@pytest.mark.parametrize("m0", [[0.0, 0.0], [3.5, 0.5], [1.0, -1.0], [2.0, 1.2], [-1.0, 0.8]])
def test_stochastic_tree_picks_the_exact_optimum_of_a_linear_gaussian_problem(m0):
    system, reward, params = linear_problem()
    A, B, Q, centre, D = params
    P0 = system.measurement_noise
    horizon, inputs = 3, [-0.5, 0.0, 0.5]
    exact = exact_sequence_values(params, m0, P0, inputs, horizon)
    ctrl = StochasticTreeSearch(system, reward, horizon=horizon)
    approx = ctrl.sequence_values(0, GaussianMixture.gaussian(m0, P0))
    # the default placement (5 x 5 Gauss-Hermite) is the hybrid prediction of METHOD.md, as the
    # plain-loop reference computes it
    want, lost = reference_tree(([1.0], [np.array(m0, float)], [P0]), lambda x, u: A @ x + B * u, Q, inputs,
                                horizon, terms=[(1.0, centre, D)])
    np.testing.assert_allclose(approx, want, rtol=1e-10, atol=1e-12)
    # The applied input is right if no value is off by half the gap between the exact values of
    # the best and the second-best first input (each the max over the rest of the sequence):
    first = np.sort(exact.reshape(len(inputs), -1).max(axis=1))
    assert np.max(np.abs(approx - exact)) < (first[-1] - first[-2]) / 2
    # ... and the chosen sequence is the exact optimum (a near tie at m0 = (3.5, 0.5): the best two
    # sequences differ by 1.7e-4, which the half-gap bound over all sequences would not guarantee).
    assert np.unravel_index(np.argmax(approx), approx.shape) == np.unravel_index(np.argmax(exact), exact.shape)
    ctrl.reset(0)
    step = ctrl.step(0, np.array(m0))
    assert step.input_index == np.unravel_index(np.argmax(exact), exact.shape)[0]
    # the step's diagnostic is the largest |1 - sum_i omega_i f(mu_i)| over the tree's nodes
    assert step.diagnostics["max_abs_lost_mass"] == pytest.approx(np.max(np.abs(lost)), rel=1e-9, abs=1e-12)


def test_stochastic_tree_on_a_mixture_belief_equals_the_reference():
    """A belief of two components at the root is placed on its moments (a batch of one density
    through the placement cache; a second mutation audit found that path unguarded)."""
    system, reward, params = linear_problem()
    A, B, Q, centre, D = params
    inputs = [-0.5, 0.0, 0.5]
    w, m = [0.3, 0.7], [np.array([0.0, 0.5]), np.array([2.5, -0.5])]
    C = [np.diag([0.2, 0.1]), np.array([[0.3, 0.05], [0.05, 0.1]])]
    approx = StochasticTreeSearch(system, reward, horizon=2).sequence_values(0, GaussianMixture(w, m, C))
    want, _ = reference_tree((w, m, C), lambda x, u: A @ x + B * u, Q, inputs, 2, terms=[(1.0, centre, D)])
    np.testing.assert_allclose(approx, want, rtol=1e-10, atol=1e-12)


def test_moment_matched_placement_equals_the_reference_and_keeps_the_spread_of_narrow_noise():
    """placement="moment-matched": each node's mixture replaced by its moment-matched Gaussian
    before it is predicted, against the plain-loop reference doing the same, on a linear system
    from a mixture and on the robot's dynamics with Q 100 times smaller from a wide belief
    (the regime of the new-user review's vehicle); in both its values differ from the
    default's, which samples a comb of narrow components."""
    system, reward, params = linear_problem()
    A, B, Q, centre, D = params
    inputs = [-0.5, 0.0, 0.5]
    w, m = [0.3, 0.7], [np.array([0.0, 0.5]), np.array([2.5, -0.5])]
    C = [np.diag([0.2, 0.1]), np.array([[0.3, 0.05], [0.05, 0.1]])]
    ctrl = StochasticTreeSearch(system, reward, horizon=3, placement="moment-matched")
    approx = ctrl.sequence_values(0, GaussianMixture(w, m, C))
    want, _ = reference_tree((w, m, C), lambda x, u: A @ x + B * u, Q, inputs, 3, terms=[(1.0, centre, D)],
                             rule="moment-matched")
    np.testing.assert_allclose(approx, want, rtol=1e-10, atol=1e-12)
    default, _ = reference_tree((w, m, C), lambda x, u: A @ x + B * u, Q, inputs, 3, terms=[(1.0, centre, D)])
    assert np.max(np.abs(default - want)) > 1e-6          # another computation, not the default's
    # the robot with narrow process noise, from a wide belief
    q = ROBOT_Q / 100.0
    narrow = System(dynamics=lambda x, u: ca.vertcat(x[0] + ca.sin(x[1]), x[1] + u), state_dim=2, inputs=ROBOT_INPUTS, process_noise=q,
                    measurement_noise=ROBOT_R)
    terms = [(1.0, np.array([2.0, 0.0]), np.diag([0.5, 0.05]))]
    g = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[terms[0][1]], gm_covs=[terms[0][2]]))
    belief = ([1.0], [np.array([1.0, 0.3])], [np.diag([0.25, 0.01])])
    approx = StochasticTreeSearch(narrow, g, horizon=3, placement="moment-matched").sequence_values(
        0, GaussianMixture(*belief))
    want, lost = reference_tree(belief, robot_dynamics, q, ROBOT_INPUTS, 3, terms=terms, rule="moment-matched")
    np.testing.assert_allclose(approx, want, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(lost)) < 1e-12            # the lost mass of a Gaussian on its own nodes
    default, _ = reference_tree(belief, robot_dynamics, q, ROBOT_INPUTS, 3, terms=terms)
    assert np.max(np.abs(default - want)) > 1e-3 * np.ptp(want)      # here the rules differ


def test_stochastic_tree_converges_to_exact_values_with_more_points():
    system, reward, params = linear_problem()
    m0, P0 = [1.0, 0.5], system.measurement_noise
    exact = exact_sequence_values(params, m0, P0, [-0.5, 0.0, 0.5], 2)
    errors = []
    for n in (3, 5, 7, 9):
        approx = StochasticTreeSearch(system, reward, horizon=2, points_per_axis=n,
                                      spread=2.5 + 0.25 * (n - 5)).sequence_values(0, GaussianMixture.gaussian(m0, P0))
        errors.append(np.max(np.abs(approx - exact)))
    assert errors[-1] < 2e-4
    assert errors[0] > errors[1] > errors[-1]


def test_stochastic_tree_batched_levels_equal_a_sequence_by_sequence_recursion():
    """The batched tree against predicting each sequence on its own with HybridTransition."""
    from nmpc_compare import HybridTransition, OnlinePlacement, expectation

    system, reward = robot_wall_system(), robot_wall_reward()
    belief = GaussianMixture.gaussian([2.0, 0.4], system.measurement_noise)
    values = StochasticTreeSearch(system, reward, horizon=3).sequence_values(0, belief)
    tr = HybridTransition(system, OnlinePlacement(5, 2.5))
    g = reward.terminal
    for seq in itertools.product(range(3), repeat=3):
        f, total = belief, expectation(belief, g)
        for n, i in enumerate(seq):
            f = tr.predict_all(f, n)[i].density
            total += expectation(f, g)
        assert values[seq] == pytest.approx(total, rel=1e-10)


def test_bad_settings_are_refused():
    system, reward = robot_wall_system(), robot_wall_reward()
    with pytest.raises(ValueError, match="points_per_axis"):
        StochasticTreeSearch(system, reward, points_per_axis=0)
    with pytest.raises(ValueError, match="horizon"):
        StochasticTreeSearch(system, reward, horizon=0)
    with pytest.raises(ValueError, match="spread"):
        StochasticTreeSearch(system, reward, spread=-1.0)


@pytest.mark.parametrize("name", ["stochastic-tree", "deterministic", "particle"])
def test_an_exhaustive_search_that_cannot_fit_in_memory_is_refused_when_built(name, monkeypatch):
    import tracemalloc

    from nmpc_compare import interface
    system, reward = robot_wall_system(), robot_wall_reward()
    with pytest.raises(ValueError, match=r"horizon: .*3\^30 = 10\^14.3 input sequences.*EXHAUSTIVE_MEMORY_LIMIT"):
        make_controller(name, system, reward, horizon=30)
    with pytest.raises(ValueError, match=r"horizon: .*3\^700 = 10\^334.0 input sequences"):   # no overflow
        make_controller(name, system, reward, horizon=700)
    # the estimate bounds what a step really allocates: with the limit set to the measured peak
    # of N = 6, N = 6 is still accepted
    ctrl = make_controller(name, system, reward, horizon=6)
    ctrl.reset(0)
    ctrl.step(0, np.array([2.0, 0.1]))
    tracemalloc.start()
    ctrl.step(1, np.array([2.0, 0.1]))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    monkeypatch.setattr(interface, "EXHAUSTIVE_MEMORY_LIMIT", peak)
    with pytest.raises(ValueError, match="horizon"):
        make_controller(name, system, reward, horizon=6)       # the estimate is above the peak ...
    # ... by less than 4x (6x for the tree search in the plane, whose level kernels are one
    # compiled pass without numpy's temporaries)
    monkeypatch.setattr(interface, "EXHAUSTIVE_MEMORY_LIMIT", (6 if name == "stochastic-tree" else 4) * peak)
    make_controller(name, system, reward, horizon=6)


def test_a_long_horizon_dp_in_three_dimensions_builds_and_bounds_its_fallback():
    from nmpc_compare.controllers import DynamicProgrammingController
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.1 * x[1], x[1] + u, 0.9 * x[2]), state_dim=3,
                    inputs=[-0.2, 0.0, 0.2], process_noise=np.diag([0.3, 0.3, 0.3]) ** 2,
                    measurement_noise=np.eye(3) * 0.01, region=([-2.0, -2.0, -2.0], [2.0, 2.0, 2.0]))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0, 0.0, 0.0]], gm_covs=[np.eye(3)]))
    dp = DynamicProgrammingController(system, reward, horizon=9)     # 3^9 sequences of 125 components
    assert dp._fallback.horizon < 9
    from nmpc_compare.interface import search_fits
    assert search_fits(3, dp._fallback.horizon, StochasticTreeSearch.bytes_per_sequence(5, 3))


def test_a_long_horizon_dp_falls_back_to_a_shorter_tree_search():
    from nmpc_compare.controllers import DynamicProgrammingController, StochasticTreeSearch
    system, reward = robot_wall_system(), robot_wall_reward()
    dp = DynamicProgrammingController(system, reward, horizon=12)        # 3^12: no full tree fits
    dp.reset(0)
    d = dp.step(0, np.array([25.0, 0.0]))                                 # off the grid
    assert d.fell_back and "over the first 9 of the 12 steps" in d.fallback_reason
    tree = StochasticTreeSearch(system, reward, horizon=9)
    tree.reset(0)
    assert d.input_index == tree.step(0, np.array([25.0, 0.0])).input_index


@pytest.mark.parametrize("name, setting, value", [("stochastic-tree", "points_per_axis", 40),
                                                  ("particle", "n_particles", 10 ** 9)])
def test_a_search_too_large_even_for_one_step_names_the_setting_not_the_horizon(name, setting, value):
    """40 points per axis in 3-D are 64000 components a node: no horizon fits, so the error
    names the setting (it had said "shorten the horizon")."""
    system = System(dynamics=lambda x, u: x + ca.vertcat(u, 0, 0), state_dim=3, inputs=[-1.0, 0.0, 1.0],
                    process_noise=np.eye(3) * 0.1, measurement_noise=np.eye(3) * 0.1)
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0, 0.0]], gm_covs=[np.eye(3)]))
    with pytest.raises(ValueError, match=rf"^{setting}: {name} holds about .* MiB per input sequence .* even the "
                                         rf"\|U\| = 3 sequences of one step .* give a smaller {setting}$"):
        make_controller(name, system, reward, horizon=2, **{setting: value})
    if name == "stochastic-tree":       # 9^3 fits one step but not six: the horizon, and the cause
        with pytest.raises(ValueError, match=r"^horizon: .* with points_per_axis \(L = 9\^3 = 729 components a "
                                             r"node\).* shorten the horizon, give a smaller points_per_axis"):
            make_controller(name, system, reward, horizon=6, points_per_axis=9)


class _TwoComponentBelief(Estimator):
    """A bimodal belief around the measurement: 0.3 N(y - (1.5, 0), R) + 0.7 N(y + (0.5, 0), R)."""

    def update(self, k, y):
        R = self.system.measurement_noise
        return GaussianMixture(weights=[0.3, 0.7], means=[y - [1.5, 0.0], y + [0.5, 0.0]], covs=[R, R])


def test_deterministic_tree_equals_brute_force_on_a_time_variant_system_and_stage_rewards():
    """A mutation audit: the deterministic search survived predicting every stage at time k
    (not k + n), taking g_0 at every stage, and starting from the belief's first component
    instead of its mean. Against a plain loop over U^N with the dynamics and rewards in numpy."""
    def a(x, u, k):                                      # the drift turns with time
        return np.array([x[0] + np.sin(x[1]) + 0.1 * k, x[1] + u])

    system = System(dynamics=lambda x, u, k: ca.vertcat(x[0] + ca.sin(x[1]) + 0.1 * k, x[1] + u),
                    state_dim=2, inputs=[-0.2, 0.0, 0.2], process_noise=np.diag([0.25, 0.0025]),
                    measurement_noise=np.diag([0.25, 0.0025]), time_variant=True)
    peaks = [([1.0, 0.0], 1.0), ([3.0, 0.3], 0.8), ([2.0, -0.3], 0.9)]     # one per stage
    cov = np.diag([1.0, 0.05])
    stages = [StageReward(MixtureFunction(gm_weights=[w], gm_means=[m], gm_covs=[cov]),
                          input_table=np.array([-0.01 * n, 0.0, -0.02])) for n, (m, w) in enumerate(peaks)]
    terminal = MixtureFunction(gm_weights=[0.5], gm_means=[[0.0, 0.0]], gm_covs=[cov * 4])
    reward = Reward(stages, terminal=terminal)

    def g(m, w, c, x):
        return w * multivariate_normal(m, c).pdf(x)

    ctrl = DeterministicTreeSearch(system, reward, horizon=3, estimator=_TwoComponentBelief(system))
    ctrl.reset(0)
    k0, y = 2, np.array([2.2, 0.1])
    x0 = 0.3 * (y - [1.5, 0.0]) + 0.7 * (y + [0.5, 0.0])           # the mixture's mean
    best = (None, -np.inf)
    for seq in itertools.product(range(3), repeat=3):
        x, total = x0.copy(), 0.0
        for n, i in enumerate(seq):
            m, w = peaks[n]
            total += g(m, w, cov, x) + stages[n].input_values(3)[i]
            x = a(x, system.inputs[i, 0], k0 + n)
        total += g([0.0, 0.0], 0.5, cov * 4, x)
        if total > best[1]:
            best = (seq, total)
    for _ in range(k0):                                 # bring the controller to step k0
        ctrl.step(_, y)
    d = ctrl.step(k0, y)
    assert d.diagnostics["sequence"] == list(best[0])
    assert d.predicted_value == pytest.approx(best[1], rel=1e-10)


def test_the_default_terminal_reward_is_the_last_stages_state_reward():
    """A mutation audit: a default terminal of the first stage's state part had survived (g_N =
    g^x of the last stage, METHOD.md). With N = 2 the deterministic value is g_0(x0) + g_1(x1) +
    g_N(x2), checked against scipy for stage rewards peaked at different places."""
    system = robot_wall_system()
    cov = np.diag([1.0, 0.05])
    first = MixtureFunction(gm_weights=[1.0], gm_means=[[1.0, 0.0]], gm_covs=[cov])
    last = MixtureFunction(gm_weights=[2.0], gm_means=[[4.0, 0.2]], gm_covs=[cov])
    reward = Reward([StageReward(first), StageReward(last)])
    x0 = np.array([3.0, 0.1])
    got = DeterministicTreeSearch(system, reward, horizon=2).sequence_values(0, x0)
    for i, j in itertools.product(range(3), repeat=2):
        x1 = np.array([x0[0] + np.sin(x0[1]), x0[1] + system.inputs[i, 0]])
        x2 = np.array([x1[0] + np.sin(x1[1]), x1[1] + system.inputs[j, 0]])
        want = (multivariate_normal([1.0, 0.0], cov).pdf(x0) + 2.0 * multivariate_normal([4.0, 0.2], cov).pdf(x1)
                + 2.0 * multivariate_normal([4.0, 0.2], cov).pdf(x2))
        assert got[i, j] == pytest.approx(want, rel=1e-10)
