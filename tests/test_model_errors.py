"""A model written the way a new user writes one: math functions, a row of inputs, one input,
a model that leaves its domain during a run. Each gets an error that names the cause."""

import math
import re
import warnings

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import MixtureFunction, Reward, StageReward, System, make_controller
from nmpc_compare import controller_names

NOISE = dict(process_noise=0.01 * np.eye(2), measurement_noise=0.01 * np.eye(2))


def pendulum(sin):
    return lambda x, u: [x[0] + 0.1 * x[1], x[1] + 0.1 * (-9.81 * sin(x[0]) + u)]


def test_numpy_functions_on_symbols_give_the_model_without_a_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # CasADi's FutureWarning about numpy on symbols
        s = System(dynamics=pendulum(np.sin), state_dim=2, inputs=[-4.0, 0.0, 4.0], **NOISE)
    want = [1.0 + 0.05, 0.5 + 0.1 * (-9.81 * math.sin(1.0) + 4.0)]
    assert np.allclose(s.mean_next([1.0, 0.5], [4.0]), want, rtol=0, atol=1e-14)


@pytest.mark.parametrize("where", ["dynamics", "process_noise", "measurement"])
def test_a_math_function_on_a_symbol_is_refused_naming_the_cause(where):
    kw = dict(dynamics=pendulum(ca.sin), state_dim=2, inputs=[-4.0, 0.0, 4.0], **NOISE)
    if where == "dynamics":
        kw["dynamics"] = pendulum(math.sin)
    elif where == "process_noise":
        kw["process_noise"] = lambda x, u: ca.diag(ca.vertcat(0.01, 0.01 * math.exp(x[0])))
    else:
        kw["measurement"] = lambda x: [math.atan(x[0]), x[1]]
    with pytest.raises(ValueError, match=rf"^{where} holds the constant NaN, which makes the model NaN; most often a function of the math module"):
        System(**kw)


def test_a_row_of_inputs_is_refused_with_the_spelling_for_scalar_inputs():
    with pytest.raises(ValueError, match=r"inputs has shape \(1, 3\): one input value of dimension 3.*"
                                         r"flat list \[-4.0, 0.0, 4.0\]"):
        System(dynamics=pendulum(ca.sin), state_dim=2, inputs=[[-4.0, 0.0, 4.0]], **NOISE)
    # a wrongly shaped result names the input size the dynamics were called with
    with pytest.raises(ValueError, match=r"got shape \(4, 1\) \(called with a state of size 2 and an input of size 3"):
        System(dynamics=lambda x, u: [x[0] + u, x[1]], state_dim=2, inputs=[[-4, 0, 4], [1, 2, 3]], **NOISE)


@pytest.mark.parametrize("name", controller_names())
def test_every_controller_refuses_an_input_set_of_one(name):
    one = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[0.5], process_noise=[[0.01]],
                 measurement_noise=[[0.01]], region=([-2.0], [2.0]))
    reward = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0]], gm_covs=[[[1.0]]])))
    with pytest.raises(ValueError, match=r"single member \[0.5\], so a controller has nothing to choose"):
        make_controller(name, one, reward, horizon=2)


@pytest.mark.parametrize("name", ["deterministic", "stochastic-tree", "particle"])
def test_a_model_that_leaves_its_domain_names_the_state_and_input(name):
    tank = System(dynamics=lambda x, u: x + 0.1 * ca.sqrt(x) + u, state_dim=1, inputs=[0.0, 0.25, 0.5],
                  process_noise=[[0.01]], measurement_noise=[[0.01]])
    reward = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0]], gm_covs=[[[1.0]]])))
    ctrl = make_controller(name, tank, reward, horizon=2)
    ctrl.reset(0)
    with np.errstate(all="ignore"), pytest.raises(
            FloatingPointError, match=r"the system's a\(x, u\) is \[nan\] at x = \[-1.0\] \(the belief's mean\), u = \[0.0\]"):
        ctrl.step(0, np.array([-1.0]))


