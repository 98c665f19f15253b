"""How the DP grid's spacing changes the DP controller's decisions and values.

    python docs/scan_dp_grid.py [OUT_DIR] [--coarse]        (default out/robot-wall)

On the measurements of the stored stochastic-tree and stochastic-dp runs of a robot-wall study
(the beliefs N(y_k, R) a closed loop visits), each spacing's first-step decisions and predicted
values are compared with those of a grid spaced 0.5 process-noise std per axis; the median
online step time is measured in the same loop. docs/hybrid_densities.md gives the table. Last,
the default DP's first inputs on those beliefs are compared with the tree search's (5 x 5 and
7 x 7 online points): docs/results/robot_wall.md quotes the shares. ``--coarse`` scans the
spacings from 1.8 to MAX_SPACING_STD = 2.5 instead, with each one's count of fallbacks, and
skips that last comparison.
"""

import sys
import time

import numpy as np

from nmpc_compare import make_controller
from nmpc_compare.controllers.dp import default_grid
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from nmpc_compare.study.report import load_results

SPACINGS = (0.5, 0.86, 1.0, 1.2, 1.5, 1.8)
COARSE = (0.5, 1.8, 2.0, 2.2, 2.4, 2.5)


def main(out: str = "out/robot-wall", coarse: bool = False) -> None:
    system, reward = robot_wall_system(), robot_wall_reward()
    _, records, _ = load_results(out)
    beliefs = [(k, y) for label in ("stochastic-tree", "stochastic-dp") for r in records[label]
               if r is not None and r.ok for k, y in enumerate(r.measurements)]
    print(f"{len(beliefs)} beliefs from {out}")
    found = {}
    for spacing in (COARSE if coarse else SPACINGS):
        grid = default_grid(system, spacing)
        dp = make_controller("stochastic-dp", system, reward, horizon=4, grid=grid)
        dp.reset(np.random.default_rng(0))
        dp.step(*beliefs[0])                                  # compiled kernels warm
        times, inputs, values, fell_back = [], [], [], 0
        for k, y in beliefs:
            t = time.perf_counter()
            d = dp.step(k, y)
            times.append(time.perf_counter() - t)
            inputs.append(d.input_index)
            values.append(d.predicted_value)
            fell_back += d.fell_back
        counts = [len(np.unique(grid.points[:, j])) for j in range(system.state_dim)]
        found[spacing] = (counts, np.array(inputs), np.array(values), np.median(times), fell_back)
    ref_inputs, ref_values = found[0.5][1], found[0.5][2]
    print("| spacing (std) | grid | decisions as the 0.5-std grid | value error, median | step |"
          + (" fallbacks |" if coarse else ""))
    for spacing, (counts, inputs, values, step, fell) in found.items():
        print(f"| {spacing} | {' x '.join(map(str, counts))} | {100 * np.mean(inputs == ref_inputs):.2f} % "
              f"| {np.median(np.abs(values - ref_values)):.1e} | {1e6 * step:.0f} µs |"
              + (f" {fell} of {len(beliefs)} |" if coarse else ""))
    if coarse:
        return
    first = {}
    for name, settings in (("stochastic-dp", {}), ("stochastic-tree", {}), ("tree 7 x 7", {"points_per_axis": 7})):
        ctrl = make_controller(name if name != "tree 7 x 7" else "stochastic-tree", system, reward, horizon=4,
                               **settings)
        ctrl.reset(np.random.default_rng(0))
        first[name] = np.array([ctrl.step(k, y).input_index for k, y in beliefs])
    print(f"the default DP chooses the tree search's first input on "
          f"{100 * np.mean(first['stochastic-dp'] == first['stochastic-tree']):.1f} % of the beliefs; the tree "
          f"search with 5 x 5 and 7 x 7 points agree on "
          f"{100 * np.mean(first['stochastic-tree'] == first['tree 7 x 7']):.1f} %")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--coarse"]
    main(*args, coarse="--coarse" in sys.argv[1:])
