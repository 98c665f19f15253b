"""EKF-linearised NMPC: the CasADi objective against a numpy reference written here, Bonmin and
the relaxed IPOPT variant against exhaustive search, solvers built once, failures as data."""

import itertools

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from nmpc_compare import GaussianMixture, MixtureFunction, Reward, StageReward, System, make_controller
from nmpc_compare.examples.robot_wall import (REWARD_COVS, REWARD_MEANS, REWARD_WEIGHTS,
                                              robot_wall_reward, robot_wall_system)
from baselines.ekf_nmpc import EKFBonminNMPC, EKFIpoptNMPC, ekf_objective, ekf_sequence_values, spread_members


# ------------------------------------------------------------ the independent numpy reference
def expect_gm(weights, means, covs, m, P):
    return sum(v * multivariate_normal.pdf(m, mean=n, cov=P + D) for v, n, D in zip(weights, means, covs))


def expect_dm(weights, points, m, P):
    return sum(v * multivariate_normal.pdf(p, mean=m, cov=P) for v, p in zip(weights, points))


def reference_objective(model, m, P, k, u_values):
    """sum_n (E g_n^x + g_n^u(u_n)) + E g_N along the EKF-linearised Gaussians; u_values (N, m)."""
    m, P = np.array(m, float), np.array(P, float)
    N = len(u_values)
    total = model.expect_state(0, m, P)
    for n, u in enumerate(u_values):
        A, Q = model.A(m, u, k + n), model.Q(m, u, k + n)
        m, P = model.a(m, u, k + n), A @ P @ A.T + Q
        total += model.input_reward(n, u)
        total += model.expect_state(n + 1, m, P) if n + 1 < N else model.expect_terminal(m, P)
    return total


class RobotReference:
    """The robot example written out by hand."""

    U = np.array([[-0.2], [0.0], [0.2]])

    def a(self, x, u, k):
        return np.array([x[0] + np.sin(x[1]), x[1] + u[0]])

    def A(self, x, u, k):
        return np.array([[1.0, np.cos(x[1])], [0.0, 1.0]])

    def Q(self, x, u, k):
        return np.diag([0.25, 0.0025])

    def expect_state(self, n, m, P):
        return expect_gm(REWARD_WEIGHTS, REWARD_MEANS, REWARD_COVS, m, P)

    expect_terminal = lambda self, m, P: self.expect_state(0, m, P)   # noqa: E731

    def input_reward(self, n, u):
        return 0.0


# a time-variant system with state/input-dependent noise, unevenly spaced inputs, stage-dependent
# rewards with input tables, and a terminal reward with a Dirac part
TV_U = np.array([-0.3, 0.0, 0.1, 0.4])
TV_TABLES = [np.array([0.05, 0.0, -0.02, 0.08]), np.array([0.0, 0.1, 0.0, -0.1]), np.array([0.02, 0.0, 0.03, 0.0])]
TV_STAGE = [
    (np.array([1.0, -0.3]), np.array([[0.5, 0.2], [1.0, -0.5]]),
     np.array([[[0.4, 0.1], [0.1, 0.3]], [[1.0, 0.0], [0.0, 2.0]]])),
    (np.array([0.7]), np.array([[0.8, 0.0]]), np.array([[[0.6, 0.0], [0.0, 0.2]]])),
    (np.array([0.9, 0.2]), np.array([[0.3, 0.3], [1.2, -0.2]]),
     np.array([[[0.2, 0.0], [0.0, 0.2]], [[0.5, -0.1], [-0.1, 0.4]]])),
]
TV_TERM_GM = (np.array([0.5]), np.array([[0.6, 0.1]]), np.array([[[0.3, 0.05], [0.05, 0.3]]]))
TV_TERM_DM = (np.array([0.2, -0.1, 0.3]), np.array([[0.5, 0.0], [1.0, 0.5], [0.2, -0.4]]))


def tv_system():
    return System(
        dynamics=lambda x, u, k: ca.vertcat(x[0] + 0.5 * ca.sin(x[1]) + 0.01 * k, 0.9 * x[1] + u),
        state_dim=2, inputs=TV_U,
        process_noise=lambda x, u: ca.diag(ca.vertcat(0.05 + 0.02 * x[0] ** 2, 0.01 + 0.05 * u ** 2)),
        measurement_noise=np.diag([0.1, 0.05]), time_variant=True)


def tv_reward():
    stages = [StageReward(MixtureFunction(gm_weights=w, gm_means=mu, gm_covs=c), input_table=t)
              for (w, mu, c), t in zip(TV_STAGE, TV_TABLES)]
    term = MixtureFunction(gm_weights=TV_TERM_GM[0], gm_means=TV_TERM_GM[1], gm_covs=TV_TERM_GM[2],
                           dm_weights=TV_TERM_DM[0], dm_points=TV_TERM_DM[1])
    return Reward(stages, terminal=term)


class TVReference:
    U = TV_U[:, None]

    def a(self, x, u, k):
        return np.array([x[0] + 0.5 * np.sin(x[1]) + 0.01 * k, 0.9 * x[1] + u[0]])

    def A(self, x, u, k):
        return np.array([[1.0, 0.5 * np.cos(x[1])], [0.0, 0.9]])

    def Q(self, x, u, k):
        return np.diag([0.05 + 0.02 * x[0] ** 2, 0.01 + 0.05 * u[0] ** 2])

    def expect_state(self, n, m, P):
        return expect_gm(*TV_STAGE[n], m, P)

    def expect_terminal(self, m, P):
        return expect_gm(*TV_TERM_GM, m, P) + expect_dm(*TV_TERM_DM, m, P)

    def input_reward(self, n, u):
        return float(np.interp(u[0], TV_U, TV_TABLES[n]))   # TV_U is sorted


# a vector input (m = 2) that is not a Cartesian grid, with an input table
VEC_U = np.array([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.5, -0.5]])
VEC_TABLE = np.array([0.0, 0.05, 0.0, -0.03, 0.02])


def vec_system():
    return System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.3 * u[0] + 0.1 * ca.sin(x[1]), 0.8 * x[1] + 0.4 * u[1]),
                  state_dim=2, inputs=VEC_U, process_noise=np.diag([0.02, 0.03]),
                  measurement_noise=np.diag([0.1, 0.1]))


def vec_reward():
    g = MixtureFunction(gm_weights=[1.0, -0.4], gm_means=[[0.8, 0.3], [0.0, 0.0]],
                        gm_covs=[np.diag([0.3, 0.2]), np.diag([0.5, 0.5])])
    return Reward(StageReward(g, input_table=VEC_TABLE))


class VecReference:
    U = VEC_U

    def a(self, x, u, k):
        return np.array([x[0] + 0.3 * u[0] + 0.1 * np.sin(x[1]), 0.8 * x[1] + 0.4 * u[1]])

    def A(self, x, u, k):
        return np.array([[1.0, 0.1 * np.cos(x[1])], [0.0, 0.8]])

    def Q(self, x, u, k):
        return np.diag([0.02, 0.03])

    def expect_state(self, n, m, P):
        return expect_gm([1.0, -0.4], [[0.8, 0.3], [0.0, 0.0]], [np.diag([0.3, 0.2]), np.diag([0.5, 0.5])], m, P)

    expect_terminal = lambda self, m, P: self.expect_state(0, m, P)   # noqa: E731

    def input_reward(self, n, u):
        return float(VEC_TABLE[np.flatnonzero(np.all(VEC_U == u, axis=1))[0]])


