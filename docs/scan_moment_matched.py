"""The default placement against rule="moment-matched" (docs/hybrid_densities.md, "Narrow process noise").

    python docs/scan_moment_matched.py

(1) A unicycle (x, y, heading; speed 1, time step 0.5) whose process noise (std 0.05, 0.05,
0.02) is about four times narrower than its belief N([0.5, 0.5, 0.75], diag(0.04, 0.04,
0.01)): standard deviations after three steps against Monte Carlo of the true system, and
the lost mass. (2) The robot of the paper's study, four steps from three beliefs N(y, R):
x-variance and expected-reward errors against Monte Carlo. Both Monte Carlo simulations are
plain numpy, 2e5 and 2e6 samples.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from nmpc_compare import GaussianMixture, HybridTransition, OnlinePlacement, System, expectation
from nmpc_compare.examples import robot_wall

RULES = ("gauss-hermite", "moment-matched")


def unicycle(points_per_axis=(3, 5, 7, 9), steps=3, samples=200_000):
    dt, q = 0.5, np.diag([0.05, 0.05, 0.02]) ** 2
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + dt * u[0] * ca.cos(x[2]),
                                                     x[1] + dt * u[0] * ca.sin(x[2]), x[2] + dt * u[1]),
                    state_dim=3, inputs=[[0.0, 0.0], [1.0, 0.0]], process_noise=q, measurement_noise=np.eye(3))
    m0, p0 = np.array([0.5, 0.5, 0.75]), np.diag([0.04, 0.04, 0.01])
    print(f"(1) unicycle, {steps} steps: std of (x, y, heading); lost mass of the last step")
    for speed in (0.0, 1.0):
        rng = np.random.default_rng(0)
        x = rng.multivariate_normal(m0, p0, samples)
        for _ in range(steps):
            x = np.column_stack([x[:, 0] + dt * speed * np.cos(x[:, 2]), x[:, 1] + dt * speed * np.sin(x[:, 2]),
                                 x[:, 2]]) + rng.normal(size=x.shape) * np.sqrt(np.diag(q))
        print(f"  speed {speed:.0f}: Monte Carlo {np.round(x.std(axis=0), 3)}")
        for rule in RULES:
            for n in points_per_axis if rule == RULES[0] else (5,):
                tr, d = HybridTransition(system, OnlinePlacement(n, rule=rule)), GaussianMixture.gaussian(m0, p0)
                for _ in range(steps):
                    pred = tr.predict(d, [speed, 0.0])
                    d = pred.density
                print(f"    {rule:14s} n = {n}: {np.round(np.sqrt(np.diag(d.cov())), 3)}  lost {pred.lost_mass:+.2f}")


def robot(steps=4, samples=2_000_000):
    system, g = robot_wall.robot_wall_system(), robot_wall.robot_wall_reward().stage(0).state
    r, q = system.measurement_noise, system.process_cov(np.zeros(2), np.zeros(1))
    rng = np.random.default_rng(1)
    print(f"(2) robot, steps 1..{steps}: x-variance error (%) | expected-reward error (x 1e3; MC standard error"
          f" about 0.2e-3)")
    for y, u in (([3.0, 0.3], -0.2), ([1.0, 0.0], 0.2), ([0.2, -0.5], 0.2)):
        x = rng.multivariate_normal(y, r, samples)
        var, rew = [], []
        for _ in range(steps):
            x = np.column_stack([x[:, 0] + np.sin(x[:, 1]), x[:, 1] + u]) + rng.normal(size=x.shape) * np.sqrt(np.diag(q))
            var.append(np.var(x[:, 0]))
            rew.append(float(np.mean(g(x))))
        print(f"  y = {y}, u = {u:+.1f}")
        for rule in RULES:
            tr, d, ev, er = HybridTransition(system, OnlinePlacement(rule=rule)), GaussianMixture.gaussian(y, r), [], []
            for k in range(steps):
                d = tr.predict(d, [u]).density
                ev.append(100 * (d.cov()[0, 0] - var[k]) / var[k])
                er.append(1e3 * (float(np.squeeze(expectation(d, g))) - rew[k]))
            print(f"    {rule:14s} " + ", ".join(f"{e:+.2f}" for e in ev) + " | " + ", ".join(f"{e:+.2f}" for e in er))


if __name__ == "__main__":
    unicycle()
    robot()
