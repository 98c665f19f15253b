"""Particle (sampling) stochastic NMPC: what a practitioner would otherwise write (METHOD.md §5).

The belief (a GaussianMixture from the estimator; by default the paper's N(y_k, R)) is drawn
into S particles with the controller's generator. Every node of the exhaustive tree over U^N
pushes its particles through x' = a_k(x, u) + chol(Q_k(x, u)) eps, and the expected reward of a
sequence is the sample mean of the particles' total rewards

    J(u_{0:N-1}) ≈ (1/S) sum_s [ sum_{n<N} ( g_n^x(x_n^s) + g_n^u(u_n) ) + g_N(x_N^s) ].

Common random numbers: the initial particles and the standard-normal draws eps_n^s of each
level are shared by every branch, so that the comparison between sequences is not drowned in
independent sampling noise. Each level of the tree is one batch of |U|^n * S particles.

Gaussian-mixture rewards are evaluated at the particles. A Dirac-mixture part has no
pointwise value; at stage n + 1 >= 1 it is replaced by its expectation given the particle's
previous state (Rao-Blackwellised), sum_j v_j N(p_j; a_k(x_n^s, u_n), Q_k(x_n^s, u_n)), which
has the same mean. A Dirac part in g_0 (no previous state) is refused.

The model a_k and Q_k are evaluated on the whole batch of a level in one call of
``System.mean_next`` / ``System.process_cov`` (numpy replay of the CasADi model).
"""

from __future__ import annotations

import numpy as np

from nmpc_compare import kernels
from nmpc_compare._validation import check_belief, check_positive_int
from nmpc_compare.interface import Choice, Controller, nan_where_not_finite, register_controller
from nmpc_compare.mixtures import GaussianMixture

__all__ = ["ParticleTreeSearch", "DEFAULT_PARTICLES"]

#: Default S, chosen so that on the robot example at N = 4 a particle step took about as long as
#: a step of the hybrid-density tree search (stochastic-tree, L = 25): tree 3.4 ms; S = 100:
#: 2.9 ms, S = 130: 3.3 ms, S = 160: 3.8 ms (medians of 120 steps, 2-core machine, one run).
#: The tree search has since become faster, and S = 140 now takes about 1.9x its step
#: (docs/performance.md); S is left as it was, not to change the study's results.
DEFAULT_PARTICLES = 140


