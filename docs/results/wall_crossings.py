"""Where the robot-wall comparison's paired differences come from: runs that cross the wall.

    python docs/results/wall_crossings.py out/robot-wall [out/robot-wall-no-trough ...]

For each stored study (an output directory of ``nmpc-compare run``) and controller: the runs
whose true distance x ever falls below -2 (through the wall and on), the share of all steps
spent behind the wall (x < 0); and for each controller against the baseline, the mean paired
difference of the average step reward in the baseline's crossing runs and in the others, and
the share of the paired differences' sum of squares (about their mean) that the baseline's
crossing runs carry. docs/results/robot_wall.md quotes these figures.
"""

from __future__ import annotations

import sys

import numpy as np

from nmpc_compare.study.store import ResultStore

THROUGH = -2.0      # "through the wall and on": below the reward's trough (x = -0.8) by 2.4 sd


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
    if len(sys.argv) < 2:
        raise SystemExit(__doc__)
    for out in sys.argv[1:]:
        describe(out)
