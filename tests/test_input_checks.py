"""Bad input found in the user review is refused with an error that names the argument.

Most tests here fail without their check: the input was accepted (a silently wrong result) or
refused only by numpy or CasADi, with a message that does not name the argument. The others
guard what must stay accepted (an unused k, a plain number for a one-dimensional system, numpy
scalars, broadcasting).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import GaussianMixture, HybridTransition, MixtureFunction, System

I2 = np.eye(2)


def make_system(**overrides):
    kwargs = dict(dynamics=lambda x, u: ca.vertcat(x[0] + 0.1 * x[1], x[1] + u), state_dim=2,
                  inputs=[-1.0, 0.0, 1.0], process_noise=0.01 * I2, measurement_noise=0.01 * I2)
    kwargs.update(overrides)
    return System(**kwargs)


def heater(**overrides):
    """The reviewer's system: the set point follows a sine in k."""
    kwargs = dict(dynamics=lambda x, u, k: x + 0.1 * (10 + 20 * ca.sin(0.1 * k) - x) + u, state_dim=1,
                  inputs=[-1, 0, 1], process_noise=[[0.04]], measurement_noise=[[0.01]], region=([0.], [40.]))
    kwargs.update(overrides)
    return System(**kwargs)


# ----------------------------------------------------- 1. k dependence and time_variant
def test_dynamics_that_use_k_need_time_variant():
    with pytest.raises(ValueError, match="dynamics depends on k; pass time_variant=True"):
        heater()
    s = heater(time_variant=True)
    assert s.time_variant is True
    assert not np.allclose(s.mean_next([20.0], [0.0], 0), s.mean_next([20.0], [0.0], 10))


@pytest.mark.parametrize("make, overrides, who", [
    (make_system, dict(process_noise=lambda x, u, k: (0.01 + 0.001 * k * k) * ca.SX.eye(2)),
     "process_noise depends on k"),
    (heater, dict(process_noise=lambda x, u, k: ca.SX(0.01 + 0.001 * k * k), measurement=lambda x, k: x + k),
     "dynamics and process_noise depend on k"),
])
def test_noise_and_measurement_that_use_k_need_time_variant(make, overrides, who):
    with pytest.raises(ValueError, match=who + "; pass time_variant=True"):
        make(**overrides)
    assert make(time_variant=True, **overrides).time_variant


def test_a_measurement_that_uses_k_needs_no_time_variant():
    # only a and Q enter the DP's value functions; the filters evaluate h_k at every k anyway
    s = make_system(measurement=lambda x, k: x * (1 + 0.1 * ca.cos(k)))
    assert s.time_variant is False
    assert not np.allclose(s.measure_mean([1.0, 2.0], 0), s.measure_mean([1.0, 2.0], 2))


def test_a_plain_number_is_the_state_or_input_of_a_one_dimensional_system():
    s = System(dynamics=lambda x, u: 0.9 * x + u, state_dim=1, inputs=[-1.0, 0.0, 1.0],
               process_noise=[[0.01]], measurement_noise=[[0.01]])
    np.testing.assert_allclose(s.mean_next(2.0, 0.5), [2.3])
    np.testing.assert_allclose(s.mean_next([2.0], 0.5), [2.3])
    assert s.process_cov(2.0, 0.5).shape == (1, 1)
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 1\)"):
        s.mean_next([2.0], [0.5, 1.0])


def test_callables_that_take_k_without_using_it_need_no_time_variant():
    s = make_system(dynamics=lambda x, u, k: ca.vertcat(x[0] + 0.1 * x[1], x[1] + u + 0 * k),
                    process_noise=lambda x, u, k: 0.01 * ca.SX.eye(2), measurement=lambda x, k: x)
    assert s.time_variant is False


def test_time_variant_without_k_dependence_stays_allowed():
    s = make_system(time_variant=True)
    np.testing.assert_array_equal(s.mean_next([1.0, 2.0], [1.0], 5), make_system().mean_next([1.0, 2.0], [1.0]))


@pytest.mark.parametrize("bad", ["no", 1, 0, None, 1.0])
def test_time_variant_must_be_a_bool(bad):
    with pytest.raises(TypeError, match="time_variant must be a bool"):
        make_system(time_variant=bad)


def test_time_variant_accepts_a_numpy_bool():
    assert make_system(time_variant=np.bool_(True)).time_variant is True


