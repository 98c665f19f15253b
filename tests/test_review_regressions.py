"""Defects found in review, each with the check that would have caught it."""

from concurrent.futures import ThreadPoolExecutor

import casadi as ca
import numpy as np
import pytest
from scipy.stats import multivariate_normal as mvn

from nmpc_compare import (FixedGrid, GaussianMixture, MixtureFunction, OnlinePlacement, Reward, System, kernels,
                          make_controller)
from nmpc_compare.controllers import DynamicProgrammingController, build_value_function, default_grid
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


def test_asymmetric_state_dependent_noise_is_refused():
    # the kernels read the lower triangle and the EKF the symmetric part: [[1, .9], [0, 1]] and
    # its transpose gave tree values 0.121 and 0.105 for "the same" noise
    from nmpc_compare import GaussianMixture
    s = System(_dyn, 2, [-0.2, 0.0, 0.2], lambda x, u: 0.01 * ca.DM([[1.0, 0.9], [0.0, 1.0]]), R)
    with pytest.raises(ValueError, match=r"process_noise.*not symmetric at x="):
        s.process_cov(np.array([1.0, 0.0]), np.array([0.0]))
    tree = make_controller("stochastic-tree", s, REWARD, horizon=1)
    with pytest.raises(ValueError, match=r"not symmetric"):
        tree.sequence_values(0, GaussianMixture.gaussian([1.0, 0.0], R))
    # symmetric up to rounding stays accepted
    ok = System(_dyn, 2, [-0.2, 0.0, 0.2], lambda x, u: ca.DM([[1.0, 0.3 + 1e-13], [0.3, 1.0]]) * 0.01, R)
    assert ok.process_cov(np.array([1.0, 0.0]), np.array([0.0])).shape == (2, 2)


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
    grid = default_grid(s, spacing_std=2.4)       # (coarse, but within MAX_SPACING_STD: a test's grid)
    ctrl = make_controller("stochastic-dp", s, REWARD, horizon=3, grid=grid, placement=placement)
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


# ---------------------------------------------- second review (compiled kernels, replay, caches)
def test_replayed_model_with_infinite_constants_equals_casadi():
    lo = -np.inf
    dyn = lambda x, u: ca.vertcat(ca.if_else(x[0] + u < lo, lo, ca.fmin(x[0] + u, np.inf)), 0.5 * x[1])  # noqa: E731
    s = System(dyn, 2, [-0.2, 0.0, 0.2], 0.1 * np.eye(2), 0.1 * np.eye(2))
    assert s._fns["np"]["a"] is not None                 # the replay, not CasADi's own evaluation
    x = np.array([[1.0, 0.4], [-3.0, 2.0], [0.0, 0.0]])
    want = np.array([np.asarray(s.casadi_functions["a"](xi, s.inputs[2], 0.0)).ravel() for xi in x])
    np.testing.assert_array_equal(s.mean_next(x, s.inputs[2]), want)


def _pickle_dyn(x, u):
    return ca.vertcat(x[0] + 2 * ca.sin(x[1]) / (1 + x[0] ** 2), ca.if_else(x[1] < 0, -x[1], x[1]) + u)


def test_a_system_pickles_with_the_standard_module():
    import pickle

    s = System(_pickle_dyn, 2, [-0.2, 0.0, 0.2], 0.1 * np.eye(2), 0.1 * np.eye(2))
    x = np.random.default_rng(0).normal(size=(5, 2))
    s.process_cov(x, s.inputs[0])                        # fills the cache of broadcast views
    t = pickle.loads(pickle.dumps(s))
    np.testing.assert_array_equal(t.mean_next(x, s.inputs[1]), s.mean_next(x, s.inputs[1]))
    assert t._fns["Q_views"] == {}