# ---- a model undefined or not differentiable where the belief sits (a new user's tank, review s8)
def _pump_tank(dynamics=None, **kw):
    """A tank whose outflow sqrt(max(x, 0)) has da/dx = -inf at x = 0 and NaN below."""
    dynamics = dynamics or (lambda x, u: x + 0.5 * u - 0.3 * np.sqrt(np.maximum(x, 0.0)))
    kw = {"process_noise": [[0.05 ** 2]], "measurement_noise": [[0.15 ** 2]], **kw}
    return System(dynamics=dynamics, state_dim=1, inputs=[0.0, 0.5, 1.0], region=([0.0], [4.0]), **kw)


_PEAK = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.5]], gm_covs=[[[0.3]]])))


def test_the_ekf_refuses_a_jacobian_that_is_not_finite_at_its_mean_naming_it():
    """Before: the prediction stored a NaN covariance and the next update failed inside scipy
    ('array must not contain infs or NaNs')."""
    from nmpc_compare.kalman import EKFEstimator
    est = EKFEstimator(_pump_tank())
    est.reset()
    est.update(0, np.array([-0.12]))
    with pytest.raises(FloatingPointError, match=r"^EKFEstimator: da/dx is \[\[nan\]\] at the belief's mean "
                                                 r"x = \[-0.12\], u = \[1.0\] \(step 0\); the filter needs a model"):
        est.applied(0, np.array([1.0]))
    ctrl = make_controller("deterministic", _pump_tank(), _PEAK, horizon=2, estimator="ekf")
    ctrl.reset(0)
    with pytest.raises(FloatingPointError, match=r"EKFEstimator: da/dx is \[\[nan\]\]"):
        ctrl.step(0, np.array([-0.12]))


def test_the_ukf_refuses_a_belief_that_is_not_finite_after_its_prediction():
    from nmpc_compare.kalman import UKFEstimator
    est = UKFEstimator(_pump_tank(dynamics=lambda x, u: x + 0.1 * np.log(x) + 0.5 * u))
    est.reset()
    est.update(0, np.array([0.05]))        # sigma points at 0.05 ± 0.15: the log's domain is left
    with np.errstate(all="ignore"), pytest.raises(
            FloatingPointError, match=r"^UKFEstimator: a\(x, u\) is not finite at the sigma point x = \[-0.0999\d*\] "
                                      r"of the belief \(mean \[0.05\]; step 0, u = \[0.0\]\)"):
        est.applied(0, np.array([0.0]))


def test_a_non_finite_prediction_from_the_jacobian_at_the_mean_names_the_jacobian():
    """Before: 'a(x, u) and Q(x, u) are finite at the belief's mean ... so it arises further along
    the horizon', though the EKF baselines linearise at the mean, where da/dx = -inf."""
    ctrl = make_controller("ekf-ipopt", _pump_tank(), _PEAK, horizon=2)
    ctrl.reset(0)
    with np.errstate(all="ignore"), pytest.raises(
            FloatingPointError, match=r"the predicted value at step 0 is not finite \(nan\); the system's da/dx is "
                                      r"\[\[-inf\]\] at x = \[0.0\] \(the belief's mean\), u = \[0.0\]$"):
        ctrl.step(0, np.array([0.0]))


@pytest.mark.parametrize("name", ["stochastic-tree", "particle"])
def test_a_non_finite_prediction_from_the_beliefs_spread_names_the_point_it_reached(name):
    """The belief N(0.05, 0.15^2) is inside log's domain at its mean, not one std below it."""
    ctrl = make_controller(name, _pump_tank(dynamics=lambda x, u: x + 0.1 * np.log(x) + 0.5 * u), _PEAK,
                           horizon=2)
    ctrl.reset(0)
    with np.errstate(all="ignore"), pytest.raises(
            FloatingPointError, match=r"the system's a\(x, u\) is not finite at x = \[-0.0999+\d*\], 1 standard "
                                      r"deviation\(s\) from the belief's mean x = \[0.05\], u = \[0.0\]: the belief's "
                                      r"spread reaches where the model is not defined$"):
        ctrl.step(0, np.array([0.05]))


