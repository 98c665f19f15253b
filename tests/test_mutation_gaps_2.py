"""Gaps found by the second mutation-testing campaign (audit11): each test checks one property
against an independent reference (a hand-written Kalman filter, a closed form, an exhaustive
search in plain numpy, numpy's own SeedSequence arithmetic), and fails on the mutant it was
written for (the eleventh session's campaign over the baselines, estimators, systems, checker
and study framework: 214 mutants, 141 killed before, these 52 tests for 69 of the rest, 2
equivalent)."""

import itertools
import json
import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from baselines.deterministic import DeterministicTreeSearch
from baselines.ekf_nmpc import ekf_objective, ekf_sequence_values
from baselines.particle import ParticleTreeSearch
from nmpc_compare import Decision, System
from nmpc_compare.checker import ControllerCheckError, check_controller
from nmpc_compare.estimators import MeasurementBelief
from nmpc_compare.examples.robot_wall import VT, robot_wall_reward, robot_wall_system
from nmpc_compare.interface import _REGISTRY, Choice, Controller, make_controller
from nmpc_compare.kalman import EKFEstimator, UKFEstimator
from nmpc_compare.mixtures import GaussianMixture, MixtureFunction
from nmpc_compare.rewards import Reward, StageReward, TimeVariantReward
from nmpc_compare.study import ResultStore, Study, StudyError, UniformBox, run_closed_loop, run_study
from nmpc_compare.study.closed_loop import replay_mismatch


# ------------------------------------------------------------------ estimators and filters
def test_the_measurement_belief_is_the_measurement_with_exactly_the_measurement_noise():
    system = robot_wall_system()
    belief = MeasurementBelief(system).update(3, np.array([0.7, -0.2]))
    np.testing.assert_array_equal(belief.weights, [1.0])
    np.testing.assert_array_equal(belief.means, [[0.7, -0.2]])
    np.testing.assert_array_equal(belief.covs, [np.diag([0.5 ** 2, 0.05 ** 2])])     # the paper's R


# A linear, time-variant system whose A_k and H_k both change with k: the EKF is then the exact
# Kalman filter, written out here in plain numpy.
def _tv_A(k):
    return np.array([[1.0, 0.1 * k], [0.0, 0.9]])


def _tv_H(k):
    return np.array([[1.0, 0.3 * k]])


TV_Q = np.array([[0.04, 0.01], [0.01, 0.03]])
TV_R = np.array([[0.2]])


def _tv_system():
    return System(dynamics=lambda x, u, k: ca.vertcat(x[0] + 0.1 * k * x[1], 0.9 * x[1] + u),
                  state_dim=2, inputs=(-1.0, 0.0, 1.0), process_noise=TV_Q, measurement_noise=TV_R,
                  measurement=lambda x, k: x[0] + 0.3 * k * x[1], time_variant=True)


def test_the_ekf_linearises_dynamics_and_measurement_at_the_current_time_step():
    system = _tv_system()
    m0, P0 = np.array([0.5, -1.0]), np.diag([0.3, 0.2])
    ys, us = [0.4, 0.9, -0.3, 1.2, 0.1], [1.0, -1.0, 0.0, 1.0, 0.0]
    est = EKFEstimator(system, initial_mean=m0, initial_cov=P0)
    est.reset(np.random.default_rng(0))
    m, P = m0.copy(), P0.copy()
    for k, (y, u) in enumerate(zip(ys, us)):
        H = _tv_H(k)
        S = H @ P @ H.T + TV_R
        K = P @ H.T / S[0, 0]
        m = m + (K * (y - (H @ m)[0])).reshape(-1)
        P = P - K @ S @ K.T
        got = est.update(k, np.array([y]))
        np.testing.assert_allclose(got.means[0], m, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got.covs[0], P, rtol=0, atol=1e-10)
        est.applied(k, np.array([u]))
        A = _tv_A(k)
        m, P = A @ m + np.array([0.0, u]), A @ P @ A.T + TV_Q


def test_a_filter_refuses_an_input_applied_at_another_step_than_its_last_update():
    for cls in (EKFEstimator, UKFEstimator):
        est = cls(robot_wall_system())
        est.reset(np.random.default_rng(0))
        est.update(0, np.array([0.1, 0.0]))
        with pytest.raises(RuntimeError, match="without a preceding update"):
            est.applied(1, np.array([0.0]))


def test_the_ukf_refuses_kappa_equal_to_minus_the_state_dimension():
    # the scaled sigma points need state_dim + kappa > 0: at d + kappa = 0 their weights divide by 0
    with pytest.raises(ValueError, match="state_dim \\+ kappa > 0"):
        UKFEstimator(robot_wall_system(), kappa=-2.0)
    UKFEstimator(robot_wall_system(), kappa=-1.5)          # d + kappa = 0.5 > 0: accepted


# ------------------------------------------------------------------ particle NMPC


P_U = np.array([-0.5, 0.0, 0.5])


def _p_q(x, u, k):                                # Q_k(x, u): state, input and time dependent
    return 0.02 + 0.01 * x ** 2 + 0.05 * u ** 2 + 0.3 * k


def _p_system():
    return System(dynamics=lambda x, u, k: 0.8 * x + u, state_dim=1, inputs=tuple(P_U),
                  process_noise=lambda x, u, k: 0.02 + 0.01 * x[0] ** 2 + 0.05 * u ** 2 + 0.3 * k,
                  measurement_noise=[[0.1]], time_variant=True)


# stage state rewards (one GM bump each, at another place per stage), stage input tables, and a
# terminal reward with a GM and a Dirac part
P_BUMPS = [(1.0, 0.0, 0.5), (2.0, 0.6, 0.3), (-1.0, -0.4, 0.2)]        # (weight, mean, variance)
P_TABLES = [np.array([0.3, 0.0, -0.1]), np.array([-0.2, 0.1, 0.4]), np.array([0.0, 0.5, -0.3])]
P_TERM_GM = (1.5, 0.2, 0.4)
P_TERM_DM = [(0.7, 0.5), (-0.3, -0.6)]                                   # (weight, point)