def random_gaussian(rng, low, high, scale):
    m = rng.uniform(low, high)
    L = np.diag(scale * rng.uniform(0.5, 2.0, size=len(m)))
    L[1, 0] = 0.3 * scale[0] * rng.uniform(-1, 1)
    return m, L @ L.T


# ------------------------------------------------------------ (a) the objective
CASES = {
    "robot": (robot_wall_system, robot_wall_reward, RobotReference, ([0.0, -0.8], [6.0, 0.8]), [0.5, 0.05]),
    "time-variant": (tv_system, tv_reward, TVReference, ([-0.5, -0.5], [1.5, 0.5]), [0.4, 0.3]),
    "vector-input": (vec_system, vec_reward, VecReference, ([-0.5, -0.5], [1.5, 0.5]), [0.3, 0.3]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_casadi_objective_equals_numpy_reference(case):
    make_sys, make_rew, Ref, box, scale = CASES[case]
    sysm, rew, ref = make_sys(), make_rew(), Ref()
    N = 3
    rng = np.random.default_rng(11)
    ctrls = [EKFBonminNMPC(sysm, rew, horizon=N), EKFBonminNMPC(sysm, rew, horizon=N, algorithm="B-Hyb")]
    assert ctrls[1].formulation == "one-hot"
    if sysm.input_dim == 1:
        ctrls.append(EKFIpoptNMPC(sysm, rew, horizon=N))
    for trial in range(4):
        m, P = random_gaussian(rng, *box, np.array(scale))
        k = int(rng.integers(0, 5))
        values = ekf_sequence_values(sysm, rew, m, P, k, N)
        for seq in itertools.product(range(sysm.n_inputs), repeat=N):
            want = reference_objective(ref, m, P, k, ref.U[list(seq)])
            assert abs(values[seq] - want) <= 1e-9 * max(1.0, abs(want))
            assert abs(ekf_objective(sysm, rew, m, P, k, np.array(seq)) - want) <= 1e-9 * max(1.0, abs(want))
            for c in ctrls:
                got = c.objective(k, m, P, seq)
                assert abs(got - want) <= 1e-9 * max(1.0, abs(want)), (type(c).__name__, seq, got, want)
        if sysm.input_dim == 1:        # the relaxed objective between the members of U too
            ipopt = ctrls[2]
            lo, hi = sysm.inputs.min(), sysm.inputs.max()
            # g^u's kinks are rounded for IPOPT, by at most eps/2 x the slope change each
            from baselines.ekf_nmpc import KINK_SMOOTHING
            U = np.sort(sysm.inputs[:, 0])
            rounding = sum(0.5 * KINK_SMOOTHING * np.min(np.diff(U)) *
                           np.abs(np.diff(np.diff(rew.stage(n).input_values(sysm.n_inputs)[np.argsort(sysm.inputs[:, 0])])
                                          / np.diff(U))).sum() for n in range(N))
            for _ in range(10):
                u = rng.uniform(lo, hi, size=(N, 1))
                want = reference_objective(ref, m, P, k, u)
                assert abs(ipopt.relaxed_objective(k, m, P, u) - want) <= rounding + 1e-9 * max(1.0, abs(want))


# ------------------------------------------------------------ (b) against exhaustive search
def bonmin_vs_exhaustive(ctrl, states, sysm, rew, N):
    matches, worse = 0, []
    for i, (m, P) in enumerate(states):
        ctrl.reset(0)                               # cold start for every state
        values = ekf_sequence_values(sysm, rew, m, P, 0, N)
        best = values.max()
        choice = ctrl._decide(0, GaussianMixture.gaussian(m, P))
        assert not choice.fell_back, choice.fallback_reason
        got = values[tuple(choice.diagnostics["sequence"])]
        assert got <= best + 1e-12
        assert abs(choice.predicted_value - got) <= 1e-9
        if got >= best - 1e-9 * max(1.0, abs(best)):
            matches += 1
        else:
            worse.append((i, best - got))
    return matches / len(states), worse


def robot_states(n, seed):
    rng = np.random.default_rng(seed)
    return [random_gaussian(rng, [0.0, -np.pi / 4], [6.0, np.pi / 4], np.array([0.5, 0.05])) for _ in range(n)]


class OneHotBonmin(EKFBonminNMPC):
    """B-BB on one-hot binaries even where the index formulation applies."""

    def _ordinal_inputs(self):
        return False


def test_bonmin_matches_exhaustive_search_on_random_states():
    sysm, rew, N = robot_wall_system(), robot_wall_reward(), 3
    states = robot_states(30, seed=21)
    bb = EKFBonminNMPC(sysm, rew, horizon=N, algorithm="B-BB")
    assert bb.formulation == "index"
    share_bb, worse_bb = bonmin_vs_exhaustive(bb, states, sysm, rew, N)
    onehot = OneHotBonmin(sysm, rew, horizon=N)
    assert onehot.formulation == "one-hot"
    share_onehot, worse_onehot = bonmin_vs_exhaustive(onehot, states, sysm, rew, N)
    assert share_onehot == 1.0, worse_onehot
    hyb = EKFBonminNMPC(sysm, rew, horizon=N, algorithm="B-Hyb")
    share_hyb, worse_hyb = bonmin_vs_exhaustive(hyb, states, sysm, rew, N)
    print(f"\nBonmin B-BB matches the exhaustive optimum on {share_bb:.0%} of {len(states)} states "
          f"(worse: {[(i, f'{g:.2e}') for i, g in worse_bb]}); "
          f"B-Hyb on {share_hyb:.0%} (worse: {[(i, f'{g:.2e}') for i, g in worse_hyb]})")
    # B-BB branches on NLP relaxations and copes with the non-concave objective; B-Hyb's outer
    # approximation cuts assume convexity and may cut off the optimum (it stays feasible, though:
    # bonmin_vs_exhaustive checks that every answer is a valid sequence no better than the optimum)
    assert share_bb == 1.0, worse_bb
    assert share_bb >= share_hyb


def test_bonmin_with_vector_inputs_matches_exhaustive_search():
    sysm, rew, N = vec_system(), vec_reward(), 2
    rng = np.random.default_rng(5)
    states = [random_gaussian(rng, [-0.5, -0.5], [1.5, 0.5], np.array([0.3, 0.3])) for _ in range(10)]
    share, worse = bonmin_vs_exhaustive(EKFBonminNMPC(sysm, rew, horizon=N), states, sysm, rew, N)
    print(f"\nBonmin (vector input) matches exhaustive search on {share:.0%}; worse: {worse}")
    assert share >= 0.9


def test_bonmin_one_hot_matches_exhaustive_search_on_the_time_variant_case():
    # uneven U and non-affine input tables: one-hot binaries, with B-BB's speed options
    sysm, rew, N = tv_system(), tv_reward(), 3
    ctrl = EKFBonminNMPC(sysm, rew, horizon=N)
    assert ctrl.formulation == "one-hot"
    rng = np.random.default_rng(8)
    states = [random_gaussian(rng, [-0.5, -0.5], [1.5, 0.5], np.array([0.4, 0.3])) for _ in range(15)]
    share, worse = bonmin_vs_exhaustive(ctrl, states, sysm, rew, N)
    assert share == 1.0, worse


def test_index_formulation_maps_unsorted_inputs_and_affine_tables():
    # U unsorted (its sorting permutation is not its own inverse) and an input table affine over
    # the sorted U: one integer per stage, whose values must map back to the right members of U
    sysm = System(dynamics=lambda x, u: ca.vertcat(x[0] + ca.sin(x[1]), x[1] + u), state_dim=2,
                  inputs=(0.0, 0.2, -0.2), process_noise=np.diag([0.25, 0.0025]),
                  measurement_noise=np.diag([0.25, 0.0025]))
    rew = Reward(StageReward(robot_wall_reward().terminal, input_table=[0.02, 0.04, 0.0]))
    N = 3
    ctrl = EKFBonminNMPC(sysm, rew, horizon=N)
    assert ctrl.formulation == "index"
    not_affine = Reward(StageReward(rew.terminal, input_table=[0.0, 0.04, 0.02]))
    assert EKFBonminNMPC(sysm, not_affine, horizon=N).formulation == "one-hot"
    m, P = np.array([1.5, 0.1]), np.diag([0.25, 0.0025])
    values = ekf_sequence_values(sysm, rew, m, P, 0, N)
    for seq in itertools.product(range(3), repeat=N):
        assert abs(ctrl.objective(0, m, P, seq) - values[seq]) <= 1e-12
    share, worse = bonmin_vs_exhaustive(ctrl, robot_states(10, seed=4), sysm, rew, N)
    assert share == 1.0, worse


def test_relaxed_variant_applies_a_member_of_U_and_reports_its_share():
    sysm, rew, N = robot_wall_system(), robot_wall_reward(), 3
    states = robot_states(30, seed=22)
    ctrl = EKFIpoptNMPC(sysm, rew, horizon=N)
    first_matches = value_matches = 0
    for m, P in states:
        ctrl.reset(0)
        values = ekf_sequence_values(sysm, rew, m, P, 0, N)
        best = np.unravel_index(np.argmax(values), values.shape)
        choice = ctrl._decide(0, GaussianMixture.gaussian(m, P))
        assert not choice.fell_back, choice.fallback_reason
        assert 0 <= choice.input_index < sysm.n_inputs
        seq = tuple(choice.diagnostics["sequence"])
        assert choice.input_index == seq[0]
        assert abs(choice.predicted_value - values[seq]) <= 1e-9
        # the applied input is the best of the candidates around the relaxed first input
        u0 = choice.diagnostics["relaxed_first_input"][0]
        cands = choice.diagnostics["candidates"]
        assert all(abs(sysm.inputs[i, 0] - u0) < 0.2 + 1e-9 for i in cands)
        assert choice.input_index in cands
        first_matches += choice.input_index == best[0]
        value_matches += values[seq] >= values[best] - 1e-9
    print(f"\nrelaxed IPOPT: first input equals the exhaustive optimum's on {first_matches / len(states):.0%}, "
          f"its sequence is an exhaustive optimum on {value_matches / len(states):.0%} of {len(states)} states")
    assert first_matches / len(states) >= 0.5


def test_input_table_is_honoured_by_both_solvers():
    # a large bonus on one input must make both controllers choose it at every stage
    sysm = robot_wall_system()
    g = robot_wall_reward().terminal
    rew = Reward(StageReward(g, input_table=[0.0, 0.0, 5.0]))
    m, P = np.array([1.0, 0.0]), np.diag([0.25, 0.0025])
    for cls in (EKFIpoptNMPC, EKFBonminNMPC):
        ctrl = cls(sysm, rew, horizon=3)
        ctrl.reset(0)
        choice = ctrl._decide(0, GaussianMixture.gaussian(m, P))
        assert choice.diagnostics["sequence"] == [2, 2, 2], cls.__name__


def _pendulum():
    return System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * (-2 * ca.sin(x[0]) - 0.3 * x[1] + u[0])),
                  state_dim=2, inputs=[-2.0, -1.0, 0.0, 1.0, 2.0], process_noise=np.diag([0.02 ** 2, 0.05 ** 2]),
                  measurement_noise=np.diag([0.05 ** 2, 0.1 ** 2]), region=([-1.0, -2.0], [2.0, 2.0]))


