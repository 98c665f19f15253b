"""Defects found in review, each with the check that would have caught it."""

from concurrent.futures import ThreadPoolExecutor

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal as mvn

from nmpc_compare import FixedGrid, GaussianMixture, MixtureFunction, Reward, System, kernels, make_controller
from nmpc_compare.controllers import DynamicProgrammingController, build_value_function
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from nmpc_compare.study import load_experiment, run_closed_loop

REWARD = robot_wall_reward()
R = np.diag([0.25, 0.0025])


def _dyn(x, u):
    return ca.vertcat(x[0] + ca.sin(x[1]), x[1] + u)


def test_runs_in_threads_equal_serial_runs():
    # A Dask worker runs tasks in several threads; each must get its own controller.
    study = load_experiment("robot-wall").replace(runs=8, steps=10, horizon=2,
                                                  controllers=["deterministic", ("particle", {"n_particles": 100})])
    serial = [run_closed_loop(study, "particle", r).input_indices.tolist() for r in range(8)]
    with ThreadPoolExecutor(4) as ex:
        threaded = [f.result().input_indices.tolist()
                    for f in [ex.submit(run_closed_loop, study, "particle", r) for r in range(8)]]
    assert threaded == serial


def test_value_function_fingerprint_covers_the_terminal_dirac_part():
    s = robot_wall_system()
    grid = FixedGrid.box(s.region[0], s.region[1], [12, 20])
    g = REWARD.terminal
    ra = Reward(g, terminal=g + MixtureFunction(dm_weights=[0.0], dm_points=[[3.0, 0.0]]))
    rb = Reward(g, terminal=g + MixtureFunction(dm_weights=[50.0], dm_points=[[3.0, 0.0]]))
    vf = build_value_function(s, ra, 3, grid)
    with pytest.raises(ValueError, match="another reward"):
        DynamicProgrammingController(s, rb, horizon=3, grid=grid, value_function=vf)


def test_indefinite_state_dependent_noise_is_refused_not_a_silent_nan():
    s = System(_dyn, 2, [-0.2, 0.0, 0.2], lambda x, u: ca.diag(ca.vertcat(0.25 * (1 - x[1] ** 2), 0.0025)), R)
    for name in ("stochastic-tree", "particle"):
        c = make_controller(name, s, REWARD, horizon=2)
        c.reset(0)
        with pytest.raises(ValueError, match="process_noise.*not positive definite at x="):
            c.step(0, np.array([2.0, 1.3]))


def test_shared_covariance_kernel_keeps_precision_far_from_the_origin():
    rng = np.random.default_rng(0)
    q = 1e-4 * np.eye(2)
    for offset in (0.0, 1e3, 1e5):
        pts = offset + rng.normal(size=(50, 2)) * 0.02
        w = rng.normal(size=(50, 1))
        means = offset + rng.normal(size=(7, 2)) * 0.02
        ref = np.array([[sum(w[i, 0] * mvn(m, q).pdf(pts[i]) for i in range(50))] for m in means])
        got = kernels.SharedCovarianceKernel(pts, w, q)(means)
        np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-12 * np.abs(ref).max())


