"""The paper's study (METHOD.md, Section 6): the robot walking along a wall.

100 Monte Carlo runs of 40 steps, horizon N = 4, x_0 ~ U[0, 6], alpha_0 ~ U[-pi/4, pi/4];
the deterministic NMPC is the baseline. Of the controllers of the comparison, those that
are registered when the study is made take part (``nmpc-compare list`` shows them).

    nmpc-compare run robot-wall
"""

from __future__ import annotations

from nmpc_compare.examples.robot_wall import (INITIAL_STATE_HIGH, INITIAL_STATE_LOW, robot_wall_reward,
                                              robot_wall_system)
from nmpc_compare.interface import controller_names
from nmpc_compare.study import Study, UniformBox

#: The controllers of Table I and the baselines, in report order, with their settings. The
#: stochastic controllers use their defaults: 25 online Dirac points (5 x 5) and the DP grid.
CONTROLLERS = (
    ("deterministic", {}),
    ("stochastic-tree", {}),
    ("stochastic-dp", {}),
    ("ekf-ipopt", {}),
    ("ekf-bonmin", {}),
    ("particle", {}),
)


def make_study() -> Study:
    known = set(controller_names())
    return Study(
        experiment="robot-wall",
        system=robot_wall_system,
        reward=robot_wall_reward,
        initial=UniformBox(INITIAL_STATE_LOW, INITIAL_STATE_HIGH),
        controllers=[c for c in CONTROLLERS if c[0] in known],
        baseline="deterministic",
        runs=100, steps=40, seed=2024, horizon=4,
    )