# ------------------------------------------------------ 2. shapes of the numeric methods
S = make_system()
S_FN = make_system(process_noise=lambda x, u: ca.diag(ca.vertcat(0.01 + 0.001 * x[0] ** 2, 0.01)),
                   measurement=lambda x: ca.vertcat(x[0], x[0] * x[1], x[1]),
                   measurement_noise=np.eye(3))
X, U = np.array([0.3, 0.5]), np.array([1.0])


@pytest.mark.parametrize("system", [S, S_FN], ids=["constant-noise", "noise-function"])
@pytest.mark.parametrize("method", ["mean_next", "process_cov", "jacobian_x"])
@pytest.mark.parametrize("x, u, match", [
    ([0.3, 0.5, 99.0], [1.0], r"x must have shape \(\.\.\., 2\), got \(3,\)"),
    (0.3, [1.0], r"x must have shape \(\.\.\., 2\), got \(\)"),
    (np.zeros((4, 1)), [1.0], r"x must have shape \(\.\.\., 2\), got \(4, 1\)"),
    ([0.3, 0.5], [1.0, 5.0, 7.0], r"u must have shape \(\.\.\., 1\), got \(3,\)"),
])
def test_state_and_input_shapes_are_checked(system, method, x, u, match):
    with pytest.raises(ValueError, match=match):
        getattr(system, method)(x, u, 0)


def test_a_scalar_state_is_not_broadcast_to_every_axis():
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 2\)"):
        S.mean_next(0.3, 1.0)


@pytest.mark.parametrize("system", [S, S_FN], ids=["identity", "function"])
@pytest.mark.parametrize("x, match", [([0.3, 0.5, 99.0], r"\(3,\)"), (0.3, r"\(\)"), ([[0.3], [0.5]], r"\(2, 1\)")])
def test_measurement_state_shapes_are_checked(system, x, match):
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 2\), got " + match):
        system.measure_mean(x, 0)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 2\), got " + match):
        system.simulate_measurement(x, 0, np.zeros(system.measurement_dim))
    with pytest.raises(ValueError, match=r"x must have shape \(2,\)"):
        system.measurement_jacobian(x, 0)


def test_simulation_shapes_are_checked():
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 2\), got \(3,\)"):
        S.simulate_step([0.3, 0.5, 99.0], U, 0, np.zeros(2))
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 1\), got \(3,\)"):
        S.simulate_step(X, [1.0, 5.0, 7.0], 0, np.zeros(2))
    for eps, got in ((np.zeros(3), r"\(3,\)"), (0.0, r"\(\)"), (np.zeros((2, 1)), r"\(2, 1\)")):
        with pytest.raises(ValueError, match=r"eps must have shape \(\.\.\., 2\), got " + got):
            S.simulate_step(X, U, 0, eps)
    with pytest.raises(ValueError, match=r"eps must have shape \(\.\.\., 3\), got \(2,\)"):
        S_FN.simulate_measurement(X, 0, np.zeros(2))


@pytest.mark.parametrize("system", [S, S_FN], ids=["constant-noise", "noise-function"])
def test_simulation_with_a_batch_of_noise_draws_matches_one_at_a_time(system):
    rng = np.random.default_rng(3)
    xs, w = rng.standard_normal((5, 2)), rng.standard_normal((5, 2))
    v = rng.standard_normal((5, system.measurement_dim))
    batch = system.simulate_step(xs, U, 1, w)
    np.testing.assert_allclose(batch, [system.simulate_step(x, U, 1, e) for x, e in zip(xs, w)], rtol=0, atol=1e-14)
    batch = system.simulate_measurement(xs, 1, v)
    np.testing.assert_allclose(batch, [system.simulate_measurement(x, 1, e) for x, e in zip(xs, v)], rtol=0, atol=1e-14)


def test_well_shaped_batches_still_broadcast():
    pts = np.zeros((4, 1, 2))
    assert S.mean_next(pts, S.inputs[None], 0).shape == (4, 3, 2)
    assert S.process_cov(pts, S.inputs[None], 0).shape == (4, 3, 2, 2)
    assert S_FN.process_cov(pts, S.inputs[None], 0).shape == (4, 3, 2, 2)
    assert S_FN.measure_mean(np.zeros((4, 2)), 0).shape == (4, 3)


