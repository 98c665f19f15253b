"""The closed loop of one (controller, run) pair, and its replay against a study's model.

The closed loop of run r (noise from ``run_noise``, the same for every controller):

    y_k     = system.simulate_measurement(x_k, k, eps_v[k])
    u_k     = ctrl.step(k, y_k).input
    x_{k+1} = system.simulate_step(x_k, u_k, k, eps_w[k])
    r_k     = g_0^x(x_k) + g_0^u(u_k)           (the stage reward at the TRUE state; a
                                                 time-variant reward's g_k = stage(k))

for k = 0 … T-1; the run's average step reward is mean_k r_k. Controllers are built once per
process and thread (cached by study, name and settings) and ``reset`` with run r's controller
seed. ``replay_mismatch`` checks stored runs against the model along their own inputs and noise.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
import traceback

import numpy as np

from ..interface import checked_input_index
from .definition import ControllerSpec, Study, StudyError, run_noise, scoring_reward
from .store import ResultStore, RunRecord

__all__ = ["run_closed_loop", "replay_mismatch", "stage_rewards", "next_state"]

# ------------------------------------------------------------- per-process controller cache
_CONTROLLERS: dict = {}


def _one_blas_thread():
    """BLAS on one thread while a controller is built or a run computed: a multi-threaded BLAS
    sums in an order that depends on its thread count (Dask workers set OPENBLAS_NUM_THREADS=1,
    batch systems others), and a study's results must not depend on where they were computed.
    The study's parallelism is over runs, not inside them. (The libraries are found once per
    process: 0.03 ms a run instead of 1.7.)"""
    if not _BLAS:
        from threadpoolctl import ThreadpoolController
        _BLAS.append(ThreadpoolController())
    return _BLAS[0].limit(limits=1, user_api="blas")


_BLAS: list = []      # this process's ThreadpoolController


def _controller(study: Study, spec: ControllerSpec):
    from ..interface import _REGISTRY, _estimator_classes, _load_builtin, make_controller
    # per thread as well: a Dask worker runs several tasks at once in threads, and a controller
    # carries per-run state (generator, filter, warm start) between reset and the last step;
    # and per registered factory: a study file loaded anew registers its edited controller again;
    # and built again when the files its settings name (a saved DP value function) changed
    # since (their stat): a file saved again since an earlier study in this process (serial,
    # or a Dask worker that outlives the command) read it is read again, replacing the old one
    _load_builtin()
    key = (study.identity, spec.name, json.dumps(dict(spec.settings), sort_keys=True), threading.get_ident(),
           _REGISTRY.get(spec.name))
    files = spec.files_signature()
    held = _CONTROLLERS.get(key)
    ctrl = held[1] if held is not None and held[0] == files else None
    if ctrl is None:
        if held is not None:             # its records of the one it replaces
            _CONTENTS_READ.pop(id(held[1]), None)
            _UNCLAIMED_BUILDS.pop(id(held[1]), None)
        system, reward = study.problem
        settings = {"horizon": study.horizon, **dict(spec.settings)}
        _estimator_classes()              # (their imports: the process's, not this construction's)
        before = spec.setting_contents() if files else None
        t0 = time.perf_counter()
        with _one_blas_thread():          # the DP's offline build is BLAS-heavy
            ctrl = make_controller(spec.name, system, reward, **settings)
        _UNCLAIMED_BUILDS[id(ctrl)] = time.perf_counter() - t0
        if files:     # what it read: the files as they were before and after it read them
            after = spec.setting_contents()
            _CONTENTS_READ[id(ctrl)] = before if after == before else {
                name: f"changed while read ({before.get(name)} before, {after.get(name)} after)"
                for name in sorted(set(before) | set(after))}
        _CONTROLLERS[key] = (files, ctrl)
    return ctrl


#: id(cached controller) -> the content hashes of the files its settings name, as it read them.
_CONTENTS_READ: dict = {}


#: id(controller) -> its construction's wall time, until the first run it serves records it.
_UNCLAIMED_BUILDS: dict = {}


def _jsonable(value, depth: int = 0):
    """A JSON-serialisable copy of a diagnostics value, or a sentinel if there is none."""
    if depth > 6:
        return _SKIP
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, np.ndarray):
        if value.size > 10_000 or value.dtype.kind not in "biuf":
            return _SKIP
        return value.tolist()
    if isinstance(value, (list, tuple)):
        out = [_jsonable(v, depth + 1) for v in value]
        return _SKIP if any(v is _SKIP for v in out) else out
    if hasattr(value, "items"):
        out = {}
        for k, v in value.items():
            v = _jsonable(v, depth + 1)
            if v is not _SKIP:
                out[str(k)] = v
        return out
    return _SKIP


_SKIP = object()


def run_closed_loop(study: Study, label: str, run: int) -> RunRecord:
    """Run ``run`` of the controller ``label``; a controller that raises gives a failed record."""
    spec = study.spec(label)
    system, reward = study.problem
    T, d, p = study.steps, system.state_dim, system.measurement_dim
    noise = run_noise(study, run, d, p)
    blank = _blank(study, system, noise.x0)
    states, inputs, indices, measurements = (blank[k] for k in ("states", "inputs", "input_indices", "measurements"))
    rewards, times, predicted, fell_back = (blank[k] for k in ("rewards", "step_times", "predicted_values",
                                                               "fell_back"))
    cpu_times, offline_times = blank["step_cpu_times"], blank["offline_times"]
    reasons, diagnostics = blank["fallback_reasons"], blank["diagnostics"]
    status, error, done, built, contents, ctrl = "ok", None, 0, None, None, None
    try:
        with _one_blas_thread():
            ctrl = _controller(study, spec)
            built = _UNCLAIMED_BUILDS.pop(id(ctrl), None)
            contents = _CONTENTS_READ.get(id(ctrl))
            ctrl.reset(noise.controller_generator())
            x = noise.x0
            for k in range(T):
                y = system.simulate_measurement(x, k, noise.measurement[k])
                measurements[k] = y
                decision = ctrl.step(k, y)
                u, idx = _applied(decision, system, k)
                inputs[k], indices[k] = u, idx
                rewards[k] = float(stage_rewards(reward, k, x[None], np.array([idx]), system.n_inputs)[0])
                if not np.isfinite(rewards[k]):
                    raise FloatingPointError(f"the stage reward is non-finite ({rewards[k]}) at step {k}")
                times[k] = decision.wall_time_s
                cpu_times[k] = getattr(decision, "cpu_time_s", np.nan)       # (a Decision of its own making)
                offline_times[k] = getattr(decision, "offline_time_s", np.nan)
                predicted[k] = decision.predicted_value
                fell_back[k] = decision.fell_back
                reasons[k] = decision.fallback_reason
                diag = _jsonable(decision.diagnostics)
                diagnostics[k] = None if diag is _SKIP else diag
                x = next_state(system, x, u, k, noise)
                states[k + 1] = x
                done = k + 1
    except KeyboardInterrupt:                # Ctrl-C or SIGTERM (cli._Terminated): the study stops
        raise
    except BaseException as exc:  # a failed run is data, not a crash of the study (SystemExit, GeneratorExit too)
        status = "failed"
        if ctrl is None:          # its controller's build failed: on the files as they are now
            with contextlib.suppress(Exception):
                contents = spec.setting_contents() or None
        error = f"{type(exc).__name__}: {_text_of(exc)}"
        try:
            tb = traceback.format_exc(limit=8)
        except Exception as why:             # (traceback prints an unprintable one itself; be sure)
            tb = f"(the traceback could not be formatted: {type(why).__name__})"
    else:
        tb = None
    return RunRecord(label=label, key=spec.key, name=spec.name, settings=dict(spec.settings), run=run,
                     status=status, error=error, traceback=tb, steps_done=done, states=states,
                     inputs=inputs, input_indices=indices, measurements=measurements, rewards=rewards,
                     step_times=times, predicted_values=predicted, fell_back=fell_back,
                     fallback_reasons=reasons, diagnostics=diagnostics, study=study.identity,
                     step_cpu_times=cpu_times, offline_times=offline_times, build_time_s=built,
                     setting_contents=contents)


def _text_of(exc: BaseException) -> str:
    """str(exc), or what is known of it where its __str__ raises (a run's error must be told,
    not end the study with a second exception)."""
    try:
        return str(exc)
    except Exception as why:
        return f"(its message could not be read: str() raised {type(why).__name__})"


def stage_rewards(reward, k: int, x: np.ndarray, idx: np.ndarray, n_inputs: int) -> np.ndarray:
    """The scored stage reward g_k(x, u) (B,) at true states x (B, d) under the members idx (B,)
    of U: what a study scores each step with (``scoring_reward``)."""
    stage = scoring_reward(reward, k)
    return stage.state(x) + stage.input_values(n_inputs)[idx]


def next_state(system, x: np.ndarray, u: np.ndarray, k: int, noise) -> np.ndarray:
    """x_{k+1} (d,) of the true system from x_k and u_k with the run's process noise of step k
    (``noise``: its RunNoise); FloatingPointError if it is not finite."""
    x = system.simulate_step(x, u, k, noise.process[k])
    if not np.all(np.isfinite(x)):
        raise FloatingPointError(f"the state became non-finite at step {k + 1}")
    return x


#: Tolerances of a stored run's replay (``replay_mismatch``): a value may differ from the
#: model's by REPLAY_RTOL of the scale of its noise (the process noise's for x_{k+1}, the
#: measurement noise's for y_k; of the value itself for x_0 and the reward) plus
#: REPLAY_VALUE_RTOL of the value's own scale (the last bits of a(x, u) between machines). A
#: noise 4 times larger moves x_{k+1} by about its std, which a tolerance on the state's scale
#: alone missed where the noise is far below the state (a heater in kelvin, Q = 1e-14).
REPLAY_RTOL = 1e-9
REPLAY_VALUE_RTOL = 1e-12


def _scale(values: np.ndarray, used: np.ndarray) -> np.ndarray:
    """The largest |value| per last-axis component over the entries ``used`` (R, T)."""
    return np.max(np.abs(np.where(used[..., None], values, 0.0)), axis=(0, 1))


def replay_mismatch(study: Study, records: list) -> str | None:
    """What of stored runs of one controller (RunRecord-s) this study's system and reward do
    not give, along each run's own inputs and noise (x_0; then per completed step y_k, the
    stage reward and x_{k+1}), or None. Batched over the runs, step by step.

    A study's identity evaluates its system at fixed points; an edit that acts only where the
    closed loops go is seen here, where they went. Records must have the study's shapes."""
    if not records:
        return None
    system, reward = study.problem
    T, d, p, n_u = study.steps, system.state_dim, system.measurement_dim, system.n_inputs
    R = len(records)
    done = np.array([int(r.steps_done) for r in records])
    X = np.stack([r.states for r in records])                     # (R, T + 1, d)
    idx = np.stack([r.input_indices for r in records])            # (R, T)
    stored = {"x_0": X[:, :1], "y_k": np.stack([r.measurements for r in records]),
              "the stage reward": np.stack([r.rewards for r in records])[..., None], "x_{k+1}": X[:, 1:]}
    given = {"x_0": np.empty((R, 1, d)), "y_k": np.full((R, T, p), np.nan),
             "the stage reward": np.full((R, T, 1), np.nan), "x_{k+1}": np.full((R, T, d), np.nan)}
    # the model's value without the noise: what the noise's scale is measured from
    mean = {"y_k": np.full((R, T, p), np.nan), "x_{k+1}": np.full((R, T, d), np.nan)}
    try:
        noises = [run_noise(study, r.run, d, p) for r in records]
        given["x_0"][:, 0] = [n.x0 for n in noises]
        W, V = np.stack([n.process for n in noises]), np.stack([n.measurement for n in noises])
        with np.errstate(all="ignore"):
            for k in range(int(done.max(initial=0))):
                rows = np.flatnonzero(done > k)
                x, i = X[rows, k], idx[rows, k]
                u = system.inputs[i]
                given["y_k"][rows, k] = system.simulate_measurement(x, k, V[rows, k])
                mean["y_k"][rows, k] = system.measure_mean(x, k)
                given["x_{k+1}"][rows, k] = system.simulate_step(x, u, k, W[rows, k])
                mean["x_{k+1}"][rows, k] = system.mean_next(x, u, k)
                given["the stage reward"][rows, k, 0] = stage_rewards(reward, k, x, i, n_u)
    except (ValueError, ArithmeticError, IndexError, np.linalg.LinAlgError) as exc:
        return f"the runs of `{records[0].label}` cannot be replayed ({exc})"
    steps = np.arange(T)[None, :] < done[:, None]                  # (R, T): the completed steps
    for what in ("x_0", "y_k", "the stage reward", "x_{k+1}"):
        a, b = stored[what], given[what]
        used = np.ones(a.shape[:2], bool) if what == "x_0" else steps
        value = _scale(np.maximum(np.abs(a), np.abs(b)), used)
        noise = _scale(b - mean[what], used) if what in mean else value
        off = used[..., None] & ~(np.abs(a - b) <= REPLAY_RTOL * noise + REPLAY_VALUE_RTOL * value)  # NaN: off
        if off.any():
            r, k = (int(v) for v in np.argwhere(off)[0][:2])
            step = "" if what == "x_0" else f" at step k = {k}"
            shown = (lambda v: v.tolist() if v.size > 1 else float(v[0]))
            return (f"run {records[r].run} of `{records[r].label}` has {what} = {shown(a[r, k])}{step}, where this "
                    f"study's system and reward give {shown(b[r, k])}")
    return None