def _p_reward():
    stages = [StageReward(MixtureFunction(gm_weights=[w], gm_means=[[m]], gm_covs=[[[v]]]), t)
              for (w, m, v), t in zip(P_BUMPS, P_TABLES)]
    w, m, v = P_TERM_GM
    terminal = MixtureFunction(gm_weights=[w], gm_means=[[m]], gm_covs=[[[v]]],
                               dm_weights=[p[0] for p in P_TERM_DM], dm_points=[[p[1]] for p in P_TERM_DM])
    return Reward(stages, terminal=terminal)


def _bump(x, wmv):
    w, m, v = wmv
    return w * norm.pdf(x, m, np.sqrt(v))


def test_particle_returns_are_the_written_out_sample_paths_of_every_sequence():
    """S particles from the belief, the same standard-normal draws in every branch, each stage's
    own state reward and input table, noise Q_{k+n}(x_n, u_n) at each level's own time, and the
    terminal Dirac part replaced by its expectation given the previous particle."""
    system, reward = _p_system(), _p_reward()
    N, S, k = 3, 7, 2
    ctrl = ParticleTreeSearch(system, reward, horizon=N, n_particles=S)
    belief = GaussianMixture(np.ones(1), np.array([[0.3]]), np.array([[[0.2]]]))
    ctrl.reset(np.random.default_rng(11))
    got = ctrl.particle_returns(k, belief)

    rng = np.random.default_rng(11)                  # the same draws: particles, then eps (N, S, d)
    x0 = belief.sample(S, rng)[:, 0]
    eps = rng.standard_normal((N, S, 1))[:, :, 0]
    want = np.empty((3,) * N + (S,))
    for seq in itertools.product(range(3), repeat=N):
        x, total = x0.copy(), _bump(x0, P_BUMPS[0])
        for n, i in enumerate(seq):
            u = P_U[i]
            mean, q = 0.8 * x + u, _p_q(x, u, k + n)
            x = mean + np.sqrt(q) * eps[n]
            total = total + P_TABLES[n][i]
            if n + 1 < N:
                total = total + _bump(x, P_BUMPS[n + 1])
            else:
                total = total + _bump(x, P_TERM_GM) + sum(v * norm.pdf(p, mean, np.sqrt(q)) for v, p in P_TERM_DM)
        want[seq] = total
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    # the decision: the best sample mean, its first input, and the standard error of its returns
    ctrl.reset(np.random.default_rng(11))
    choice = ctrl._decide(k, belief)
    best = np.unravel_index(np.argmax(want.mean(axis=-1)), want.shape[:-1])
    assert choice.input_index == best[0]
    assert choice.diagnostics["sequence"] == list(best)
    assert choice.diagnostics["value_standard_error"] == pytest.approx(np.std(want[best], ddof=1) / np.sqrt(S),
                                                                       rel=1e-9)


# ------------------------------------------------------------------ deterministic tree search


@pytest.mark.parametrize("where", ["stage 1", "terminal"])
def test_the_deterministic_search_refuses_a_dirac_part_after_stage_0(where):
    # a Dirac part has no value at a point: evaluated pointwise it would silently count as 0
    gm = MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)])
    with_dm = MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)],
                              dm_weights=[0.5], dm_points=[[1.0, 0.0]])
    reward = Reward([gm, with_dm, gm]) if where == "stage 1" else Reward(gm, terminal=with_dm)
    with pytest.raises(ValueError, match="Dirac"):
        DeterministicTreeSearch(robot_wall_system(), reward, horizon=3)


# ------------------------------------------------------------------ systems: state-dependent noise checks
def _noise_system(bad):
    """Q(x) = I + x_0 (bad - I): the identity at x_0 = 0, the matrix ``bad`` at x_0 = 1."""
    d = bad.shape[0]
    eye = np.eye(d)
    return System(dynamics=lambda x, u: ca.vertcat(x[0] + u, *[x[i] for i in range(1, d)]), state_dim=d,
                  inputs=(-1.0, 1.0), process_noise=lambda x, u: ca.DM(eye) + x[0] * ca.DM(bad - eye),
                  measurement_noise=np.eye(d))


@pytest.mark.parametrize("bad", [
    np.array([[1.0, 0.5], [0.1, 1.0]]),                                   # 2 x 2, not symmetric
    np.array([[1.0, 1.5], [1.5, 1.0]]),                                   # 2 x 2, positive diagonal, det < 0
    np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]),      # 3 x 3, det > 0, 2nd minor < 0
    np.array([[0.9, -0.7, 1.5], [-0.7, 1.7, 0.4], [1.5, 0.4, 1.7]]),      # 3 x 3, minors 1, 2 > 0, det < 0
    np.diag([1.0, 2.0, -0.5, 1.0]),                                       # 4 x 4, one negative eigenvalue
], ids=["asymmetric-2", "indefinite-2", "minor-2-of-3", "det-of-3", "indefinite-4"])
def test_state_dependent_noise_that_is_not_a_covariance_is_refused_where_it_is_not(bad):
    system = _noise_system(bad)
    d = bad.shape[0]
    u = np.array([1.0])
    good = system.process_cov(np.zeros(d), u)            # the identity: accepted
    np.testing.assert_array_equal(good, np.eye(d))
    # the reference: numpy's symmetry test and eigenvalues of the matrix at x_0 = 1
    assert not (np.array_equal(bad, bad.T) and np.linalg.eigvalsh(bad)[0] > 0)
    x = np.zeros(d)
    x[0] = 1.0
    why = "not symmetric" if not np.array_equal(bad, bad.T) else "not positive definite"
    with pytest.raises(ValueError, match=why):
        system.process_cov(x, u)
    with pytest.raises(ValueError, match=why):            # also inside a batch
        system.process_cov(np.stack([np.zeros(d), x]), u)