def test_relaxed_solver_converges_on_a_kinked_input_cost():
    # g^u = -c |u|: a kink at u = 0, where the relaxed problem starts. With the kink exact, IPOPT
    # ran into its 3000-iteration limit at (0.2, 0) and (0.5, 0.3) (2 s a step, then the fallback).
    sysm = _pendulum()
    g = MixtureFunction(gm_weights=[1.0, -0.5], gm_means=[[1.0, 0.0], [-0.5, 0.0]],
                        gm_covs=[np.diag([0.09, 0.25])] * 2)
    rew = Reward(StageReward(g, input_table=[-0.02, -0.01, 0.0, -0.01, -0.02]))
    ctrl = EKFIpoptNMPC(sysm, rew, horizon=4)
    P = np.diag([0.05 ** 2, 0.1 ** 2])
    hits = 0
    states = [np.array(m) for m in ([0.2, 0.0], [0.5, 0.3], [-0.3, 0.1], [1.0, 0.0], [0.8, -0.5], [0.0, 0.0])]
    for m in states:
        ctrl.reset(0)
        choice = ctrl._decide(0, GaussianMixture.gaussian(m, P))
        assert not choice.fell_back, (m, choice.fallback_reason)
        assert choice.diagnostics["iterations"] < 100
        values = ekf_sequence_values(sysm, rew, m, P, 0, 4)
        assert choice.predicted_value == pytest.approx(values[tuple(choice.diagnostics["sequence"])], abs=1e-9)
        hits += choice.predicted_value >= values.max() - 1e-9
    assert hits >= len(states) - 1          # the relaxation finds the exhaustive optimum (nearly) always


def test_rounded_input_interpolant_stays_within_its_bound():
    from baselines.ekf_nmpc import KINK_SMOOTHING, _piecewise_linear
    knots, table = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]), np.array([-0.02, -0.01, 0.0, -0.01, 0.03])
    f = _piecewise_linear(knots, table)
    u = ca.SX.sym("u")
    fn = ca.Function("f", [u], [f(u)])
    grid = np.linspace(-2, 2, 2001)
    got = np.array([float(fn(v)) for v in grid])
    change = np.abs(np.diff(np.diff(table)))               # slope changes (unit spacing)
    assert np.max(np.abs(got - np.interp(grid, knots, table))) <= 0.5 * KINK_SMOOTHING * change.sum() + 1e-12
    assert np.max(np.abs(got - np.interp(grid, knots, table))) > 0       # rounded, not exact


# ------------------------------------------------------------ (c) built once; failures; silence
def closed_loop(ctrl, sysm, steps, seed):
    rng = np.random.default_rng(seed)
    x = np.array([3.0, 0.2])
    out = []
    for k in range(steps):
        d = ctrl.step(k, sysm.simulate_measurement(x, k, rng.standard_normal(2)))
        out.append(d)
        x = sysm.simulate_step(x, d.input, k, rng.standard_normal(2))
    return out


