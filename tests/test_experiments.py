"""The registered experiments load, and the rewards they fix have the properties they claim."""

import itertools

import numpy as np
import pytest
from scipy.optimize import minimize

from nmpc_compare.examples import robot_wall
from nmpc_compare.study import load_experiment
from nmpc_compare.study.loading import experiment_names

ALPHAS = np.linspace(-1.3, 1.3, 27)        # the DP region's orientations
BEHIND = np.linspace(-10.0, 0.0, 1001)     # far behind the wall up to the wall


def _state_reward(study):
    _, reward = study.problem
    return reward.stage(0).state


def _maximum(g):
    """The global maximum: a scan of the plotted region, refined by Nelder-Mead from its best point."""
    X, A = np.meshgrid(np.linspace(-3.0, 9.0, 1201), np.linspace(-1.3, 1.3, 261))
    Z = g(np.column_stack([X.ravel(), A.ravel()]))
    start = [X.ravel()[np.argmax(Z)], A.ravel()[np.argmax(Z)]]
    res = minimize(lambda z: -g(z)[0], x0=start, method="Nelder-Mead",
                   options=dict(xatol=1e-10, fatol=1e-14, maxiter=4000))
    return res.x, -res.fun


def _along_x(g, alpha, xs):
    return g(np.column_stack([xs, np.full_like(xs, alpha)]))


@pytest.mark.parametrize("name", ["robot-wall", "robot-wall-no-trough"])
def test_robot_wall_experiments_share_the_protocol(name):
    assert name in experiment_names()
    s = load_experiment(name)
    assert (s.runs, s.steps, s.horizon, s.seed, s.baseline) == (100, 40, 4, 2024, "deterministic")
    system, _ = s.problem
    assert np.allclose(system.process_cov(np.zeros(2), system.inputs[0], 0), np.diag([0.25, 0.0025]))


@pytest.mark.parametrize("name", ["robot-wall", "robot-wall-no-trough"])
def test_robot_wall_rewards_peak_at_one_one_and_favour_away_from_the_wall(name):
    g = _state_reward(load_experiment(name))
    (x, alpha), top = _maximum(g)
    assert abs(x - 1.0) < 1e-3 and abs(alpha) < 1e-6 and abs(top - 1.0) < 1e-4
    # closer to the wall is worse than as far the other way, much worse at the wall itself
    assert g([0.5, 0.0])[0] < g([1.5, 0.0])[0]
    assert g([0.0, 0.0])[0] < g([2.0, 0.0])[0] - 0.2


def test_the_reconstruction_has_a_trough_behind_the_wall_that_rises_again():
    """The property the sensitivity variant removes (docs/results/robot_wall.md)."""
    v = _along_x(robot_wall.robot_wall_state_reward(), 0.0, BEHIND)
    i = np.argmin(v)
    assert v[i] < -0.05 and -2.0 < BEHIND[i] < 0.0 and v[0] > v[i] + 0.05


def test_the_variant_without_trough_rises_from_behind_the_wall_to_the_peak():
    g = _state_reward(load_experiment("robot-wall-no-trough"))
    assert np.all(g.gm_weights > 0) and g.n_dm == 0      # hence g >= 0
    for alpha in ALPHAS:
        v = _along_x(g, alpha, np.linspace(-10.0, 1.0, 1101))
        assert np.all(np.diff(v) >= -1e-12), alpha
    # and it is the reconstruction's five positive components, otherwise unchanged
    full = robot_wall.robot_wall_state_reward()
    pts = np.array(list(itertools.product([2.5, 4.0, 6.0], [-0.3, 0.0, 0.3])))
    assert np.allclose(g(pts), full(pts) + 0.3924 * np.array(
        [np.exp(-0.5 * ((p[0] + 0.8) ** 2 / 0.25 + p[1] ** 2 / 0.8)) / (2 * np.pi * np.sqrt(0.2)) for p in pts]),
        rtol=2e-3, atol=1e-6)