def test_has_diagonal_noise_says_whether_a_constant_noise_has_off_diagonal_entries():
    def make(q):
        return System(dynamics=lambda x, u: ca.vertcat(x[0] + u, x[1]), state_dim=2, inputs=(-1.0, 1.0),
                      process_noise=q, measurement_noise=np.eye(2))
    assert make(np.diag([0.1, 0.2])).has_diagonal_noise
    assert not make(np.array([[0.1, 0.02], [0.02, 0.2]])).has_diagonal_noise


# Q_k(x, u) correlated, state-, input- and time-dependent; R correlated
def _sim_q(x, u, k):
    return np.array([[0.1 + 0.05 * k + 0.02 * x[0] ** 2, 0.03 + 0.01 * u], [0.03 + 0.01 * u, 0.08 + 0.02 * k]])


SIM_R = np.array([[0.3, 0.1], [0.1, 0.2]])


def _sim_system():
    return System(dynamics=lambda x, u, k: ca.vertcat(0.9 * x[0] + 0.2 * x[1], x[1] + u + 0.1 * k), state_dim=2,
                  inputs=(-1.0, 0.0, 1.0),
                  process_noise=lambda x, u, k: ca.vertcat(
                      ca.horzcat(0.1 + 0.05 * k + 0.02 * x[0] ** 2, 0.03 + 0.01 * u),
                      ca.horzcat(0.03 + 0.01 * u, 0.08 + 0.02 * k)),
                  measurement_noise=SIM_R, time_variant=True)


def test_simulation_adds_the_lower_cholesky_factor_of_q_k_and_r_times_the_draws():
    system = _sim_system()
    rng = np.random.default_rng(5)
    X, E, V = rng.normal(size=(4, 2)), rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    u, k = np.array([1.0]), 3
    for x, e, v in zip(X, E, V):           # one state: (d,) draws
        mean = np.array([0.9 * x[0] + 0.2 * x[1], x[1] + 1.0 + 0.1 * k])
        want = mean + np.linalg.cholesky(_sim_q(x, 1.0, k)) @ e
        np.testing.assert_allclose(system.simulate_step(x, u, k, e), want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(system.simulate_measurement(x, k, v), x + np.linalg.cholesky(SIM_R) @ v,
                                   rtol=0, atol=1e-12)
    # a batch of states with a batch of draws
    want = [np.array([0.9 * x[0] + 0.2 * x[1], x[1] + 1.0 + 0.1 * k]) + np.linalg.cholesky(_sim_q(x, 1.0, k)) @ e
            for x, e in zip(X, E)]
    np.testing.assert_allclose(system.simulate_step(X, u, k, E), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(system.simulate_measurement(X, k, V),
                               [x + np.linalg.cholesky(SIM_R) @ v for x, v in zip(X, V)], rtol=0, atol=1e-12)


def test_the_input_tolerance_is_relative_plus_the_smallest_nonzero_member_of_u_times_the_rtol():
    from nmpc_compare.systems import INPUT_RTOL
    system = System(dynamics=lambda x, u: x + u[0] + u[1], state_dim=1,
                    inputs=[[0.0, -4.0], [2e-6, 0.0], [-3.0, 8.0]], process_noise=[[0.1]], measurement_noise=[[0.1]])
    # smallest nonzero magnitudes per component: 2e-6 and 4.0
    np.testing.assert_allclose(system.input_tolerance([0.0, 0.0]), INPUT_RTOL * np.array([2e-6, 4.0]), rtol=1e-15)
    np.testing.assert_allclose(system.input_tolerance([-3.0, 8.0]),
                               INPUT_RTOL * np.array([3.0 + 2e-6, 8.0 + 4.0]), rtol=1e-15)
    # a value within the tolerance of the member 0 is that member, one beyond it is not
    assert system.input_index([1e-19, -4.0]) == 0
    with pytest.raises(ValueError, match="not a member"):
        system.input_index([1e-17, -4.0])


def test_a_measurement_outside_the_numpy_replay_is_evaluated_at_its_own_time():
    from scipy.special import erfinv
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + u, x[1]), state_dim=2, inputs=(-1.0, 1.0),
                    process_noise=np.eye(2), measurement_noise=np.eye(2),
                    measurement=lambda x, k: ca.vertcat(ca.erfinv(0.5 * ca.tanh(x[0])) + 0.1 * k, x[1] * k))
    assert system._fns["np"]["h"] is None                 # CasADi's own evaluation (erfinv has no replay)
    X = np.random.default_rng(2).normal(size=(5, 2))
    want = np.stack([erfinv(0.5 * np.tanh(X[:, 0])) + 0.3, 3.0 * X[:, 1]], axis=-1)
    np.testing.assert_allclose(system.measure_mean(X, 3), want, rtol=0, atol=1e-10)
    # its Jacobian at time 3: d/dx1 of x1 k is k
    np.testing.assert_allclose(system.measurement_jacobian(X[0], 3)[1], [0.0, 3.0], rtol=0, atol=1e-12)


# ------------------------------------------------------------------ the controller checker