@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
def test_solver_is_built_once_per_controller(name):
    sysm, rew = robot_wall_system(), robot_wall_reward()
    ctrl = make_controller(name, sysm, rew, horizon=3)
    after_build = type(ctrl).total_solver_constructions
    decisions = []
    for run in range(3):
        ctrl.reset(run)
        decisions += closed_loop(ctrl, sysm, 10, seed=run)
    assert ctrl.solver_constructions == 1
    assert type(ctrl).total_solver_constructions == after_build       # stepping built nothing
    assert all(d.diagnostics["solver_constructions"] == 1 for d in decisions)
    assert not any(d.fell_back for d in decisions)


def test_warm_start_is_used_and_cleared_by_reset():
    sysm, rew = robot_wall_system(), robot_wall_reward()
    ctrl = make_controller("ekf-ipopt", sysm, rew, horizon=3)
    ctrl.reset(0)
    closed_loop(ctrl, sysm, 3, seed=0)
    assert ctrl._warm is not None
    ctrl.reset(0)
    assert ctrl._warm is None and ctrl._previous_plan is None


@pytest.mark.parametrize("name, options", [("ekf-ipopt", {"ipopt.max_iter": 1}),
                                           ("ekf-bonmin", {"bonmin.node_limit": 0})])
def test_solver_failure_is_a_recorded_fallback(name, options):
    sysm, rew = robot_wall_system(), robot_wall_reward()
    ctrl = make_controller(name, sysm, rew, horizon=3, solver_options=options)
    ctrl.reset(0)
    y = np.array([2.0, 0.3])
    d = ctrl.step(0, y)
    assert d.fell_back
    assert "failed" in d.fallback_reason and "exhaustive" in d.fallback_reason
    assert d.diagnostics["solver_status"] in d.fallback_reason
    values = ekf_sequence_values(sysm, rew, y, sysm.measurement_noise, 0, 3)
    assert d.input_index == np.unravel_index(np.argmax(values), values.shape)[0]
    assert abs(d.predicted_value - values.max()) <= 1e-12


def test_solvers_are_silent(capfd):
    sysm, rew = robot_wall_system(), robot_wall_reward()
    for name in ("ekf-ipopt", "ekf-bonmin"):
        ctrl = make_controller(name, sysm, rew, horizon=3)
        ctrl.reset(0)
        closed_loop(ctrl, sysm, 3, seed=1)
    hyb = make_controller("ekf-bonmin", sysm, rew, horizon=3, algorithm="B-Hyb")
    hyb.reset(0)
    closed_loop(hyb, sysm, 3, seed=1)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


class _FixedBelief:
    """An estimator whose belief is always the same Gaussian mixture."""
    sequential = False

    def __init__(self, gm):
        self.gm = gm

    def reset(self, rng=None):
        pass

    def update(self, k, y):
        return self.gm

    def applied(self, k, u):
        pass


@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
def test_casadi_warnings_of_a_failed_solve_are_its_diagnostics_not_stderr(capfd, name):
    """A model undefined between the members of U (the sqrt of a polynomial negative between
    them) from stage 1 on: the solvers fail on a NaN gradient; CasADi's warnings about it,
    which it writes to sys.stderr, are the step's diagnostics and named in its fallback reason."""
    U = np.array([-0.4, -0.2, 0.0, 0.2, 0.4])

    def dynamics(x, u, k):
        p = (u + 0.4) * (u + 0.2) * u * (u - 0.2) * (u - 0.4)
        return ca.vertcat(x[0] + 0.5 * ca.sin(x[1]) + ca.if_else(k >= 1, 1e-2 * ca.sqrt(p), 0), 0.9 * x[1] + u)

    sysm = System(dynamics=dynamics, state_dim=2, inputs=U, process_noise=np.diag([0.05, 0.02]),
                  measurement_noise=np.eye(2) * 0.1, time_variant=True)
    rew = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0, 0.0]],
                                             gm_covs=[np.diag([0.5, 0.3])])))
    m, P = np.array([0.3, 0.1]), np.diag([0.1, 0.1])
    ctrl = make_controller(name, sysm, rew, horizon=3, estimator=_FixedBelief(GaussianMixture.gaussian(m, P)))
    ctrl.reset(0)
    capfd.readouterr()
    d = ctrl.step(0, np.zeros(2))
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert d.fell_back
    warnings = d.diagnostics["solver_warnings"]
    assert warnings and all("NaN detected" in w for w in warnings)
    assert len(set(warnings)) == len(warnings)                  # each once
    assert f"after CasADi's warning {warnings[0]!r}" in d.fallback_reason
    values = ekf_sequence_values(sysm, rew, m, P, 0, 3)         # the fallback's exhaustive search
    assert d.input_index == np.unravel_index(np.argmax(values), values.shape)[0]


def test_warnings_are_kept_per_controller_when_threads_solve_at_once():
    """Dask's worker threads step their own controllers at the same time: sys.stderr, which the
    solves replace, is the original afterwards, and each step keeps its own warnings."""
    import sys
    import threading
    U = np.array([-0.4, -0.2, 0.0, 0.2, 0.4])

    def dynamics(x, u, k):
        p = (u + 0.4) * (u + 0.2) * u * (u - 0.2) * (u - 0.4)
        return ca.vertcat(x[0] + ca.if_else(k >= 1, 1e-2 * ca.sqrt(p), 0), 0.9 * x[1] + u)

    sysm = System(dynamics=dynamics, state_dim=2, inputs=U, process_noise=np.diag([0.05, 0.02]),
                  measurement_noise=np.eye(2) * 0.1, time_variant=True)
    rew = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0, 0.0]],
                                             gm_covs=[np.diag([0.5, 0.3])])))
    belief = _FixedBelief(GaussianMixture.gaussian([0.3, 0.1], np.diag([0.1, 0.1])))
    ctrls = [make_controller("ekf-ipopt", sysm, rew, horizon=3, estimator=belief) for _ in range(3)]
    original = sys.stderr
    kept = {i: [] for i in range(len(ctrls))}

    def run(i):
        ctrls[i].reset(i)
        for k in range(8):
            kept[i].append(ctrls[i].step(k, np.zeros(2)).diagnostics.get("solver_warnings"))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(ctrls))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sys.stderr is original
    assert all(w and all("NaN detected" in line for line in w) for steps in kept.values() for w in steps)


def test_another_threads_stderr_during_a_solve_is_neither_kept_nor_delayed(capsys):
    """A review: the solve replaced sys.stderr for the whole process, so another thread's
    CasADi-style warning became this step's solver_warnings (20 of 20 steps) and never reached
    stderr. Now only the solving thread's text is kept; the other's reaches stderr at once."""
    import sys
    import threading
    ctrl = make_controller("ekf-ipopt", robot_wall_system(), robot_wall_reward(), horizon=3)
    ctrl.reset(0)
    line = 'CasADi - 2026-12-25 00:00:00 WARNING("from another thread") [x.cpp:1]\n'
    stop, written = threading.Event(), []
    original = sys.stderr

    def chatter():
        while not stop.is_set():
            replaced = sys.stderr is not original         # a solve holds sys.stderr right now
            sys.stderr.write(line)
            written.append(replaced)
            stop.wait(0.0002)

    other = threading.Thread(target=chatter)
    other.start()
    try:
        decisions = [ctrl.step(k, np.array([2.0, 0.1 * k])) for k in range(15)]
    finally:
        stop.set()
        other.join()
    assert any(written), "the other thread never wrote during a solve"
    assert not any("solver_warnings" in d.diagnostics for d in decisions)
    assert capsys.readouterr().err.count(line) == len(written)


