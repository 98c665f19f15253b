"""Every bad input of issue 2 is refused before any computation, with a message that names it."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import (DiracMixture, FixedGrid, GaussianMixture, HybridTransition, MixtureFunction,
                          OnlinePlacement, Reward, StageReward, System, expectation)
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system

I2 = np.eye(2)


def dyn(x, u):
    return ca.vertcat(x[0] + u, x[1])


def make_system(**overrides):
    kwargs = dict(dynamics=dyn, state_dim=2, inputs=[-1.0, 0.0, 1.0], process_noise=I2, measurement_noise=I2)
    kwargs.update(overrides)
    return System(**kwargs)


def gm1(dim=1):
    return GaussianMixture.gaussian(np.zeros(dim), np.eye(dim))


# ------------------------------------------------------------------------ wrong shapes
@pytest.mark.parametrize("make, match", [
    (lambda: GaussianMixture([0.5, 0.3, 0.2], [[0, 0], [1, 1]], [I2, I2]), r"weights must have shape \(2,\)"),
    (lambda: GaussianMixture([1.0], [0.0, 0.0], [I2]), "means must have 2 dimension"),
    (lambda: GaussianMixture([1.0], [[0.0, 0.0]], [np.eye(3)]), r"covs must have shape \(1, 2, 2\)"),
    (lambda: GaussianMixture([1.0], [[0.0, 0.0]], I2), r"covs must have shape \(1, 2, 2\)"),
    (lambda: GaussianMixture.gaussian([0.0, 0.0], np.eye(3)), r"cov must have shape \(2, 2\)"),
    (lambda: DiracMixture([0.5, 0.5], [[0.0]]), r"weights must have shape \(1,\)"),
    (lambda: DiracMixture([1.0], [0.0, 1.0, 2.0]), "points must have 2 dimension"),
    (lambda: MixtureFunction(dm_weights=[1.0, 2.0], dm_points=[[0.0]]), r"dm_weights must have shape \(1,\)"),
    (lambda: MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[[[1.0]]]), "gm_covs must have shape"),
    (lambda: gm1(2).pdf([[0.0, 0.0, 0.0]]), r"points must have shape \(M, 2\)"),
    (lambda: gm1(2).logpdf([0.0]), r"points must have shape \(M, 2\)"),
    (lambda: MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])([[0.0, 1.0]]),
     r"points must have shape \(M, 1\)"),
    (lambda: make_system(inputs=np.zeros((2, 1, 1))), r"inputs must have shape \(\|U\|,\) or \(\|U\|, m\)"),
    (lambda: make_system(process_noise=np.eye(3)), r"process_noise must have shape \(2, 2\)"),
    (lambda: make_system(measurement_noise=np.eye(3)), r"measurement_noise must have shape \(2, 2\)"),
    (lambda: make_system(dynamics=lambda x, u: x[0] + u), "dynamics must return 2 values"),
    (lambda: make_system(process_noise=lambda x, u: ca.SX.eye(3)), r"process_noise must return a \(2, 2\) matrix"),
    (lambda: make_system(dynamics=lambda x, u: ca.vertcat(x[0] + u[0], x[1] + u[2]), inputs=[[0, 1], [1, 0]]),
     "dynamics could not be evaluated with a state of size 2 and an input of size 2"),
    (lambda: make_system(state_dim=0), "state_dim must be a positive integer"),
    (lambda: make_system(state_names=("x",)), "state_names must name 2 states"),
    (lambda: robot_wall_system().check_state([1.0, 2.0, 3.0]), r"x must have shape \(2,\)"),
    (lambda: robot_wall_system().check_measurement([1.0]), r"measurement must have shape \(2,\)"),
    (lambda: robot_wall_system().input_index([0.2, 0.2]), r"input must have shape \(1,\)"),
    (lambda: FixedGrid.box([0.0, 0.0], [1.0, 1.0, 1.0], [3, 3]), r"upper must have shape \(2,\)"),
    (lambda: FixedGrid.box([0.0, 0.0], [1.0, 1.0], [3]), "counts must be 2 positive integer\\(s\\), the points per axis"),
    (lambda: FixedGrid(np.zeros((2, 2)) + [[0, 0], [1, 1]], [1.0]), r"weights must have shape \(2,\)"),
    (lambda: FixedGrid.box([0.0, 0.0], [1.0, 1.0], [3, 3]).aliasing(np.eye(3)), r"cov must have shape \(2, 2\)"),
    (lambda: StageReward(robot_wall_reward().terminal, input_table=[[0.0, 1.0]]), "input_table must have 1 dimension"),
])
def test_wrong_shapes_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# ------------------------------------------------------------------------------ NaN / inf
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("make, match", [
    (lambda b: GaussianMixture([1.0], [[b, 0.0]], [I2]), "means must be finite"),
    (lambda b: GaussianMixture([1.0], [[0.0, 0.0]], [[[b, 0.0], [0.0, 1.0]]]), "covs must be finite"),
    (lambda b: GaussianMixture([b, 0.5], [[0.0, 0.0], [1.0, 1.0]], [I2, I2]), "weights must be finite"),
    (lambda b: DiracMixture([1.0], [[b]]), "points must be finite"),
    (lambda b: MixtureFunction(gm_weights=[b], gm_means=[[0.0]], gm_covs=[[[1.0]]]), "gm_weights must be finite"),
    (lambda b: MixtureFunction(dm_weights=[1.0], dm_points=[[b]]), "dm_points must be finite"),
    (lambda b: gm1(2).pdf([[b, 0.0]]), "points must be finite"),
    (lambda b: make_system(inputs=[0.0, b]), "inputs must be finite"),
    (lambda b: make_system(process_noise=[[1.0, b], [b, 1.0]]), "process_noise must be finite"),
    (lambda b: make_system(measurement_noise=[[b, 0.0], [0.0, 1.0]]), "measurement_noise must be finite"),
    (lambda b: FixedGrid(np.array([[0.0, b]]), [1.0]), "points must be finite"),
    (lambda b: FixedGrid.box([0.0, b], [1.0, 1.0], [3, 3]), "lower must be finite"),
    (lambda b: OnlinePlacement(spread=b), "spread must be a positive finite number"),
    (lambda b: StageReward(robot_wall_reward().terminal, input_table=[0.0, b, 1.0]), "input_table must be finite"),
    (lambda b: robot_wall_system().check_state([b, 0.0]), "x must be finite"),
])
def test_nan_and_inf_are_refused(make, match, bad):
    if np.isinf(bad) and "spread" in match and bad < 0:
        match = "spread must be a positive"
    with pytest.raises(ValueError, match=match):
        make(bad)


# ------------------------------------------------------------------ non-SPD covariances
@pytest.mark.parametrize("cov, match", [
    ([[1.0, 0.5], [0.1, 1.0]], "must be symmetric"),
    ([[1.0, 2.0], [2.0, 1.0]], "must be positive definite"),
    ([[0.0, 0.0], [0.0, 0.0]], "must be positive definite"),
    ([[-1.0, 0.0], [0.0, 1.0]], "must be positive definite"),
    ([[1.0, 1.0], [1.0, 1.0]], "must be positive definite"),            # singular
])
def test_non_spd_covariances_are_refused_everywhere(cov, match):
    cov = np.array(cov)
    with pytest.raises(ValueError, match="covs " + match):
        GaussianMixture([1.0], [[0.0, 0.0]], [cov])
    with pytest.raises(ValueError, match="covs " + match):
        GaussianMixture([0.5, 0.5], [[0.0, 0.0], [1.0, 1.0]], [I2, cov])      # only one bad component
    with pytest.raises(ValueError, match="cov " + match):
        GaussianMixture.gaussian([0.0, 0.0], cov)
    with pytest.raises(ValueError, match="gm_covs " + match):
        MixtureFunction(gm_weights=[-1.0], gm_means=[[0.0, 0.0]], gm_covs=[cov])
    with pytest.raises(ValueError, match="process_noise " + match):
        make_system(process_noise=cov)
    with pytest.raises(ValueError, match="measurement_noise " + match):
        make_system(measurement_noise=cov)
    with pytest.raises(ValueError, match="cov " + match):
        FixedGrid.box([0.0, 0.0], [10.0, 10.0], [21, 21]).aliasing(cov)


def test_symmetry_is_judged_relative_to_the_covariances_own_size():
    """A review: an absolute slack of 1e-15 let a covariance in SI units be 9 % asymmetric,
    [[1e-16, 9e-16], [0, 1e-14]], and the kernels, which read the lower triangle, took its
    intended correlation 0.9 for 0. Rounding relative to its size is still accepted."""
    with pytest.raises(ValueError, match=r"^cov must be symmetric \(largest \|C - C\^T\| 9e-16\)$"):
        GaussianMixture.gaussian([0.0, 0.0], [[1e-16, 9e-16], [0.0, 1e-14]])
    si = 1e-14 * np.array([[1.0, 0.3], [0.3, 2.0]])
    si[0, 1] *= 1.0 + 1e-12                         # a product's rounding, relative 1e-12
    g = GaussianMixture.gaussian([0.0, 0.0], si)
    assert g.covs[0, 1, 0] == pytest.approx(0.3e-14, rel=1e-15)


def test_a_bad_covariance_among_several_is_named_by_its_index_and_eigenvalue():
    bad = np.array([[1.0, 0.0], [0.0, -0.25]])
    with pytest.raises(ValueError) as err:
        MixtureFunction(gm_weights=[1.0, -0.5, 0.2], gm_means=np.zeros((3, 2)), gm_covs=[I2, bad, [[1.0, 0.0], [0.0, 0.0]]])
    assert str(err.value) == "gm_covs must be positive definite; gm_covs[1] is not (smallest eigenvalue -0.25)"
    with pytest.raises(ValueError, match=r"^covs must be positive definite; covs\[2\] is not \(smallest eigenvalue -1\)$"):
        GaussianMixture([0.25, 0.25, 0.5], np.zeros((3, 2)), [I2, I2, [[1.0, 2.0], [2.0, 1.0]]])
    with pytest.raises(ValueError, match=r"^covs must be symmetric; covs\[1\] is not \(largest \|C - C\^T\| 0\.4\)$"):
        GaussianMixture([0.5, 0.5], np.zeros((2, 2)), [I2, [[1.0, 0.5], [0.1, 1.0]]])
    # one matrix: no index, but its smallest eigenvalue (the noise checks share this code)
    with pytest.raises(ValueError, match=r"^process_noise must be positive definite \(smallest eigenvalue -1\)$"):
        make_system(process_noise=[[-1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match=r"^measurement_noise must be positive definite \(smallest eigenvalue -2\)$"):
        make_system(measurement_noise=[[1.0, 0.0], [0.0, -2.0]])
    with pytest.raises(ValueError, match=r"^cov must be positive definite \(smallest eigenvalue 0\)$"):
        GaussianMixture.gaussian([0.0, 0.0], np.zeros((2, 2)))


# ------------------------------------------------------------------ density weights
@pytest.mark.parametrize("weights, match", [
    ([1.5, -0.5], "must be non-negative"),
    ([0.5, 0.4], "must sum to 1, got 0.9"),
    ([0.6, 0.6], "must sum to 1, got 1.2"),
    ([0.0, 0.0], "must sum to 1, got 0"),
])
def test_bad_density_weights_are_refused(weights, match):
    with pytest.raises(ValueError, match="weights of a density " + match):
        GaussianMixture(weights, [[0.0], [1.0]], [[[1.0]], [[1.0]]])
    with pytest.raises(ValueError, match="weights of a density " + match):
        DiracMixture(weights, [[0.0], [1.0]])


def test_signed_function_weights_are_allowed():
    """The weight rules are for densities only: a reward may be negative and unnormalised."""
    g = MixtureFunction(gm_weights=[3.0, -5.0], gm_means=[[0.0], [1.0]], gm_covs=[[[1.0]], [[2.0]]],
                        dm_weights=[-0.1], dm_points=[[2.0]])
    assert g.n_gm == 2 and g.n_dm == 1


# ---------------------------------------------------------------- empty inputs and sets
@pytest.mark.parametrize("make, exc, match", [
    (lambda: GaussianMixture([], np.zeros((0, 2)), np.zeros((0, 2, 2))), ValueError, "means must not be empty"),
    (lambda: DiracMixture([], np.zeros((0, 1))), ValueError, "points must not be empty"),
    (lambda: MixtureFunction(), ValueError, "needs at least one component: a GM part"),
    (lambda: MixtureFunction(dim=2), ValueError, "needs at least one component: a GM part"),
    (lambda: MixtureFunction(gm_weights=[], gm_means=np.zeros((0, 2)), gm_covs=np.zeros((0, 2, 2))), ValueError,
     "needs at least one component: a GM part"),
    (lambda: MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]]), ValueError, "needs gm_weights, gm_means and gm_covs"),
    (lambda: MixtureFunction(dm_weights=[1.0]), ValueError, "needs dm_weights and dm_points"),
    (lambda: make_system(inputs=[]), ValueError, "input set U is empty"),
    (lambda: make_system(inputs=np.zeros((0, 1))), ValueError, "input set U is empty"),
    (lambda: make_system(inputs=[0.0, 0.5, 0.0]), ValueError, "must not contain duplicated input values"),
    (lambda: make_system(dynamics=lambda x, u: ca.vertcat(x[0] + u[0], x[1] + u[1]),
                         inputs=[[0.0, 1.0], [0.5, 0.5], [0.0, 1.0]]), ValueError, "duplicated input values"),
    (lambda: FixedGrid(np.zeros((0, 2)), np.zeros(0)), ValueError, "grid must hold at least one point"),
    (lambda: FixedGrid.box([0.0, 0.0], [1.0, 1.0], [0, 3]), ValueError, "counts must be 2 positive integer\\(s\\), the points per axis"),
    (lambda: FixedGrid.box([0.0, 0.0], [1.0, 1.0], [2.5, 3]), ValueError, "counts must be 2 positive integer\\(s\\), the points per axis"),
    (lambda: FixedGrid.box([0.0, 0.0], [1.0, -1.0], [3, 3]), ValueError, "upper must exceed lower"),
    (lambda: FixedGrid(np.array([[0.0, 0.0], [1.0, 1.0]]), [1.0, -1.0]), ValueError, "must be positive"),
    (lambda: FixedGrid(np.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]]), np.ones(3)), ValueError,
     "points of a grid must be distinct: 1 duplicated"),
    (lambda: OnlinePlacement(points_per_axis=0), ValueError, "points_per_axis must be an integer >= 1"),
    (lambda: OnlinePlacement(points_per_axis=2.5), TypeError, "points_per_axis must be an integer >= 1"),
    (lambda: OnlinePlacement(points_per_axis=True), TypeError, "points_per_axis must be an integer"),
    (lambda: OnlinePlacement(spread=0.0), ValueError, "spread must be a positive"),
    (lambda: OnlinePlacement(spread=-1.0), ValueError, "spread must be a positive"),
    (lambda: OnlinePlacement(rule="sigma"), ValueError, "rule must be one of 'gauss-hermite', 'grid', 'moment-matched', got 'sigma'"),
    (lambda: Reward([]), ValueError, "stage must hold at least one stage reward"),
])
def test_empty_or_duplicated_sets_and_empty_grids_are_refused(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


# ------------------------------------------------- dimension mismatches between objects
def test_inputs_closer_than_input_index_can_tell_apart_are_duplicates_and_named():
    with pytest.raises(ValueError, match=r"duplicated input values \(equal within 1e-12 relative\): "
                                         r"rows 1 and 3 \(\[0.5\], \[0.5000000000001\]\)"):
        make_system(inputs=[0.0, 0.5, 1.0, 0.5 + 1e-13])
    # relative to U's scale: inputs in small units are no duplicates (an audit: 2e-13 A apart were)
    small = make_system(inputs=[-2e-13, 0.0, 2e-13])
    assert [small.input_index([u]) for u in (-2e-13, 0.0, 2e-13)] == [0, 1, 2]
    # ... and so do values 12 decades apart, while a computed zero is the member 0 (a review)
    wide = make_system(inputs=[0.0, 1e-6, 1e6])
    assert [wide.input_index([u]) for u in (0.0, 1e-6, 1e6 * (1 + 1e-15))] == [0, 1, 2]
    assert make_system(inputs=[-1.0, 0.0, 1.0]).input_index([0.3 - 0.1 - 0.2]) == 1
    assert make_system(inputs=[0.0, 0.5, 1.0, 0.5 + 1e-9]).input_index([0.5 + 1e-9]) == 3
    many = np.arange(2000.0)                  # the large-set path: exact duplicates, named
    with pytest.raises(ValueError, match=r"duplicated input values .*rows 7 and 1999 \(\[7.0\], \[7.0\]\)"):
        make_system(inputs=np.append(many[:-1], 7.0))


def test_input_tolerance_is_what_input_index_applies():
    wide = make_system(inputs=[0.0, 1e-6, 1e6])
    # by hand: 1e-12 |u| + 1e-12 x the smallest nonzero |member| (1e-6)
    assert wide.input_tolerance([1e6]) == pytest.approx([1e-6 + 1e-18], rel=1e-12)
    assert wide.input_tolerance([0.0]) == pytest.approx([1e-18], rel=1e-12)
    assert wide.input_index([1e6 + 0.5e-6]) == 2
    with pytest.raises(ValueError, match="not a member"):
        wide.input_index([1e6 + 2e-6])
    with pytest.raises(ValueError, match=r"u must have shape \(1,\)"):
        wide.input_tolerance([1.0, 2.0])


def test_dimension_mismatch_system_density_reward():
    system = robot_wall_system()
    tr = HybridTransition(system)
    with pytest.raises(ValueError, match="density has dimension 3 but the system's state has 2"):
        tr.predict(gm1(3), [0.2])
    with pytest.raises(ValueError, match="density has dimension 1 but the system's state has 2"):
        tr.predict_all(gm1(1))
    with pytest.raises(ValueError, match="grid has dimension 1 but the system's state has 2"):
        HybridTransition(system, FixedGrid.box([0.0], [1.0], [3]))
    from nmpc_compare import make_controller      # the DP's grid setting, as a triple or a FixedGrid
    for grid in (([0.0], [1.0], [3]), FixedGrid.box([0.0], [1.0], [3])):
        with pytest.raises(ValueError, match=r"^grid has dimension 1 but the system's state has 2 \(lower, upper"):
            make_controller("stochastic-dp", system, robot_wall_reward(), horizon=2, grid=grid)
    reward = robot_wall_reward()
    with pytest.raises(ValueError, match="reward has state dimension 2 but the system's state has 3"):
        reward.check(3, 3, 4)
    reward.check(system.state_dim, system.n_inputs, 4)      # the matching pair passes
    g = reward.terminal
    with pytest.raises(ValueError, match="density has dimension 1 but function has dimension 2"):
        expectation(gm1(1), g)
    with pytest.raises(ValueError, match="density has dimension 3 but function has dimension 2"):
        expectation(DiracMixture([1.0], [[0.0, 0.0, 0.0]]), g)
    with pytest.raises(ValueError, match="cannot add mixture functions of dimension 2 and 1"):
        g + MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])
    with pytest.raises(ValueError, match="dm_points must have 1 columns"):
        MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]], dm_weights=[1.0], dm_points=[[0.0, 0.0]])
    with pytest.raises(ValueError, match="stage and terminal rewards must share one state dimension"):
        Reward(g, terminal=MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]]))
    with pytest.raises(ValueError, match="share one state dimension"):
        Reward([g, MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])])


def test_reward_must_fit_the_inputs_and_the_horizon():
    g = robot_wall_reward().terminal
    with pytest.raises(ValueError, match=r"input_table of stage 0 must have one entry per input \(3\)"):
        Reward(StageReward(g, input_table=[0.0, 1.0])).check(2, 3, 4)
    with pytest.raises(ValueError, match="reward defines 2 stage"):
        Reward([g, g]).check(2, 3, 4)
    with pytest.raises(ValueError, match="asked for stage 3"):
        Reward([g]).stage(3)


def test_inputs_must_be_members_of_U():
    tr = HybridTransition(robot_wall_system())
    with pytest.raises(ValueError, match=r"input \[0.3\] is not a member of the input set"):
        tr.predict(gm1(2), [0.3])
    with pytest.raises(ValueError, match=r"input must have shape \(1,\)"):
        tr.predict(gm1(2), [0.2, 0.2])


# --------------------------------------------------------------------------- wrong types
@pytest.mark.parametrize("make, match", [
    (lambda: GaussianMixture("abc", [[0.0]], [[[1.0]]]), "weights must be an array of numbers"),
    (lambda: GaussianMixture(None, [[0.0]], [[[1.0]]]), "weights must be an array of numbers"),
    (lambda: expectation(gm1(1), 3.0), "function must be a MixtureFunction"),
    (lambda: expectation("f", gm1(1)), "density must be a GaussianMixture or DiracMixture"),
    (lambda: gm1(1).sample(10, 0), "rng must be a numpy.random.Generator"),
    (lambda: make_system(dynamics=3), "dynamics must be a callable"),
    (lambda: make_system(inputs="abc"), "inputs must be an array of input values"),
    (lambda: HybridTransition("robot"), "system must be a System"),
    (lambda: HybridTransition(robot_wall_system(), 25), "placement must be an OnlinePlacement or a FixedGrid"),
    (lambda: HybridTransition(robot_wall_system()).predict(DiracMixture([1.0], [[0.0, 0.0]]), [0.2]),
     "density must be a GaussianMixture"),
    (lambda: StageReward("g"), "state must be a MixtureFunction"),
    (lambda: Reward(3), "stage must be a StageReward, a MixtureFunction or a sequence"),
])
def test_wrong_types_are_refused(make, match):
    with pytest.raises(TypeError, match=match):
        make()


# ---------------------------------------------------------- refusals of undefined results
def test_undefined_operations_are_refused():
    dm = DiracMixture([1.0], [[0.0]])
    with pytest.raises(ValueError, match="delta times delta"):
        expectation(dm, MixtureFunction(dm_weights=[1.0], dm_points=[[0.0]]))
    with pytest.raises(ValueError, match="has no pointwise value"):
        MixtureFunction(dm_weights=[1.0], dm_points=[[0.0]])([[0.0]])
    off = HybridTransition(robot_wall_system(), FixedGrid.box([0.0, -1.0], [6.0, 1.0], [13, 9]))
    with pytest.raises(ValueError, match="no mass on the Dirac points"):
        off.predict(GaussianMixture.gaussian([100.0, 0.0], np.diag([0.01, 0.001])), [0.2])
    with pytest.raises(ValueError, match="aliasing needs a box grid"):
        FixedGrid(np.array([[0.0, 0.0]]), [1.0]).aliasing(I2)
    with pytest.raises(ValueError, match="too small for this covariance"):
        FixedGrid.box([0.0, 0.0], [1.0, 1.0], [5, 5]).aliasing(I2)


@pytest.mark.parametrize("name, options, reason", [
    ("ekf-ipopt", {"ipopt.no_such_option": 1}, "No such IPOPT option"),
    ("ekf-ipopt", {"no_such_option": 1}, "Unknown option"),
    ("ekf-bonmin", {"no_such_option": 1}, "Unknown option"),
])
def test_unknown_solver_options_name_the_argument(name, options, reason):
    # (unknown "bonmin.*" options are refused at construction too: tests/test_ekf_nmpc.py)
    from nmpc_compare import make_controller
    from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system

    with pytest.raises(ValueError, match=f"solver_options: .* refused an option \\({reason}"):
        make_controller(name, robot_wall_system(), robot_wall_reward(), horizon=2, solver_options=options)


def test_a_dynamics_error_from_casadi_is_one_line():
    """A new-user review: CasADi's out-of-bounds assertion spans two lines, and so did the error."""
    with pytest.raises(ValueError) as info:
        make_system(dynamics=lambda x, u: ca.vertcat(x[0] + u[0], x[1] + u[1]), inputs=[0.0, 1.0])
    text = str(info.value)
    assert text.startswith("dynamics could not be evaluated with a state of size 2 and an input of size 1: ")
    assert "\n" not in text and "out of bounds" in text
