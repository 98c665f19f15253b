"""Findings of the new-user review (L2: plotting defaults, L4: discoverable controller settings)."""

from __future__ import annotations

import inspect

import matplotlib.pyplot as plt
import numpy as np
import pytest

from nmpc_compare import MixtureFunction, interface
from nmpc_compare.examples.robot_wall import robot_wall_state_reward
from nmpc_compare.interface import controller_names, controller_settings, make_controller
from nmpc_compare.plotting import default_range, plot_reward


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


# ------------------------------------------------------------------ L2: plot_reward's defaults
def far_from_the_robot():
    """A 2-D function nowhere near the robot's x in (-1, 7), alpha in (-1, 1)."""
    return MixtureFunction(gm_weights=[1.0, -0.5], gm_means=[[100.0, -50.0], [104.0, -40.0]],
                           gm_covs=[np.diag([4.0, 1.0]), np.diag([1.0, 9.0])],
                           dm_weights=[0.2], dm_points=[[120.0, -45.0]])


def test_default_range_is_means_plus_minus_three_std_and_the_dirac_points():
    g = far_from_the_robot()
    # axis 0: 100 - 3*2 = 94 … max(100 + 6, 104 + 3, Dirac 120) = 120
    assert default_range(g, 0) == pytest.approx((94.0, 120.0))
    # axis 1: min(-50 - 3, -40 - 9) = -53 … max(-47, -31) = -31 (the Dirac point -45 is inside)
    assert default_range(g, 1) == pytest.approx((-53.0, -31.0))
    one_point = MixtureFunction(dm_weights=[1.0], dm_points=[[3.0]])
    assert default_range(one_point, 0) == (2.0, 4.0)                 # zero width: widened by 1
    with pytest.raises(ValueError, match="axis must be an integer in 0 .. 1"):
        default_range(g, 2)


def test_plot_reward_defaults_are_generic():
    g = far_from_the_robot()
    fig = plot_reward(g)
    ax, colorbar = fig.axes[0], fig.axes[1]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x_1", "x_2")
    assert ax.get_xlim() == pytest.approx((94.0, 120.0)) and ax.get_ylim() == pytest.approx((-53.0, -31.0))
    assert colorbar.get_ylabel() == "g(x)" and ax.get_title() == "reward g(x)"
    assert "wall" not in fig.axes[0].get_xlabel()
    # 1-D: the same derivation and x_1
    line = MixtureFunction(gm_weights=[1.0], gm_means=[[10.0]], gm_covs=[[[0.25]]])
    ax1 = plot_reward(line).axes[0]
    xs = ax1.lines[0].get_xdata()
    assert (xs.min(), xs.max()) == pytest.approx((8.5, 11.5))
    assert (ax1.get_xlabel(), ax1.get_ylabel()) == ("x_1", "g(x)")


def test_plot_reward_uses_what_it_is_given():
    g = robot_wall_state_reward()
    labels = ("x (distance to the wall)", "alpha (orientation)")
    fig = plot_reward(g, x_range=(-1.0, 7.0), alpha_range=(-1.0, 1.0), labels=labels,
                      value_label="g(x, alpha)", wall=0.0, title="robot")
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == labels
    assert ax.get_xlim() == pytest.approx((-1.0, 7.0)) and ax.get_ylim() == pytest.approx((-1.0, 1.0))
    assert fig.axes[1].get_ylabel() == "g(x, alpha)" and ax.get_title() == "robot"
    with pytest.raises(ValueError, match="labels must name each of the function's 2 coordinate"):
        plot_reward(g, labels=("x only",))
    with pytest.raises(ValueError, match="x_range must be"):
        plot_reward(g, x_range=(1.0, 1.0))


# ----------------------------------------------------------- L4: a controller's settings
def test_controller_settings_lists_every_setting_with_its_default():
    assert controller_settings("stochastic-tree") == {
        "horizon": 4, "estimator": None, "points_per_axis": 5, "placement": "gauss-hermite", "spread": 2.5}
    assert list(controller_settings("particle")) == ["horizon", "estimator", "n_particles"]
    for name in controller_names():
        settings = controller_settings(name)
        assert "horizon" in settings and "estimator" in settings, name
        # the same list the error for a misspelt setting gives
        with pytest.raises(TypeError) as err:
            make_controller(name, None, None, not_a_setting=1)
        assert str(err.value).endswith("its settings: " + ", ".join(settings)), name
        # and what a study records, but for the horizon
        assert set(interface.controller_defaults(name)) == set(settings) - {"horizon"}, name
    with pytest.raises(ValueError, match="unknown controller 'stochastic-tre'; registered: ") as err:
        controller_settings("stochastic-tre")      # (other tests may have registered theirs)
    assert "deterministic, ekf-bonmin" in str(err.value)


def test_controller_settings_of_a_factory_with_a_required_setting_and_kwargs(monkeypatch):
    def factory(system, reward, *, horizon=3, scale, **extra):
        raise AssertionError("not built")

    monkeypatch.setitem(interface._REGISTRY, "review-test-controller", factory)
    assert controller_settings("review-test-controller") == {"horizon": 3, "scale": inspect.Parameter.empty}
