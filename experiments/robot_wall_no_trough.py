"""Sensitivity variant of the robot-wall study: the same reward without its trough behind the wall.

The reconstructed reward (nmpc_compare/examples/robot_wall.py) has a negative sixth component
centred at x = -0.8: g dips to -0.09 just behind the wall and returns to 0 further behind it.
A noise-free 4-step plan near the wall, heading into it, then prefers driving on through the
trough (to where g is 0 again) over turning back through it, and once there, where g is flat
within its reach, it has nothing to steer by (docs/results/robot_wall.md). This variant drops
that component and changes nothing else but what keeps the stated properties: the peak mean
is re-placed so that the maximum stays at (1, 0), and the weights are rescaled so that it stays
1. g is then >= 0 and non-decreasing in x from far behind the wall up to the peak.

    nmpc-compare run robot-wall-no-trough --out out/robot-wall-no-trough

The protocol is the paper's (100 runs, 40 steps, N = 4, seed 2024), as in ``robot-wall``.
"""

from __future__ import annotations

import numpy as np

from experiments import robot_wall
from nmpc_compare.examples.robot_wall import REWARD_COVS, REWARD_MEANS
from nmpc_compare.mixtures import MixtureFunction
from nmpc_compare.rewards import Reward
from nmpc_compare.study import Study

#: Components 1-5 of the reconstruction; weights divided by 1.000513 (the maximum of their sum
#: with the peak at 0.8126), the peak mean moved from 0.8115 to 0.8126 (found by root-finding on
#: the Nelder-Mead argmax, as for the original).
WEIGHTS = np.array([1.3071, 1.0458, 0.7843, 0.3922, 0.3922])
MEANS = np.vstack([[0.8126, 0.0], REWARD_MEANS[1:5]])
COVS = REWARD_COVS[:5]


def reward_without_trough() -> Reward:
    """g_n = g_N = the five positive components of the reconstruction, maximum 1 at (1, 0)."""
    return Reward(MixtureFunction(gm_weights=WEIGHTS, gm_means=MEANS, gm_covs=COVS))


def make_study() -> Study:
    """The robot-wall study (same protocol and controllers) on the reward without the trough."""
    return robot_wall.make_study().replace(experiment="robot-wall-no-trough", reward=reward_without_trough)
