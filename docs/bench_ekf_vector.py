"""The EKF baselines with a vector input set that is not a box: how often their first input
misses the optimum of their own objective (docs/baselines.md, "Vector inputs").

A linear-Gaussian system x' = A x + B u + w, y = x + v, with U the five "plus" pairs
{(0, 0), (+-1, 0), (0, +-1)} (a user trial's), and a signed two-component Gaussian-mixture
reward. Linear dynamics make the EKF's belief exact, so its objective is the true expected
reward; every one of the 125 sequences of U^3 is scored by hand in closed form
(E N(x; c, D) = N(m; c, P + D) under x ~ N(m, P)), and a controller's first input misses when no
sequence starting with it reaches the best value. 40 beliefs N(y, R), y drawn uniformly.

Then the same U on a nonlinear system with state- and input-dependent noise (a second user
trial's "puck"), where the EKF objective is an approximation and its own optimum is found by
``ekf_sequence_values`` over all 125 sequences: (a) a time-variant reward whose peak moves at
k = 3, planned at k = 0 and k = 2; (b) a signed Gaussian-mixture reward with Dirac parts and an
input table (ekf-bonmin only: ekf-ipopt interpolates an input table over scalar U only).
20 beliefs each.

    python docs/bench_ekf_vector.py          # about 40 s
"""

from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
from scipy.stats import multivariate_normal

from baselines.ekf_nmpc import ekf_sequence_values
from nmpc_compare import MixtureFunction, Reward, StageReward, System, TimeVariantReward, make_controller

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
    nonlinear()


PUCK_R = np.diag([0.3 ** 2, 0.3 ** 2])
PUCK_GM = dict(gm_weights=[1.0, -0.8], gm_means=[[2.0, 0.0], [1.0, 0.8]],
               gm_covs=[np.diag([0.5, 0.3]), np.diag([0.2, 0.2])])
PUCK_DM = dict(dm_weights=[-0.3, 0.2], dm_points=[[1.0, -0.5], [2.5, 0.5]])
PUCK_TABLE = np.array([0.0, -0.03, -0.03, -0.02, -0.05])


def puck() -> System:
    """x' = (x0 + 0.6 u0 + 0.25 sin x1, 0.9 x1 + 0.6 u1 + 0.1 x0) + w, Q(x, u) diagonal."""
    def noise(x, u):
        return ca.diag(ca.vertcat(0.04 + 0.02 * u[0] ** 2 + 0.02 * x[1] ** 2 / (1 + x[1] ** 2),
                                  0.03 + 0.03 * u[1] ** 2))
    return System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.6 * u[0] + 0.25 * ca.sin(x[1]),
                                                   0.9 * x[1] + 0.6 * u[1] + 0.1 * x[0]),
                  state_dim=2, inputs=U, process_noise=noise, measurement_noise=PUCK_R,
                  region=([-3.0, -3.0], [5.0, 3.0]))


def puck_moving_peak() -> TimeVariantReward:
    def stage(k):
        c = 2.0 if k < 3 else -1.0
        return StageReward(MixtureFunction(gm_weights=[1.0, -0.8], gm_means=[[c, 0.0], [0.5 * c, 0.8]],
                                           gm_covs=[np.diag([0.5, 0.3]), np.diag([0.2, 0.2])]))
    return TimeVariantReward(stage)


def puck_signed_dirac() -> Reward:
    g0, gd = MixtureFunction(**PUCK_GM), MixtureFunction(**PUCK_GM, **PUCK_DM)
    return Reward([StageReward(g0, input_table=PUCK_TABLE), StageReward(gd, input_table=PUCK_TABLE),
                   StageReward(gd, input_table=PUCK_TABLE)], terminal=gd)


def nonlinear() -> None:
    system = puck()
    beliefs = np.random.default_rng(0).uniform([-0.5, -1.0], [3.0, 1.5], size=(20, 2))
    settings = {"ekf-ipopt (rounding='nearest')": ("ekf-ipopt", {}),
                "ekf-ipopt, rounding='bracket'": ("ekf-ipopt", {"rounding": "bracket"}),
                "ekf-ipopt, rounding='bracket', starts=3": ("ekf-ipopt", {"rounding": "bracket", "starts": 3}),
                "ekf-bonmin": ("ekf-bonmin", {}),
                "ekf-bonmin, starts=3": ("ekf-bonmin", {"starts": 3})}
    cases = [("moving peak, plan at k = 0", puck_moving_peak(), 0, settings),
             ("moving peak, plan at k = 2", puck_moving_peak(), 2, settings),
             ("signed GM + Dirac parts + input table, k = 0", puck_signed_dirac(), 0,
              {label: v for label, v in settings.items() if v[0] == "ekf-bonmin"})]
    for title, reward, k, variants in cases:
        own = [ekf_sequence_values(system, reward, y, PUCK_R, k, N).reshape(len(U), -1).max(axis=1) for y in beliefs]
        print(f"nonlinear puck, {title}: first-input misses of the controller's own objective's optimum "
              f"(largest loss), {len(beliefs)} cold beliefs:")
        for label, (name, extra) in variants.items():
            ctrl = make_controller(name, system, reward, horizon=N, **extra)
            losses = []
            for b, y in enumerate(beliefs):
                ctrl.reset(b)
                losses.append(own[b].max() - own[b][ctrl.step(k, y).input_index])
            losses = np.array(losses)
            print(f"  {label:42s} {int((losses > 1e-9).sum())}/{len(beliefs)} ({losses.max():.3g})")


if __name__ == "__main__":
    main()