@register_controller("particle")
class ParticleTreeSearch(Controller):
    """Exhaustive tree search over U^N with sampled particles and sample-mean rewards.

    n_particles : S, the number of particles drawn from the belief at every step.
    """

    name = "particle"
    default_estimator = "measurement"      # the paper's N(y_k, R)

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None,
                 n_particles: int = DEFAULT_PARTICLES):
        super().__init__(system, reward, horizon=horizon, estimator=estimator)
        self.n_particles = check_positive_int(n_particles, "n_particles")
        self._check_search_size(8 * self.n_particles * self._floats_per_particle(),
                                f"n_particles (S = {self.n_particles})")
        if self.plan_reward(0).stage(0).state.n_dm:      # (the structure of every k)
            raise ValueError("the particle controller cannot use a Dirac-mixture part in the stage-0 reward "
                             "g_0 (it has no value at a sampled state, and no previous state to take its "
                             "expectation from); "
                             + ("with a TimeVariantReward every stage is the g_0 of some plan, so only its "
                                "terminal reward may have one" if reward.time_variant else
                                "later stages and the terminal reward may have one"))
        self._chol_q = np.linalg.cholesky(system.process_noise) if system.has_constant_noise else None
        self._dirac_kernels = {}      # id(reward function) -> (it, its SharedCovarianceKernel)

    def _floats_per_particle(self) -> int:
        """An upper estimate of the deepest level's floats per particle and sequence, for the
        memory check. Peak / estimate measured with tracemalloc at S = 4000 to 400 000: 0.78 on
        the robot; 0.65-0.95 with state-dependent noise or Dirac parts (which needed up to 3x the
        constant-noise estimate used before). Blocked kernels hold < 0.4 GiB besides."""
        d, varying = self.system.state_dim, not self.system.has_constant_noise
        floats = 5 * d + 3                        # particles, inputs, means, values
        if varying:
            floats += 2 * d * d + 4               # Q_k(x, u) and its Cholesky factor per particle
        plan = self.plan_reward(0)                # (the structure of every k)
        n_dm = max([plan.stage(n).state.n_dm for n in range(1, self.horizon)] + [plan.terminal.n_dm])
        if n_dm:       # kernels of one Dirac point at a time (blocks of more hold < 0.4 GiB at once)
            floats += d + 7 + (2 * d * d if varying else 0)     # with Q_k(x, u): it, its inverse factor
        return floats

    def particle_returns(self, k: int, belief: GaussianMixture) -> np.ndarray:
        """Total reward of every particle under every sequence, as (|U|,)*N + (S,).

        Draws S particles and N levels of noise from ``self.rng``.
        """
        sysm, U, S, d = self.system, self.system.inputs, self.n_particles, self.system.state_dim
        nu = sysm.n_inputs
        reward = self.plan_reward(k)
        check_belief(belief, d)
        x = belief.sample(S, self.rng)[None]                         # (1, S, d): level 0
        eps = self.rng.standard_normal((self.horizon, S, d))         # common random numbers
        value = reward.stage(0).state.evaluate_gm(x.reshape(-1, d)).reshape(1, S)
        for n in range(self.horizon):
            B = x.shape[0]
            xx = np.broadcast_to(x[:, None], (B, nu, S, d)).reshape(-1, d)
            uu = np.broadcast_to(U[None, :, None, :], (B, nu, S, U.shape[1])).reshape(-1, U.shape[1])
            mean = sysm.mean_next(xx, uu, k + n).reshape(B, nu, S, d)
            if self._chol_q is not None:
                noise = eps[n] @ self._chol_q.T                       # (S, d), the same in every branch
            else:
                chol = np.linalg.cholesky(sysm.process_cov(xx, uu, k + n)).reshape(B, nu, S, d, d)
                noise = np.einsum("busij,sj->busi", chol, eps[n])
            x = (mean + noise).reshape(B * nu, S, d)
            value = (value[:, None, :] + reward.stage(n).input_values(nu)[None, :, None]).reshape(B * nu, S)
            value = nan_where_not_finite(value, x)     # not the reward 0 of a state at infinity
            g = reward.stage(n + 1).state if n + 1 < self.horizon else reward.terminal
            value = value + g.evaluate_gm(x.reshape(-1, d)).reshape(B * nu, S)
            if g.n_dm:          # its expectation given the previous state: N(p_j; a(x, u), Q(x, u))
                value = value + self._dirac_given(g, mean.reshape(-1, d), xx, uu, k + n).reshape(B * nu, S)
        return value.reshape((nu,) * self.horizon + (S,))

    def _dirac_given(self, g, mean: np.ndarray, x: np.ndarray, u: np.ndarray, k: int) -> np.ndarray:
        """E{g's Dirac part (x')} for x' ~ N(mean_b, Q_k(x_b, u_b)), at each of B rows -> (B,)."""
        if self._chol_q is not None:            # one kernel per reward function, built once
            hit = self._dirac_kernels.get(id(g))
            if hit is None or hit[0] is not g:   # an id is unique among live objects only: the keys of
                #                                  a copied controller are its original's functions' ids
                if len(self._dirac_kernels) >= 1024:     # a time-variant reward: a function per time
                    self._dirac_kernels.clear()
                kern = kernels.SharedCovarianceKernel(g.dm_points, g.dm_weights[:, None], self.system.process_noise)
                hit = self._dirac_kernels[id(g)] = (g, kern)
            return hit[1](mean)[:, 0]
        cov = self.system.process_cov(x, u, k)                                   # (B, d, d)
        return kernels.gm_expect_dm(np.ones((mean.shape[0], 1)), mean[:, None], cov[:, None],
                                    g.dm_weights, g.dm_points)

    def sequence_values(self, k: int, belief: GaussianMixture) -> np.ndarray:
        """Sample-mean expected total reward of every sequence in U^N, as (|U|,)*N."""
        return self.particle_returns(k, belief).mean(axis=-1)

    def _decide(self, k, belief) -> Choice:
        returns = self.particle_returns(k, belief)
        values = returns.mean(axis=-1)
        flat = int(np.argmax(values))
        best = np.unravel_index(flat, values.shape)
        se = float(returns[best].std(ddof=1) / np.sqrt(self.n_particles)) if self.n_particles > 1 else float("nan")
        return Choice(input_index=int(best[0]), predicted_value=float(values.flat[flat]),
                      diagnostics={"sequence": [int(i) for i in best], "n_particles": self.n_particles,
                                   "value_standard_error": se})
