"""The interface's own refusals over every registered controller. The conformance check itself
(well-formed, paired and repeatable decisions) is the public ``nmpc_compare.checker``, run over
every built-in controller in tests/test_checker.py."""

import numpy as np
import pytest

from nmpc_compare import controller_names, make_controller
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system

SYSTEM = robot_wall_system()
REWARD = robot_wall_reward()
HORIZON = 3
_CACHE = {}


def controller(name):
    # Built once per name: construction (DP value function, CasADi solvers) is the slow part,
    # and re-use across runs is exactly what must not leak state.
    if name not in _CACHE:
        _CACHE[name] = make_controller(name, SYSTEM, REWARD, horizon=HORIZON)
    return _CACHE[name]


def test_registry_has_the_paper_controllers():
    names = controller_names()
    for required in ("deterministic", "stochastic-tree", "stochastic-dp"):
        assert required in names


@pytest.mark.parametrize("name", controller_names())
def test_bad_steps_are_refused(name):
    ctrl = controller(name)
    ctrl.reset(0)
    with pytest.raises(ValueError, match="measurement"):
        ctrl.step(0, np.array([1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="measurement must be finite"):
        ctrl.step(0, np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="k must be"):
        ctrl.step(-1, np.array([1.0, 0.0]))


@pytest.mark.parametrize("name", controller_names())
def test_step_before_reset_and_bad_settings(name):
    with pytest.raises(ValueError, match="horizon"):
        make_controller(name, SYSTEM, REWARD, horizon=0)
    with pytest.raises(TypeError, match=f"controller '{name}' has no setting 'no_such_setting'; its settings: horizon, "):
        make_controller(name, SYSTEM, REWARD, horizon=2, no_such_setting=1)
    with pytest.raises(RuntimeError, match="reset"):
        make_controller(name, SYSTEM, REWARD, horizon=2).step(0, np.array([1.0, 0.0]))


def test_unknown_controller_is_named():
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        make_controller("nope", SYSTEM, REWARD)


@pytest.mark.parametrize("name", ["deterministic", "stochastic-tree", "stochastic-dp", "particle"])
def test_exact_ties_go_to_the_first_input(name):
    """A mutation audit: tree and DP breaking ties towards the last sequence had survived. A
    reward 10^4 away is exactly 0 for every sequence: the first input, as ``Decision`` says."""
    from nmpc_compare import MixtureFunction, Reward, StageReward
    far = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[1e4, 0.0]],
                                             gm_covs=[np.diag([1.0, 0.05])])))
    ctrl = make_controller(name, SYSTEM, far, horizon=3)
    ctrl.reset(0)
    decisions = [ctrl.step(k, np.array([3.0, 0.1])) for k in range(2)]
    assert [(d.input_index, d.predicted_value, d.fell_back) for d in decisions] == [(0, 0.0, False)] * 2


def test_a_ctrl_c_that_a_c_extension_turned_into_a_system_error_is_an_interrupt():
    """Found while a test flaked: Ctrl-C inside CasADi's DM.__array__ surfaced as "SystemError:
    ... returned a result with an exception set", which a study would store as a failed run."""
    from nmpc_compare.interface import Controller

    class InterruptedInC(Controller):
        name = "test-interrupted-in-c"

        def _decide(self, k, belief):
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as exc:
                raise SystemError("<function DM.__array__> returned a result with an exception set") from exc

    class RaisedWhileHandling(Controller):
        """The SystemError raised while the interrupt is handled: chained as its context only."""
        name = "test-raised-while-handling"

        def _decide(self, k, belief):
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt:
                raise SystemError("returned a result with an exception set")

    class PlainSystemError(Controller):
        name = "test-plain-system-error"

        def _decide(self, k, belief):
            try:
                raise ValueError("not an interrupt")
            except ValueError as exc:
                raise SystemError("returned a result with an exception set") from exc

    for cls in (InterruptedInC, RaisedWhileHandling):
        ctrl = cls(SYSTEM, REWARD, horizon=1)
        ctrl.reset(0)
        with pytest.raises(KeyboardInterrupt):
            ctrl.step(0, np.array([3.0, 0.1]))
    ctrl = PlainSystemError(SYSTEM, REWARD, horizon=1)      # anything else stays what it is
    ctrl.reset(0)
    with pytest.raises(SystemError, match="exception set"):
        ctrl.step(0, np.array([3.0, 0.1]))


@pytest.mark.parametrize("name", controller_names())
def test_a_time_variant_reward_plans_at_k_as_the_plain_reward_of_its_plan_at_k(name):
    """Every controller, given a TimeVariantReward, decides at time k as it does given the plain
    Reward ``reward.at(k, N)`` from the same measurements: and that is the right decision, to hold
    at 0 while the plan sees the reference at 0, to climb once it sees the step to 3 at k = 5."""
    from nmpc_compare import MixtureFunction, StageReward, System, TimeVariantReward

    def integrator():
        return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-1.0, 0.0, 1.0],
                      process_noise=[[0.3 ** 2]], measurement_noise=[[0.2 ** 2]], region=([-4.0], [7.0]))

    def stage(k):
        peak = MixtureFunction(gm_weights=[1.0], gm_means=[[0.0 if k < 5 else 3.0]], gm_covs=[[[1.0]]])
        return StageReward(peak, input_table=np.array([-0.02, 0.0, -0.03]))

    tracking = TimeVariantReward(stage)
    # the paper's belief N(y_k, R) for all: a filter's belief would depend on the inputs applied
    varying = make_controller(name, integrator(), tracking, horizon=3, estimator="measurement")
    varying.reset(7)
    chosen = {}
    for k in range(5):
        chosen[k] = varying.step(k, np.array([0.0]))
        if k in (0, 4):
            plain = make_controller(name, integrator(), tracking.at(k, 3), horizon=3, estimator="measurement")
            plain.reset(7)
            for j in range(k + 1):
                want = plain.step(j, np.array([0.0]))
            assert (chosen[k].input_index, chosen[k].fell_back) == (want.input_index, want.fell_back), k
            np.testing.assert_allclose(chosen[k].predicted_value, want.predicted_value, rtol=1e-9, atol=1e-12)
    assert chosen[0].input_index == 1 and chosen[4].input_index == 2
