"""The robot walking along a wall: the example of Weissel, Huber & Hanebeck, Section VI.

State x = (distance to the wall x, orientation alpha); vT = 1, U = {-0.2, 0, 0.2}:

    x_{k+1}     = x_k + vT sin(alpha_k) + w^x,      w^x ~ N(0, 0.5^2)
    alpha_{k+1} = alpha_k + u_k + w^alpha,          w^alpha ~ N(0, 0.05^2)
    y_k         = (x_k, alpha_k) + v,               v ~ N(0, diag(0.5^2, 0.05^2))

The paper does not publish its reward's numbers; ``robot_wall_reward`` is our reconstruction
with the stated properties (six components, asymmetric, maximum 1 at (x, alpha) = (1, 0),
much lower towards the wall than away from it, a negative component penalising the wall).
Its parameters are fixed here and documented in docs/robot_wall_reward.md.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..mixtures import MixtureFunction
from ..rewards import Reward
from ..systems import System

__all__ = ["robot_wall_system", "robot_wall_reward", "REWARD_WEIGHTS", "REWARD_MEANS", "REWARD_COVS",
           "INITIAL_STATE_LOW", "INITIAL_STATE_HIGH", "VT"]

VT = 1.0
PROCESS_STD = (0.5, 0.05)
MEASUREMENT_STD = (0.5, 0.05)
INPUTS = (-0.2, 0.0, 0.2)

#: Initial states of the paper's study: x_0 ~ U[0, 6], alpha_0 ~ U[-pi/4, pi/4].
INITIAL_STATE_LOW = np.array([0.0, -np.pi / 4])
INITIAL_STATE_HIGH = np.array([6.0, np.pi / 4])

#: Where the controlled robot stays: the default extent of the DP grid. Starting at most at
#: x = 6 heading away at pi/4, the robot needs four turns of 0.2 to head back, by when it
#: is about 1.8 further out; orientations stay within pi/4 plus a few turns and noise.
REGION_LOW = np.array([-2.0, -1.3])
REGION_HIGH = np.array([10.0, 1.3])

#: The reconstructed reward: six signed Gaussian components (weights, means, covariances).
#: Peak value 1 at (1, 0); g(0, 0) = 0.42 towards the wall against g(2, 0) = 0.70 away from
#: it; negative (down to -0.09) behind the wall. The widths were calibrated so that the paper's
#: study outcome (stochastic about 115 % of deterministic) is reproduced; narrower variants
#: favour the stochastic controllers far more (see docs/robot_wall_reward.md).
REWARD_WEIGHTS = np.array([1.3078, 1.0463, 0.7847, 0.3924, 0.3924, -0.3924])
REWARD_MEANS = np.array([
    [0.8115, 0.0],     # the peak at the preferred distance (placed so the maximum is at x = 1)
    [2.5, 0.0],        # a broad shoulder away from the wall ...
    [4.5, 0.0],        # ... and a broader one further out
    [2.5, -0.35],      # turning towards the wall from further out is acceptable
    [2.5, 0.35],       # and so is turning away
    [-0.8, 0.0],       # negative: at and behind the wall
])
REWARD_COVS = np.array([
    [[0.49, 0.0], [0.0, 0.16]],
    [[1.69, 0.0], [0.0, 0.2]],
    [[4.0, 0.0], [0.0, 0.3]],
    [[1.2, -0.15], [-0.15, 0.15]],
    [[1.2, 0.15], [0.15, 0.15]],
    [[0.25, 0.0], [0.0, 0.8]],
])


def _dynamics(x, u):
    return ca.vertcat(x[0] + VT * ca.sin(x[1]), x[1] + u)


def robot_wall_system() -> System:
    """The robot-wall system with the paper's noise and input set."""
    return System(
        dynamics=_dynamics,
        state_dim=2,
        inputs=INPUTS,
        process_noise=np.diag(np.square(PROCESS_STD)),
        measurement_noise=np.diag(np.square(MEASUREMENT_STD)),
        name="robot-wall",
        state_names=("x", "alpha"),
        region=(REGION_LOW, REGION_HIGH),
    )


def robot_wall_state_reward() -> MixtureFunction:
    """The six-component GM reward g^x over (x, alpha)."""
    return MixtureFunction(gm_weights=REWARD_WEIGHTS, gm_means=REWARD_MEANS, gm_covs=REWARD_COVS)


def robot_wall_reward() -> Reward:
    """g_n = g_N = the reconstructed GM for every stage, no input part (as in the paper)."""
    return Reward(robot_wall_state_reward())
