"""Where the robot-wall comparison's paired differences come from: runs that cross the wall.

    python docs/results/wall_crossings.py [out/robot-wall out/robot-wall-no-trough ...]

First, the mechanism, on both rewards (no stored runs needed): the noise-free 4-step plan
values of the deterministic controller at a state just behind the wall, heading into it, the
input each controller applies there from that measurement, and the deterministic controller's
noise-free closed loop from (0.3, -0.6). Then, for each stored study (an output directory of ``nmpc-compare run``) and controller: the runs
whose true distance x ever falls below -2 (through the wall and on), the share of all steps
spent behind the wall (x < 0); and for each controller against the baseline, the mean paired
difference of the average step reward in the baseline's crossing runs and in the others, and
the share of the paired differences' sum of squares (about their mean) that the baseline's
crossing runs carry. docs/results/robot_wall.md quotes these figures.
"""

from __future__ import annotations

import itertools
import sys

import numpy as np

from experiments.robot_wall_no_trough import reward_without_trough
from nmpc_compare import make_controller
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from nmpc_compare.study.store import ResultStore

THROUGH = -2.0      # "through the wall and on": below the reward's trough (x = -0.8) by 2.4 sd


def _plan_value(g, x, alpha, inputs) -> float:
    """Sum of g over the four noise-free predicted states (g at the current state left out)."""
    total = 0.0
    for u in inputs:
        x, alpha = x + np.sin(alpha), alpha + u
        total += g([x, alpha])[0]
    return total


def mechanism() -> None:
    system = robot_wall_system()
    for label, reward in (("with the trough (robot-wall)", robot_wall_reward()),
                          ("without it (robot-wall-no-trough)", reward_without_trough())):
        g = reward.stage(0).state
        at = (-0.26, -0.4)
        values = {seq: _plan_value(g, *at, seq) for seq in itertools.product(system.inputs[:, 0].tolist(), repeat=4)}
        best = max(values, key=values.get)
        back = max((s for s in values if s[0] > 0), key=values.get)
        print(f"## reward {label}")
        print(f"at (x, alpha) = {at}: best plan {best} scores {values[best]:+.3f}; the best that starts "
              f"by turning back {back} {values[back]:+.3f}; four turns back {values[(0.2,) * 4]:+.3f}")
        applied = {}
        for name in ("deterministic", "stochastic-tree", "stochastic-dp", "particle"):
            c = make_controller(name, system, reward, horizon=4)
            c.reset(np.random.default_rng(0))
            applied[name] = float(c.step(0, np.array(at)).input[0])
        print("applied there from that measurement: " + ", ".join(f"{n} {u:+.1f}" for n, u in applied.items()))
        c = make_controller("deterministic", system, reward, horizon=4)
        c.reset(np.random.default_rng(0))
        state, xs = np.array([0.3, -0.6]), [0.3]
        for k in range(40):
            u = c.step(k, state).input[0]
            state = np.array([state[0] + np.sin(state[1]), state[1] + u])
            xs.append(state[0])
        print(f"deterministic, noise-free closed loop from (0.3, -0.6): lowest x {min(xs):.2f}, "
              f"x after 40 steps {xs[-1]:.2f}\n")


def describe(out: str) -> None:
    store = ResultStore(out)
    definition = store.manifest()["definition"]
    records = store.records()
    if any(r is None or not r.ok for runs in records.values() for r in runs):
        raise SystemExit(f"{out}: some runs are missing or failed; this summary needs complete studies")
    base = definition["baseline"]
    avg = {c: np.array([r.average_reward for r in runs]) for c, runs in records.items()}
    lowest = {c: np.array([r.states[:, 0].min() for r in runs]) for c, runs in records.items()}
    print(f"## {definition['experiment']} ({out}): {definition['runs']} runs of {definition['steps']} steps")
    print("| controller | runs with x < -2 | steps with x < 0 |")
    print("|---|---:|---:|")
    for c, runs in records.items():
        behind = np.mean([np.mean(r.states[:-1, 0] < 0) for r in runs])
        print(f"| {c} | {int(np.sum(lowest[c] < THROUGH))} | {behind:.1%} |")
    crossing = lowest[base] < THROUGH
    print(f"\nagainst {base} ({int(crossing.sum())} crossing runs):")
    print("| controller | mean difference | in crossing runs | in the others | sd of the others | "
          "share of sum of squares |")
    print("|---|---:|---:|---:|---:|---:|")
    for c in records:
        if c == base:
            continue
        d = avg[c] - avg[base]
        ss = (d - d.mean()) ** 2
        print(f"| {c} | {d.mean():+.4f} | {d[crossing].mean():+.4f} | {d[~crossing].mean():+.4f} | "
              f"{d[~crossing].std(ddof=1):.4f} | {ss[crossing].sum() / ss.sum():.0%} |")
    print()


if __name__ == "__main__":
    mechanism()
    for out in sys.argv[1:]:
        describe(out)
