"""ekf-bonmin variants side by side: median step time and exhaustive-match rate (robot-wall, N = 4).

    python docs/bench_bonmin.py [--runs 5] [--steps 20] [--cold 200]     (from a git checkout)

States: (a) the EKF beliefs along `runs` closed loops of `steps` steps on the true robot-wall
system (x_0 ~ U[0, 6] x U[-pi/4, pi/4], driven by ekf-ipopt), replayed to every variant in
order, each variant warm-started along the run as in a study; (b) `cold` random beliefs
(the tests' distribution), each solved cold after reset. Per state, the variants run one after
another in a rotating order (a shared machine's drift hits all alike). Times are of
`_decide_gaussian` (the solve and its bookkeeping; the EKF update is the same for all).
A match: the chosen sequence's value is within 1e-9 (relative) of the exhaustive optimum over
all 81 sequences. "before" is the controller of commit ea9842f, loaded from git.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = str(Path(__file__).resolve().parents[1])
sys.path.insert(0, ROOT)
from baselines import ekf_nmpc as new                                            # noqa: E402
from nmpc_compare import interface, make_controller                              # noqa: E402
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system  # noqa: E402

SYS, REW, N = robot_wall_system(), robot_wall_reward(), 4
BEFORE_COMMIT = "ea9842f"


def load_before():
    """The ekf-bonmin of BEFORE_COMMIT, without letting it replace the registered controllers."""
    src = subprocess.run(["git", "-C", ROOT, "show", f"{BEFORE_COMMIT}:baselines/ekf_nmpc.py"],
                         check=True, capture_output=True, text=True).stdout
    saved = dict(interface._REGISTRY)
    mod = types.ModuleType("ekf_nmpc_before")
    exec(compile(src, "ekf_nmpc_before.py", "exec"), mod.__dict__)
    interface._REGISTRY.clear()
    interface._REGISTRY.update(saved)
    return mod.EKFBonminNMPC


def variant(formulation: str, bbb: bool, extra: dict | None = None):
    """A factory for the new controller with a forced formulation, with or without BBB_OPTIONS."""
    class Variant(new.EKFBonminNMPC):
        def _ordinal_inputs(self):
            return formulation == "index" and super()._ordinal_inputs()

        def _solver_plugin_and_options(self):
            plugin, opts = super()._solver_plugin_and_options()
            if not bbb:
                opts["bonmin"] = {k: v for k, v in opts["bonmin"].items() if k not in new.BBB_OPTIONS}
            return plugin, opts
    return lambda: Variant(SYS, REW, horizon=N, solver_options=extra or {})


def closed_loop_states(runs: int, steps: int):
    """[(run, k, m, P)]: the beliefs ekf-ipopt planned from along closed loops."""
    ctrl = make_controller("ekf-ipopt", SYS, REW, horizon=N)
    out, run = [], [0]
    update = ctrl.estimator.update

    def recording(k, y):
        belief = update(k, y)
        out.append((run[0], k, belief.mean().copy(), belief.cov().copy()))
        return belief
    ctrl.estimator.update = recording
    for r in range(runs):
        run[0] = r
        rng = np.random.default_rng(1000 + r)
        x = rng.uniform([0.0, -np.pi / 4], [6.0, np.pi / 4])
        ctrl.reset(r)
        for k in range(steps):
            d = ctrl.step(k, SYS.simulate_measurement(x, k, rng.standard_normal(2)))
            x = SYS.simulate_step(x, d.input, k, rng.standard_normal(2))
    return out


def cold_states(n: int, seed: int = 21):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        m = rng.uniform([0.0, -np.pi / 4], [6.0, np.pi / 4])
        L = np.diag(np.array([0.5, 0.05]) * rng.uniform(0.5, 2.0, size=2))
        L[1, 0] = 0.3 * 0.5 * rng.uniform(-1, 1)
        out.append((-1 - i, 0, m, L @ L.T))          # a run of its own: reset before each
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--cold", type=int, default=200)
    args = ap.parse_args()

    Before = load_before()
    factories = {
        "before: one-hot, Bonmin B-BB defaults": lambda: Before(SYS, REW, horizon=N),
        "one-hot + osi-simple": variant("one-hot", False, {"bonmin.variable_selection": "osi-simple"}),
        "one-hot + osi-simple + no dive": variant("one-hot", False, {"bonmin.variable_selection": "osi-simple",
                                                                     "bonmin.heuristic_dive_MIP_fractional": "no"}),
        "one-hot + BBB_OPTIONS": variant("one-hot", True),
        "index, Bonmin B-BB defaults": variant("index", False),
        "index + osi-simple": variant("index", False, {"bonmin.variable_selection": "osi-simple"}),
        "index + BBB_OPTIONS (new default)": lambda: new.EKFBonminNMPC(SYS, REW, horizon=N),
    }
    t0 = time.perf_counter()
    ctrls = {name: f() for name, f in factories.items()}
    print(f"built {len(ctrls)} variants in {time.perf_counter() - t0:.1f} s; "
          f"new default formulation: {ctrls['index + BBB_OPTIONS (new default)'].formulation}")
    loop = closed_loop_states(args.runs, args.steps)
    cold = cold_states(args.cold)
    names = list(ctrls)
    rec = {name: {"t_loop": [], "t_cold": [], "match_loop": 0, "match_cold": 0, "fell_back": 0, "first": None,
                  "seqs": []} for name in names}
    for group, states in (("loop", loop), ("cold", cold)):
        prev_run = None
        for i, (run, k, m, P) in enumerate(states):
            values = new.ekf_sequence_values(SYS, REW, m, P, k, N)
            best = values.max()
            order = names[i % len(names):] + names[:i % len(names)]
            for name in order:
                c, r = ctrls[name], rec[name]
                if run != prev_run:
                    c.reset(0)
                t = time.perf_counter()
                ch = c._decide_gaussian(k, m, P)
                dt = time.perf_counter() - t
                if r["first"] is None:
                    r["first"] = dt
                r[f"t_{group}"].append(dt)
                r["fell_back"] += ch.fell_back
                seq = tuple(ch.diagnostics["sequence"])
                r["seqs"].append(seq)
                r[f"match_{group}"] += (not ch.fell_back) and values[seq] >= best - 1e-9 * max(1.0, abs(best))
            prev_run = run
    print(f"\nrobot-wall, N = 4, {len(loop)} closed-loop steps ({args.runs} runs x {args.steps}, warm-started) "
          f"and {len(cold)} cold random states; times in ms\n")
    print("| variant | median (closed loop) | mean (closed loop) | median (cold) | first solve | "
          "exhaustive match closed loop | cold | fallbacks |")
    print("|---|---|---|---|---|---|---|---|")
    for name in names:
        r = rec[name]
        print(f"| {name} | {1e3 * np.median(r['t_loop']):.1f} | {1e3 * np.mean(r['t_loop']):.1f} | "
              f"{1e3 * np.median(r['t_cold']):.1f} | {1e3 * r['first']:.1f} | "
              f"{r['match_loop']}/{len(loop)} | {r['match_cold']}/{len(cold)} | {r['fell_back']} |")
    a, b = rec[names[0]]["seqs"], rec[names[-1]]["seqs"]
    print(f"\nnew default vs before: same first input on {sum(x[0] == y[0] for x, y in zip(a, b))}/{len(a)} "
          f"states, same sequence on {sum(x == y for x, y in zip(a, b))}/{len(a)}")


if __name__ == "__main__":
    main()
