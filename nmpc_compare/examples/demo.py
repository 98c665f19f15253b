"""A four-step closed-form prediction of the robot walking along the wall, checked by Monte Carlo.

    python -m nmpc_compare.examples.demo

From the belief N(y, R) (a measurement y and its noise covariance R), the hybrid transition
density (5 x 5 Dirac points on the Gauss-Hermite nodes) predicts four steps in closed form;
each step's mean, covariance and expected reward are printed next to a Monte Carlo
simulation of the true nonlinear system.
"""

from __future__ import annotations

import time

import numpy as np

from ..mixtures import GaussianMixture, expectation
from ..transition import HybridTransition, OnlinePlacement
from .robot_wall import robot_wall_state_reward, robot_wall_system

__all__ = ["main", "run"]


def run(y=(3.0, 0.3), inputs=(-0.2, -0.2, -0.2, -0.2), *, placement: OnlinePlacement | None = None,
        n_samples: int = 200_000, seed: int = 0) -> list[dict]:
    """Closed-form prediction and Monte Carlo side by side; one dict per step."""
    system = robot_wall_system()
    reward = robot_wall_state_reward()
    transition = HybridTransition(system, placement)
    rng = np.random.default_rng(seed)

    belief = GaussianMixture.gaussian(y, system.measurement_noise)
    samples = belief.sample(n_samples, rng)
    rows = []
    for k, u in enumerate(inputs):
        t0 = time.perf_counter()
        pred = transition.predict(belief, [u], k=k)
        seconds = time.perf_counter() - t0
        belief = pred.density
        eps = rng.standard_normal(samples.shape)
        samples = (system.mean_next(samples, np.array([u]), k)
                   + eps @ np.linalg.cholesky(system.process_noise).T)
        g = reward(samples)
        rows.append(dict(step=k + 1, input=u, mean=belief.mean(), cov=belief.cov(),
                         reward=expectation(belief, reward), lost_mass=pred.lost_mass, seconds=seconds,
                         mc_mean=samples.mean(axis=0), mc_cov=np.cov(samples.T),
                         mc_reward=g.mean(), mc_reward_se=g.std(ddof=1) / np.sqrt(n_samples)))
    return rows


def main() -> None:
    y, n = (3.0, 0.3), 200_000
    print(f"robot-wall: 4 closed-form prediction steps from N(y, R), y = {y}, u = -0.2 each step;")
    print(f"Monte Carlo reference: {n} samples of the true nonlinear system\n")
    for r in run(y, n_samples=n):
        rel = (np.diag(r["cov"]) - np.diag(r["mc_cov"])) / np.diag(r["mc_cov"])
        print(f"step {r['step']}  ({r['seconds'] * 1e3:.1f} ms, 25 components, lost mass {r['lost_mass']:+.4f})")
        print(f"  mean         closed form {np.array2string(r['mean'], precision=4)}"
              f"   Monte Carlo {np.array2string(r['mc_mean'], precision=4)}")
        print(f"  variances    closed form {np.array2string(np.diag(r['cov']), precision=5)}"
              f"   Monte Carlo {np.array2string(np.diag(r['mc_cov']), precision=5)}"
              f"   rel. error {np.array2string(100 * rel, precision=2)} %")
        print(f"  E{{reward}}    closed form {r['reward']:.5f}   Monte Carlo {r['mc_reward']:.5f}"
              f" +- {r['mc_reward_se']:.5f}   error {r['reward'] - r['mc_reward']:+.5f}")


if __name__ == "__main__":
    main()
