"""The EKF baselines' objective on beliefs that are thin along a direction (nearly singular
covariances, from 3-D on): against exact Kalman values written out here. The cofactor inverse
and determinant it used lost every digit there (an audit: 28 % off, and the wrong input)."""

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import MixtureFunction, Reward, System, make_controller


def normal_pdf(x, m, S):
    """N(x; m, S) through numpy's LU solve and slogdet."""
    diff = np.asarray(x, float) - np.asarray(m, float)
    sign, logdet = np.linalg.slogdet(S)
    assert sign > 0
    return float(np.exp(-0.5 * (diff @ np.linalg.solve(S, diff) + logdet + len(diff) * np.log(2 * np.pi))))


def expected(g, m, P):
    """E{g(x)}, x ~ N(m, P): Gaussian parts v N(m; n, P + D), Dirac parts v N(p; m, P)."""
    return (sum(v * normal_pdf(m, n, P + D) for v, n, D in zip(g.gm_weights, g.gm_means, g.gm_covs))
            + sum(v * normal_pdf(p, m, P) for v, p in zip(g.dm_weights, g.dm_points)))


@pytest.mark.parametrize("d, eps", [(3, 1e-6), (3, 1e-8), (4, 1e-7)])
def test_the_objective_of_a_thin_belief_is_the_exact_kalman_value(d, eps):
    A = np.eye(d) + 0.1 * np.eye(d, k=1)
    B = np.zeros(d)
    B[-1] = 0.5
    Q = 0.1 * np.eye(d)
    g = MixtureFunction(gm_weights=[1.0], gm_means=[np.ones(d)], gm_covs=[np.eye(d)],
                        dm_weights=[0.3], dm_points=[np.full(d, 0.5)])
    R = np.ones((d, d)) + eps * np.eye(d)          # condition number about d / eps
    Ad, Bd = ca.DM(A), ca.DM(B)
    system = System(dynamics=lambda x, u: ca.mtimes(Ad, x) + Bd * u, state_dim=d, inputs=[-1.0, 0.0, 1.0],
                    process_noise=Q, measurement_noise=R)
    y = np.full(d, 0.2)          # the Dirac at 0.5 lies along the belief's wide direction
    for name in ("ekf-bonmin", "ekf-ipopt"):
        ctrl = make_controller(name, system, Reward(g), horizon=1, estimator="measurement")
        for i, u in enumerate([-1.0, 0.0, 1.0]):
            exact = expected(g, y, R) + expected(g, A @ y + B * u, A @ R @ A.T + Q)
            assert ctrl.objective(0, y, R, [i]) == pytest.approx(exact, rel=1e-7), (name, i)


def test_a_thin_belief_gets_the_exactly_best_input():
    """Noise along one direction g (Q and R = 0.1 g g^T + 1e-9 I); the terminal reward a Gaussian
    bump at -g and a Dirac at +g, weighted so that u = +1 is exactly 0.4 % better than u = -1."""
    gdir = np.ones(3) / np.sqrt(3)
    Q = R = 0.1 * np.outer(gdir, gdir) + 1e-9 * np.eye(3)
    Bd = ca.DM(gdir)
    system = System(dynamics=lambda x, u: x + Bd * u, state_dim=3, inputs=[-1.0, 0.0, 1.0], process_noise=Q,
                    measurement_noise=R)
    y, P1 = np.zeros(3), R + Q
    bump = MixtureFunction(gm_weights=[1.0], gm_means=[-gdir], gm_covs=[np.eye(3)])
    dirac = MixtureFunction(dm_weights=[1.0], dm_points=[gdir])
    a = {u: expected(bump, y + gdir * u, P1) for u in (-1.0, 1.0)}
    b = {u: expected(dirac, y + gdir * u, P1) for u in (-1.0, 1.0)}
    w = (1.004 * a[-1.0] - a[1.0]) / (b[1.0] - 1.004 * b[-1.0])
    stage = MixtureFunction(gm_weights=[1e-3], gm_means=[np.zeros(3)], gm_covs=[np.eye(3)])
    terminal = MixtureFunction(gm_weights=[1.0], gm_means=[-gdir], gm_covs=[np.eye(3)], dm_weights=[w],
                               dm_points=[gdir])
    exact = [expected(stage, y, R) + expected(terminal, y + gdir * u, P1) for u in (-1.0, 0.0, 1.0)]
    assert np.argmax(exact) == 2 and exact[2] / exact[0] == pytest.approx(1.004, rel=1e-4)
    for name in ("ekf-bonmin", "ekf-ipopt"):
        ctrl = make_controller(name, system, Reward(stage, terminal=terminal), horizon=1, estimator="measurement",
                               starts=4)
        ctrl.reset(np.random.default_rng(0))
        decision = ctrl.step(0, y)
        assert decision.input_index == 2, name
        assert decision.predicted_value == pytest.approx(exact[2], rel=1e-7), name
