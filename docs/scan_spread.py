"""Scan of the online placement's spread c on the robot-wall example (docs/hybrid_densities.md).

    python docs/scan_spread.py

Four closed-form prediction steps at u = -0.2 from N([3, 0.3], R); covariance error against
the exact moments of the true nonlinear system (alpha is Gaussian, x_k = x_0 + sum sin(alpha_j)
+ noise has closed-form moments), expected-reward error against 2e6 Monte Carlo samples.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import multivariate_normal

from nmpc_compare import GaussianMixture, HybridTransition, OnlinePlacement, expectation
from nmpc_compare.examples import robot_wall

Y, U, STEPS, N_MC = np.array([3.0, 0.3]), -0.2, 4, 2_000_000
CASES = [(5, 3.0), (5, 2.5), (5, 2.2), (5, 2.0), (7, 3.0), (9, 3.5), (5, None), (7, None), (9, None)]   # None: Gauss-Hermite


def exact_moments(y, r, inputs, qx=0.25, qa=0.0025):
    mu, s2 = [y[1]], [r[1]]
    for u in inputs:
        mu.append(mu[-1] + u)
        s2.append(s2[-1] + qa)
    mu, s2 = np.array(mu), np.array(s2)
    k = len(inputs)
    j = np.arange(k)
    e_sin = np.sin(mu[j]) * np.exp(-0.5 * s2[j])
    a, b = np.meshgrid(j, j, indexing="ij")
    c = s2[np.minimum(a, b)]
    e_ss = 0.5 * (np.cos(mu[a] - mu[b]) * np.exp(-0.5 * (s2[a] + s2[b] - 2 * c))
                  - np.cos(mu[a] + mu[b]) * np.exp(-0.5 * (s2[a] + s2[b] + 2 * c)))
    var_x = r[0] + k * qx + (e_ss - np.outer(e_sin, e_sin)).sum()
    cov_xa = (s2[j] * np.cos(mu[j]) * np.exp(-0.5 * s2[j])).sum()
    return np.array([y[0] + e_sin.sum(), mu[k]]), np.array([[var_x, cov_xa], [cov_xa, s2[k]]])


def main():
    system = robot_wall.robot_wall_system()
    reward = robot_wall.robot_wall_state_reward()
    r = np.diag(system.measurement_noise)
    rng = np.random.default_rng(2024)
    x = np.column_stack([rng.normal(Y[0], np.sqrt(r[0]), N_MC), rng.normal(Y[1], np.sqrt(r[1]), N_MC)])
    for _ in range(STEPS):
        x = np.column_stack([x[:, 0] + np.sin(x[:, 1]) + 0.5 * rng.standard_normal(N_MC),
                             x[:, 1] + U + 0.05 * rng.standard_normal(N_MC)])
    g = sum(w * multivariate_normal(m, c).pdf(x) for w, m, c in
            zip(robot_wall.REWARD_WEIGHTS, robot_wall.REWARD_MEANS, robot_wall.REWARD_COVS))
    g_mc, g_se = g.mean(), g.std(ddof=1) / np.sqrt(N_MC)
    _, c_ex = exact_moments(Y, r, [U] * STEPS)
    print(f"after {STEPS} steps at u = {U} from N({Y.tolist()}, R); MC reward {g_mc:.5f} +- {g_se:.5f}")
    print("placement    cov error x   cov error alpha   lost mass (steps 1..4)             reward error")
    for n, c in CASES:
        rule = "gauss-hermite" if c is None else "grid"
        tr = HybridTransition(system, OnlinePlacement(points_per_axis=n, spread=c or 2.5, rule=rule))
        d, lost = GaussianMixture.gaussian(Y, system.measurement_noise), []
        for _ in range(STEPS):
            p = tr.predict(d, [U])
            d = p.density
            lost.append(p.lost_mass)
        rel = (np.diag(d.cov()) - np.diag(c_ex)) / np.diag(c_ex)
        name = f"{n}x{n} " + ("GH    " if c is None else f"c={c:<4}")
        print(f"{name}  {100 * rel[0]:+8.2f} %   {100 * rel[1]:+10.2f} %     "
              f"{' '.join(f'{v:+.4f}' for v in lost)}   {expectation(d, reward) - g_mc:+.5f}")


if __name__ == "__main__":
    main()