class _Duck:
    """A duck-typed controller around the deterministic one that breaks one property (``lie``)."""
    first_measurements: list = []
    calls = 0

    def __init__(self, system, reward, horizon=3, lie=None):
        self.inner, self.system, self.lie = make_controller("deterministic", system, reward, horizon=horizon), system, lie

    def reset(self, rng):
        self.inner.reset(rng)

    def step(self, k, y):
        d = self.inner.step(k, y)
        if k == 0:
            type(self).first_measurements.append(np.array(y, dtype=float))
        fields = dict(input=d.input, input_index=d.input_index, predicted_value=d.predicted_value,
                      wall_time_s=d.wall_time_s, diagnostics=d.diagnostics)
        if self.lie == "index" and k == 1:
            fields.update(input_index=self.system.n_inputs, input=self.system.inputs[0])
        elif self.lie == "infinite" and k == 1:
            fields.update(predicted_value=float("inf"))
        elif self.lie == "time" and k == 1:
            fields.update(wall_time_s=-0.5)
        elif self.lie == "diagnostics":
            fields.update(diagnostics=[1, 2])
        elif self.lie == "value":          # the same inputs, a value that changes from run to run
            type(self).calls += 1
            fields.update(predicted_value=d.predicted_value + type(self).calls)
        return Decision(**fields)


@pytest.fixture
def duck():
    _REGISTRY["t-duck"] = _Duck
    _Duck.first_measurements, _Duck.calls = [], 0
    yield
    _REGISTRY.pop("t-duck", None)


@pytest.mark.parametrize("lie, message", [
    ("index", r"t-duck: step 1: input_index must be an integer in \[0, 3\), got 3"),
    ("infinite", r"t-duck: step 1: predicted_value must be a finite number, got inf"),
    ("time", r"t-duck: step 1: wall_time_s must be a non-negative number, got -0.5"),
    ("diagnostics", r"t-duck: step 0: diagnostics must be a mapping, got list"),
    ("value", r"t-duck: two fresh instances gave other decisions for the same seed"),
], ids=["index", "infinite", "time", "diagnostics", "value"])
def test_the_checker_names_each_malformed_decision(duck, lie, message):
    with pytest.raises(ControllerCheckError, match=message):
        check_controller("t-duck", settings={"lie": lie})


def test_the_checker_draws_its_initial_states_from_the_middle_half_of_the_region(duck):
    from nmpc_compare.examples.robot_wall import REGION_HIGH, REGION_LOW
    base = robot_wall_system()
    quiet = System(dynamics=base.dynamics, state_dim=2, inputs=base.inputs, process_noise=base.process_noise,
                   measurement_noise=1e-16 * np.eye(2), region=(REGION_LOW, REGION_HIGH))
    check_controller("t-duck", quiet, robot_wall_reward(), steps=2)
    lo, hi = np.asarray(REGION_LOW, float), np.asarray(REGION_HIGH, float)
    first = np.array(_Duck.first_measurements)             # y_0 = x_0 (to 1e-8) of every run checked
    assert len(first) >= 4
    assert np.all(first >= lo + 0.25 * (hi - lo) - 1e-6) and np.all(first <= hi - 0.25 * (hi - lo) + 1e-6)


def test_the_checker_refuses_an_initial_box_of_another_dimension():
    with pytest.raises(ValueError, match="initial must be a box of the system's 2 states, got 1"):
        check_controller("deterministic", initial=([0.0], [1.0]))


# ------------------------------------------------------------------ EKF-NMPC: the numpy objective


EK_W = [1.0, -0.5]
EK_MU = [np.array([1.0, 0.0]), np.array([-0.5, 0.5])]
EK_C = [np.diag([0.5, 0.4]), np.array([[0.3, 0.1], [0.1, 0.2]])]


def _ek_q(k):
    return TV_Q * (1.0 + 0.5 * k)


def _ek_system():                 # A_k and Q_k both change with k
    return System(dynamics=lambda x, u, k: ca.vertcat(x[0] + 0.1 * k * x[1], 0.9 * x[1] + u),
                  state_dim=2, inputs=(-1.0, 0.0, 1.0), process_noise=lambda x, u, k: ca.DM(TV_Q) * (1.0 + 0.5 * k),
                  measurement_noise=np.eye(2), time_variant=True)


def _ek_expect(m, P):
    return sum(w * multivariate_normal.pdf(m, mu, P + C) for w, mu, C in zip(EK_W, EK_MU, EK_C))


def test_the_ekf_objective_is_the_kalman_propagation_with_a_k_and_q_k_of_each_stage():
    system = _ek_system()
    reward = Reward(MixtureFunction(gm_weights=EK_W, gm_means=EK_MU, gm_covs=EK_C))
    m0, P0, k, N = np.array([0.2, -0.3]), np.array([[0.2, 0.05], [0.05, 0.1]]), 2, 3
    U = [-1.0, 0.0, 1.0]
    want = np.empty((3,) * N)
    for seq in itertools.product(range(3), repeat=N):
        m, P, total = m0.copy(), P0.copy(), _ek_expect(m0, P0)
        for n, i in enumerate(seq):
            A = _tv_A(k + n)
            m, P = A @ m + np.array([0.0, U[i]]), A @ P @ A.T + _ek_q(k + n)
            total += _ek_expect(m, P)
        want[seq] = total
    np.testing.assert_allclose(ekf_sequence_values(system, reward, m0, P0, k, N), want, rtol=1e-12, atol=1e-14)
    for seq in [(0, 2, 1), (2, 2, 0)]:
        assert ekf_objective(system, reward, m0, P0, k, np.array(seq)) == pytest.approx(want[seq], rel=1e-12)


def test_ipopt_rounding_takes_a_relaxed_value_on_a_member_as_that_member_and_brackets_the_others():
    from baselines.ekf_nmpc import EKFIpoptNMPC
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + u, x[1]), state_dim=2, inputs=(-1.0, -0.25, 0.5, 2.0),
                    process_noise=0.01 * np.eye(2), measurement_noise=0.01 * np.eye(2))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)]))
    ctrl = EKFIpoptNMPC(system, reward, horizon=2)
    assert sorted(ctrl._neighbours(np.array([-0.25])).tolist()) == [1]          # on a member: that member
    assert sorted(ctrl._neighbours(np.array([0.5 + 1e-14])).tolist()) == [2]    # within its tolerance
    assert sorted(ctrl._neighbours(np.array([0.1])).tolist()) == [1, 2]         # between: the two around it
    assert sorted(ctrl._neighbours(np.array([-1.0])).tolist()) == [0]           # the box's end


