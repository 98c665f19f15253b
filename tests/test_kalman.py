"""The filterpy EKF/UKF adapters against plain numpy filters written here, independently.

The reference filters below use hand-written models (no CasADi, no filterpy) and the textbook
equations; the adapters must reproduce them at 1e-10 over multi-step runs.
"""

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import cholesky

from nmpc_compare import System
from nmpc_compare.examples.robot_wall import robot_wall_system
from nmpc_compare.kalman import EKFEstimator, UKFEstimator

TOL = 1e-10


# ------------------------------------------------------------------ hand-written models
class RobotModel:
    """x' = (x + sin(alpha), alpha + u), Q, R of the paper; y = x + v."""

    Q = np.diag([0.5 ** 2, 0.05 ** 2])
    R = np.diag([0.5 ** 2, 0.05 ** 2])

    @staticmethod
    def a(x, u, k):
        return np.array([x[0] + np.sin(x[1]), x[1] + u[0]])

    @staticmethod
    def A(x, u, k):
        return np.array([[1.0, np.cos(x[1])], [0.0, 1.0]])

    def q(self, x, u, k):
        return self.Q

    @staticmethod
    def h(x, k):
        return np.array(x, dtype=float)

    @staticmethod
    def H(x, k):
        return np.eye(2)


class GeneralModel:
    """Time-variant linear dynamics, state-dependent noise, nonlinear h with p = 3 != d = 2."""

    R = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.01]])

    @staticmethod
    def a(x, u, k):
        return np.array([0.9 * x[0] + 0.2 * x[1] + 0.05 * k, -0.1 * x[0] + 0.95 * x[1] + u[0]])

    @staticmethod
    def A(x, u, k):
        return np.array([[0.9, 0.2], [-0.1, 0.95]])

    @staticmethod
    def q(x, u, k):
        return np.array([[0.02 + 0.01 * x[0] ** 2, 0.005], [0.005, 0.03 + 0.02 * u[0] ** 2]])

    @staticmethod
    def h(x, k):
        return np.array([x[0] + 0.5 * x[1], np.sin(x[1]), 0.1 * x[0] ** 2 + 0.01 * k])

    @staticmethod
    def H(x, k):
        return np.array([[1.0, 0.5], [0.0, np.cos(x[1])], [0.2 * x[0], 0.0]])


def general_system() -> System:
    return System(
        dynamics=lambda x, u, k: ca.vertcat(0.9 * x[0] + 0.2 * x[1] + 0.05 * k, -0.1 * x[0] + 0.95 * x[1] + u),
        state_dim=2, inputs=(-0.5, 0.0, 0.5),
        process_noise=lambda x, u: ca.vertcat(ca.horzcat(0.02 + 0.01 * x[0] ** 2, 0.005),
                                              ca.horzcat(0.005, 0.03 + 0.02 * u ** 2)),
        measurement_noise=GeneralModel.R,
        measurement=lambda x, k: ca.vertcat(x[0] + 0.5 * x[1], ca.sin(x[1]), 0.1 * x[0] ** 2 + 0.01 * k),
        time_variant=True)


LIN_F = np.array([[1.0, 0.3], [-0.2, 0.9]])
LIN_B = np.array([0.1, 1.0])
LIN_C = np.array([[1.0, -0.4]])
LIN_Q = np.array([[0.05, 0.01], [0.01, 0.02]])
LIN_R = np.array([[0.1]])


def linear_system() -> System:
    """x' = F x + B u + w, y = C x + v (p = 1)."""
    F, B, C = (ca.DM(M) for M in (LIN_F, LIN_B, LIN_C))
    return System(dynamics=lambda x, u: ca.mtimes(F, x) + B * u, state_dim=2, inputs=(-1.0, 0.0, 1.0),
                  process_noise=LIN_Q, measurement_noise=LIN_R,
                  measurement=lambda x: ca.mtimes(C, x))


# ------------------------------------------------------------------ reference filters
def _start(model, prior, y0):
    """The filters' state before the first update: N(y_0, R) without a prior (identity h)."""
    if prior is None:
        return y0.copy(), model.R.copy()
    return prior[0].copy(), prior[1].copy()


def ekf_reference(model, prior, ys, us):
    """Textbook EKF; prior None means N(y_0, R) at k = 0 (identity h)."""
    out = []
    for k, y in enumerate(ys):
        if k == 0:
            m, P = _start(model, prior, y)
        if k > 0 or prior is not None:
            H = model.H(m, k)
            S = H @ P @ H.T + model.R
            K = P @ H.T @ np.linalg.inv(S)
            m = m + K @ (y - model.h(m, k))
            P = (np.eye(len(m)) - K @ H) @ P
            P = 0.5 * (P + P.T)
        out.append((m.copy(), P.copy()))
        u = us[k]
        A = model.A(m, u, k)
        Q = model.q(m, u, k)
        m, P = model.a(m, u, k), A @ P @ A.T + Q
    return out


def merwe(n, alpha, beta, kappa):
    lam = alpha ** 2 * (n + kappa) - n
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = lam / (n + lam) + 1 - alpha ** 2 + beta
    return lam, wm, wc


