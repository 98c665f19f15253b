"""check_controller: every built-in controller passes; each broken property is caught and named."""

import numpy as np
import pytest

from nmpc_compare import Decision, controller_names
from nmpc_compare.checker import ControllerCheckError, check_controller
from nmpc_compare.interface import _REGISTRY, Choice, Controller, make_controller


@pytest.mark.parametrize("name", controller_names())
def test_every_built_in_controller_passes(name):
    check_controller(name)


class GlobalRandom(Controller):
    """Draws its input from numpy's global generator, not the one given to reset."""
    def _decide(self, k, belief):
        return Choice(input_index=int(np.random.randint(self.system.n_inputs)), predicted_value=0.0)


class Leaky(Controller):
    """Counts steps over its whole life: the second run differs from the first."""
    steps = 0

    def _decide(self, k, belief):
        self.steps += 1
        return Choice(input_index=self.steps % self.system.n_inputs, predicted_value=0.0)


class WrongValue(Controller):
    def _decide(self, k, belief):
        return Choice(input_index=0, predicted_value=float("nan") if k == 2 else 0.0)


class Loose:
    """Not a Controller subclass: its decisions and its checks are its own."""
    def __init__(self, system, reward, horizon=3, lie=None):
        self.inner, self.system, self.lie = make_controller("deterministic", system, reward, horizon=horizon), system, lie

    def reset(self, rng):
        self.inner.reset(rng)

    def step(self, k, y):
        if self.lie == "accepts" and (len(y) != self.system.measurement_dim or np.any(np.isnan(y))):
            return Decision(input=self.system.inputs[0], input_index=0, predicted_value=0.0, wall_time_s=0.0)
        d = self.inner.step(k, y)
        if self.lie == "input" and k == 1:
            return Decision(input=self.system.inputs[(d.input_index + 1) % 3], input_index=d.input_index,
                            predicted_value=d.predicted_value, wall_time_s=d.wall_time_s)
        if self.lie == "reason":
            return Decision(input=d.input, input_index=d.input_index, predicted_value=d.predicted_value,
                            wall_time_s=d.wall_time_s, fell_back=True)
        return d


class Mutates(Controller):
    """Rescales the terminal reward it was given: every other controller of a study would see it."""
    def __init__(self, system, reward, **kw):
        super().__init__(system, reward, **kw)
        reward.terminal = reward.stage(0).state.scaled(5.0)

    def _decide(self, k, belief):
        return Choice(input_index=0, predicted_value=0.0)


class AlwaysFallsBack(Controller):
    def _decide(self, k, belief):
        return Choice(input_index=0, predicted_value=0.0, fell_back=True, fallback_reason="off its grid")


@pytest.fixture
def registered():
    added = {"t-global": GlobalRandom, "t-leaky": Leaky, "t-nan": WrongValue, "t-loose": Loose,
             "t-mutates": Mutates, "t-falls-back": AlwaysFallsBack}
    _REGISTRY.update(added)
    yield
    for name in added:
        _REGISTRY.pop(name, None)


@pytest.mark.parametrize("name, settings, message", [
    ("t-global", {}, r"t-global: two fresh instances gave other decisions for the same seed .*generator given to reset"),
    ("t-leaky", {}, r"t-leaky: the same seed gave other decisions after another run .*reset\(\) must clear"),
    ("t-nan", {}, r"t-nan: step 2 raised FloatingPointError: .*predicted value at step 2 is not finite"),
    ("t-loose", {"lie": "input"}, r"t-loose: step 1: input \[.*\] is not inputs\[\d\]"),
    ("t-loose", {"lie": "reason"}, r"t-loose: step 0: fallback_reason must be a str exactly when fell_back"),
    ("t-loose", {"lie": "accepts"}, r"t-loose: a measurement of the wrong shape was accepted"),
    ("t-mutates", {}, r"t-mutates: the system or the reward changed while it was built or ran"),
    ("t-falls-back", {}, r"t-falls-back: every step of the check fell back \(off its grid\)"),
    ("t-loose", {"no_such": 1}, r"t-loose: it does not build with make_controller \(TypeError"),
])
def test_each_broken_property_is_named(registered, name, settings, message):
    # 20 steps: two runs of numpy's global generator agree on 5 draws from 3 inputs once in 243
    with pytest.raises(ControllerCheckError, match=message):
        check_controller(name, settings=settings, steps=20)


def test_an_honest_duck_typed_controller_passes(registered):
    check_controller("t-loose")