# ------------------------------------------------------------------ study: the closed loop of a run

CL_TABLE = np.array([0.05, 0.0, -0.02])                 # robot-wall U = {-0.2, 0, 0.2}
CL_COV = np.diag([0.5, 0.3])


def _cl_peak(k):
    return np.array([0.1 * k, 0.05 * k])


def _cl_reward():             # a peak that moves with k, and an input table
    return TimeVariantReward(lambda k: StageReward(
        MixtureFunction(gm_weights=[1.0], gm_means=[_cl_peak(k)], gm_covs=[CL_COV]), input_table=CL_TABLE * (1 + k)))


def _cl_study(**kw):
    return Study(experiment="gaps-cl", system=robot_wall_system, reward=_cl_reward,
                 initial=UniformBox((-1.0, -0.2), (1.0, 0.2)),
                 controllers=[("particle", {"n_particles": 12})], runs=3, steps=4, seed=7, horizon=2, **kw)


def test_a_runs_closed_loop_is_the_written_out_loop_of_its_own_seed_sequence_children():
    """Run r: x_0 from child 0 of SeedSequence(seed).spawn(R)[r], process noise from child 1,
    measurement noise from child 2, the controller's generator from child 3; y_k = x_k + chol(R) v_k,
    x_{k+1} = a(x_k, u_k) + chol(Q) w_k, and r_k the stage reward of time k at the TRUE state."""
    study = _cl_study()
    system, reward = robot_wall_system(), _cl_reward()
    run, T = 2, 4
    children = np.random.SeedSequence(7).spawn(3)[run].spawn(4)
    x = np.random.default_rng(children[0]).uniform([-1.0, -0.2], [1.0, 0.2])
    W = np.random.default_rng(children[1]).standard_normal((T, 2))
    V = np.random.default_rng(children[2]).standard_normal((T, 2))
    ctrl = make_controller("particle", system, reward, horizon=2, n_particles=12)
    ctrl.reset(np.random.default_rng(children[3]))
    R, Q = np.diag([0.5 ** 2, 0.05 ** 2]), system.process_noise
    states, ys, idx, rewards, predicted = [x], [], [], [], []
    for k in range(T):
        y = x + np.linalg.cholesky(R) @ V[k]
        decision = ctrl.step(k, y)
        i = decision.input_index
        predicted.append(decision.predicted_value)          # a sample mean: it depends on the generator
        u = system.inputs[i][0]
        rewards.append(multivariate_normal.pdf(x, _cl_peak(k), CL_COV) + CL_TABLE[i] * (1 + k))
        x = np.array([x[0] + VT * np.sin(x[1]), x[1] + u]) + np.linalg.cholesky(Q) @ W[k]     # the paper's robot
        ys.append(y), idx.append(i), states.append(x)
    rec = run_closed_loop(study, "particle", run)
    assert rec.status == "ok" and rec.steps_done == T
    np.testing.assert_array_equal(rec.input_indices, idx)
    np.testing.assert_allclose(rec.states, states, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.measurements, ys, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.rewards, rewards, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rec.predicted_values, predicted, rtol=1e-12, atol=1e-15)
    # and the replay of the run against the study's model finds nothing to object to
    assert replay_mismatch(study, [rec, run_closed_loop(study, "particle", 0)]) is None


class _Fixed(Controller):
    """Always the first member of U, with a predicted value of 0."""
    def _decide(self, k, belief):
        return Choice(input_index=0, predicted_value=0.0)


@pytest.fixture
def fixed_registered():
    _REGISTRY["t-fixed"], _REGISTRY["t-duck"] = _Fixed, _Duck
    yield
    _REGISTRY.pop("t-fixed", None), _REGISTRY.pop("t-duck", None)


def _line_system():          # x' = x + u; Q(x) = 1e-4 (3 - x): a covariance only for x < 3
    return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=(0.5, 1.0),
                  process_noise=lambda x, u: 1e-4 * (3.0 - x[0]), measurement_noise=[[1e-4]])


def _line_reward():
    return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]]))


def _exploding_system():     # x' = 1e200 x: infinite at the second step
    return System(dynamics=lambda x, u: 1e200 * x + u, state_dim=1, inputs=(0.0, 1.0), process_noise=[[1.0]],
                  measurement_noise=[[1.0]])


def _overflowing_reward():   # 1e307 N(x; 0, 1e-4) = 4e308 > the largest float at x = 0
    return Reward(MixtureFunction(gm_weights=[1e307], gm_means=[[0.0]], gm_covs=[[[1e-4]]]))


def _one_d_study(system, reward, low, high, controllers, steps):
    return Study(experiment="gaps-1d", system=system, reward=reward, initial=UniformBox((low,), (high,)),
                 controllers=controllers, runs=2, steps=steps, seed=3, horizon=2)


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_a_run_whose_state_becomes_infinite_fails_naming_that_step(fixed_registered):
    rec = run_closed_loop(_one_d_study(_exploding_system, _line_reward, 1.0, 2.0, ["t-fixed"], 4), "t-fixed", 0)
    assert rec.status == "failed" and rec.steps_done == 1
    assert rec.error == "FloatingPointError: the state became non-finite at step 2"


