"""The registered experiments load, and the rewards they fix have the properties they claim."""

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.stats import multivariate_normal

from nmpc_compare.examples import robot_wall
from nmpc_compare.mixtures import MixtureFunction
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
    # What the variant is, from the reconstruction's own parameters (not its constants): the
    # reconstruction with its one negative component removed, the peak mean moved (so that the
    # maximum stays at x = 1) and the weights rescaled (so that it stays 1), rounded to 4 decimals.
    # It is not literally "full minus that component": the rescaling (about 5e-4) and the moved
    # peak (about 1e-3 in x) are why a plain comparison needed rtol=2e-3.
    full = robot_wall.robot_wall_state_reward()
    assert full.n_dm == 0
    (neg,) = np.flatnonzero(full.gm_weights < 0)
    keep = np.flatnonzero(full.gm_weights > 0)
    assert g.n_gm == keep.size == full.n_gm - 1
    peak = int(np.argmax(full.gm_weights))                  # of the reconstruction ...
    at = int(np.flatnonzero(keep == peak)[0])              # ... and of the variant
    np.testing.assert_array_equal(g.gm_covs, full.gm_covs[keep])
    moved = g.gm_means - full.gm_means[keep]
    np.testing.assert_array_equal(np.delete(moved, at, axis=0), 0.0)
    assert moved[at, 1] == 0.0 and 0.0 < abs(moved[at, 0]) < 2e-3
    # the scale: the maximum of the unscaled five components with the moved peak
    unscaled = MixtureFunction(gm_weights=full.gm_weights[keep], gm_means=g.gm_means, gm_covs=g.gm_covs)
    scale = _maximum(unscaled)[1]
    assert np.all(np.abs(g.gm_weights - full.gm_weights[keep] / scale) <= 5e-5)     # 4-decimal rounding

    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-3.0, 9.0, 500), rng.uniform(-1.3, 1.3, 500)])

    def component(w, m, c):
        return w * multivariate_normal(mean=m, cov=c).pdf(pts)

    removed = component(full.gm_weights[neg], full.gm_means[neg], full.gm_covs[neg])
    peak_at = component(full.gm_weights[peak], full.gm_means[peak], full.gm_covs[peak])
    peak_moved = component(full.gm_weights[peak], g.gm_means[at], full.gm_covs[peak])
    # the reconstruction is its components: minus the removed one, exactly the other five
    np.testing.assert_allclose(full(pts) - removed, sum(component(full.gm_weights[j], full.gm_means[j],
                                                                  full.gm_covs[j]) for j in keep),
                               rtol=0, atol=1e-12)
    # the reconstruction minus exactly that component, its peak moved, divided by the scale ...
    want = (full(pts) - removed - peak_at + peak_moved) / scale
    # ... is the variant up to the rounding of its weights: |error| <= 5e-5 sum_j N_j(x)
    unit = sum(component(1.0, m, c) for m, c in zip(g.gm_means, g.gm_covs))
    assert np.all(np.abs(g(pts) - want) <= 5e-5 * unit + 1e-12)
    # and the variant is exactly its five components (by hand), to rounding in the last digits
    by_hand = sum(component(w, m, c) for w, m, c in zip(g.gm_weights, g.gm_means, g.gm_covs))
    np.testing.assert_allclose(g(pts), by_hand, rtol=1e-12, atol=1e-14)
