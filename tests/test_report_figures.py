"""What the report's figures show: the study's own region, names and inputs, and one colour per
controller in every figure (checked on the drawn matplotlib objects, not on the PNG files)."""

import numpy as np
import pytest

from nmpc_compare import MixtureFunction, Reward, System
from nmpc_compare.study import Study, UniformBox, load_experiment, run_study
from nmpc_compare.study.report import (differences_figure, load_results, reward_figure, step_reward_figure,
                                       trajectories_figure, value_function_figure)


def tank():
    # a 1-D system without a region, far from the robot's [-1, 7]
    return System(dynamics=lambda x, u: 0.9 * x + u, state_dim=1, inputs=[0.0, 5.0],
                  process_noise=[[1.0]], measurement_noise=[[1.0]], name="tank", state_names=("level",))


def tank_reward():
    return Reward(MixtureFunction(gm_weights=[2.0, -1.0], gm_means=[[40.0], [30.0]],
                                  gm_covs=[[[9.0]], [[25.0]]]))


TANK = Study(experiment="tank-figures", system=tank, reward=tank_reward, initial=UniformBox([30.0], [50.0]),
             controllers=["deterministic", "stochastic-tree"], runs=3, steps=4, seed=3, horizon=2)


@pytest.fixture(scope="module")
def robot_out(tmp_path_factory):
    study = load_experiment("robot-wall").replace(runs=3, steps=5, horizon=2,
                                                  controllers=["deterministic", "stochastic-tree", "stochastic-dp"])
    out = str(tmp_path_factory.mktemp("figs") / "rw")
    run_study(study, out, workers=1)
    return study, out


def test_reward_figure_of_a_1d_study_shows_its_own_box_and_names():
    definition = {"initial": {"low": [30.0], "high": [50.0]}}
    fig = reward_figure(TANK, definition)
    ax = fig.axes[0]
    # no region: the initial box [30, 50] widened by a quarter on each side
    assert ax.get_xlabel() == "level"
    line = ax.get_lines()[0]
    x, y = line.get_data()
    assert x[0] == pytest.approx(25.0) and x[-1] == pytest.approx(55.0)
    # the curve is the reward: 2 N(x; 40, 9) - N(x; 30, 25), written out here
    expected = (2.0 * np.exp(-0.5 * (x - 40.0) ** 2 / 9.0) / np.sqrt(2 * np.pi * 9.0)
                - np.exp(-0.5 * (x - 30.0) ** 2 / 25.0) / np.sqrt(2 * np.pi * 25.0))
    np.testing.assert_allclose(y, expected, rtol=1e-10, atol=1e-14)


def test_reward_figure_of_the_robot_shows_the_system_region(robot_out):
    study, out = robot_out
    definition, _, _ = load_results(out)
    ax = reward_figure(study, definition).axes[0]
    lo, hi = study.problem[0].region
    assert ax.get_xlim() == pytest.approx((lo[0], hi[0])) and ax.get_ylim() == pytest.approx((lo[1], hi[1]))
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x", "alpha")


def test_policy_panel_is_categorical_over_the_inputs(robot_out):
    study, out = robot_out
    definition, _, _ = load_results(out)
    fig = value_function_figure(study, definition)
    policy_ax = fig.axes[1]            # axes: J_1, its colour bar, the policy, its colour bar
    for a in fig.axes:
        if a.get_title().startswith("DP input"):
            policy_ax = a
    bar_ax = [a for a in fig.axes if a.get_ylabel() == "u"][0]
    assert [t.get_text() for t in bar_ax.get_yticklabels()] == ["-0.2", "0", "0.2"]
    mesh = policy_ax.collections[0]
    choice = np.asarray(mesh.get_array()).reshape(160, 160)
    assert set(np.unique(choice)) <= {0, 1, 2}
    # known answers: far out and heading away (x = 9, alpha = 1) turn towards the wall (-0.2);
    # at the wall heading into it (x = 0.5, alpha = -1) turn away (+0.2)
    lo, hi = study.problem[0].region
    xs, ys = np.linspace(lo[0], hi[0], 160), np.linspace(lo[1], hi[1], 160)
    at = lambda x, a: choice[np.argmin(abs(ys - a)), np.argmin(abs(xs - x))]   # noqa: E731
    assert at(9.0, 1.0) == 0 and at(0.5, -1.0) == 2


def test_every_record_figure_gives_a_controller_the_same_colour(robot_out):
    from matplotlib.colors import to_rgba
    _, out = robot_out
    definition, records, stats = load_results(out)
    traj = trajectories_figure(records, 0, ["x", "alpha"])
    steps = step_reward_figure(records, 0)
    diffs = differences_figure(records, definition["baseline"], stats)
    colour = {}
    for fig in (traj, steps):
        for ax in fig.axes:
            for line in ax.get_lines():
                label = line.get_label()
                c = to_rgba(line.get_color())
                assert colour.setdefault(label or "?", c) == c, label
    assert set(colour) == {"deterministic", "stochastic-tree", "stochastic-dp"}
    assert len(set(colour.values())) == 3
    ax = diffs.axes[0]
    points = [col for col in ax.collections if col.get_offsets().shape[0] == 3]
    labels = [t.get_text() for t in ax.get_yticklabels()]
    assert labels == ["stochastic-tree", "stochastic-dp"]
    for col, label in zip(points, labels):
        assert tuple(col.get_facecolor()[0][:3]) == pytest.approx(colour[label][:3])
    # coinciding trajectories stay visible: each drawn line is narrower than the one before
    widths = [line.get_linewidth() for line in traj.axes[0].get_lines()]
    assert widths == sorted(widths, reverse=True) and len(set(widths)) == 3