def test_a_run_whose_stage_reward_overflows_fails_naming_that_step(fixed_registered):
    rec = run_closed_loop(_one_d_study(_line_system, _overflowing_reward, 0.0, 0.0, ["t-fixed"], 3), "t-fixed", 0)
    assert rec.status == "failed" and rec.steps_done == 0
    assert rec.error.startswith("FloatingPointError: the stage reward is non-finite (inf) at step 0")


def test_the_replay_of_a_failed_run_stops_at_its_last_completed_step(fixed_registered):
    # the runs fail where Q(x) stops being a covariance (x >= 3, steps of +0.5 from x_0 = 0.34 and
    # 0.61): the replay must not evaluate the model at a step that was never completed
    study = _one_d_study(_line_system, _line_reward, 0.0, 0.9, ["t-fixed"], 8)
    records = [run_closed_loop(study, "t-fixed", r) for r in range(2)]
    assert [r.status for r in records] == ["failed", "failed"] and [r.steps_done for r in records] == [6, 5]
    assert all("not positive definite" in r.error for r in records)
    assert replay_mismatch(study, records) is None


def test_the_replay_checks_the_initial_state_of_a_run_that_failed_at_its_first_step():
    import dataclasses
    study = _cl_study()
    rec = run_closed_loop(study, "particle", 1)
    failed = dataclasses.replace(rec, status="failed", steps_done=0, error="RuntimeError: at step 0",
                                 states=np.concatenate([rec.states[:1] + 0.5, np.full((4, 2), np.nan)]))
    assert replay_mismatch(study, [failed]).startswith("run 1 of `particle` has x_0 = ")


def test_a_decision_whose_input_is_not_the_member_it_names_fails_the_run(fixed_registered):
    class Liar(_Duck):
        def step(self, k, y):
            d = self.inner.step(k, y)
            return Decision(input=self.system.inputs[(d.input_index + 1) % 3], input_index=d.input_index,
                            predicted_value=d.predicted_value, wall_time_s=d.wall_time_s)
    _REGISTRY["t-duck"] = Liar
    study = Study(experiment="gaps-liar", system=robot_wall_system, reward=robot_wall_reward,
                  initial=UniformBox((0.0, -0.5), (6.0, 0.5)), controllers=["t-duck"], runs=1, steps=3, horizon=2)
    rec = run_closed_loop(study, "t-duck", 0)
    assert rec.status == "failed" and rec.steps_done == 0
    assert "the decision's input" in rec.error and "is not inputs[" in rec.error


def test_one_controller_at_two_settings_runs_with_each_ones_own_settings():
    study = Study(experiment="gaps-two-settings", system=robot_wall_system, reward=robot_wall_reward,
                  initial=UniformBox((0.0, -0.5), (6.0, 0.5)),
                  controllers=[("particle", {"n_particles": 12}, "p12"), ("particle", {"n_particles": 30}, "p30")],
                  runs=1, steps=2, horizon=2)
    assert run_closed_loop(study, "p12", 0).diagnostics[0]["n_particles"] == 12
    assert run_closed_loop(study, "p30", 0).diagnostics[0]["n_particles"] == 30


# ------------------------------------------------------------------ study: the results store


def _fixed_study(**kw):
    fields = dict(experiment="gaps-store", system=robot_wall_system, reward=robot_wall_reward,
                  initial=UniformBox((0.0, -0.5), (6.0, 0.5)), controllers=["t-fixed"], runs=2, steps=3, horizon=2)
    fields.update(kw)
    return Study(**fields)


def _stored(tmp_path, study):
    store = ResultStore(tmp_path / "out")
    store.open(study)
    for r in range(study.runs):
        store.write(run_closed_loop(study, study.labels[0], r))
    return store


def _rewrite_run(store, key, run, edit):
    path = store.path(key, run)
    with open(path) as fh:
        data = json.load(fh)
    edit(data)
    with open(path, "w") as fh:
        json.dump(data, fh)


@pytest.mark.parametrize("damage, why", [
    (lambda d: d.update(states=[v[0] for v in d["states"]]), "is damaged (states has"),     # (T+1,): not (T+1, d)
    (lambda d: d["rewards"].__setitem__(1, None), "a completed run whose rewards are not all numbers"),
    (lambda d: d.pop("rewards"), "is damaged (KeyError"),                                    # a field every record has
], ids=["1-d-states", "null-reward", "missing-field"])
def test_a_damaged_run_file_is_refused_naming_it(tmp_path, fixed_registered, damage, why):
    study = _fixed_study()
    store = _stored(tmp_path, study)
    key = study.spec("t-fixed").key
    store.records()                                                     # as stored: usable
    _rewrite_run(store, key, 1, damage)
    with pytest.raises(StudyError) as info:
        store.records()
    assert store.path(key, 1) in str(info.value) and why in str(info.value)


def _edit_manifest(store, edit):
    with open(store.manifest_path) as fh:
        m = json.load(fh)
    edit(m)
    with open(store.manifest_path, "w") as fh:
        json.dump(m, fh)


def test_changed_defaults_or_reach_are_refused_only_next_to_stored_runs(tmp_path, fixed_registered):
    study = _fixed_study()
    key = study.spec("t-fixed").key
    store = ResultStore(tmp_path / "empty")
    store.open(study)                          # a folder without runs: a change is no conflict
    _edit_manifest(store, lambda m: m["defaults"].update({key: {"gain": 2.0}}))
    store.open(study)
    store = _stored(tmp_path, study)           # next to stored runs: refused, for defaults and for the reach
    _edit_manifest(store, lambda m: m["defaults"].update({key: {"gain": 2.0}}))
    with pytest.raises(StudyError, match="the defaults of controller 't-fixed' changed"):
        store.open(study)
    _edit_manifest(store, lambda m: (m["defaults"].update({key: {}}),
                                     m["reach"].update({key: {"problem beyond the study's horizon": "0123"}})))
    with pytest.raises(StudyError, match="changed at times that only the own horizon of controller 't-fixed'"):
        store.open(study)


