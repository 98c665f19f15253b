"""A model written the way a new user writes one: math functions, a row of inputs, one input,
a model that leaves its domain during a run. Each gets an error that names the cause."""

import math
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