def test_other_text_on_stderr_during_a_solve_still_reaches_stderr(capfd):
    ctrl = make_controller("ekf-ipopt", robot_wall_system(), robot_wall_reward(), horizon=2)
    ctrl._solve_warnings = []
    ctrl._keep_warnings('CasADi - 2026-12-25 03:42:57 WARNING("solver:nlp_f failed: NaN detected") [x.cpp:1]\n'
                        "a user's own line\n")
    assert ctrl._solve_warnings == ["solver:nlp_f failed: NaN detected"]
    assert capfd.readouterr().err == "a user's own line\n"


@pytest.mark.parametrize("options, key, reason", [
    ({"bonmin.no_such_option": 1}, "bonmin.no_such_option", "No such BONMIN option"),
    ({"bonmin.time_limit": 5, "bonmin.node_comparison": "bogus"}, "bonmin.node_comparison", "not a valid setting"),
    ({"bonmin": {"max_iter": "many"}}, "bonmin.max_iter", "type mismatch"),
    ({"bonmin.tol": -1.0}, "bonmin.tol", "not a valid setting"),
])
def test_bad_bonmin_options_are_refused_at_construction(capfd, options, key, reason):
    # Bonmin reads its options only when it solves; without the construction-time check the
    # controller would be built and every step would silently fall back to exhaustive search
    sysm, rew = robot_wall_system(), robot_wall_reward()
    with pytest.raises(ValueError) as info:
        make_controller("ekf-bonmin", sysm, rew, horizon=2, solver_options=options)
    msg = str(info.value)
    assert msg.startswith("solver_options: ") and repr(key) in msg and reason in msg, msg
    assert "bonmin.time_limit" not in msg                 # the valid option is not blamed
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_bonmin_option_spellings_are_checked():
    sysm, rew = robot_wall_system(), robot_wall_reward()
    with pytest.raises(ValueError, match=r"solver_options: 'ipopt.tol': .* give it as 'bonmin.tol'"):
        make_controller("ekf-bonmin", sysm, rew, horizon=2, solver_options={"ipopt.tol": 1e-6})
    with pytest.raises(ValueError, match="Bonmin option 'node_limit' is given twice with different values"):
        make_controller("ekf-bonmin", sysm, rew, horizon=2,
                        solver_options={"bonmin.node_limit": 5, "bonmin": {"node_limit": 7}})
    # the same value in both spellings, and IPOPT's options as Bonmin's, are fine
    ctrl = make_controller("ekf-bonmin", sysm, rew, horizon=2,
                           solver_options={"bonmin.node_limit": 50, "bonmin": {"node_limit": 50, "tol": 1e-7}})
    assert ctrl.solver_constructions == 1


def test_bonmin_settings_that_crash_bonmin_are_refused():
    sysm, rew = robot_wall_system(), robot_wall_reward()
    with pytest.raises(ValueError, match="solver_options: bonmin.variable_selection='strong-branching'"):
        make_controller("ekf-bonmin", sysm, rew, horizon=2,
                        solver_options={"bonmin.variable_selection": "strong-branching"})
    with pytest.raises(ValueError, match="solver_options: sos1_groups"):
        make_controller("ekf-bonmin", sysm, rew, horizon=2, solver_options={"sos1_groups": [[0, 1, 2]]})
    # Bonmin takes string values in any case, and in either spelling of the options
    for options in ({"bonmin.variable_selection": " Strong-Branching"},
                    {"bonmin": {"variable_selection": "RELIABILITY-BRANCHING"}}):
        with pytest.raises(ValueError, match="solver_options: bonmin.variable_selection=.* is refused with B-BB"):
            make_controller("ekf-bonmin", sysm, rew, horizon=2, solver_options=options)
    # the algorithm is the setting's (which also picks the formulation), not an option's
    for options in ({"bonmin.algorithm": "B-Hyb"}, {"bonmin": {"algorithm": "B-BB"}}):
        with pytest.raises(ValueError, match="solver_options: bonmin.algorithm is refused .*algorithm= setting"):
            make_controller("ekf-bonmin", sysm, rew, horizon=2, algorithm="B-Hyb", solver_options=options)
    with pytest.raises(ValueError, match="solver_options: bonmin.nlp_solver='filterSQP' is refused"):
        make_controller("ekf-bonmin", sysm, rew, horizon=2, solver_options={"bonmin.nlp_solver": "filterSQP"})
    # valid options are accepted, including ones that only make a solve fail (a fallback then)
    ctrl = make_controller("ekf-bonmin", sysm, rew, horizon=2, algorithm="B-Hyb",
                           solver_options={"bonmin.variable_selection": "strong-branching",
                                           "bonmin.node_limit": 0})
    assert ctrl.solver_constructions == 1


def test_bad_settings_are_refused():
    sysm, rew = robot_wall_system(), robot_wall_reward()
    with pytest.raises(ValueError, match="algorithm"):
        make_controller("ekf-bonmin", sysm, rew, algorithm="B-OA-foo")
    with pytest.raises(TypeError, match="solver_options"):
        make_controller("ekf-ipopt", sysm, rew, solver_options=3)
    with pytest.raises(ValueError, match="scalar inputs"):
        make_controller("ekf-ipopt", vec_system(), vec_reward())
    ctrl = make_controller("ekf-ipopt", sysm, rew, horizon=2)
    with pytest.raises(ValueError, match="input_indices"):
        ctrl.objective(0, [1.0, 0.0], np.eye(2), [0, 5])
    with pytest.raises(ValueError, match="input_indices"):
        ekf_objective(sysm, rew, [1.0, 0.0], np.eye(2), 0, [0.5])


def test_solver_option_files_in_the_working_directory_do_not_steer_the_controllers(tmp_path, monkeypatch):
    """IPOPT and Bonmin read ipopt.opt / bonmin.opt from the working directory: ekf-ipopt turns
    that off; for Bonmin it cannot be turned off, so ekf-bonmin refuses to run next to one
    (an invalid line there would abort the whole process)."""
    sysm, rew = robot_wall_system(), robot_wall_reward()
    y = np.array([3.0, 0.3])
    clean = make_controller("ekf-ipopt", sysm, rew, horizon=3)
    clean.reset(np.random.default_rng(0))
    expected = clean.step(0, y)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ipopt.opt").write_text("no_such_option 3\nmax_iter 0\n")
    ipopt = make_controller("ekf-ipopt", sysm, rew, horizon=3)
    ipopt.reset(np.random.default_rng(0))
    got = ipopt.step(0, y)
    assert not got.fell_back and got.input_index == expected.input_index
    assert got.predicted_value == pytest.approx(expected.predicted_value, rel=1e-9)

    bonmin = make_controller("ekf-bonmin", sysm, rew, horizon=2)     # built before the file exists
    (tmp_path / "bonmin.opt").write_text("bonmin.no_such_option 3\n")
    with pytest.raises(FileExistsError, match=r"ekf-bonmin: .*bonmin.opt exists, and Bonmin reads it at every solve"):
        make_controller("ekf-bonmin", sysm, rew, horizon=2)
    bonmin.reset(np.random.default_rng(0))
    with pytest.raises(FileExistsError, match="rename it, or run from another directory"):
        bonmin.step(0, y)