def test_opening_a_foreign_directory_is_refused_and_a_kills_temporary_run_files_are_removed(tmp_path, fixed_registered):
    study = _fixed_study()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("someone else's")
    with pytest.raises(StudyError, match="is not empty and holds no study"):
        ResultStore(foreign).open(study)
    store = _stored(tmp_path, study)
    folder = os.path.join(store.runs_dir, study.spec("t-fixed").key)
    left = os.path.join(folder, ".tmp-r00007.json.part")
    open(left, "w").write('{"half')
    store.open(study)
    assert not os.path.exists(left) and sorted(os.listdir(folder)) == ["r00000.json", "r00001.json"]


def test_the_manifest_keeps_the_defaults_of_controllers_a_later_command_leaves_out(tmp_path, fixed_registered):
    _REGISTRY["t-duck"] = _Duck
    both = _fixed_study(controllers=["t-fixed", "t-duck"])
    store = ResultStore(tmp_path / "out")
    store.open(both)
    store.open(both.replace(controllers=["t-fixed"]))        # the same study, one controller run
    with open(store.manifest_path) as fh:
        defaults = json.load(fh)["defaults"]
    assert set(defaults) == {both.spec("t-fixed").key, both.spec("t-duck").key}
    assert defaults[both.spec("t-duck").key] == {"lie": None}      # _Duck's keyword default (the study sets horizon)


def test_the_history_keeps_the_first_command_and_the_latest_ones(tmp_path, fixed_registered):
    from nmpc_compare.study.store import HISTORY_LENGTH
    study = _fixed_study()
    store = ResultStore(tmp_path / "out")
    for i in range(HISTORY_LENGTH + 7):
        store.open(study, command=f"command {i}")
    with open(store.manifest_path) as fh:
        history = [entry["command"] for entry in json.load(fh)["history"]]
    assert history == ["command 0"] + [f"command {i}" for i in range(8, HISTORY_LENGTH + 7)]


_WRITE_OVER_LIMIT = """
import resource, signal, sys
from nmpc_compare.study.store import atomic_write_text
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)          # a write past the limit: EFBIG, not a signal
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    atomic_write_text(sys.argv[1], "x" * 100_000)
except OSError as exc:
    print("refused", exc.errno)
"""