# ------------------------------------------------------------------- 3. smaller gaps
@pytest.mark.parametrize("inputs", [["a", "b"], [[0.0, 1.0], [1.0]], [object(), object()]])
def test_inputs_that_are_not_numbers_are_refused_by_name(inputs):
    with pytest.raises(TypeError, match="inputs must be an array of numbers"):
        make_system(inputs=inputs)


@pytest.mark.parametrize("bad", [3, None, b"sys", ("a",)])
def test_name_must_be_a_str(bad):
    with pytest.raises(TypeError, match="name must be a str"):
        make_system(name=bad)


@pytest.mark.parametrize("bad", ["temp", "xy", b"xy", 3, ("x", 2), {"x": 0, "y": 1}])
def test_state_names_must_be_a_sequence_of_names(bad):
    with pytest.raises(TypeError, match="state_names must be a sequence"):
        make_system(state_names=bad)


def test_state_names_as_a_list_are_kept():
    assert make_system(state_names=["pos", "vel"]).state_names == ("pos", "vel")


GM = GaussianMixture.gaussian([0.0], [[1.0]])
MF = GM.as_function()


@pytest.mark.parametrize("call, name", [(GM.as_function, "scale"), (MF.scaled, "factor")])
@pytest.mark.parametrize("bad", ["2", None, True, [2.0], np.array([2.0]), 1j])
def test_scale_factors_must_be_real_numbers(call, name, bad):
    with pytest.raises(TypeError, match=f"{name} must be a real number"):
        call(bad)


@pytest.mark.parametrize("call, name", [(GM.as_function, "scale"), (MF.scaled, "factor")])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_scale_factors_must_be_finite(call, name, bad):
    with pytest.raises(ValueError, match=f"{name} must be a finite number"):
        call(bad)


def test_scale_factors_accept_numpy_and_integer_numbers():
    np.testing.assert_array_equal(GM.as_function(np.float32(2.0)).gm_weights, [2.0])
    np.testing.assert_array_equal(MF.scaled(-3).gm_weights, [-3.0])


@pytest.mark.parametrize("dim, error", [("x", TypeError), (1.0, TypeError), (True, TypeError),
                                         (0, ValueError), (-1, ValueError)])
def test_mixture_function_dim_must_be_a_positive_int(dim, error):
    with pytest.raises(error, match="dim must be an integer >= 1"):
        MixtureFunction(dm_weights=[], dm_points=np.zeros((0, 1)), dim=dim)
    with pytest.raises(error, match="dim must be an integer >= 1"):
        MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]], dim=dim)


def test_mixture_function_dim_mismatch_names_dim():
    with pytest.raises(ValueError, match="dm_points must have 2 columns, the given dim; got 1"):
        MixtureFunction(dm_weights=[1.0], dm_points=[[0.0]], dim=2)
    assert MixtureFunction(dm_weights=[1.0], dm_points=[[0.0]], dim=np.int64(1)).dim == 1


@pytest.mark.parametrize("k", [-1, 0.5, 1.0, True, "0", None])
def test_predict_refuses_a_time_step_that_step_refuses(k):
    t = HybridTransition(make_system())
    b = GaussianMixture.gaussian([0.0, 0.0], 0.1 * I2)
    with pytest.raises(ValueError, match="k must be a non-negative integer time step"):
        t.predict(b, u=[1.0], k=k)
    with pytest.raises(ValueError, match="k must be a non-negative integer time step"):
        t.predict_all(b, k=k)
    assert t.predict(b, u=[1.0], k=np.int64(3)).density.dim == 2


def test_a_box_grid_too_large_to_hold_is_refused_by_its_counts():
    from nmpc_compare import FixedGrid
    with pytest.raises(ValueError, match=r"counts \[100000, 100000\] make 1e\+10 grid points, more than MAX_GRID_POINTS"):
        FixedGrid.box([-1.0, -2.0], [2.0, 2.0], [100000, 100000])
    assert FixedGrid.box([-1.0, -2.0], [2.0, 2.0], [1000, 1000]).n_points == 10 ** 6


def test_a_default_dp_grid_too_large_names_the_grid_argument():
    from nmpc_compare import MixtureFunction, Reward, make_controller
    s = System(dynamics=lambda x, u: x + u, state_dim=2, inputs=[[0.0, 0.0], [0.1, 0.0]],
               process_noise=np.eye(2) * 1e-8, measurement_noise=np.eye(2) * 1e-2, region=([-10.0, -10.0], [10.0, 10.0]))
    r = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)]))
    with pytest.raises(ValueError, match=r"grid: the default grid over the system's region.*pass grid=FixedGrid.box"):
        make_controller("stochastic-dp", s, r, horizon=3)