@pytest.mark.parametrize("options, message", [
    ({"ipopt.max_iter": "abc"}, r"solver_options: ipopt.max_iter = 'abc' has the wrong type for ipopt"),
    ({"ipopt.tol": -1}, r"refused the value '-1' of its option 'tol' \(allowed: 0 < \(1e-08\) <= \+inf\)"),
    ({"ipopt.mu_strategy": "bogus"}, r"refused the value 'bogus' of its option 'mu_strategy' \(allowed: monotone, adaptive\)"),
    ({"print_time": "x"}, r"solver_options: ipopt refused the options \(Illegal type for print_time"),
])
def test_bad_ipopt_option_values_name_the_option(options, message):
    with pytest.raises(ValueError, match=message):
        EKFIpoptNMPC(robot_wall_system(), robot_wall_reward(), horizon=2, solver_options=options)


# ------------------------------------------------------------ several starts per step (starts=)
def sine_system():
    """A nonconvex 1-D problem on which both solvers stop at local optima from one start."""
    return System(dynamics=lambda x, u: x + 0.5 * ca.sin(x) + u, state_dim=1, inputs=[-1.0, 0.0, 1.0],
                  process_noise=[[0.2 ** 2]], measurement_noise=[[0.3 ** 2]])


def sine_reward():
    g = MixtureFunction(gm_weights=[2.0, -1.0], gm_means=[[2.0], [-1.0]], gm_covs=[[[0.5]], [[1.0]]])
    return Reward(StageReward(g, input_table=np.array([-0.05, 0.0, -0.05])))


@pytest.mark.parametrize("cls", [EKFIpoptNMPC, EKFBonminNMPC])
def test_extra_starts_escape_a_local_optimum_of_the_ekf_objective(cls):
    sysm, rew, N = sine_system(), sine_reward(), 3
    y = np.array([-0.905])
    values = ekf_sequence_values(sysm, rew, y, sysm.measurement_noise, 0, N)
    best = values.max()
    assert np.unravel_index(np.argmax(values), values.shape) == (2, 2, 2)        # u = +1 throughout
    one = cls(sysm, rew, horizon=N)                                              # starts=1, the default
    one.reset(0)
    d1 = one.step(0, y)
    # from the box midpoint, both solvers end in the local optimum (-1, -1, 0), 0.64 below the best
    assert tuple(d1.diagnostics["sequence"]) == (0, 0, 1)
    assert d1.predicted_value < best - 0.5
    assert (d1.diagnostics["start"], d1.diagnostics["solves"], d1.diagnostics["solves_succeeded"]) == (0, 1, 1)
    three = cls(sysm, rew, horizon=N, starts=3)
    assert three.start_members == (0, 2)                                         # U = -1, then U = +1
    three.reset(0)
    d3 = three.step(0, y)
    assert abs(d3.predicted_value - best) <= 1e-9
    assert tuple(d3.diagnostics["sequence"]) == (2, 2, 2) and d3.input_index == 2 and not d3.fell_back
    diag = d3.diagnostics
    assert (diag["start"], diag["start_input"], diag["solves"], diag["solves_succeeded"]) == (2, 2, 3, 3)
    assert abs(diag["start_values"][0] - d1.predicted_value) <= 1e-12           # the usual start, as before
    assert tuple(three._previous_plan) == (2, 2, 2)                              # the winner warm-starts next


@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
def test_extra_starts_never_choose_worse_than_the_usual_start(name):
    # every step's usual solve is among the candidates, and ties keep it: per cold state, the
    # value with starts=3 is at least that with starts=1, and equal where the extra starts find nothing better
    sysm, rew, N = robot_wall_system(), robot_wall_reward(), 3
    one, three = (make_controller(name, sysm, rew, horizon=N, starts=s) for s in (1, 3))
    tied = 0
    for m, P in robot_states(8, seed=31):
        one.reset(0)
        three.reset(0)
        c1 = one._decide(0, GaussianMixture.gaussian(m, P))
        c3 = three._decide(0, GaussianMixture.gaussian(m, P))
        assert c3.predicted_value >= c1.predicted_value
        assert c3.diagnostics["start_values"][0] == c1.predicted_value
        if c3.diagnostics["start"] == 0:
            assert c3.diagnostics["sequence"] == c1.diagnostics["sequence"]
        # the winner is the first start reaching the best value (its plan warm-starts the next step)
        vals = c3.diagnostics["start_values"]
        best = max(v for v in vals if v is not None)
        assert c3.diagnostics["start"] == vals.index(best), vals
        tied += vals.count(best) > 1
    assert tied >= 2, tied          # the tie rule was exercised: starts that end in the same sequence


@pytest.mark.parametrize("name, options", [("ekf-ipopt", {"ipopt.max_iter": 1}),
                                           ("ekf-bonmin", {"bonmin.node_limit": 0})])
def test_every_start_failing_is_a_recorded_fallback(name, options):
    sysm, rew = robot_wall_system(), robot_wall_reward()
    ctrl = make_controller(name, sysm, rew, horizon=3, solver_options=options, starts=3)
    ctrl.reset(0)
    d = ctrl.step(0, np.array([2.0, 0.3]))
    assert d.fell_back and "no solve of 3 starts succeeded" in d.fallback_reason
    assert d.diagnostics["solver_status"] in d.fallback_reason and "exhaustive" in d.fallback_reason
    assert (d.diagnostics["start"], d.diagnostics["solves"], d.diagnostics["solves_succeeded"]) == (None, 3, 0)


def test_extra_starts_are_spread_over_U():
    assert spread_members([[-1.0], [0.0], [1.0]], 3) == [0, 2, 1]
    assert spread_members([[0.0], [1.0], [-1.0]], 2) == [1, 2]           # ties: the member listed first
    assert spread_members(np.arange(5.0)[:, None], 4) == [0, 4, 1, 3]
    # a vector U, each component scaled to [min U, max U] = [-1, 1] x [-0.5, 1]: the member
    # farthest from the box's centre first, (0, 0) (nearest to it) last
    order = spread_members(VEC_U, 5)
    assert order == [4, 0, 3, 2, 1]
    assert spread_members(VEC_U, 0) == []
    sysm, rew = vec_system(), vec_reward()
    ctrl = EKFBonminNMPC(sysm, rew, horizon=2, starts=3)
    assert ctrl.start_members == tuple(order[:2])
    ctrl.reset(0)
    d = ctrl.step(0, np.array([0.3, 0.1]))
    assert d.diagnostics["solves"] == 3 and d.diagnostics["solves_succeeded"] == 3


