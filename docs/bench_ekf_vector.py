"""The EKF baselines with a vector input set that is not a box: how often their first input
misses the optimum of their own objective (docs/baselines.md, "Vector inputs").

A linear-Gaussian system x' = A x + B u + w, y = x + v, with U the five "plus" pairs
{(0, 0), (+-1, 0), (0, +-1)} (a user trial's), and a signed two-component Gaussian-mixture
reward. Linear dynamics make the EKF's belief exact, so its objective is the true expected
reward; every one of the 125 sequences of U^3 is scored by hand in closed form
(E N(x; c, D) = N(m; c, P + D) under x ~ N(m, P)), and a controller's first input misses when no
sequence starting with it reaches the best value. 40 beliefs N(y, R), y drawn uniformly.

    python docs/bench_ekf_vector.py
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.stats import multivariate_normal

from nmpc_compare import MixtureFunction, Reward, System, make_controller

A = np.array([[1.0, 0.2], [-0.1, 0.95]])
B = 0.2 * np.eye(2)
U = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
Q = np.diag([0.05 ** 2, 0.08 ** 2])
R = np.diag([0.1 ** 2, 0.15 ** 2])
W = [1.0, -0.8]                                   # a peak to reach, a pit to avoid
M = [np.array([1.0, 0.0]), np.array([0.3, 0.4])]
C = [np.diag([0.3, 0.3]), np.array([[0.08, 0.02], [0.02, 0.08]])]
N = 3


def exact(m, P, seq) -> float:
    """The expected total reward of ``seq`` from the belief N(m, P), by hand."""
    total = 0.0
    for j in seq:
        total += sum(w * multivariate_normal(c, P + D).pdf(m) for w, c, D in zip(W, M, C))
        m, P = A @ m + B @ U[j], A @ P @ A.T + Q
    return total + sum(w * multivariate_normal(c, P + D).pdf(m) for w, c, D in zip(W, M, C))


def main() -> None:
    system = System(dynamics=lambda x, u: A @ x + B @ u, state_dim=2, inputs=U, process_noise=Q,
                    measurement_noise=R, region=([-2.5, -2.5], [2.5, 2.5]))
    reward = Reward(MixtureFunction(gm_weights=W, gm_means=M, gm_covs=C))
    variants = {
        "ekf-ipopt (rounding='nearest')": make_controller("ekf-ipopt", system, reward, horizon=N),
        "ekf-ipopt, rounding='bracket'": make_controller("ekf-ipopt", system, reward, horizon=N, rounding="bracket"),
        "ekf-ipopt, rounding='bracket', starts=3": make_controller("ekf-ipopt", system, reward, horizon=N,
                                                                   rounding="bracket", starts=3),
        "ekf-bonmin": make_controller("ekf-bonmin", system, reward, horizon=N),
        "ekf-bonmin, starts=3": make_controller("ekf-bonmin", system, reward, horizon=N, starts=3),
    }
    sequences = list(itertools.product(range(len(U)), repeat=N))
    rng = np.random.default_rng(3)
    beliefs = [rng.uniform([-1.0, -0.5], [1.5, 1.0]) for _ in range(40)]
    misses = dict.fromkeys(variants, 0)
    for y in beliefs:
        values = np.array([exact(y, R, s) for s in sequences])
        best_first = {i: max(v for s, v in zip(sequences, values) if s[0] == i) for i in range(len(U))}
        for label, ctrl in variants.items():
            ctrl.reset(0)
            if best_first[ctrl.step(0, y).input_index] < values.max() - 1e-9:
                misses[label] += 1
    print(f"first-input misses of the optimum, {len(beliefs)} cold beliefs, N = {N}, |U| = {len(U)} (vector):")
    for label, n in misses.items():
        print(f"  {label:42s} {n}/{len(beliefs)}")


if __name__ == "__main__":
    main()
