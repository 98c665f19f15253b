"""Stochastic NMPC by exhaustive tree search with hybrid transition densities (METHOD.md §4).

From the belief f_0 every node of the tree over U^N is predicted in closed form (online
Dirac placement, L = 25 by default in 2-D) and its expected stage reward integrated in
closed form. Each level of the tree is one batch: level n holds |U|^n Gaussian mixtures of
L components, stored as arrays (B, L), (B, L, d), (B, L, d, d).
"""

from __future__ import annotations

import numpy as np

from .._validation import check_belief as _check_belief
from ..interface import Choice, Controller, nan_where_not_finite, register_controller
from ..mixtures import GaussianMixture
from ..transition import OnlinePlacement, check_rule, predict_online

__all__ = ["StochasticTreeSearch", "expand_level"]


def expand_level(system, placement: OnlinePlacement, w, m, c, k: int):
    """Predict every density of a level (B nodes) under every input.

    Returns children w (B*|U|, L), m (B*|U|, L, d), c (B*|U|, L, d, d), node-major (the
    children of node b are rows b*|U| … b*|U| + |U| - 1), and the lost mass per parent (B,).
    """
    pred = predict_online(system, placement, w, m, c, system.inputs, k)
    B, nu, L, d = pred.means.shape
    cw = np.repeat(pred.weights, nu, axis=0)          # (B*|U|, L): the weights do not depend on u
    cm = pred.means.reshape(B * nu, L, d)
    cc = pred.covs if pred.covs.shape == (B, nu, L, d, d) else np.broadcast_to(pred.covs, (B, nu, L, d, d))
    cc = cc.reshape(B * nu, L, d, d)
    return cw, cm, cc, pred.lost_mass


@register_controller("stochastic-tree")
class StochasticTreeSearch(Controller):
    """Exhaustive tree search over U^N with closed-form GM prediction and expected rewards.

    points_per_axis, placement, spread : the online Dirac placement (L = points_per_axis ** d;
    placement "gauss-hermite", the paper's plain "grid" of ±spread standard deviations, or
    "moment-matched": Gauss-Hermite on each node's moment-matched Gaussian, for process noise
    much narrower than the belief; see ``OnlinePlacement``).
    """

    name = "stochastic-tree"
    default_estimator = "measurement"      # the paper's N(y_k, R)

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None,
                 points_per_axis: int = 5, placement: str = "gauss-hermite", spread: float = 2.5):
        super().__init__(system, reward, horizon=horizon, estimator=estimator)
        check_rule(placement, "placement")
        self.placement = OnlinePlacement(points_per_axis, spread, placement)
        d = system.state_dim
        self._check_search_size(self.bytes_per_sequence(points_per_axis, d),
                                f"points_per_axis (L = {points_per_axis}^{d} = {points_per_axis ** d} components a node)")

    @staticmethod
    def bytes_per_sequence(points_per_axis: int, state_dim: int) -> int:
        """Memory of one sequence at the deepest level, an upper estimate: the measured peak is
        0.6–0.9 of it, and in the plane about 0.2 of it (the level kernels are one compiled pass
        there, ``kernels.log_weighted_pairwise``) (L = points_per_axis ** d components in d
        dimensions)."""
        L, d = points_per_axis ** state_dim, state_dim
        return 8 * L * (2 * L + 2 + 2 * d + 2 * d * d)

    def sequence_values(self, k: int, belief: GaussianMixture) -> np.ndarray:
        """Closed-form expected total reward of every sequence in U^N, as (|U|,)*N: NaN for a
        sequence along which a predicted density is not finite (the model overflowed there: its
        reward would integrate to 0 and be scored so), which the step then refuses."""
        nu = self.system.n_inputs
        _check_belief(belief, self.system.state_dim)
        w, m, c = belief.weights[None], belief.means[None], belief.covs[None]
        reward = self.plan_reward(k)
        value = reward.stage(0).state.expect_under_gm(w, m, c)        # (1,)
        self._max_lost = 0.0
        for n in range(self.horizon):
            w, m, c, lost = expand_level(self.system, self.placement, w, m, c, k + n)
            self._max_lost = max(self._max_lost, float(np.max(np.abs(lost))))
            value = (value[:, None] + reward.stage(n).input_values(nu)[None, :]).reshape(-1)
            g = reward.stage(n + 1).state if n + 1 < self.horizon else reward.terminal
            value = value + g.expect_under_gm(w, m, c)
            value = nan_where_not_finite(value, m.reshape(m.shape[0], -1))    # a node's means (B, L*d)
            value = nan_where_not_finite(value, c.reshape(c.shape[0], -1))    # and covariances
        return value.reshape((nu,) * self.horizon)

    def _decide(self, k, belief) -> Choice:
        values = self.sequence_values(k, belief)
        flat = int(np.argmax(values))
        best = np.unravel_index(flat, values.shape)
        return Choice(input_index=int(best[0]), predicted_value=float(values.flat[flat]),
                      diagnostics={"sequence": [int(i) for i in best],
                                   "max_abs_lost_mass": self._max_lost})