@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
@pytest.mark.parametrize("starts, error", [(0, ValueError), (-1, ValueError), (1.5, TypeError), (True, TypeError),
                                           ("3", TypeError), (None, TypeError), (5, ValueError)])
def test_bad_starts_are_refused(name, starts, error):
    # robot-wall: |U| = 3, so at most 4 starts (the usual one and one per member of U)
    before = EKFIpoptNMPC.total_solver_constructions + EKFBonminNMPC.total_solver_constructions
    with pytest.raises(error, match="starts"):
        make_controller(name, robot_wall_system(), robot_wall_reward(), horizon=2, starts=starts)
    assert EKFIpoptNMPC.total_solver_constructions + EKFBonminNMPC.total_solver_constructions == before


def test_bracket_rounding_is_never_worse_than_nearest_and_finds_the_robots_optimum():
    sysm, rew, N = robot_wall_system(), robot_wall_reward(), 4
    near = EKFIpoptNMPC(sysm, rew, horizon=N)
    bracket = EKFIpoptNMPC(sysm, rew, horizon=N, rounding="bracket")
    near_misses = bracket_misses = 0
    for m, P in robot_states(40, seed=23):
        values = ekf_sequence_values(sysm, rew, m, P, 0, N)
        near.reset(0)
        bracket.reset(0)
        a = near._decide(0, GaussianMixture.gaussian(m, P))
        b = bracket._decide(0, GaussianMixture.gaussian(m, P))
        # "bracket" scores a superset of "nearest"'s sequences, each on the exact objective
        assert b.predicted_value >= a.predicted_value - 1e-12
        assert b.predicted_value == pytest.approx(values[tuple(b.diagnostics["sequence"])], abs=1e-9)
        near_misses += a.predicted_value < values.max() - 1e-9
        bracket_misses += b.predicted_value < values.max() - 1e-9
    # measured: nearest misses the exhaustive optimum on about a third of these, bracket on none
    assert near_misses >= 5 and bracket_misses == 0, (near_misses, bracket_misses)


@pytest.mark.parametrize("kwargs, error, message", [
    ({"rounding": "round"}, ValueError, r"rounding must be one of \('nearest', 'bracket'\)"),
    ({"rounding": "bracket", "horizon": 13}, ValueError, r"rounding='bracket' scores up to \(2\^1\)\^13 sequences"),
])
def test_bad_rounding_is_refused(kwargs, error, message):
    with pytest.raises(error, match=message):
        EKFIpoptNMPC(robot_wall_system(), robot_wall_reward(), **{"horizon": 3, **kwargs})


_SIGNAL_SCRIPT = """
import os, signal, sys, threading
import numpy as np
from nmpc_compare import make_controller
from nmpc_compare.cli import _terminate, _Terminated
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
name, which = sys.argv[1], sys.argv[2]
# a background job (CI) starts with SIGINT ignored: give it Python's handler, as a terminal has
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.signal(signal.SIGTERM, _terminate)                  # as the CLI does
ctrl = make_controller(name, robot_wall_system(), robot_wall_reward(), horizon=4)
if which == "SIGINT":
    # building ekf-bonmin ran a Bonmin probe solve, which installs Bonmin's own SIGINT handler:
    # Ctrl-C must still reach Python afterwards (before, it only set Bonmin's flag)
    try:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(100):
            pass
        sys.exit("no KeyboardInterrupt after the build")
    except KeyboardInterrupt:
        pass
ctrl.reset(0)
ctrl.step(0, np.array([3.0, 0.3]))
sig = getattr(signal, which)
want = _Terminated if which == "SIGTERM" else KeyboardInterrupt
looping = threading.Event()


def send():         # only once the steps run: a loaded machine can delay this thread's start
    looping.wait()  # (a signal that landed in Thread.start itself escaped the try below)
    threading.Event().wait(0.05)
    os.kill(os.getpid(), sig)


threading.Thread(target=send, daemon=True).start()
try:
    for k in range(1, 100_000):
        looping.set()
        d = ctrl.step(k % 40, np.array([3.0 - 0.01 * (k % 300), 0.3]))
        if d.fell_back:
            sys.exit("fell back: " + d.fallback_reason)
    sys.exit("the signal never arrived")
except want:
    pass
handler = signal.getsignal(sig)
if handler is not (_terminate if which == "SIGTERM" else signal.default_int_handler):
    sys.exit(f"handler not restored: {handler!r}")
print("OK")
"""