def sigma_points(m, P, lam):
    n = len(m)
    U = cholesky((n + lam) * P)          # upper factor: rows are the offsets
    return np.vstack([m, m + U, m - U])


def ukf_reference(model, prior, ys, us, alpha=1.0, beta=2.0, kappa=0.0):
    out = []
    n = 2
    lam, wm, wc = merwe(n, alpha, beta, kappa)
    for k, y in enumerate(ys):
        if k == 0:
            m, P = _start(model, prior, y)
        if k > 0 or prior is not None:
            X = sigma_points(m, P, lam)
            Z = np.array([model.h(x, k) for x in X])
            zp = wm @ Z
            dz, dx = Z - zp, X - m
            S = np.einsum("i,ij,ik->jk", wc, dz, dz) + model.R
            Pxz = np.einsum("i,ij,ik->jk", wc, dx, dz)
            K = Pxz @ np.linalg.inv(S)
            m = m + K @ (y - zp)
            P = P - K @ S @ K.T
            P = 0.5 * (P + P.T)
        out.append((m.copy(), P.copy()))
        u = us[k]
        X = sigma_points(m, P, lam)
        Xf = np.array([model.a(x, u, k) for x in X])
        mf = wm @ Xf
        d = Xf - mf
        P = np.einsum("i,ij,ik->jk", wc, d, d) + model.q(m, u, k)
        m = mf
    return out


def kalman_reference(prior, ys, us):
    """The exact Kalman filter of the linear system (standard form)."""
    m, P = prior[0].copy(), prior[1].copy()
    out = []
    for k, y in enumerate(ys):
        S = LIN_C @ P @ LIN_C.T + LIN_R
        K = P @ LIN_C.T @ np.linalg.inv(S)
        m = m + K @ (y - LIN_C @ m)
        P = P - K @ S @ K.T
        out.append((m.copy(), P.copy()))
        m, P = LIN_F @ m + LIN_B * us[k][0], LIN_F @ P @ LIN_F.T + LIN_Q
    return out


# ------------------------------------------------------------------ helpers
def simulate(system, x0, steps, seed):
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, dtype=float)
    ys, us = [], []
    for k in range(steps):
        ys.append(system.simulate_measurement(x, k, rng.standard_normal(system.measurement_dim)))
        u = system.inputs[rng.integers(system.n_inputs)]
        us.append(u)
        x = system.simulate_step(x, u, k, rng.standard_normal(system.state_dim))
    return ys, us


def run_adapter(est, ys, us, seed=0):
    est.reset(np.random.default_rng(seed))
    out = []
    for k, (y, u) in enumerate(zip(ys, us)):
        b = est.update(k, y)
        assert b.means.shape == (1, est.system.state_dim)
        assert b.covs.shape == (1, est.system.state_dim, est.system.state_dim)
        assert b.weights.tolist() == [1.0]
        out.append((b.means[0].copy(), b.covs[0].copy()))
        est.applied(k, u)
    return out


def assert_runs_equal(got, want, tol):
    assert len(got) == len(want)
    for k, ((m1, P1), (m2, P2)) in enumerate(zip(got, want)):
        np.testing.assert_allclose(m1, m2, rtol=0, atol=tol, err_msg=f"mean at step {k}")
        np.testing.assert_allclose(P1, P2, rtol=0, atol=tol, err_msg=f"covariance at step {k}")


# ------------------------------------------------------------------ the tests
STEPS = 25


def test_ekf_robot_matches_reference():
    sysm = robot_wall_system()
    ys, us = simulate(sysm, [2.0, 0.3], STEPS, seed=1)
    assert_runs_equal(run_adapter(EKFEstimator(sysm), ys, us), ekf_reference(RobotModel(), None, ys, us), TOL)


def test_ukf_robot_matches_reference():
    sysm = robot_wall_system()
    ys, us = simulate(sysm, [2.0, 0.3], STEPS, seed=2)
    for alpha, beta, kappa in [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0)]:
        got = run_adapter(UKFEstimator(sysm, alpha=alpha, beta=beta, kappa=kappa), ys, us)
        assert_runs_equal(got, ukf_reference(RobotModel(), None, ys, us, alpha, beta, kappa), TOL)


def test_filters_general_measurement_state_dependent_noise():
    sysm = general_system()
    prior = (np.array([0.5, -0.2]), np.array([[0.3, 0.05], [0.05, 0.2]]))
    ys, us = simulate(sysm, [0.7, -0.1], STEPS, seed=3)
    ekf = EKFEstimator(sysm, initial_mean=prior[0], initial_cov=prior[1])
    assert_runs_equal(run_adapter(ekf, ys, us), ekf_reference(GeneralModel(), prior, ys, us), TOL)
    ukf = UKFEstimator(sysm, initial_mean=prior[0], initial_cov=prior[1])
    assert_runs_equal(run_adapter(ukf, ys, us), ukf_reference(GeneralModel(), prior, ys, us), TOL)