def test_public_planning_methods_name_a_wrong_belief_or_state():
    from nmpc_compare import GaussianMixture, make_controller
    from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
    from nmpc_compare.kalman import UKFEstimator
    s, r = robot_wall_system(), robot_wall_reward()
    tree = make_controller("stochastic-tree", s, r, horizon=2)
    dp = make_controller("stochastic-dp", s, r, horizon=2)
    one_d = GaussianMixture.gaussian([1.0], [[0.1]])
    for call in (lambda: tree.sequence_values(0, one_d), lambda: dp.input_values(0, one_d)):
        with pytest.raises(ValueError, match=r"belief is a density over 1 dimension\(s\), but the system's state has 2"):
            call()
    with pytest.raises(TypeError, match="belief must be a GaussianMixture"):
        tree.sequence_values(0, [1.0, 0.0])
    with pytest.raises(ValueError, match="x must be finite states of shape"):
        dp.state_values([[np.nan, 0.0]])
    with pytest.raises(ValueError, match=r"n must be a stage 0..1 of the plan, got 2"):
        dp.state_values([[1.0, 0.0]], n=2)
    with pytest.raises(ValueError, match="beta must be a finite number, got 'x'"):
        UKFEstimator(s, beta="x")


def test_an_input_component_the_model_never_uses_is_refused_and_a_transposed_set_is_named():
    """U given as (m, |U|) had been accepted: 2 'members' of 5 components, three of them unused."""
    U = np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.4], [0.5, -0.4], [1.0, 0.0]])

    def unicycle(x, u):
        return ca.vertcat(x[0] + u[0] * ca.cos(x[2]), x[1] + u[0] * ca.sin(x[2]), x[2] + u[1])
    common = dict(dynamics=unicycle, state_dim=3, process_noise=np.eye(3) * 0.01, measurement_noise=np.eye(3) * 0.04)
    assert System(inputs=U, **common).inputs.shape == (5, 2)
    with pytest.raises(ValueError, match=r"^inputs: component\(s\) \[2, 3, 4\] of the 5-dimensional inputs affect "
                                         r"neither the dynamics nor the process noise \(with 5 components and 2 "
                                         r"members, was it given transposed\?\); inputs must be \(\|U\|, m\)"):
        System(inputs=U.T, **common)
    # a component used by the process noise only counts as used; one used nowhere is refused
    noisy = dict(common, dynamics=lambda x, u: ca.vertcat(x[0] + u[0], x[1], x[2]),
                 process_noise=lambda x, u: ca.diag(ca.vertcat(0.01 + u[1] ** 2, 0.01, 0.01)))
    assert System(inputs=U, **noisy).inputs.shape == (5, 2)
    with pytest.raises(ValueError, match=r"^inputs: component\(s\) \[1\] of the 2-dimensional .*process noise; "):
        System(inputs=U, **dict(noisy, process_noise=np.eye(3) * 0.01))


def test_a_plain_number_is_the_measurement_of_a_system_measured_in_one_value():
    """New-user review L4: `c.step(0, 20.0)` on a one-state heater was refused with "measurement
    must have shape (1), got ()"; a number is taken for p = 1, and the shape reads (1,)."""
    heater = System(dynamics=lambda x, u: 0.9 * x + u, state_dim=1, inputs=[0.0, 1.0], process_noise=[[0.1]],
                    measurement_noise=[[0.2]])
    np.testing.assert_array_equal(heater.check_measurement(20.0), [20.0])
    np.testing.assert_array_equal(heater.check_measurement(np.float32(2.5)), [2.5])
    np.testing.assert_array_equal(heater.check_measurement(np.array(3)), [3.0])
    for not_a_number in (True, None, "1.0"):        # as before: refused by the general check
        with pytest.raises((TypeError, ValueError), match="measurement") as err:
            heater.check_measurement(not_a_number)
        assert "NaN" not in str(err.value)
    with pytest.raises(ValueError, match=r"measurement must have shape \(1,\), got \(2,\)"):
        heater.check_measurement([1.0, 2.0])
    robot = make_system()
    with pytest.raises(ValueError, match=r"measurement must have shape \(2,\), got \(\)"):
        robot.check_measurement(1.0)                      # p = 2: a number is not a measurement