def test_the_check_runs_where_the_system_is_defined():
    # a heater whose noise variance 0.005 x is positive only for x > 0, and no region: from the
    # default box [-1, 1] the check cannot simulate it and says so; from the study's box it passes
    from nmpc_compare import MixtureFunction, Reward, System
    heater = System(dynamics=lambda x, u: x + 0.1 * (10.0 - x) + u, state_dim=1, inputs=[0.0, 1.0, 2.0],
                    process_noise=lambda x, u: 0.005 * x[0], measurement_noise=[[0.25]])
    comfort = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[21.0]], gm_covs=[[[1.0]]]))
    with pytest.raises(ControllerCheckError, match=r"give initial="):
        check_controller("deterministic", heater, comfort)
    for name in ("deterministic", "stochastic-tree", "particle", "ekf-ipopt"):
        check_controller(name, heater, comfort, initial=([15.0], [24.0]))
    # a study's factories, and numbers for a 1-D box, serve as well
    check_controller("stochastic-tree", lambda: heater, lambda: comfort, initial=(15.0, 24.0))
    # and a study's Gaussian initial states (the check draws from the Gaussian and evaluates the
    # system over its ±3 std box: here where the noise is defined, whereas around 2 with std 1
    # that box reaches x < 0)
    from nmpc_compare.study import GaussianInitial
    check_controller("deterministic", heater, comfort, initial=GaussianInitial([19.5], [[1.0]]))
    with pytest.raises(ControllerCheckError, match=r"give initial="):
        check_controller("deterministic", heater, comfort, initial=GaussianInitial([2.0], [[1.0]]))
    with pytest.raises(TypeError, match="system and reward must be a System and a Reward"):
        check_controller("deterministic", heater, "comfort")


def test_the_documented_controller_passes_the_check_and_runs_in_a_study(tmp_path):
    """docs/own_controller.md: the example file, its check, and a study file that uses it, run
    with two workers (which re-load the study file, and so register the controller)."""
    import json
    import os
    import re
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = open(os.path.join(root, "docs", "own_controller.md")).read()
    controller, check = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(controller.strip().splitlines()) < 40
    (tmp_path / "shooting.py").write_text(controller)
    (tmp_path / "check.py").write_text(check)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{root}")
    res = subprocess.run([sys.executable, "check.py"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=180, env=env)
    assert res.returncode == 0, res.stderr
    study = re.search(r"\n((?:    .*\n)+)\nand run it", text).group(1)
    study = "\n".join(line[4:] for line in study.splitlines())
    (tmp_path / "my_study.py").write_text(study + "\nstudy = study.replace(runs=4, steps=5, horizon=3)\n")
    res = subprocess.run([sys.executable, "-m", "nmpc_compare.cli", "run", "my_study.py", "--workers", "2",
                          "--out", "out", "--no-progress"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    summary = json.load(open(tmp_path / "out" / "summary.json"))
    assert summary["runs"] == 4 and summary["controllers"]["random-shooting"]["failed_runs"] == 0
    # with far more samples than the 27 sequences of U^3 it finds the exhaustive noise-free
    # optimum: the deterministic NMPC's decisions and values
    import importlib.util
    spec = importlib.util.spec_from_file_location("doc_shooting", tmp_path / "shooting.py")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
        system, reward = robot_wall_system(), robot_wall_reward()

        def as_deterministic(reward, seed, steps):
            shoot = make_controller("random-shooting", system, reward, horizon=3, samples=2000)
            det = make_controller("deterministic", system, reward, horizon=3)
            shoot.reset(1), det.reset(1)
            for k, y in enumerate(np.random.default_rng(seed).uniform([-0.5, -0.8], [6.0, 0.8], size=(steps, 2))):
                a, b = shoot.step(k, y), det.step(k, y)
                assert a.input_index == b.input_index
                assert a.predicted_value == pytest.approx(b.predicted_value, rel=1e-12)
        as_deterministic(reward, 4, 10)
        # and with a reward that changes with time (its plans take stages k ... k + N - 1)
        from nmpc_compare import MixtureFunction, TimeVariantReward

        def stage(k):                   # the robot's reward, its peaks turned to alpha = 0.4 from k = 3 on
            g = reward.stage(0).state
            means = g.gm_means + ([0.0, 0.4] if k >= 3 else 0.0)
            return MixtureFunction(gm_weights=g.gm_weights, gm_means=means, gm_covs=g.gm_covs)
        as_deterministic(TimeVariantReward(stage), 5, 6)
    finally:
        _REGISTRY.pop("random-shooting", None)


FIRST_BELIEFS = []


class RecordsFirstBelief(Controller):
    """Keeps the mean of its belief at k = 0 (the first measurement, N(y_0, R))."""
    def _decide(self, k, belief):
        if k == 0:
            FIRST_BELIEFS.append(belief.means[0].copy())
        return Choice(input_index=0, predicted_value=0.0)


def test_the_check_draws_initial_states_from_a_gaussian_not_from_its_box():
    """Along a strongly correlated Gaussian the states have x0 ≈ x1; its ±3 std box would fill
    the corners (|x0 - x1| < 0.05 in under 2 % of the draws)."""
    from nmpc_compare import MixtureFunction, Reward, System
    from nmpc_compare.study import GaussianInitial
    plane = System(dynamics=lambda x, u: x + u, state_dim=2, inputs=[[0.0, 0.0], [0.1, 0.0]],
                   process_noise=np.eye(2) * 1e-4, measurement_noise=np.eye(2) * 1e-10)
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)]))
    cov = np.array([[1.0, 0.9999], [0.9999, 1.0]])
    _REGISTRY["t-records"] = RecordsFirstBelief
    try:
        FIRST_BELIEFS.clear()
        check_controller("t-records", plane, reward, initial=GaussianInitial([0.0, 0.0], cov))
    finally:
        _REGISTRY.pop("t-records", None)
    assert len(FIRST_BELIEFS) >= 3
    assert all(abs(m[0] - m[1]) < 0.05 for m in FIRST_BELIEFS), FIRST_BELIEFS
    assert max(abs(m[0]) for m in FIRST_BELIEFS) > 0.05         # not all at the mean