@pytest.mark.parametrize("name", ["stochastic-tree", "stochastic-dp"])
def test_a_belief_too_large_for_float64_to_resolve_its_spread_is_named(name):
    """A measurement of 1e300 m: the spread 0.5 is below the spacing of float64 there (1.5e284),
    so the placed points round to the mean. Before: 'it arises further along the horizon'."""
    from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
    ctrl = make_controller(name, robot_wall_system(), robot_wall_reward(), horizon=2)
    ctrl.reset(0)
    spacing = np.spacing(1e300)
    assert spacing > 1e280
    with np.errstate(all="ignore"), pytest.raises(
            FloatingPointError, match=r"the belief's mean x = \[1e\+300, 0.0\] is so large against its standard "
                                      r"deviations \[0.5, 0.05\] that float64 barely tells the points of its spread "
                                      r"apart \(its spacing there is \[" + re.escape(repr(float(spacing)))):
        ctrl.step(0, np.array([1e300, 0.0]))
    # far, but resolvable: nothing is near any reward component, and every input is worth 0
    ctrl.reset(0)
    assert ctrl.step(0, np.array([1e8, 0.0])).predicted_value == 0.0


@pytest.mark.parametrize("where", ["process_noise", "measurement"])
def test_a_model_callable_that_raises_is_named_in_one_line(where):
    """As dynamics already was; before, the user's own KeyError or IndexError came out bare."""
    kw = {"process_noise": lambda x, u: {}["a"]} if where == "process_noise" else \
        {"measurement": lambda x: [][0]}
    called = "a state of size 1 and an input of size 1" if where == "process_noise" else "a state of size 1"
    with pytest.raises(ValueError, match=rf"^{where} could not be evaluated with {called}: \S"):
        _pump_tank(**kw)


def test_an_exception_in_the_users_model_names_its_type_and_the_users_line():
    """A new user's KeyError in dynamics came out as "...: 'b'", without its type or where."""
    table = {"a": 1.0}

    def dynamics(x, u):
        return x + table["b"] * u
    line = dynamics.__code__.co_firstlineno + 1
    with pytest.raises(ValueError, match=rf"^dynamics could not be evaluated with a state of size 1 and an input of "
                                         rf"size 1: KeyError: 'b' \(at {re.escape(__file__)}:{line} in dynamics\)$"):
        _pump_tank(dynamics=dynamics)
    with pytest.raises(ValueError, match=r"truth value of a CasADi SXElem symbolic expression\. \(x, u and k are CasADi "
                                         r"symbols: use casadi\.if_else"):
        _pump_tank(dynamics=lambda x, u: x if x[0] > 0 else x + u)


@pytest.mark.parametrize("y", [["1.0"], np.array(["1.0"]), "1.0", [b"1"]])
def test_a_measurement_given_as_text_is_refused(y):
    """numpy reads "1.0" as 1.0; a number given as text is most likely a parsing mistake upstream."""
    ctrl = make_controller("deterministic", _pump_tank(), _PEAK, horizon=2)
    ctrl.reset(0)
    with pytest.raises(TypeError, match=r"^measurement must be an array of numbers, got "):
        ctrl.step(0, y)


@pytest.mark.parametrize("which", ["process_noise", "measurement_noise"])
def test_a_noise_free_channel_is_refused_with_the_remedy(which):
    """A new user: noise in only some channels is common in control; the refusal said only
    'smallest eigenvalue 0'. An indefinite matrix gets no such hint (it is no noise model)."""
    singular = {which: np.diag([0.0, 0.01])}
    kw = {"process_noise": np.eye(2) * 0.01, "measurement_noise": np.eye(2) * 0.01}
    make = lambda **over: System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.1 * x[1], x[1] + 0.1 * u), state_dim=2,
                                 inputs=[-1.0, 0.0, 1.0], **{**kw, **over})
    with pytest.raises(ValueError, match=rf"^{which} must be positive definite \(smallest eigenvalue 0\): a channel "
                                         r"without noise is not supported .* give it a small variance of its own"):
        make(**singular)
    with pytest.raises(ValueError, match=rf"^{which} must be positive definite \(smallest eigenvalue -0.1\)$"):
        make(**{which: np.diag([-0.1, 0.01])})