def _check_stored_runs_replay(study: Study, store: ResultStore) -> None:
    """Refuse to add to stored runs that this study's system or reward does not reproduce
    (``replay_mismatch``), every stored run of every controller of the study; called by the
    store before it writes the manifest (a refused command leaves it as it was)."""
    identities = store.identities()
    system = study.problem[0]
    shapes = {"states": (study.steps + 1, system.state_dim), "measurements": (study.steps, system.measurement_dim),
              "inputs": (study.steps, system.input_dim)}
    for label in study.labels:
        key = study.spec(label).key
        records = []
        for r in range(study.runs):
            rec = store.usable(key, r, study.steps, identities)[0]
            if rec is None:     # damaged or foreign files are the report's to refuse, all at once (``records``)
                continue
            wrong = next((f"{name} has shape {np.shape(getattr(rec, name))} where the study gives {shape}"
                          for name, shape in shapes.items() if np.shape(getattr(rec, name)) != shape), None)
            if wrong is None:      # a replay of what no closed loop can have stored would blame the model
                wrong = _impossible(rec, system.n_inputs)
            if wrong:
                raise StudyError(f"the run file {store.path(key, r)} is damaged ({wrong}); delete it and run the "
                                 f"study's command again to compute that run anew")
            records.append(rec)
        why = replay_mismatch(study, records)
        if why:
            raise StudyError(f"{store.root} holds runs that are not this study's: {why}. The system or reward "
                             f"was edited where the runs go, which the study's identity (the model at fixed "
                             f"points) did not see; choose another --out")