@pytest.mark.parametrize("which", ["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
def test_a_signal_during_the_steps_interrupts_instead_of_falling_back(name, which):
    # Ctrl-C (SIGINT) or the CLI's SIGTERM while the steps run, most likely inside a solve:
    # before, IPOPT's solve ended with NonIpopt_Exception_Thrown and Bonmin's with USER_INTERRUPT,
    # and the step fell back as if the solver had failed (a study stored such runs as completed).
    # In a process of its own: a Ctrl-C leaves Bonmin's internal flag set for good.
    import os
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    res = subprocess.run([sys.executable, "-c", _SIGNAL_SCRIPT, name, which], capture_output=True, text=True,
                         env=env, timeout=120)
    assert res.returncode == 0 and res.stdout.strip().endswith("OK"), (res.stdout, res.stderr[-2000:])


def test_a_signal_while_stdout_is_being_restored_is_raised_after_it_is(monkeypatch):
    """A SIGTERM test failed now and then with 'I/O operation on closed file': a signal's
    exception raised in the middle of undoing the silencing of stdout left fd 1 or sys.stdout
    on /dev/null. Here the CLI's SIGTERM arrives deterministically while ekf-bonmin's silencing
    is undone (at its last flush of C's stdout): it is raised after the undoing, which completes."""
    import os
    import signal
    import sys
    import baselines.ekf_nmpc as ekf
    from nmpc_compare.cli import _terminate, _Terminated
    previous = signal.signal(signal.SIGTERM, _terminate)             # as the CLI does
    try:
        ctrl = make_controller("ekf-bonmin", robot_wall_system(), robot_wall_reward(), horizon=2)
        ctrl.reset(0)
        ctrl.step(0, np.array([3.0, 0.3]))
        before_fd, before_stdout = os.fstat(1), sys.stdout
        flush, calls = ekf._flush_c_stdout, []

        def flush_then_signal():
            flush()
            calls.append(1)
            if len(calls) == 2:                  # the flush in the undoing, after the solve
                os.kill(os.getpid(), signal.SIGTERM)
        monkeypatch.setattr(ekf, "_flush_c_stdout", flush_then_signal)
        with pytest.raises(_Terminated):
            ctrl.step(1, np.array([3.0, 0.3]))
        assert len(calls) >= 2
        after = os.fstat(1)
        assert (after.st_dev, after.st_ino) == (before_fd.st_dev, before_fd.st_ino)     # fd 1 is back
        assert sys.stdout is before_stdout and not sys.stdout.closed
        assert signal.getsignal(signal.SIGTERM) is _terminate
    finally:
        signal.signal(signal.SIGTERM, previous)


# ------------------------------------------------- the objective's scale (review of the baselines)
@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
def test_a_small_objective_is_solved_as_well_as_a_large_one(name):
    """IPOPT's stopping tests are absolute: without scaling, an objective of order 1e-9 was
    declared optimal near its start, a worse sequence applied with status success."""
    sysm, N = robot_wall_system(), 4
    P = np.diag([0.25, 0.0025])

    def decide(reward, m):
        c = make_controller(name, sysm, reward, horizon=N)
        c.reset(0)
        choice = c._decide(0, GaussianMixture.gaussian(m, P))
        assert not choice.fell_back
        return tuple(choice.diagnostics["sequence"]), choice.diagnostics["objective_scale"]

    def scaled(c):
        return Reward(MixtureFunction(gm_weights=c * REWARD_WEIGHTS, gm_means=REWARD_MEANS, gm_covs=REWARD_COVS))

    m = np.array([3.822, -0.368])
    plain, scale = decide(scaled(1.0), m)
    values = ekf_sequence_values(sysm, scaled(1.0), m, P, 0, N)
    assert values[plain] >= 0.99 * values.max() and scale == 1.0
    for c in (1e-6, 1e-9):       # the best sequence of c J is that of J: so is the decision
        seq, scale = decide(scaled(c), m)
        assert seq == plain and scale < 1.0
    # far from the wall (best value 7e-19): the exhaustive optimum's first input (-0.2), not
    # the cold start's 0
    far = np.array([25.0, 0.3])
    values = ekf_sequence_values(sysm, robot_wall_reward(), far, P, 0, N)
    best = np.unravel_index(np.argmax(values), values.shape)
    seq, _ = decide(robot_wall_reward(), far)
    assert seq[0] == best[0] and sysm.inputs[seq[0], 0] == -0.2
    assert values[seq] >= 0.9 * values.max()


@pytest.mark.filterwarnings("ignore:invalid value encountered in log")     # the NaN sequence, on purpose
@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
def test_the_objective_scale_ignores_a_constant_sequence_that_leaves_the_models_domain(name):
    """x' = x + u + 1e-6 log(x + 1.5): held at u = -1 for three steps the state leaves log's
    domain and that sequence's J is NaN; the scale must come from the finite ones (a review
    found s = 1 then, and the small objective stopped at its start)."""
    system = System(dynamics=lambda x, u: x + u + 1e-6 * ca.log(x + 1.5), state_dim=1,
                    inputs=[-1.0, -0.5, 0.0, 0.5, 1.0], process_noise=[[0.05]], measurement_noise=[[0.05]])
    reward = Reward(MixtureFunction(gm_weights=[1e-10], gm_means=[[2.5]], gm_covs=[[[0.2]]]))
    c = make_controller(name, system, reward, horizon=3)
    for m0 in (-0.4, 0.0, 0.3):
        c.reset(0)
        P = np.array([[0.05]])
        values = ekf_sequence_values(system, reward, np.array([m0]), P, 0, 3)
        best = np.unravel_index(np.nanargmax(values), values.shape)
        choice = c._decide(0, GaussianMixture.gaussian([m0], P))
        assert 0 < choice.diagnostics["objective_scale"] < 1e-9
        assert choice.input_index == best[0], (m0, choice.diagnostics["sequence"], best)


@pytest.mark.parametrize("name", ["ekf-ipopt", "ekf-bonmin"])
def test_the_next_solve_starts_from_the_last_one_shifted_and_a_failed_one_applies_the_plan_shifted(name, monkeypatch):
    """A mutation audit: an unshifted warm start, and a fallback (when U^N is too large to
    search) that reused the previous plan unshifted, had both survived. A solve's decision
    vector is stage-major: the next step starts from stages 1 .. N-1 and the last one again."""
    import baselines.ekf_nmpc as ekf_module
    monkeypatch.setattr(ekf_module, "EXHAUSTIVE_LIMIT", 0)         # the fallback of a long horizon
    ctrl = make_controller(name, robot_wall_system(), robot_wall_reward(), horizon=3, starts=1)
    solve, seen = ctrl._solve, []

    def recording(x0, params, bounds, scale):
        out = solve(x0, params, bounds, scale)
        seen.append((np.array(x0, dtype=float), np.array(out[0], dtype=float)))
        return out
    ctrl._solve = recording
    ctrl.reset(0)
    first = ctrl.step(0, np.array([2.0, 0.3]))
    assert not first.fell_back and len(seen) == 1
    ctrl.step(1, np.array([2.1, 0.2]))
    last = seen[0][1].reshape(3, -1)                                 # (N, per-stage block)
    np.testing.assert_array_equal(seen[1][0], np.concatenate([last[1:], last[-1:]]).reshape(-1))
    # a failed solve: the previous plan shifted, as the reason says
    plan = ctrl.step(2, np.array([2.2, 0.1])).diagnostics["sequence"]
    ctrl._solve = lambda x0, params, bounds, scale: (np.asarray(x0, float), "Forced_Failure", False, {})
    d = ctrl.step(3, np.array([2.3, 0.1]))
    assert d.fell_back and "previous plan shifted" in d.fallback_reason
    assert d.diagnostics["sequence"] == plan[1:] + plan[-1:] and d.input_index == plan[1]


@pytest.mark.parametrize("unit", [1.0, 1e-13])
def test_ekf_ipopt_finds_the_middle_input_of_a_set_in_small_units(unit):
    """A randomized audit: with U = {-4, 0, 4} x 1e-13 (legal: inputs are told apart relative to
    their scale) the candidates next to the relaxed optimum u = 0 were chosen with an absolute
    1e-12, so every member was "next to" it and the optimum, the middle one, never applied.
    Oracle: the exhaustive search over U^N of the same objective."""
    from baselines.ekf_nmpc import ekf_sequence_values
    system = System(dynamics=lambda x, u: x + u / unit, state_dim=1, inputs=np.array([-4.0, 0.0, 4.0]) * unit,
                    process_noise=np.array([[0.1]]), measurement_noise=np.array([[0.1]]))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[0.5]]]))
    m, P = np.array([0.0]), np.array([[0.2]])
    values = ekf_sequence_values(system, reward, m, P, 0, 2)
    best = np.unravel_index(int(np.argmax(values)), values.shape)
    ctrl = make_controller("ekf-ipopt", system, reward, horizon=2,
                           estimator=_FixedBelief(GaussianMixture.gaussian(m, P)))   # N(m, P) at every step
    ctrl.reset(0)
    decision = ctrl.step(0, np.zeros(1))
    assert decision.input_index == best[0] == 1


def test_a_solver_error_is_said_with_its_cause_in_one_line():
    """A randomized audit: Bonmin's fallback reason kept only CasADi's first line, which names no cause."""
    from baselines.ekf_nmpc import _solver_error
    raw = ("Error in Function::call for 'ekf_bonmin_solver' [BonminInterface] at .../casadi/core/function.cpp:1655:\n"
           "Error in Function::call for 'ekf_bonmin_solver' [BonminInterface] at .../casadi/core/function.cpp:514:\n"
           ".../casadi/interfaces/bonmin/bonmin_interface.cpp:480: Uncaught error in Bonmin")
    assert _solver_error(RuntimeError(raw)) == ("solver error: Error in Function::call for 'ekf_bonmin_solver' "
                                                "[BonminInterface] ... Uncaught error in Bonmin")
    assert _solver_error(RuntimeError("one line")) == "solver error: one line"
