"""``nmpc-compare bench``: the paper's performance claims, measured side by side in one process.

Every figure is a median over many repetitions after warm-up, on the robot-wall system:

- ``step_time_s``: online step time of every registered controller at N = 4, from one set of
  measurements spread over the study's initial-state range;
- ``tree_step_s``: the hybrid tree search at N = 1 … 6 (it grows as |U|^N);
- ``dp_online_s`` / ``dp_offline_s``: the DP controller's online step and offline build at
  N = 4, 8, 16, 32;
- ``kernel_floor_s``: the bare kernel arithmetic of one DP online step (the same number of
  Gaussian-kernel evaluations, |U| L x (grid + GM components), done once in the fastest plain
  numpy form: whitened coordinates, one matrix product, one exp, one weighted sum), and
  ``dp_overhead_ratio`` = DP online step / kernel floor (below 1 when the DP's separable,
  windowed grid sum skips most of those evaluations, as it does on the robot);
- ``accuracy``: closed-form expected reward of a few input sequences against a 10^6-sample
  Monte Carlo simulation of the true system (relative error), and the particle controller's
  agreement with the exhaustive closed-form choice at (about) equal step time;
- ``varying_noise``: the DP on a 3-D unicycle with diagonal noise that grows with the speed
  input, its grid kernels summed over each kernel's window of a uniform grid against the same
  sums over every grid point (the path of correlated noise): online step on 35 x 25 x 32 points
  at N = 2, and offline build on 20 x 15 x 16 points at N = 3 (the build only without ``--quick``);
- ``study_wall_s``: wall time of the 100-run robot-wall study without ekf-bonmin, with
  ``--workers 1`` and ``--workers 2`` (skipped with ``--quick``).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

from .controllers import DynamicProgrammingController, StochasticTreeSearch, build_value_function
from .examples.robot_wall import (INITIAL_STATE_HIGH, INITIAL_STATE_LOW, robot_wall_reward,
                                  robot_wall_system)
from .interface import controller_names, make_controller
from .mixtures import GaussianMixture

__all__ = ["run_bench", "main"]

STUDY_CONTROLLERS = "deterministic,stochastic-tree,stochastic-dp,ekf-ipopt,particle"


def _measurements(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(INITIAL_STATE_LOW, INITIAL_STATE_HIGH, size=(n, 2))


def _median_step(ctrl, ys, rounds: int) -> float:
    """Median wall time of ctrl.step over ``rounds`` passes through ys, after a warm-up pass."""
    ctrl.reset(0)
    k = 0
    for y in ys[:3]:
        ctrl.step(k, y)
        k += 1
    times = []
    for _ in range(rounds):
        for y in ys:
            t0 = time.perf_counter()
            ctrl.step(k, y)
            times.append(time.perf_counter() - t0)
            k += 1
    return float(np.median(times))


def _median_call(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def kernel_floor(dp: DynamicProgrammingController, belief: GaussianMixture, repeat: int) -> float:
    """Time of the bare kernel sums one DP online step needs, in the fastest plain numpy form."""
    sys_ = dp.system
    n_pred = sys_.n_inputs * dp.placement.n_points(sys_.state_dim)
    J1 = dp.value_function.J(1)
    rng = np.random.default_rng(1)
    means = belief.means[0] + rng.standard_normal((n_pred, sys_.state_dim)) * 0.3
    q = sys_.process_noise
    inv_t = np.linalg.inv(np.linalg.cholesky(q)).T
    points = np.concatenate([J1.dm_points, J1.gm_means])            # every kernel centre
    pt = points @ inv_t
    sq_p = np.einsum("gi,gi->g", pt, pt)
    weights = np.concatenate([J1.dm_weights, J1.gm_weights])
    pw = np.full(n_pred, 1.0 / n_pred)

    def floor():
        mt = means @ inv_t
        logk = mt @ pt.T - 0.5 * (sq_p[None, :] + np.einsum("bi,bi->b", mt, mt)[:, None])
        return pw @ (np.exp(logk) @ weights)

    return _median_call(floor, repeat)


def _mc_sequence_value(system, reward, y, seq, n_samples, rng) -> tuple[float, float]:
    """Monte Carlo of E{sum_n g_n(x_n)} for an open-loop sequence from x_0 ~ N(y, R)."""
    chol_r = np.linalg.cholesky(system.measurement_noise)
    x = y + rng.standard_normal((n_samples, 2)) @ chol_r.T
    total = reward.stage(0).state.evaluate_gm(x)
    chol_q = np.linalg.cholesky(system.process_noise)
    for n, i in enumerate(seq):
        x = system.mean_next(x, system.inputs[i], n) + rng.standard_normal(x.shape) @ chol_q.T
        g = reward.stage(n + 1).state if n + 1 < len(seq) else reward.terminal
        total = total + reward.stage(n).input_values(system.n_inputs)[i] + g.evaluate_gm(x)
    return float(total.mean()), float(total.std() / np.sqrt(n_samples))


def _study_wall(workers: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", "robot-wall", "--controllers",
               STUDY_CONTROLLERS, "--workers", str(workers), "--out", os.path.join(out, "study")]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0


def _unicycle():
    """x, y, heading; inputs (speed, turn); process noise that grows with the speed (diagonal)."""
    import casadi as ca

    from .rewards import Reward
    from .mixtures import MixtureFunction
    from .systems import System
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + u[0] * ca.cos(x[2]), x[1] + u[0] * ca.sin(x[2]),
                                                     x[2] + u[1]), state_dim=3,
                    inputs=[[0.0, 0.0], [0.5, 0.0], [0.5, 0.4], [0.5, -0.4], [1.0, 0.0]],
                    process_noise=lambda x, u: ca.diag(ca.vertcat(0.01 + 0.02 * u[0] ** 2,
                                                                  0.01 + 0.02 * u[0] ** 2, 0.005)),
                    measurement_noise=np.eye(3) * 0.04)
    reward = Reward(MixtureFunction(gm_weights=[1.0, -0.5], gm_means=[[3.0, 2.0, 0.0], [1.5, 1.0, 0.0]],
                                    gm_covs=[np.diag([0.5, 0.5, 1.0]), np.diag([0.2, 0.2, 4.0])]))
    return system, reward


def varying_noise(quick: bool, progress=print) -> dict:
    """The DP with diagonal varying noise: windowed grid sums against the pairwise ones."""
    from .controllers import dp as dp_module
    system, reward = _unicycle()
    windowed = dp_module._diagonal_grid_kernel

    def controller(pairwise: bool, horizon: int, counts):
        grid = ([-0.5, -0.5, -1.0], [3.7, 2.5, 1.2], counts)
        if pairwise:
            dp_module._diagonal_grid_kernel = lambda *a: None
        try:
            t0 = time.perf_counter()
            ctrl = DynamicProgrammingController(system, reward, horizon=horizon, grid=grid)
            return ctrl, time.perf_counter() - t0
        finally:
            dp_module._diagonal_grid_kernel = windowed

    rng = np.random.default_rng(2)
    ys = np.column_stack([rng.uniform(0.5, 3.0, 6), rng.uniform(0.3, 2.0, 6), rng.uniform(-0.5, 0.5, 6)])
    fast, _ = controller(False, 2, [35, 25, 32])
    slow, _ = controller(True, 2, [35, 25, 32])
    times = {"windowed": [], "pairwise": []}
    for c in (fast, slow):         # warm-up (each picked its online path when it was built)
        c.reset(0)
        c.step(0, ys[0])
    for y in ys[: 3 if quick else 6]:         # interleaved: a shared machine's drift hits both
        for name, c in (("windowed", fast), ("pairwise", slow)):
            c.reset(0)
            t0 = time.perf_counter()
            c.step(0, y)
            times[name].append(time.perf_counter() - t0)
    out = {"online_s": {k: float(np.median(v)) for k, v in times.items()},
           "online_grid_points": fast.grid.n_points}
    if not quick:
        progress("varying_noise build (the pairwise one takes several seconds) ...")
        # the windowed build a median of 3 after a warm-up (its first call in a process loads
        # compiled kernels); the pairwise one, seconds long, once
        out["build_s"] = {"windowed": _median_call(lambda: controller(False, 3, [20, 15, 16]), 3),
                          "pairwise": controller(True, 3, [20, 15, 16])[1]}
    return out


def run_bench(quick: bool = False, progress=print) -> dict:
    """Run every benchmark; returns the JSON-ready dictionary of figures. Builds and steps run
    with BLAS on one thread, as a study computes them (``closed_loop._one_blas_thread``)."""
    from .study.closed_loop import _one_blas_thread
    with _one_blas_thread():
        return _run_bench(quick, progress)


def _run_bench(quick: bool, progress) -> dict:
    system, reward = robot_wall_system(), robot_wall_reward()
    ys = _measurements(12 if quick else 40)
    rounds = 1 if quick else 3
    out: dict = {}

    progress("step_time_s (N = 4) ...")
    out["step_time_s"] = {}
    for name in controller_names():
        ctrl = make_controller(name, system, reward, horizon=4)
        out["step_time_s"][name] = _median_step(ctrl, ys, rounds)

    progress(f"tree_step_s (N = 1..{6 if not quick else 5}) ...")
    out["tree_step_s"] = {}
    for N in range(1, 7 if not quick else 6):
        ctrl = StochasticTreeSearch(system, reward, horizon=N)
        out["tree_step_s"][str(N)] = _median_step(ctrl, ys[:20] if N >= 5 else ys, rounds)

    progress("dp_online_s, dp_offline_s (N = 4, 8, 16, 32) ...")
    out["dp_online_s"], out["dp_offline_s"] = {}, {}
    dps = {}
    for N in (4, 8, 16, 32):
        out["dp_offline_s"][str(N)] = _median_call(lambda: build_value_function(system, reward, N),
                                                   1 if quick else 5)
        dps[N] = DynamicProgrammingController(system, reward, horizon=N)
    # online steps interleaved over N, so that drift of a shared machine hits every N alike
    times = {N: [] for N in dps}
    for N, ctrl in dps.items():
        _median_step(ctrl, ys[:3], 1)
    for _ in range(rounds):
        for y in ys:
            for N, ctrl in dps.items():
                t0 = time.perf_counter()
                ctrl.step(1, y)
                times[N].append(time.perf_counter() - t0)
    for N in dps:
        out["dp_online_s"][str(N)] = float(np.median(times[N]))

    progress("kernel_floor_s ...")
    belief = GaussianMixture.gaussian(ys[0], system.measurement_noise)
    out["kernel_floor_s"] = kernel_floor(dps[4], belief, 200 if quick else 2000)
    out["dp_overhead_ratio"] = out["dp_online_s"]["4"] / out["kernel_floor_s"]

    progress("accuracy ...")
    rng = np.random.default_rng(7)
    tree = StochasticTreeSearch(system, reward, horizon=4)
    rel = {}
    for y, seq in (((3.0, 0.3), (0, 0, 1, 1)), ((1.0, 0.0), (1, 1, 1, 1)), ((0.5, -0.4), (2, 2, 1, 0)),
                   ((5.0, 0.6), (0, 0, 0, 0))):
        y = np.array(y)
        closed = float(tree.sequence_values(0, GaussianMixture.gaussian(y, system.measurement_noise))[seq])
        mc, se = _mc_sequence_value(system, reward, y, seq, 10 ** 6, rng)
        rel[f"y={y.tolist()} seq={list(seq)}"] = {"closed_form": closed, "monte_carlo": mc, "mc_se": se,
                                                 "rel_error": abs(closed - mc) / abs(mc)}
    particle = make_controller("particle", system, reward, horizon=4)
    particle.reset(3)
    agree = []
    for k, y in enumerate(ys):
        b = GaussianMixture.gaussian(y, system.measurement_noise)
        exact = np.unravel_index(np.argmax(tree.sequence_values(0, b)), (3,) * 4)[0]
        agree.append(particle.step(k, y).input_index == exact)
    out["accuracy"] = {"closed_form_vs_mc": rel,
                       "max_rel_error": max(v["rel_error"] for v in rel.values()),
                       "particle_agreement": float(np.mean(agree)),
                       "particle_n": int(getattr(particle, "n_particles", 0)),
                       "particle_step_over_tree_step":
                           out["step_time_s"].get("particle", float("nan")) / out["step_time_s"]["stochastic-tree"]}

    progress("varying_noise (DP, 3-D, diagonal noise that varies with the input) ...")
    out["varying_noise"] = varying_noise(quick, progress)

    if not quick:
        progress("study_wall_s (workers 1 and 2; takes a few minutes) ...")
        out["study_wall_s"] = {"1": _study_wall(1), "2": _study_wall(2)}
    return out


def machine() -> str:
    """One line naming the machine the figures were measured on."""
    return (f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, {platform.platform()}, "
            f"Python {platform.python_version()}, numpy {np.__version__}")


def _table(res: dict) -> str:
    st = res["step_time_s"]
    lines = [f"machine: {machine()}", "", "figure                                  value", "-" * 56]
    for name, t in st.items():
        lines.append(f"step_time_s[{name}]".ljust(40) + f"{t * 1e3:9.3f} ms")
    for N, t in res["tree_step_s"].items():
        lines.append(f"tree_step_s[N={N}]".ljust(40) + f"{t * 1e3:9.3f} ms")
    for N in res["dp_online_s"]:
        lines.append(f"dp_online_s[N={N}]".ljust(40) + f"{res['dp_online_s'][N] * 1e3:9.3f} ms")
        lines.append(f"dp_offline_s[N={N}]".ljust(40) + f"{res['dp_offline_s'][N] * 1e3:9.1f} ms")
    lines.append("kernel_floor_s".ljust(40) + f"{res['kernel_floor_s'] * 1e3:9.3f} ms")
    lines.append("dp_overhead_ratio".ljust(40) + f"{res['dp_overhead_ratio']:9.2f}")
    acc = res["accuracy"]
    lines.append("accuracy: max rel. error vs MC".ljust(40) + f"{acc['max_rel_error'] * 100:9.3f} %")
    lines.append("accuracy: particle agreement".ljust(40) + f"{acc['particle_agreement'] * 100:9.1f} %")
    vn = res.get("varying_noise")
    if vn:
        for how, t in vn["online_s"].items():
            lines.append(f"varying_noise online[{how}]".ljust(40) + f"{t * 1e3:9.3f} ms")
        for how, t in vn.get("build_s", {}).items():
            lines.append(f"varying_noise build[{how}]".ljust(40) + f"{t:9.2f} s")
    if "study_wall_s" in res:
        for w, t in res["study_wall_s"].items():
            lines.append(f"study_wall_s[workers={w}]".ljust(40) + f"{t:9.1f} s")
    lines += ["", "targets (ratios from this run):"]
    ipopt = st.get("ekf-ipopt")
    if ipopt:
        lines.append(f"  ekf-ipopt / stochastic-dp step      {ipopt / st['stochastic-dp']:7.1f} x  (>= 20)")
        lines.append(f"  stochastic-tree / ekf-ipopt step    {st['stochastic-tree'] / ipopt:7.2f}    (<= 1)")
    lines.append(f"  dp online N=32 / N=4                {res['dp_online_s']['32'] / res['dp_online_s']['4']:7.2f}    (<= 1.2)")
    lines.append(f"  dp offline N=32 / N=8               {res['dp_offline_s']['32'] / res['dp_offline_s']['8']:7.2f}    (<= 4.5)")
    lines.append(f"  dp_overhead_ratio                   {res['dp_overhead_ratio']:7.2f}    (<= 3)")
    lines.append(f"  closed form vs MC, max rel. error   {acc['max_rel_error'] * 100:7.3f} %  (<= 1 %)")
    if vn:
        on = vn["online_s"]
        lines.append(f"  varying noise, online pairwise / windowed {on['pairwise'] / on['windowed']:7.1f} x")
        if "build_s" in vn:
            b = vn["build_s"]
            lines.append(f"  varying noise, build pairwise / windowed  {b['pairwise'] / b['windowed']:7.1f} x")
    if "study_wall_s" in res:
        s1, s2 = res["study_wall_s"]["1"], res["study_wall_s"]["2"]
        lines.append(f"  study, 2 workers                    {s2:7.1f} s  (< 60)")
        lines.append(f"  study, speed-up 1 -> 2 workers      {s1 / s2:7.2f} x  (>= 1.6)")
    return "\n".join(lines)


def check_json_path(path: str) -> None:
    """ValueError unless ``path`` can be written: checked before the bench runs, not after."""
    full = os.path.abspath(path)
    folder = os.path.dirname(full)
    if os.path.isdir(full):
        raise ValueError(f"{path} is a directory")
    if not os.path.isdir(folder):
        raise ValueError(f"cannot write {path}: no folder {folder}")
    if not os.access(full if os.path.exists(full) else folder, os.W_OK):
        raise ValueError(f"cannot write {path}: permission denied")


def main(quick: bool = False, json_path: str | None = None) -> int:
    if json_path:
        check_json_path(json_path)
    res = run_bench(quick=quick, progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(_table(res))
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0