def _impossible(rec, n_inputs: int) -> str | None:
    """What of a usable stored run (``ResultStore.usable``: of the study's shapes and steps)
    no closed loop of the study stores, or None: a completed step's input index outside U."""
    idx = np.asarray(rec.input_indices)[:rec.steps_done]
    bad = np.flatnonzero((idx < 0) | (idx >= n_inputs))
    if bad.size:
        return (f"input_indices[{int(bad[0])}] is {int(idx[bad[0]])}, not one of the system's {n_inputs} inputs "
                f"(a completed step's)")
    return None


def _applied(decision, system, k: int) -> tuple:
    """The input (m,) and its index in U of a step's decision, refused unless the index is one
    of U's and the input that member (-1 would wrap to U's last member, and is what a stored
    run holds for a step not computed)."""
    idx = checked_input_index(getattr(decision, "input_index", None), system.n_inputs, k, "the decision's ")
    u = np.asarray(decision.input, dtype=float)
    if u.shape != (system.input_dim,) or not np.array_equal(u, system.inputs[idx]):
        raise ValueError(f"the decision's input {u.tolist()} is not inputs[{idx}] = {system.inputs[idx].tolist()} "
                         f"at step {k}")
    return u, idx


def _blank(study: Study, system, x0) -> dict:
    """A run's arrays before its first step (NaN, index -1; states[0] = x0)."""
    T = study.steps
    states = np.full((T + 1, system.state_dim), np.nan)
    states[0] = x0
    return {"states": states, "inputs": np.full((T, system.input_dim), np.nan),
            "input_indices": np.full(T, -1, dtype=int), "measurements": np.full((T, system.measurement_dim), np.nan),
            "rewards": np.full(T, np.nan), "step_times": np.full(T, np.nan), "predicted_values": np.full(T, np.nan),
            "step_cpu_times": np.full(T, np.nan), "offline_times": np.full(T, np.nan),
            "fell_back": np.zeros(T, dtype=bool), "fallback_reasons": [None] * T, "diagnostics": [None] * T}