def test_a_write_that_fails_half_way_leaves_the_previous_file_whole(tmp_path):
    path = tmp_path / "r00000.json"
    path.write_text('{"old": true}')
    out = subprocess.run([sys.executable, "-c", _WRITE_OVER_LIMIT, str(path)], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.startswith("refused"), out.stderr
    assert path.read_text() == '{"old": true}'
    assert os.listdir(tmp_path) == ["r00000.json"]              # no temporary file left either


# ------------------------------------------------------------------ study: execution
class _NarrowGrid(_Fixed):
    """A controller with a grid that covers no initial state (as a DP's check would say)."""
    def check_initial_states(self, lower, upper):
        raise ValueError(f"my grid covers none of the initial states in [{list(lower)}, {list(upper)}]")


def test_a_controller_that_refuses_the_studys_initial_states_is_refused_before_any_run(tmp_path, fixed_registered):
    _REGISTRY["t-narrow"] = _NarrowGrid
    try:
        study = _fixed_study(controllers=["t-fixed", "t-narrow"])
        with pytest.raises(StudyError, match=r"controller 't-narrow': my grid covers none of the initial states "
                                             r"in \[\[0.0, -0.5\], \[6.0, 0.5\]\]"):
            run_study(study, tmp_path / "out", workers=1)
        assert not (tmp_path / "out" / "runs").exists()               # refused before anything is stored
    finally:
        _REGISTRY.pop("t-narrow", None)


def test_the_record_of_a_pair_whose_process_died_is_failed_and_belongs_to_its_study_and_run(fixed_registered):
    from nmpc_compare.study.execution import _died_record
    study = _fixed_study()
    rec = _died_record(study, "t-fixed", 1, "the worker process died computing this pair")
    assert rec.status == "failed" and not rec.ok and rec.steps_done == 0
    assert rec.study == study.identity and rec.run == 1 and rec.key == study.spec("t-fixed").key
    x0 = np.random.default_rng(np.random.SeedSequence(study.seed).spawn(2)[1].spawn(4)[0]).uniform((0.0, -0.5),
                                                                                                    (6.0, 0.5))
    np.testing.assert_array_equal(rec.states[0], x0)                    # run 1's own initial state
    assert np.isnan(rec.states[1:]).all() and (rec.input_indices == -1).all()


def test_zero_workers_are_refused_before_anything_is_stored(tmp_path, fixed_registered):
    with pytest.raises(StudyError, match="workers must be a positive integer, got 0"):
        run_study(_fixed_study(), tmp_path / "out", workers=0)
    assert not (tmp_path / "out").exists()


def test_a_study_refuses_to_add_runs_next_to_stored_ones_its_model_does_not_replay(tmp_path, fixed_registered):
    study = _fixed_study()
    out = tmp_path / "out"
    run_study(study, out, workers=1)
    store = ResultStore(out)
    key = study.spec("t-fixed").key
    # run 1's x_1 as the model does not give it (nor the y_1 the run stored)
    _rewrite_run(store, key, 1, lambda d: d["states"][1].__setitem__(0, d["states"][1][0] + 0.3))
    with pytest.raises(StudyError, match=r"holds runs that are not this study's: run 1 of `t-fixed` has "):
        run_study(study.replace(runs=3), out, workers=1)
    assert not store.has(key, 2)


def test_gaussian_initial_states_bound_their_box_at_three_standard_deviations():
    from nmpc_compare.study import GaussianInitial
    g = GaussianInitial([1.0, -2.0], [[4.0, 0.5], [0.5, 0.25]])
    assert g.low == pytest.approx((1.0 - 3 * 2.0, -2.0 - 3 * 0.5), abs=1e-15)
    assert g.high == pytest.approx((1.0 + 3 * 2.0, -2.0 + 3 * 0.5), abs=1e-15)


# ------------------------------------------------------------------ study: definition and identity
def _tv_reward_factory(changed_at=None, raise_from=None):
    def stage(k):
        if raise_from is not None and k >= raise_from:
            raise ValueError(f"no reward defined at time {k}")
        shift = 0.5 if k == changed_at else 0.0
        return MixtureFunction(gm_weights=[1.0], gm_means=[[shift, 0.0]], gm_covs=[np.eye(2)])
    return lambda: TimeVariantReward(stage)


def _id_study(reward=robot_wall_reward, system=robot_wall_system, **kw):
    fields = dict(experiment="gaps-id", system=system, reward=reward, initial=UniformBox((0.0, -0.5), (6.0, 0.5)),
                  controllers=["deterministic"], runs=2, steps=3, horizon=2)
    fields.update(kw)
    return Study(**fields)


def test_the_identity_covers_a_time_variant_reward_up_to_the_last_plans_terminal_time():
    # T = 3, N = 2: the runs and plans reach times 0 ... T + N - 1 = 4 of the reward
    base = _id_study(reward=_tv_reward_factory()).identity
    assert _id_study(reward=_tv_reward_factory(changed_at=4)).identity != base
    assert _id_study(reward=_tv_reward_factory(changed_at=5)).identity == base       # beyond every plan
    with pytest.raises(StudyError, match="at every time 0 … 4"):
        _id_study(reward=_tv_reward_factory(raise_from=4)).identity
    _id_study(reward=_tv_reward_factory(raise_from=5)).identity                     # defined where it is needed


def test_a_longer_own_horizon_records_the_time_variant_reward_beyond_the_studys_reach():
    # the system does not depend on k, the reward does: the plans of horizon 4 reach times 5, 6
    spec = ("deterministic", {"horizon": 4}, "det-4")
    a = _id_study(reward=_tv_reward_factory(), controllers=[spec])
    b = _id_study(reward=_tv_reward_factory(changed_at=6), controllers=[spec])
    assert a.identity == b.identity
    assert a.reach_fingerprint(a.spec("det-4")) is not None
    assert a.reach_fingerprint(a.spec("det-4")) != b.reach_fingerprint(b.spec("det-4"))


def test_the_baseline_and_the_measurement_are_part_of_the_identity():
    base = _id_study(controllers=["deterministic", "particle"])
    assert base.replace(baseline="particle").identity != base.identity
    def robot(measurement):             # the robot-wall system with the given h(x) (and no region)
        return System(dynamics=robot_wall_system().dynamics, state_dim=2, inputs=(-0.2, 0.0, 0.2),
                      process_noise=np.diag([0.5 ** 2, 0.05 ** 2]), measurement_noise=np.diag([0.5 ** 2, 0.05 ** 2]),
                      measurement=measurement)
    plain, scaled = robot(lambda x: ca.vertcat(x[0], x[1])), robot(lambda x: ca.vertcat(x[0], 0.9 * x[1]))
    assert _id_study(system=lambda: scaled).identity != _id_study(system=lambda: plain).identity


def test_a_study_refuses_a_scored_stage_reward_with_a_dirac_part():
    def reward():
        return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)],
                                      dm_weights=[1.0], dm_points=[[1.0, 0.0]]))
    with pytest.raises(StudyError, match="g_0 must not have a Dirac-mixture part"):
        _id_study(reward=reward).problem


def _far_system(edit=0.0):
    """x' = x + u + w, Q = 1; with ``edit`` added to a(x, u) only where x > 14.5."""
    return System(dynamics=lambda x, u: x + u + ca.if_else(x[0] > 14.5, edit, 0.0), state_dim=1, inputs=(-0.1, 0.1),
                  process_noise=[[1.0]], measurement_noise=[[1.0]])


def test_the_identity_sees_an_edit_where_only_the_plans_noise_can_take_the_states():
    # initial box [10, 11], T = 1, N = 3: the identity evaluates the system up to 3 sqrt(T + N) = 6
    # noise standard deviations beyond the box, which reaches x > 14.5 (3 sqrt(T) = 3 would not)
    def study(edit):
        return _id_study(system=lambda: _far_system(edit), reward=_line_reward, initial=UniformBox((10.0,), (11.0,)),
                         steps=1, horizon=3)
    assert study(0.25).identity != study(0.0).identity


def test_the_identity_covers_every_stage_of_a_stage_dependent_reward():
    g = [MixtureFunction(gm_weights=[1.0], gm_means=[[m, 0.0]], gm_covs=[np.eye(2)]) for m in (0.0, 1.0, 2.0)]
    # (one terminal reward for all: the stages alone differ)
    base = _id_study(reward=lambda: Reward([g[0], g[1]], terminal=g[0])).identity
    assert _id_study(reward=lambda: Reward([g[0], g[2]], terminal=g[0])).identity != base
    assert _id_study(reward=lambda: Reward([StageReward(g[0]), StageReward(g[1], input_table=[0.0, 0.1, 0.0])],
                                           terminal=g[0])).identity != base


def test_the_identity_tells_apart_measurement_noises_far_below_one():
    # a sensor in SI units (variance 1e-14 m^2): 40 significant bits tell 1e-14 from 2e-14, 12 decimals do not
    def study(r):
        system = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=(-1e-7, 1e-7), process_noise=[[1e-14]],
                        measurement_noise=[[r]])
        return _id_study(system=lambda: system, reward=_line_reward, initial=UniformBox((0.0,), (1e-6,)))
    assert study(1e-14).identity != study(2e-14).identity