def test_a_spread_that_leaves_the_models_domain_is_named_far_from_the_origin_too():
    """A review: the spread test above moved to x = 1e6 and scaled by 1e-4 (std 1.5e-5, 1.3e5
    ulps of x there) was blamed on float64 ('so large against its standard deviations that
    float64 cannot tell the points of its spread apart'), not on log's domain 1 std below."""
    s, x0 = 1e-4, 1e6
    system = System(dynamics=lambda x, u: x + 0.1 * s * np.log((x - x0) / s) + 0.5 * s * u, state_dim=1,
                    inputs=[0.0, 0.5, 1.0], process_noise=[[(0.05 * s) ** 2]],
                    measurement_noise=[[(0.15 * s) ** 2]], region=([x0], [x0 + 4 * s]))
    peak = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[x0 + 1.5 * s]], gm_covs=[[[0.3 * s * s]]])))
    ctrl = make_controller("stochastic-tree", system, peak, horizon=2)
    ctrl.reset(0)
    with np.errstate(all="ignore"), pytest.raises(
            FloatingPointError, match=r"1 standard deviation\(s\) from the belief's mean .*: the belief's spread "
                                      r"reaches where the model is not defined$"):
        ctrl.step(0, np.array([x0 + 0.05 * s]))


def _wrapped(f):
    """A decorator without functools.wraps: the wrapper's signature is (*args, **kwargs)."""
    def wrapper(*args, **kwargs):
        return f(*args, **kwargs)
    return wrapper


def test_a_casadi_function_or_a_wrapped_model_is_called_with_its_own_arguments():
    """A user trial: a casadi.Function (signature (*args, **kwargs)) was called with no
    arguments, and so was a model wrapped by a decorator without functools.wraps."""
    x, u, k = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("k")
    plain = System(dynamics=pendulum(np.sin), state_dim=2, inputs=[-4.0, 0.0, 4.0], **NOISE)
    want = [1.0 + 0.05, 0.5 + 0.1 * (-9.81 * math.sin(1.0) + 4.0)]
    as_function = ca.Function("f", [x, u], [ca.vertcat(*pendulum(ca.sin)(x, u))])
    for dynamics in (as_function, _wrapped(pendulum(np.sin))):
        s = System(dynamics=dynamics, state_dim=2, inputs=[-4.0, 0.0, 4.0], **NOISE)
        assert np.allclose(s.mean_next([1.0, 0.5], [4.0]), want, rtol=0, atol=1e-14)
        assert np.array_equal(s.mean_next([1.0, 0.5], [4.0]), plain.mean_next([1.0, 0.5], [4.0]))
    # with k: three arguments, time-variant
    drift = _wrapped(lambda x, u, k: [x[0] + 0.1 * k, x[1] + u])
    s = System(dynamics=drift, state_dim=2, inputs=[-1.0, 1.0], time_variant=True, **NOISE)
    assert np.allclose(s.mean_next([1.0, 0.5], [1.0], 3), [1.3, 1.5], rtol=0, atol=1e-14)
    tv = ca.Function("g", [x, u, k], [ca.vertcat(x[0] + 0.1 * k, x[1] + u)])
    s = System(dynamics=tv, state_dim=2, inputs=[-1.0, 1.0], time_variant=True, **NOISE)
    assert np.allclose(s.mean_next([1.0, 0.5], [1.0], 3), [1.3, 1.5], rtol=0, atol=1e-14)
    # a wrapped model that fails either way: one line naming dynamics and both attempts
    with pytest.raises(ValueError, match=r"^dynamics could not be evaluated .*its parameters could not be read "
                                         r"from its signature .*with 3 arguments .* and with 2"):
        System(dynamics=_wrapped(lambda a, b, c, d: a), state_dim=2, inputs=[-1.0, 1.0], **NOISE)


@pytest.mark.parametrize("dynamics", [lambda x: 0.9 * x, lambda x, u: 0.9 * x])
def test_dynamics_the_input_does_not_enter_is_refused(dynamics):
    """A user trial: a model without u was accepted, and every input predicted the same state."""
    with pytest.raises(ValueError, match=r"^dynamics: the input u affects neither the dynamics nor the process "
                                         r"noise"):
        System(dynamics=dynamics, state_dim=2, inputs=[-1.0, 0.0, 1.0], **NOISE)
    # an input that sets only the noise (a sensing or actuation mode) is a model
    s = System(dynamics=lambda x, u: 0.9 * x, state_dim=2, inputs=[0.0, 1.0],
               process_noise=lambda x, u: (0.01 + 0.1 * u) * np.eye(2), measurement_noise=0.01 * np.eye(2))
    assert np.allclose(s.process_cov(np.zeros(2), np.array([1.0])), 0.11 * np.eye(2))