def _reference_values(ctrl, belief):
    """V(u) and the grid mass of the DP online step with scipy and loops (independent of kernels)."""
    sysm, pl = ctrl.system, ctrl.placement
    J1, st = ctrl.value_function.J(1), ctrl.reward.stage(0)
    now = sum(wi * sum(v * mvn(n, D + C).pdf(mi) for v, n, D in
                       zip(st.state.gm_weights, st.state.gm_means, st.state.gm_covs))
              for wi, mi, C in zip(belief.weights, belief.means, belief.covs))
    ev, V = np.linalg.eigh(belief.cov())
    if pl.rule == "grid":      # equally spaced within +-spread, equal quadrature weights
        ax = np.linspace(-pl.spread, pl.spread, pl.points_per_axis)
        aw = np.ones_like(ax)
    else:                      # Gauss-Hermite nodes; weight / standard normal density = omega
        ax, aw = np.polynomial.hermite_e.hermegauss(pl.points_per_axis)
        aw = aw / np.exp(-0.5 * ax ** 2)
    Z = np.array([[a, b] for a in ax for b in ax])
    omega = np.array([wa * wb for wa in aw for wb in aw])
    P = belief.mean() + Z @ (V * np.sqrt(ev)).T
    f = np.array([sum(wi * mvn(mi, C).pdf(p) for wi, mi, C in zip(belief.weights, belief.means, belief.covs))
                  for p in P])
    pw = omega * f / (omega * f).sum()
    values, mass = [], []
    for u in sysm.inputs:
        tot = ms = 0.0
        for wl, p in zip(pw, P):
            a, qp = sysm.mean_next(p, u), sysm.process_cov(p, u)
            e = sum(v * mvn(n, D + qp).pdf(a) for v, n, D in zip(J1.gm_weights, J1.gm_means, J1.gm_covs))
            kk = mvn(a, qp).pdf(J1.dm_points)
            tot += wl * (e + kk @ J1.dm_weights)
            ms += wl * (kk[-ctrl.grid.n_points:] @ ctrl.grid.weights)
        values.append(now + tot)
        mass.append(ms)
    return np.array(values), np.array(mass)


@pytest.mark.parametrize("noise, path", [
    (np.diag([0.25, 0.0025]), kernels.SeparableGridKernel),                 # diagonal constant Q
    (np.array([[0.25, 0.02], [0.02, 0.0025]]), kernels.SharedCovarianceKernel),   # full constant Q
    (lambda x, u: ca.diag(ca.vertcat(0.25 * (1 + 0.1 * x[1] ** 2), 0.0025)), None),   # state-dependent
])
@pytest.mark.parametrize("placement", ["gauss-hermite", "grid"])
def test_every_dp_path_against_an_independent_reference(noise, path, placement):
    s = System(_dyn, 2, [-0.2, 0.0, 0.2], noise, R, region=(np.array([-3.0, -1.6]), np.array([9.0, 1.6])))
    ctrl = make_controller("stochastic-dp", s, REWARD, horizon=3, grid=(s.region[0], s.region[1], [25, 25]),
                           placement=placement)
    assert (ctrl._fast is not None) == (path is not None)
    if path is not None:       # the grid kernel the constant-noise path chose
        assert [type(p) for p in ctrl._fast._parts] == [path]
    beliefs = [GaussianMixture.gaussian([2.0, 0.3], R),
               GaussianMixture([0.3, 0.7], [[2.0, 0.3], [3.0, -0.1]], [R, [[0.3, 0.01], [0.01, 0.004]]])]
    for b in beliefs:
        v, m = ctrl.input_values(0, b)
        rv, rm = _reference_values(ctrl, b)
        np.testing.assert_allclose(v, rv, rtol=1e-10)
        np.testing.assert_allclose(m, rm, rtol=1e-10)


def test_small_argument_checks():
    s = robot_wall_system()
    with pytest.raises(ValueError, match="min_grid_mass must be in"):
        DynamicProgrammingController(s, REWARD, horizon=2, min_grid_mass=5.0)
    with pytest.raises(TypeError, match="value_function must be"):
        DynamicProgrammingController(s, REWARD, horizon=2, value_function=3)
    with pytest.raises(ValueError, match="at least one component"):
        MixtureFunction(gm_weights=[], gm_means=np.zeros((0, 2)), gm_covs=np.zeros((0, 2, 2)))
    with pytest.raises(ValueError, match="factor must be a finite"):
        REWARD.terminal.scaled(float("nan"))
    with pytest.raises(ValueError, match="n must be"):
        GaussianMixture.gaussian([0.0], [[1.0]]).sample(-1, np.random.default_rng(0))