def test_filters_on_linear_system_equal_exact_kalman_filter():
    sysm = linear_system()
    prior = (np.array([1.0, -1.0]), np.array([[0.5, 0.1], [0.1, 0.4]]))
    ys, us = simulate(sysm, [1.2, -0.8], STEPS, seed=4)
    exact = kalman_reference(prior, ys, us)
    for est in (EKFEstimator(sysm, initial_mean=prior[0], initial_cov=prior[1]),
                UKFEstimator(sysm, initial_mean=prior[0], initial_cov=prior[1]),
                UKFEstimator(sysm, alpha=0.3, kappa=1.0, initial_mean=prior[0], initial_cov=prior[1])):
        assert_runs_equal(run_adapter(est, ys, us), exact, 1e-8)


def test_the_nonlinear_model_is_used_not_F_x():
    # one prediction from a mean with alpha far from 0: a(m) differs from A m
    sysm = robot_wall_system()
    est = EKFEstimator(sysm)
    est.reset(np.random.default_rng(0))
    est.update(0, np.array([2.0, 1.0]))
    est.applied(0, np.array([0.2]))
    b = est.update(1, np.array([2.0 + np.sin(1.0), 1.2]))
    # the innovation is zero exactly when the prediction is x + sin(alpha): the mean stays there
    np.testing.assert_allclose(b.means[0], [2.0 + np.sin(1.0), 1.2], atol=1e-12)


def test_initialisation_and_reset():
    sysm = robot_wall_system()
    ys, us = simulate(sysm, [3.0, 0.0], 6, seed=5)
    for est in (EKFEstimator(sysm), UKFEstimator(sysm)):
        first = run_adapter(est, ys, us)
        np.testing.assert_array_equal(first[0][0], ys[0])
        np.testing.assert_array_equal(first[0][1], sysm.measurement_noise)
        again = run_adapter(est, ys, us)           # reset clears the filter state
        assert_runs_equal(again, first, 0.0)
    cov0 = np.diag([1.0, 0.1])
    est = EKFEstimator(sysm, initial_cov=cov0)
    est.reset()
    b = est.update(0, ys[0])
    np.testing.assert_array_equal(b.covs[0], cov0)


def test_bad_use_is_refused():
    sysm = robot_wall_system()
    with pytest.raises(ValueError, match="needs a prior"):
        EKFEstimator(general_system())
    with pytest.raises(ValueError, match="needs a prior"):
        UKFEstimator(linear_system())
    with pytest.raises(ValueError, match="initial_cov"):
        EKFEstimator(sysm, initial_mean=[0.0, 0.0])
    with pytest.raises(ValueError, match="initial_cov"):
        EKFEstimator(sysm, initial_mean=[0.0, 0.0], initial_cov=[[1.0, 0.0], [0.0, -1.0]])
    with pytest.raises(ValueError, match="alpha"):
        UKFEstimator(sysm, alpha=0.0)
    with pytest.raises(TypeError):
        UKFEstimator(sysm, lambda_=1.0)
    est = EKFEstimator(sysm)
    est.reset()
    with pytest.raises(ValueError, match="y"):
        est.update(0, np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="y"):
        est.update(0, np.array([1.0, 0.0, 0.0]))
    est.update(0, np.array([1.0, 0.0]))
    with pytest.raises(RuntimeError, match="out of order"):
        est.update(1, np.array([1.0, 0.0]))
    est.applied(0, np.array([0.2]))
    with pytest.raises(RuntimeError, match="without a preceding"):
        est.applied(1, np.array([0.2]))


@pytest.mark.parametrize("estimator", ["ekf", "ukf"])
def test_a_controller_with_a_filter_refuses_steps_out_of_order_in_its_own_terms(estimator):
    """New-user review L5: with a filter, step(0), step(0) raised the estimator's internal
    "update(0) out of order; ... call applied(j, u)"; the controller says which step it expected.
    A memoryless belief (the paper's N(y, R)) may be asked for any k: the same decision for the
    same measurement, as a fresh controller gives (a policy evaluated on a grid of y, say)."""
    from nmpc_compare import make_controller
    from nmpc_compare.examples.robot_wall import robot_wall_reward
    system, reward = robot_wall_system(), robot_wall_reward()
    c = make_controller("stochastic-tree", system, reward, horizon=2, estimator=estimator)
    c.reset(0)
    c.step(0, [1.0, 0.1])
    for k in (0, 2):
        with pytest.raises(ValueError, match=r"step\(%d\) out of order: .* after step\(0\) the run's next step is "
                                             r"step\(1\); call reset\(rng\) to start a new run" % k):
            c.step(k, [1.0, 0.1])
    c.step(1, [1.2, 0.1])
    c.reset(0)
    c.step(5, [1.0, 0.1])                     # a run may start at any step
    plain = make_controller("stochastic-tree", system, reward, horizon=2)
    plain.reset(0)
    got = [plain.step(k, [1.0, 0.1]).input_index for k in (0, 0, 7, 3)]
    fresh = make_controller("stochastic-tree", system, reward, horizon=2)
    fresh.reset(0)
    assert got == [fresh.step(0, [1.0, 0.1]).input_index] * 4
