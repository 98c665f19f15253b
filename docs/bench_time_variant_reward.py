"""What a time-variant reward costs each controller: median step time with the robot's reward
as a plain ``Reward`` and as a ``TimeVariantReward`` whose stage and terminal are the same at
every k (the decisions must then be the same too; the script checks it).

    python docs/bench_time_variant_reward.py [--steps 30] [--horizon 4]   (from a git checkout)

For each controller both variants are built once (the build time is printed: the EKF
baselines build one CasADi solver either way, with the reward's numbers as parameters in
the time-variant one; the DP builds one value function per start time in the time-variant
one, before the step's clock starts, so its first use of each k is timed separately). Then the
two step through the same measurements in alternation, step by step, so that a shared
machine's drift hits both alike (the first to step alternates too). Times: wall-clock seconds of ``Controller.step``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nmpc_compare import TimeVariantReward, make_controller
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system

CONTROLLERS = ("deterministic", "stochastic-tree", "stochastic-dp", "particle", "ekf-ipopt", "ekf-bonmin")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--horizon", type=int, default=4)
    args = ap.parse_args(argv)
    system, plain = robot_wall_system(), robot_wall_reward()
    varying = TimeVariantReward(lambda k: plain.stage(0), terminal=lambda k: plain.terminal)
    rng = np.random.default_rng(3)
    ys = np.column_stack([rng.uniform(0.5, 5.5, args.steps), rng.uniform(-0.6, 0.6, args.steps)])
    print(f"robot-wall, N = {args.horizon}, {args.steps} steps; median step time (ms), plain Reward "
          f"against TimeVariantReward, same measurements")
    print(f"{'controller':16s} {'build plain':>11s} {'build tv':>9s} {'plain':>8s} {'tv':>8s} {'ratio':>6s}  same")
    for name in CONTROLLERS:
        t = time.perf_counter()
        a = make_controller(name, system, plain, horizon=args.horizon)
        build_a = time.perf_counter() - t
        t = time.perf_counter()
        b = make_controller(name, system, varying, horizon=args.horizon)
        build_b = time.perf_counter() - t
        a.reset(1), b.reset(1)
        ta, tb, same = [], [], True
        for k, y in enumerate(ys):
            if hasattr(b, "value_function_at"):      # the DP's build of start time k, untimed
                b.value_function_at(k)
            timed = {}
            for which, ctrl in ((("a", a), ("b", b)) if k % 2 == 0 else (("b", b), ("a", a))):
                t = time.perf_counter()
                timed[which] = (ctrl.step(k, y), time.perf_counter() - t)
            (da, sa), (db, sb) = timed["a"], timed["b"]
            ta.append(sa), tb.append(sb)
            same &= da.input_index == db.input_index and abs(da.predicted_value - db.predicted_value) <= 1e-6
        ma, mb = 1e3 * np.median(ta), 1e3 * np.median(tb)
        print(f"{name:16s} {build_a:10.2f}s {build_b:8.2f}s {ma:8.2f} {mb:8.2f} {mb / ma:6.2f}  {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
