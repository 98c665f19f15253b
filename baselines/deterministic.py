"""Deterministic NMPC: point estimate, noise-free prediction, exhaustive search over U^N.

All |U|^N sequences are propagated as one batch: level n holds |U|^n states, and the reward
of every sequence is accumulated along the tree before the best is taken.
"""

from __future__ import annotations

import numpy as np

from nmpc_compare._validation import check_belief
from nmpc_compare.interface import Choice, Controller, nan_where_not_finite, register_controller
from nmpc_compare.mixtures import GaussianMixture

__all__ = ["DeterministicTreeSearch"]


@register_controller("deterministic")
class DeterministicTreeSearch(Controller):
    """Exhaustive noise-free tree search from the belief's mean (the paper: the measurement)."""

    name = "deterministic"
    default_estimator = "measurement"      # the paper's N(y_k, R)

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None):
        super().__init__(system, reward, horizon=horizon, estimator=estimator)
        self._check_search_size(8 * (self.horizon + 2) * system.state_dim)     # measured: 0.35 of this
        first = self.plan_reward(0)         # (a time-variant reward has its structure at every k)
        for n in range(self.horizon):
            if first.stage(n).state.n_dm:
                raise ValueError("the deterministic controller evaluates rewards at points and "
                                 "cannot use a reward with a Dirac-mixture part")
        if first.terminal.n_dm:
            raise ValueError("the deterministic controller cannot use a terminal reward with a Dirac part")

    def sequence_values(self, k: int, x0: np.ndarray) -> np.ndarray:
        """Total reward of every sequence in U^N from state x0 (d,), as (|U|,)*N."""
        sys, U = self.system, self.system.inputs
        nu = sys.n_inputs
        reward = self.plan_reward(k)
        if isinstance(x0, GaussianMixture):
            raise TypeError(f"x0 must be a state ({self.system.state_dim},), the point the deterministic search "
                            f"plans from; got a GaussianMixture: give its mean, belief.mean()")
        x = self.system.check_state(x0, "x0")[None]       # (1, d): level 0
        value = np.zeros(1)
        for n in range(self.horizon):
            stage = reward.stage(n)
            value = value + stage.state.evaluate_gm(x)     # same for every child
            # children: (B, |U|) — every node expanded with every input at once
            value = (value[:, None] + stage.input_values(nu)[None, :]).reshape(-1)
            x = sys.mean_next(x[:, None, :], U[None, :, :], k + n).reshape(-1, sys.state_dim)
            value = nan_where_not_finite(value, x)     # not the reward 0 of a state at infinity
        value = value + reward.terminal.evaluate_gm(x)
        return value.reshape((nu,) * self.horizon)

    def _decide(self, k, belief) -> Choice:
        check_belief(belief, self.system.state_dim, f"the belief of its estimator ({type(self.estimator).__name__})")
        x0 = belief.mean()
        values = self.sequence_values(k, x0)
        flat = int(np.argmax(values))
        best = np.unravel_index(flat, values.shape)
        return Choice(input_index=int(best[0]), predicted_value=float(values.flat[flat]),
                      diagnostics={"sequence": [int(i) for i in best]})