def test_expectation_of_one_weight_vector_over_a_batch_of_means():
    g = REWARD.terminal
    w = np.array([0.2, 0.3, 0.5])
    m = np.random.default_rng(1).normal(size=(3, 3, 2)) + [2.0, 0.0]
    shared = np.broadcast_to(R, (3, 3, 2, 2))
    per = [sum(wl * g.expect_under_gm(np.ones(1), m[b, l][None], R[None]) for l, wl in enumerate(w))
           for b in range(3)]
    np.testing.assert_allclose(g.expect_under_gm(w, m, shared), np.ravel(per), rtol=1e-12)


def test_per_density_log_weights_are_refused_by_predict_batch():
    from nmpc_compare.transition import predict_batch

    s = robot_wall_system()
    pl = OnlinePlacement(5, 2.5, rule="grid")
    m = np.random.default_rng(2).normal(size=(25, 2, 2)) + [2.0, 0.0]
    c = np.broadcast_to(R, (25, 2, 2, 2))
    w = np.full((25, 2), 0.5)
    points, log_omega = pl.place(m.mean(axis=1), np.broadcast_to(R, (25, 2, 2)))
    assert log_omega.shape == (25, 25)
    predict_batch(s, w, m, c, points, log_omega, s.inputs)
    with pytest.raises(ValueError, match="log_omega must have the points' shape"):
        predict_batch(s, w, m, c, points, log_omega[:, 0], s.inputs)


def test_compiled_grid_sum_keeps_nan_and_refuses_a_wrong_dimension():
    kern = kernels.SeparableGridKernel([np.linspace(0, 10, 12)], np.ones((12, 1)), np.array([[0.25]]))
    out = kern(np.array([[np.nan], [5.0]]))
    assert np.isnan(out[0, 0]) and np.isfinite(out[1, 0])
    two = kernels.SeparableGridKernel([np.linspace(0, 1, 3), np.linspace(0, 1, 4)], np.ones((12, 1)), np.eye(2))
    with pytest.raises(ValueError, match="means must have 2 coordinates"):
        two(np.zeros((3, 1)))


def test_placement_caches_are_read_only_and_mixtures_snapshot_foreign_arrays():
    pl = OnlinePlacement()
    _, log_omega = pl.place(np.zeros(2), R)
    with pytest.raises(ValueError):
        log_omega[0] = 0.0
    covs = np.array([np.eye(2)])
    alias = covs[:]
    covs.setflags(write=False)
    g = GaussianMixture(np.ones(1), np.zeros((1, 2)), covs)
    alias[0, 0, 0] = 50.0
    assert g.covs[0, 0, 0] == 1.0


def test_replacing_a_system_field_leaves_the_original_alone():
    import dataclasses

    s = robot_wall_system()
    t = dataclasses.replace(s, process_noise=np.eye(2))
    np.testing.assert_array_equal(s.process_cov(np.zeros(2), s.inputs[0]), s.process_noise)
    np.testing.assert_array_equal(t.process_cov(np.zeros(2), s.inputs[0]), np.eye(2))


@pytest.mark.parametrize("d", [2, 3, 4])
def test_the_noise_definiteness_check_agrees_with_the_eigenvalues(d):
    """Sylvester's criterion in closed form for d = 2, 3 (eigenvalues beyond): a second mutation
    audit found the 3 x 3 determinant without its third term unguarded. Random symmetric
    matrices, about half of them indefinite, against numpy's smallest eigenvalue."""
    from nmpc_compare.systems import _check_noise_batch
    rng = np.random.default_rng(d)
    verdicts = []
    for _ in range(1500):
        a = rng.normal(size=(d, d))
        q = a @ a.T - rng.uniform(0.0, 0.6 / d) * np.eye(d) * np.trace(a @ a.T) / d
        low = np.linalg.eigvalsh(q)[0]
        if abs(low) < 1e-9 * np.abs(q).max():
            continue                                     # on the boundary: either verdict is rounding
        try:
            _check_noise_batch(q[None], np.zeros((1, d)), np.zeros((1, 1)), 0)
            accepted = True
        except ValueError as exc:
            assert "not positive definite" in str(exc)
            accepted = False
        assert accepted == (low > 0), (q, low)
        verdicts.append(accepted)
    assert 0.2 < np.mean(verdicts) < 0.8                 # both kinds were tested
