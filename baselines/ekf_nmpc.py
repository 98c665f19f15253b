"""EKF-linearised NMPC with CasADi: relaxed (IPOPT) and mixed-integer (Bonmin) (METHOD.md §5).

The belief N(m, P) (by default from ``nmpc_compare.kalman.EKFEstimator``) is propagated over
the horizon with the linearised covariance recursion, in CasADi symbols:

    m_{n+1} = a_{k+n}(m_n, u_n),   P_{n+1} = A_n P_n A_n^T + Q_{k+n}(m_n, u_n),   A_n = da/dx (m_n, u_n)

and the objective is the closed-form expected reward under these Gaussians,

    J = sum_{n=0}^{N-1} ( E{g_n^x} + g_n^u(u_n) ) + E{g_N},
    E{GM part} = sum_j v_j N(m; n_j, P + D_j),   E{DM part} = sum_j v_j N(p_j; m, P).

(Stage 0's E{g_0^x} does not depend on the inputs; it is included so that the value is
comparable with the tree searches.) A belief with several components is collapsed to its
moments first.

Two controllers, each building its NLP solver **once** (``nlpsol`` with m, P and k as
parameters, and for a time-variant reward its numbers too), warm-started from its previous
solution shifted by one stage:

- ``ekf-ipopt``: u_n continuous in the box [min U, max U] (per input component), g^u
  interpolated piecewise-linearly over U with its kinks slightly rounded (``KINK_SMOOTHING``;
  scalar inputs; a vector input with an input table is refused). The applied input is, among
  the members of U neighbouring the relaxed first input (the enclosing values per component;
  for scalar U the one or two bracketing values), the one whose sequence — the rest of the
  relaxed plan rounded to the nearest members of U — scores best on the EKF objective with
  g^u read from the exact table.
- ``ekf-bonmin``: the inputs stay discrete. With B-BB, if U is an evenly spaced scalar grid
  and every g^u is affine over it (the robot example), one integer z_n in {0, ..., |U|-1} per
  stage indexes the sorted U: u_n = U_(0) + z_n dU and g^u_n is affine in z_n, so that a branch
  z_n <= j / z_n >= j+1 splits the input interval (the relaxation is ekf-ipopt's box).
  Otherwise (and always with B-Hyb) binary one-hot variables b_{n,i} per stage with
  sum_i b_{n,i} = 1, u_n = sum_i b_{n,i} U_i and g^u_n = sum_i b_{n,i} g^u_n(U_i) (vector inputs
  work alike). ``algorithm`` chooses Bonmin's B-BB (NLP branch and bound, default) or B-Hyb;
  B-BB runs with ``BBB_OPTIONS`` (simple branching, children warm-started from the parent's
  optimum, no diving heuristic, no cutoff decrement; docs/baselines.md). The objective is not
  concave, so Bonmin is a heuristic here; tests compare it with exhaustive search. Bonmin's
  options (``solver_options`` keys ``"bonmin.*"`` or a ``"bonmin"`` dict) are tried at
  construction on a one-variable MINLP, so that an unknown or invalid one raises ValueError
  there (Bonmin itself reads them only when it solves); settings that crash or hang this
  Bonmin build are refused outright (``BONMIN_REFUSED``).

Several starts (``starts``, both controllers, default 1): the objective is not concave, so one
local solve may stop at a local optimum of it. With ``starts`` = s, each step solves s times: from
the usual start (the warm start, or the cold start of the box midpoint) and from the constant
sequences u_n = U_i at the s - 1 members of U that ``spread_members`` picks (farthest-point
order over U's box from its midpoint: U = {-1, 0, 1} gives -1, then +1, then 0; a vector U
alike, each component scaled to its range). Of the successful solves, the sequence with the best
exact-table value is applied (ties keep the earlier start, so a step is never worse by its own
objective than its usual solve); the winner warm-starts the next step. Diagnostics: ``start``
(0: the usual one; i: the constant sequence at U[``start_members``[i - 1]]), ``start_input``,
``solves``, ``solves_succeeded``, ``start_values``. Step time grows about s-fold.

Objective scale: IPOPT's stopping tests are absolute and its gradient-based scaling only ever
scales an objective down, so an objective of order 1e-8 (a reward scaled by a small constant, or
a state far from the reward's peaks) would be declared optimal at its start point. Each solve
therefore maximises J / s with s = min(1, max |J| over the constant sequences u_n = U_i whose J
is finite) (1 if there is none, or it is 0), a parameter of the solver built once: an objective below 1 is brought to order 1,
a larger one is left to IPOPT's own scaling. Diagnostic ``objective_scale``.

Time-variant rewards: with a ``TimeVariantReward`` the plan at time k has the stage rewards of
times k … k + N - 1 and the terminal reward of k + N (``plan_reward(k)``). Every time has the
structure of time 0, so the weights, means, covariances and points of those N + 1 state rewards
and the N input tables become solver parameters theta (after m, P and k), filled at each step;
the solver is still built once. With input tables ekf-bonmin then uses the one-hot formulation
(the tables of later times need not be affine), and ekf-ipopt refuses a vector input. A plain
``Reward`` keeps its numbers as constants of the objective, as before.

Solver failure is not a crash: the decision's ``fell_back``/``fallback_reason`` carry the
solver status (that of the usual start, when no start succeeded) and the input comes from an
exhaustive numpy search over U^N of the same objective (``ekf_sequence_values``) when
|U|^N <= ``EXHAUSTIVE_LIMIT``, otherwise from the previous plan shifted by one stage (the first
input of U on the first step).

Solver output is silenced (IPOPT print_level 0; Bonmin's log levels 0 and, because its B-BB
node log ignores them, stdout — file descriptor 1 and ``sys.stdout`` — sent to /dev/null
during the solve, under a process-wide lock). CasADi's own warnings during a solve (such as
"NaN detected" where the model is not defined), which it writes to ``sys.stderr``, become the
step's ``diagnostics["solver_warnings"]`` (each once), and a fallback's reason names the first.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import io
import itertools
import os
import re
import signal
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nmpc_compare._validation import (as_float_array, check_positive_float, check_positive_int, check_spd,
                                      check_time_step)
from nmpc_compare.interface import Choice, Controller, register_controller
from nmpc_compare.rewards import REWARD_TYPES

__all__ = ["EKFIpoptNMPC", "EKFBonminNMPC", "ekf_objective", "ekf_sequence_values", "spread_members",
           "EXHAUSTIVE_LIMIT", "BBB_OPTIONS", "BONMIN_REFUSED"]

#: Largest |U|^N for which the fallback enumerates every sequence.
EXHAUSTIVE_LIMIT = 200_000

#: Bonmin options ekf-bonmin sets for B-BB (``solver_options`` override them): simple branching
#: instead of NLP strong branching, children warm-started from the parent's optimum, no diving
#: heuristic (measured in docs/baselines.md), and no cutoff decrement, so that a sequence
#: better than the incumbent by less than Bonmin's default 1e-5 is not pruned.
BBB_OPTIONS = {"variable_selection": "osi-simple", "warm_start": "optimum",
               "heuristic_dive_MIP_fractional": "no", "cutoff_decr": 0.0}

#: Settings refused at construction because they crash or hang this CasADi/Bonmin build on the
#: robot example, or would run another algorithm than ``algorithm``: (option, values (lower case)
#: or None for any value, algorithms, why). Bonmin takes string values in any case.
BONMIN_REFUSED = (
    ("bonmin.algorithm", None, ("B-BB", "B-Hyb"),
     "choose it with the algorithm= setting, which also chooses the formulation and the B-BB options"),
    ("bonmin.nlp_solver", ("filtersqp", "all"), ("B-BB", "B-Hyb"), "aborts the process in this Bonmin build"),
    ("bonmin.variable_selection", ("most-fractional", "strong-branching", "reliability-branching"),
     ("B-BB",), "segmentation fault at the first branching"),
    ("sos1_groups", None, ("B-BB", "B-Hyb"),
     "B-BB hangs or corrupts the heap, B-Hyb fails every solve (and the variable layout is internal)"),
    ("sos1_weights", None, ("B-BB", "B-Hyb"), "see sos1_groups"),
    ("sos1_priorities", None, ("B-BB", "B-Hyb"), "see sos1_groups"),
)

_LOG_2PI = float(np.log(2.0 * np.pi))
_STDOUT_LOCK = threading.Lock()
_STDERR_LOCK = threading.Lock()         # always taken after _STDOUT_LOCK, never before
try:
    _LIBC = ctypes.CDLL(None)
except OSError:  # pragma: no cover - no C library handle on this platform
    _LIBC = None


def _flush_c_stdout() -> None:
    if _LIBC is not None:
        _LIBC.fflush(None)


# --------------------------------------------------------------------- numpy reference
def _expect_gaussians(g, m: np.ndarray, P: np.ndarray) -> np.ndarray:
    """E{g} under N(m_b, P_b) for a batch m (B, d), P (B, d, d) -> (B,)."""
    B = m.shape[0]
    return g.expect_under_gm(np.ones((B, 1)), m[:, None, :], P[:, None, :, :])


def _plan(reward, k: int, horizon: int):
    """The ``Reward`` of the plan that starts at time k (``reward.at(k, horizon)``)."""
    if not isinstance(reward, REWARD_TYPES):
        raise TypeError(f"reward must be a Reward or TimeVariantReward, got {type(reward).__name__}")
    return reward.at(k, horizon)


def ekf_sequence_values(system, reward, mean, cov, k: int, horizon: int) -> np.ndarray:
    """EKF-linearised expected total reward of every sequence in U^N, as (|U|,)*N (numpy), of the
    plan that starts at time k (a ``TimeVariantReward``'s stages k … k + N - 1).

    The tree is expanded level by level as one batch (|U|^n nodes at level n).
    """
    reward = _plan(reward, k, horizon)
    nu, U = system.n_inputs, system.inputs
    m = np.asarray(mean, dtype=float)[None]
    P = np.asarray(cov, dtype=float)[None]
    value = _expect_gaussians(reward.stage(0).state, m, P)
    for n in range(horizon):
        B = m.shape[0]
        mm = np.repeat(m, nu, axis=0)
        PP = np.repeat(P, nu, axis=0)
        uu = np.tile(U, (B, 1))
        A = system.jacobian_x(mm, uu, k + n)
        Q = system.process_cov(mm, uu, k + n)
        m = system.mean_next(mm, uu, k + n)
        P = A @ PP @ np.swapaxes(A, -1, -2) + Q
        value = (value[:, None] + reward.stage(n).input_values(nu)[None, :]).reshape(-1)
        g = reward.stage(n + 1).state if n + 1 < horizon else reward.terminal
        value = value + _expect_gaussians(g, m, P)
    return value.reshape((nu,) * horizon)


def ekf_objective(system, reward, m, P, k: int, input_indices) -> float:
    """EKF-linearised expected total reward of one index sequence (N,) from N(m, P) (numpy), with
    the reward of the plan that starts at time k (N = the sequence's length)."""
    idx = np.asarray(input_indices)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"input_indices must be a non-empty 1-D integer sequence, got {input_indices!r}")
    if np.any(idx < 0) or np.any(idx >= system.n_inputs):
        raise ValueError(f"input_indices must lie in 0..{system.n_inputs - 1}, got {idx.tolist()}")
    m = system.check_state(m, "m")[None]
    P = as_float_array(P, "P", shape=(system.state_dim, system.state_dim))[None]
    horizon = idx.size
    reward = _plan(reward, k, horizon)
    value = float(_expect_gaussians(reward.stage(0).state, m, P)[0])
    for n, i in enumerate(idx):
        u = system.inputs[i][None]
        A = system.jacobian_x(m, u, k + n)
        Q = system.process_cov(m, u, k + n)
        m, P = system.mean_next(m, u, k + n), A @ P @ np.swapaxes(A, -1, -2) + Q
        value += float(reward.stage(n).input_values(system.n_inputs)[i])
        g = reward.stage(n + 1).state if n + 1 < horizon else reward.terminal
        value += float(_expect_gaussians(g, m, P)[0])
    return value


# --------------------------------------------------------------------- CasADi pieces
def _quadratic_and_logdet(diff, S):
    """diff^T S^-1 diff and log det S, in CasADi symbols. In 1-D and 2-D by the explicit
    inverse; from 3-D on through a Cholesky factor S = L L^T and forward substitution: the
    cofactor inverse and determinant (``inv_minor``, ``det``) lose every digit of a nearly
    singular S (a belief thin along one direction), which turned decisions (audit7 F1)."""
    d = S.shape[0]
    if d == 1:
        return ca.mtimes([diff.T, 1.0 / S, diff]), ca.log(S)
    if d == 2:
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        inv = ca.vertcat(ca.horzcat(S[1, 1], -S[0, 1]), ca.horzcat(-S[1, 0], S[0, 0])) / det
        return ca.mtimes([diff.T, inv, diff]), ca.log(det)
    L = [[None] * d for _ in range(d)]            # the lower triangle, built once per expression
    for j in range(d):
        L[j][j] = ca.sqrt(S[j, j] - sum(L[j][k] ** 2 for k in range(j)))
        for i in range(j + 1, d):
            L[i][j] = (S[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    z = []                                        # L z = diff
    for i in range(d):
        z.append((diff[i] - sum(L[i][k] * z[k] for k in range(i))) / L[i][i])
    return sum(zi ** 2 for zi in z), 2 * sum(ca.log(L[i][i]) for i in range(d))


def _gauss(diff, S):
    """N(diff; 0, S) in CasADi symbols."""
    quad, logdet = _quadratic_and_logdet(diff, S)
    d = S.shape[0]
    return ca.exp(-0.5 * (quad + logdet + d * _LOG_2PI))


def _expected_reward_sym(g, m, P):
    """Closed-form E{g} under N(m, P), symbolic; ``g`` a MixtureFunction (its numbers become
    constants of the expression) or a ``_SymbolicMixture`` (they are solver parameters)."""
    if isinstance(g, _SymbolicMixture):
        gm = zip(g.gm_weights, g.gm_means, g.gm_covs)
        dm = zip(g.dm_weights, g.dm_points)
    else:
        gm = ((float(v), ca.DM(n), ca.DM(D)) for v, n, D in zip(g.gm_weights, g.gm_means, g.gm_covs))
        dm = ((float(v), ca.DM(p)) for v, p in zip(g.dm_weights, g.dm_points))
    total = 0
    for v, n, D in gm:
        total = total + v * _gauss(m - n, P + D)
    for v, p in dm:
        total = total + v * _gauss(p - m, P)
    return total


@dataclass(frozen=True)
class _SymbolicMixture:
    """A state reward whose numbers are symbols: weights (scalars), means and points (d, 1),
    covariances (d, d), one entry per component, as lists."""

    gm_weights: list
    gm_means: list
    gm_covs: list
    dm_weights: list
    dm_points: list


class _PlanParameters:
    """The numbers of a plan's reward as one parameter vector theta of fixed size (the
    time-variant path; module docstring, "Time-variant rewards").

    Layout: for each of the N + 1 state rewards (stages 0 … N-1, then the terminal) its GM
    weights (L,), means (L, d) row by row, covariances (L, d, d) each column-major, DM weights
    (M,) and points (M, d) row by row; then, if the reward has input tables, the N tables (|U|,)
    one after the other. ``plan``: the plan at time 0, whose structure every time shares;
    ``offset``: where theta starts in the solver's parameter vector (entries after it, such as
    the objective scale, do not move it).
    """

    def __init__(self, plan, horizon: int, n_inputs: int, offset: int):
        self.horizon, self.n_inputs, self.offset = horizon, n_inputs, int(offset)
        self.dim = plan.dim
        self.has_tables = plan.stage(0).input_table is not None
        first, term = plan.stage(0).state, plan.terminal
        self.counts = [(first.n_gm, first.n_dm)] * horizon + [(term.n_gm, term.n_dm)]
        d = self.dim
        per = [L * (1 + d + d * d) + M * (1 + d) for L, M in self.counts]
        self.table_offset = int(sum(per))
        self.size = self.table_offset + (horizon * n_inputs if self.has_tables else 0)
        self.symbol = ca.SX.sym("reward", self.size)
        sym, o = self.symbol, 0
        self.state_rewards = []
        for L, M in self.counts:
            w = [sym[o + i] for i in range(L)]
            o += L
            means = [sym[o + i * d:o + (i + 1) * d] for i in range(L)]
            o += L * d
            covs = [ca.reshape(sym[o + i * d * d:o + (i + 1) * d * d], d, d) for i in range(L)]
            o += L * d * d
            v = [sym[o + j] for j in range(M)]
            o += M
            points = [sym[o + j * d:o + (j + 1) * d] for j in range(M)]
            o += M * d
            self.state_rewards.append(_SymbolicMixture(w, means, covs, v, points))
        if self.has_tables:
            t = sym[self.table_offset:]
            self.input_tables = [t[n * n_inputs:(n + 1) * n_inputs] for n in range(horizon)]
        else:                                    # g^u = 0 at every time: constants
            self.input_tables = [np.zeros(n_inputs) for _ in range(horizon)]

    def values(self, plan) -> np.ndarray:
        """theta for the plan ``plan`` (a ``Reward`` with the structure of time 0's)."""
        N = self.horizon
        parts = []
        for g in [plan.stage(n).state for n in range(N)] + [plan.terminal]:
            parts += [g.gm_weights, g.gm_means.reshape(-1), np.swapaxes(g.gm_covs, 1, 2).reshape(-1),
                      g.dm_weights, g.dm_points.reshape(-1)]
        if self.has_tables:
            parts += [plan.stage(n).input_values(self.n_inputs) for n in range(N)]
        theta = np.concatenate(parts)
        if theta.shape != (self.size,):         # TimeVariantReward keeps the structure; a guard
            raise ValueError(f"reward: the plan's reward has {theta.size} numbers, but the solver was built for "
                             f"{self.size} (the structure of time 0)")
        return theta

    def tables(self, params: np.ndarray) -> np.ndarray:
        """The N input tables (N, |U|) in a solver parameter vector (theta at ``offset``)."""
        if not self.has_tables:
            return np.zeros((self.horizon, self.n_inputs))
        start = self.offset + self.table_offset
        return np.asarray(params[start:start + self.horizon * self.n_inputs]).reshape(self.horizon, self.n_inputs)


#: The input reward's kinks are rounded over this share of the smallest knot spacing, so that
#: IPOPT sees a twice differentiable objective (at an exact kink, e.g. g^u = -c|u| started at
#: u = 0, it ran into its iteration limit). The applied input is scored on the exact table.
KINK_SMOOTHING = 0.02

#: Objectives smaller than this (at the constant sequences) are scaled up to it for the solver
#: (module docstring, "Objective scale").
OBJECTIVE_SCALE_BELOW = 1.0


def _piecewise_linear(knots: np.ndarray, values):
    """A function u -> the piecewise-linear interpolant of (knots, values) on [knots[0], knots[-1]],
    each kink max(0, v) rounded to (v + sqrt(v^2 + eps^2)) / 2, eps = KINK_SMOOTHING x the
    smallest spacing: at most eps/2 x the slope change off the exact interpolant, and exact at
    the knots up to that bound. ``values``: numbers (|U|,), whose kinks without a slope change
    add nothing, or symbols (solver parameters of a time-variant reward), whose every kink is
    there with its slope change a symbol."""
    numeric = isinstance(values, np.ndarray)
    order = np.argsort(knots)
    s = knots[order]
    t = [float(values[i]) if numeric else values[int(i)] for i in order]
    if s.size == 1:
        return lambda u: t[0]
    slopes = [(t[i + 1] - t[i]) / float(s[i + 1] - s[i]) for i in range(s.size - 1)]
    eps = KINK_SMOOTHING * float(np.min(np.diff(s)))

    def f(u):
        out = t[0] + slopes[0] * (u - float(s[0]))
        for i in range(1, s.size - 1):
            change = slopes[i] - slopes[i - 1]
            if numeric and change == 0.0:
                continue
            v = u - float(s[i])
            out = out + change * 0.5 * (v + ca.sqrt(v * v + eps * eps))
        return out
    return f


@contextlib.contextmanager
def _stdout_silenced(capture=None):
    """Send the process's stdout (fd 1 and sys.stdout) to /dev/null; for native solver logs.

    ``capture``: a text stream that receives what CasADi routes through ``sys.stdout`` instead.
    """
    with _STDOUT_LOCK:
        try:
            sys.stdout.flush()
        except Exception:  # pragma: no cover - a closed or odd sys.stdout
            pass
        saved = os.dup(1)
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            _flush_c_stdout()
            os.dup2(devnull, 1)
            with contextlib.ExitStack() as stack:
                sink = capture if capture is not None else stack.enter_context(open(os.devnull, "w"))
                stack.enter_context(contextlib.redirect_stdout(sink))
                yield          # CasADi routes some native logs through Python's sys.stdout
        finally:
            _flush_c_stdout()          # the solver's buffered lines go to /dev/null, not later to fd 1
            os.dup2(saved, 1)
            os.close(devnull)
            os.close(saved)


class _ThreadStderr(io.TextIOBase):
    """A stand-in for ``sys.stderr`` during one thread's solve: that thread's text goes to
    ``captured``, every other thread's to the stream it replaced, at once (``sys.stderr`` is
    process-global, and a Dask worker's other threads go on while a solve runs)."""

    def __init__(self, captured, replaced):
        self._captured, self._replaced, self._owner = captured, replaced, threading.get_ident()

    def write(self, text):
        target = self._captured if threading.get_ident() == self._owner else self._replaced
        return target.write(text)

    def flush(self):
        self._replaced.flush()

    def __getattr__(self, name):           # encoding, fileno, isatty, ...: the replaced stream's
        return getattr(self._replaced, name)


@contextlib.contextmanager
def _stderr_to(stream):
    """This thread's ``sys.stderr`` output sent to ``stream`` (other threads' goes on as it
    was); one solve at a time replaces ``sys.stderr``, under a process-wide lock."""
    with _STDERR_LOCK:
        replaced = sys.stderr
        try:                # (a signal between the two assignments still restores it)
            sys.stderr = _ThreadStderr(stream, replaced)
            yield
        finally:
            sys.stderr = replaced


#: A warning CasADi writes during a solve: 'CasADi - <time> WARNING("<message>") [<source>]'.
_CASADI_WARNING = re.compile(r'WARNING\("(.*)"\)')

#: Solver statuses that mean the solve was stopped by Ctrl-C (Bonmin handles SIGINT itself).
INTERRUPTED_STATUSES = ("USER_INTERRUPT",)


@contextlib.contextmanager
def _interrupt_after_solve():
    """Re-raise, when a solver returns, what a Python signal handler raised during the solve
    (Ctrl-C's KeyboardInterrupt; the CLI's SIGTERM, a KeyboardInterrupt too).

    Otherwise IPOPT (through CasADi) catches the exception and the step falls back as if the
    solve had failed, and Bonmin installs its own SIGINT handler, which stops every later solve
    with USER_INTERRUPT: a study would store the damaged runs as completed. Restoring the
    handlers after the solve also undoes Bonmin's. (Only in the main thread, where signal
    handlers live; elsewhere the solve runs as it is.)

    Yields a gate: only inside ``gate.live()`` (the solver call) does a signal's exception
    raise at once, to stop the solver; elsewhere in the block (the silencing of stdout and
    stderr around it, set up and undone) it is kept and raised when the block ends, so that a
    signal at an unlucky moment cannot leave ``sys.stdout`` on a closed /dev/null (as a test
    sending SIGTERM at random moments found, about once in 15 runs).
    """
    gate = _SignalGate()
    if threading.current_thread() is not threading.main_thread():
        gate.live_now = True
        yield gate
        return
    raised = []
    saved = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous = signal.getsignal(sig)
        saved[sig] = previous
        if callable(previous):         # a Python handler (not SIG_IGN, SIG_DFL or a C one)
            def relay(signum, frame, handler=previous):
                try:
                    handler(signum, frame)
                except BaseException as exc:     # CasADi stops IPOPT on it and swallows it
                    raised.append(exc)
                    if gate.live_now:
                        raise
            signal.signal(sig, relay)
    try:
        yield gate
    finally:
        gate.live_now = True           # a relay left behind (a signal while restoring) raises, as before
        with _signals_blocked():       # both handlers back before a signal can run either
            for sig, previous in saved.items():
                # None: not set from Python (e.g. Bonmin's C handler); Python's default for SIGINT then
                fallback = signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL
                signal.signal(sig, previous if previous is not None else fallback)
        if raised:
            raise raised[0]


class _SignalGate:
    """Whether a signal's exception raises at once (inside ``live()``) or when the block ends."""

    def __init__(self):
        self.live_now = False

    @contextlib.contextmanager
    def live(self):
        before, self.live_now = self.live_now, True
        try:
            yield
        finally:
            self.live_now = before


@contextlib.contextmanager
def _signals_blocked():
    """SIGINT and SIGTERM held back (delivered when this ends) where the platform can."""
    block = getattr(signal, "pthread_sigmask", None)
    if block is None:  # pragma: no cover - not POSIX
        yield
        return
    previous = block(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        block(signal.SIG_SETMASK, previous)


def spread_members(inputs, count: int) -> list[int]:
    """Indices of ``count`` distinct members of U (``inputs`` (|U|, m)) spread over its box, in
    farthest-point order: each is the member farthest (Euclidean, each component scaled to
    [0, 1] over [min U, max U]) from the box midpoint and from the members chosen before it;
    ties go to the member listed first. Scalar U = {-1, 0, 1}: -1, then 1, then 0.

    These are the constant sequences the extra ``starts`` of ekf-ipopt and ekf-bonmin begin from
    (the usual start, a warm start or the box midpoint, counts as covering the midpoint).
    """
    U = np.asarray(inputs, dtype=float)
    count = int(count)
    if count < 0 or count > U.shape[0]:
        raise ValueError(f"count must lie in 0..{U.shape[0]}, got {count}")
    lo, hi = U.min(axis=0), U.max(axis=0)
    Z = (U - lo) / np.where(hi > lo, hi - lo, 1.0)
    dist = np.linalg.norm(Z - 0.5, axis=1)
    chosen: list[int] = []
    for _ in range(count):
        d = np.round(dist, 12)          # ties (up to rounding) go to the member listed first
        d[chosen] = -1.0
        i = int(np.argmax(d))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(Z - Z[i], axis=1))
    return chosen


class _EKFNMPCBase(Controller):
    """Shared: symbolic EKF horizon, the solver built once, warm start, fallback."""

    name = "ekf-nmpc"
    default_estimator = "ekf"         # the standard answer of the field plans from a filter
    #: Number of NLP solvers built by all instances of this class (tests count constructions).
    total_solver_constructions = 0

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None,
                 solver_options: Mapping | None = None, starts: int = 1):
        starts = check_positive_int(starts, "starts")
        super().__init__(system, reward, horizon=horizon, estimator=estimator)
        if starts > system.n_inputs + 1:
            raise ValueError(f"starts must be at most |U| + 1 = {system.n_inputs + 1} (the usual start and one "
                             f"constant sequence per member of U), got {starts}")
        self.starts = starts
        #: members of U whose constant sequences the extra starts begin from (``spread_members``)
        self.start_members = tuple(spread_members(system.inputs, starts - 1))
        if solver_options is not None and not isinstance(solver_options, Mapping):
            raise TypeError(f"solver_options must be a mapping of CasADi/solver options, "
                            f"got {type(solver_options).__name__}")
        odd = [k for k in (solver_options or {}) if not isinstance(k, str)]
        if odd:
            raise TypeError(f"solver_options must have option names (str) as keys, got {odd[0]!r}")
        self._extra_options = dict(solver_options or {})
        d = system.state_dim
        self._m_sym = ca.SX.sym("m", d)
        self._P_sym = ca.SX.sym("P", d, d)
        self._k_sym = ca.SX.sym("k")
        self._p_sym = ca.vertcat(self._m_sym, ca.vec(self._P_sym), self._k_sym)
        # the reward's numbers: constants of the objective for a Reward (as they always were),
        # solver parameters theta for a TimeVariantReward, filled at each step from plan_reward(k)
        N, nu = self.horizon, system.n_inputs
        if reward.time_variant:
            self._plan_parameters = _PlanParameters(self.plan_reward(0), N, nu, offset=self._p_sym.numel())
            self._p_sym = ca.vertcat(self._p_sym, self._plan_parameters.symbol)
            self._state_rewards = self._plan_parameters.state_rewards
            self._input_tables = self._plan_parameters.input_tables
        else:
            self._plan_parameters = None
            self._state_rewards = [reward.stage(n).state for n in range(N)] + [reward.terminal]
            self._input_tables = [reward.stage(n).input_values(nu) for n in range(N)]
            self._tables = np.array(self._input_tables)                           # (N, |U|)
        self.solver_constructions = 0
        x, f, g = self._formulate()
        self._objective_fn = ca.Function(self.name.replace("-", "_") + "_objective", [x, self._p_sym], [f])
        # J at the constant sequences u_n = U_i, in one mapped call, for the objective's scale
        self._constant_decisions = np.stack([np.asarray(self._decision_from_sequence(
            np.full(self.horizon, i, dtype=int)), dtype=float).reshape(-1)
            for i in range(system.n_inputs)], axis=1)                        # (n_x, |U|)
        self._constant_objectives = self._objective_fn.map(system.n_inputs)
        self._solver = self._build_solver(x, f, g)
        self._warm = None
        self._previous_plan = None
        self._solve_warnings: list = []       # CasADi's warnings during the step's solves

    # subclass API -------------------------------------------------------------------
    def _formulate(self):
        """(decision vector, objective J (to maximise), constraints or None)."""
        raise NotImplementedError

    def _solver_plugin_and_options(self) -> tuple[str, dict]:
        raise NotImplementedError

    # shared ---------------------------------------------------------------------------
    def _objective_sym(self, u_of, gu_of):
        """J in symbols, given u_n = u_of(n) (m,) and the input reward gu_of(n)."""
        fns = self.system.casadi_functions
        m, P = self._m_sym, self._P_sym
        J = _expected_reward_sym(self._state_rewards[0], m, P)
        for n in range(self.horizon):
            u = u_of(n)
            kn = self._k_sym + n
            A = fns["A"](m, u, kn)
            Q = fns["Q"](m, u, kn)
            m = fns["a"](m, u, kn)
            P = ca.mtimes([A, P, A.T]) + Q
            J = J + gu_of(n)
            J = J + _expected_reward_sym(self._state_rewards[n + 1], m, P)    # [N]: the terminal
        return J

    def _merged_options(self, opts: dict) -> dict:
        """The plugin's options with ``solver_options`` on top."""
        return {**opts, **self._extra_options}

    def _build_solver(self, x, f, g):
        plugin, opts = self._solver_plugin_and_options()
        opts = self._merged_options(opts)
        scale = ca.SX.sym("objective_scale")
        nlp = {"x": x, "p": ca.vertcat(self._p_sym, scale), "f": -f / scale}
        if g is not None:
            nlp["g"] = g
        log = io.StringIO()
        try:
            with _stdout_silenced(capture=log):     # IPOPT explains a refused value on stdout
                solver = ca.nlpsol(self.name.replace("-", "_") + "_solver", plugin, nlp, opts)
        except RuntimeError as exc:     # an option CasADi or the solver does not know or accept
            error = self._option_error(plugin, str(exc), log.getvalue())
            if error is None:
                raise
            raise error from None
        self.solver_constructions += 1
        type(self).total_solver_constructions += 1
        return solver

    def _option_error(self, plugin: str, msg: str, log: str) -> Exception | None:
        """A ValueError naming the refused solver option and why, from CasADi's message and the
        solver's log; None if no option is to blame (the original error then stands)."""
        given = f"given: {sorted(self._extra_options)}"
        reason = next((line.split(": ", 1)[-1] for line in msg.splitlines()
                       if "Unknown option" in line or "No such" in line), None)
        if reason is not None:
            return ValueError(f"solver_options: {plugin} refused an option ({reason.strip()}); {given}")
        bad = re.search(r'Setting: "(.*)" is not a valid setting for Option: (\S+?)\.', log)
        if bad:
            value, name = bad.groups()
            block = [line.strip() for line in log[bad.end():].splitlines() if line.strip()]
            if "Valid Settings:" in block:          # a string option: its settings, first word each
                rest = block[block.index("Valid Settings:") + 1:]
                allowed = ", ".join(line.split()[0] for line in rest if not line.startswith("Default"))
            else:                                   # a number: its range, the block's last line
                allowed = block[-1] if block else ""
            return ValueError(f"solver_options: {plugin} refused the value {value!r} of its option {name!r}"
                              + (f" (allowed: {allowed})" if allowed else "") + f"; {given}")
        if "type mismatch" in msg:      # CasADi names no option: find the one with the wrong type
            x = ca.SX.sym("x")
            for key, value in self._extra_options.items():
                try:
                    with _stdout_silenced():
                        ca.nlpsol("probe", plugin, {"x": x, "f": x * x}, {key: value})
                except RuntimeError as probe:
                    if "type mismatch" in str(probe):
                        return ValueError(f"solver_options: {key} = {value!r} has the wrong type for {plugin}; "
                                          f"{given}")
            return ValueError(f"solver_options: {plugin} refused an option value of the wrong type; {given}")
        if self._extra_options and ("Invalid options" in msg or "Illegal type for" in msg):
            return ValueError(f"solver_options: {plugin} refused the options ({msg.splitlines()[-1].strip()}); "
                              f"{given}")
        return None

    def _params(self, k, m, P) -> np.ndarray:
        """The solver's parameters at time k from N(m, P) (but for the objective scale): m, P
        (column-major), k, and for a time-variant reward theta of ``plan_reward(k)``."""
        params = np.concatenate([m, np.asarray(P, dtype=float).reshape(-1, order="F"), [float(k)]])
        if self._plan_parameters is None:
            return params
        return np.concatenate([params, self._plan_parameters.values(self.plan_reward(k))])

    def _exact_tables(self, params) -> np.ndarray:
        """The plan's input tables g^u_n(U_i) (N, |U|) for the parameters ``params``."""
        if self._plan_parameters is None:
            return self._tables
        return self._plan_parameters.tables(params)

    def objective_scale(self, params) -> float:
        """s of the module docstring's "Objective scale": min(1, max |J| over the constant
        sequences whose J is finite) for the parameters ``params`` (1 if none is, or all are 0)."""
        values = np.abs(np.asarray(self._constant_objectives(self._constant_decisions, params), dtype=float))
        finite = values[np.isfinite(values)]       # a sequence may leave the model's domain (log, sqrt)
        largest = float(finite.max()) if finite.size else 0.0
        if largest <= 0.0:
            return 1.0
        return min(OBJECTIVE_SCALE_BELOW, largest)

    @staticmethod
    def result_constants() -> dict:
        """Package constants that shape its results (recorded by studies)."""
        return {"OBJECTIVE_SCALE_BELOW": OBJECTIVE_SCALE_BELOW}

    def _reset(self) -> None:
        self._warm = None
        self._previous_plan = None

    def _start_points(self, usual: np.ndarray) -> list:
        """The decision vectors the step's solves begin from: ``usual`` (the warm start, or the
        cold start), then one constant sequence per member of ``start_members``."""
        N = self.horizon
        return [usual] + [np.asarray(self._decision_from_sequence(np.full(N, i, dtype=int)), dtype=float)
                          for i in self.start_members]

    def _start_diagnostics(self, winner, values) -> dict:
        """Which start won (0: the usual one; i: the constant sequence at U[start_members[i-1]]),
        how many solves ran and succeeded, and each start's best sequence value (None: failed)."""
        return {"start": winner,
                "start_input": None if winner is None or winner == 0 else int(self.start_members[winner - 1]),
                "solves": len(values), "solves_succeeded": sum(v is not None for v in values),
                "start_values": list(values)}

    def _shift(self, plan: np.ndarray) -> np.ndarray:
        """A plan with stages along the last axis, shifted by one stage (last stage repeated)."""
        return np.concatenate([plan[..., 1:], plan[..., -1:]], axis=-1)

    def _fallback(self, k, m, P, reason: str, diagnostics: dict) -> Choice:
        nu, N = self.system.n_inputs, self.horizon
        if nu ** N <= EXHAUSTIVE_LIMIT:
            values = ekf_sequence_values(self.system, self.plan_reward(k), m, P, k, N)
            flat = int(np.argmax(values))
            seq = np.array(np.unravel_index(flat, values.shape))
            how = "exhaustive search over U^N"
        else:
            prev = self._previous_plan
            seq = np.zeros(N, dtype=int) if prev is None else np.concatenate([prev[1:], prev[-1:]])
            how = "previous plan shifted" if prev is not None else "first input of U"
        value = ekf_objective(self.system, self.plan_reward(k), m, P, k, seq)
        self._remember(seq)
        diagnostics.update(sequence=[int(i) for i in seq], fallback=how)
        if self._solve_warnings:                # what CasADi saw: a NaN of the model, say
            reason = f"{reason}, after CasADi's warning {self._solve_warnings[0]!r}"
        return Choice(input_index=int(seq[0]), predicted_value=value, fell_back=True,
                      fallback_reason=f"{reason}; input from {how}", diagnostics=diagnostics)

    def _remember(self, seq: np.ndarray) -> None:
        self._previous_plan = np.asarray(seq, dtype=int)
        self._warm = self._decision_from_sequence(self._previous_plan)

    def _solve(self, x0, params, bounds: dict, scale: float):
        """Call the solver on J / ``scale``; returns (x, status, success, stats).

        CasADi's warnings during the solve (a NaN in an evaluation of the model, say), which it
        writes to ``sys.stderr``, are kept in ``self._solve_warnings`` for the step's diagnostics
        instead (anything else written there goes on to stderr)."""
        errors = io.StringIO()
        try:
            with _interrupt_after_solve() as gate, self._quiet(), _stderr_to(errors):
                with gate.live():
                    out = self._solver(x0=x0, p=np.append(params, scale), **bounds)
            stats = self._solver.stats()
            status = str(stats.get("return_status", "unknown"))
            if status in INTERRUPTED_STATUSES:
                raise KeyboardInterrupt
            success = bool(stats.get("success", False))
            return np.asarray(out["x"]).reshape(-1), status, success, stats
        except RuntimeError as exc:   # CasADi raises on evaluation errors inside the solver
            return None, _solver_error(exc), False, {}
        finally:
            self._keep_warnings(errors.getvalue())

    def _keep_warnings(self, text: str) -> None:
        """Add CasADi's distinct warnings in ``text`` to the step's; write the rest to stderr as
        it was written."""
        rest = []
        for line in text.splitlines(keepends=True):
            found = _CASADI_WARNING.search(line)
            if found is None:
                rest.append(line)
            elif found.group(1) not in self._solve_warnings:
                self._solve_warnings.append(found.group(1))
        if rest:
            sys.stderr.write("".join(rest))

    def _quiet(self):
        return contextlib.nullcontext()

    def objective(self, k: int, m, P, input_indices) -> float:
        """The CasADi objective J at an index sequence (N,) from N(m, P), as the controller scores
        members of U (for ekf-ipopt with g^u from the exact table, not its rounded interpolant)."""
        idx = np.asarray(input_indices, dtype=int)
        if idx.shape != (self.horizon,) or np.any(idx < 0) or np.any(idx >= self.system.n_inputs):
            raise ValueError(f"input_indices must be {self.horizon} indices in 0..{self.system.n_inputs - 1}, "
                             f"got {input_indices!r}")
        return self._sequence_value(idx, self._params(k, *self._checked_gaussian(k, m, P)))

    def _checked_gaussian(self, k, m, P) -> tuple:
        """(m (d,), P (d, d)) of a public method's belief N(m, P) at time step k, refused naming them."""
        k = check_time_step(k)
        d = self.system.state_dim
        m = as_float_array(m, "m", shape=(d,))
        P = as_float_array(P, "P", shape=(d, d))
        check_spd(P, "P")
        return m, P

    def _sequence_value(self, seq, params) -> float:
        return float(self._objective_fn(self._decision_from_sequence(seq), params))

    def _decision_from_sequence(self, idx):
        """The solver's decision vector for the index sequence ``idx`` (N,): constant starts,
        warm starts and objective evaluations of a sequence all use it."""
        raise NotImplementedError

    def _decide(self, k, belief) -> Choice:
        m, P = belief.mean(), belief.cov()
        self._solve_warnings = []
        choice = self._decide_gaussian(k, m, P)
        if self._solve_warnings:
            choice = dataclasses.replace(choice, diagnostics={**choice.diagnostics,
                                                              "solver_warnings": list(self._solve_warnings)})
        return choice


@register_controller("ekf-ipopt")
class EKFIpoptNMPC(_EKFNMPCBase):
    """EKF-linearised NMPC, inputs relaxed to [min U, max U] and solved by IPOPT.

    Settings: ``horizon``, ``estimator`` (default EKFEstimator), ``solver_options`` (extra
    nlpsol/IPOPT options, e.g. {"ipopt.max_iter": 50}), ``starts`` (IPOPT solves per step, 1 to
    |U| + 1: the usual warm start plus constant sequences at members of U; module docstring),
    ``rounding``: how the relaxed plan becomes a sequence of members of U. "nearest" (the
    default): the first input's bracketing members, the later stages' nearest member; "bracket":
    every combination of each stage's bracketing members (and its nearest), 2^N sequences for a
    scalar U, the best by the exact-table objective — never worse than "nearest", whose
    sequences it contains.
    """

    name = "ekf-ipopt"
    ROUNDINGS = ("nearest", "bracket")
    #: The most sequences "bracket" rounding may score per solve.
    MAX_BRACKET_SEQUENCES = 4096

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None,
                 solver_options: Mapping | None = None, starts: int = 1, rounding: str = "nearest"):
        if rounding not in self.ROUNDINGS:
            raise ValueError(f"rounding must be one of {self.ROUNDINGS}, got {rounding!r}")
        if rounding == "bracket" and (2 ** system.input_dim) ** horizon > self.MAX_BRACKET_SEQUENCES:
            raise ValueError(f"rounding='bracket' scores up to (2^{system.input_dim})^{horizon} sequences per "
                             f"solve, more than {self.MAX_BRACKET_SEQUENCES}; use rounding='nearest' or a shorter "
                             f"horizon")
        self.rounding = rounding
        super().__init__(system, reward, horizon=horizon, estimator=estimator, solver_options=solver_options,
                         starts=starts)

    @staticmethod
    def result_constants() -> dict:
        """Package constants that shape its results (recorded by studies)."""
        return {**_EKFNMPCBase.result_constants(), "KINK_SMOOTHING": KINK_SMOOTHING}

    def _formulate(self):
        sysm, N = self.system, self.horizon
        mdim = sysm.input_dim
        tables = self._input_tables        # (|U|,) each: numbers, or parameters (time-variant)
        if mdim > 1 and self._plan_parameters is not None and self._plan_parameters.has_tables:
            raise ValueError("reward: ekf-ipopt interpolates the input reward g^u over U only for scalar inputs, "
                             "and a time-variant reward with input tables may have nonzero ones at later times; "
                             "use ekf-bonmin for a vector input with an input table, or give input_table=None")
        if mdim > 1 and any(np.any(t != 0) for t in tables):
            raise ValueError("ekf-ipopt interpolates the input reward g^u over U only for scalar inputs; "
                             "use ekf-bonmin for a vector input with an input table")
        u = ca.SX.sym("u", mdim, N)
        if mdim == 1:
            interp = [_piecewise_linear(sysm.inputs[:, 0], t) for t in tables]
            gu_of = (lambda n: interp[n](u[0, n]))
        else:
            gu_of = (lambda n: 0.0)
        J = self._objective_sym(lambda n: u[:, n], gu_of)
        # members of U are scored on the exact table: the state part here, plus the table values
        # (``_exact_tables``: those of the step's plan)
        self._state_part_fn = ca.Function("ekf_ipopt_state_part", [ca.vec(u), self._p_sym],
                                          [self._objective_sym(lambda n: u[:, n], lambda n: 0.0)])
        self._state_part_maps = {}              # number of sequences -> the mapped function
        self._lb = np.tile(sysm.inputs.min(axis=0), N)
        self._ub = np.tile(sysm.inputs.max(axis=0), N)
        self._default_x0 = 0.5 * (self._lb + self._ub)
        return ca.vec(u), J, None

    def _solver_plugin_and_options(self):
        # option_file_name "": IPOPT would otherwise read an ipopt.opt in the working directory
        return "ipopt", {"ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.option_file_name": "",
                         "print_time": False, "error_on_fail": False}

    def _sequence_value(self, seq, params) -> float:
        """The EKF objective of the index sequence ``seq``, with g^u read from the exact table."""
        return float(self._sequence_values(np.asarray(seq, dtype=int)[None], params)[0])

    def _sequence_values(self, seqs: np.ndarray, params) -> np.ndarray:
        """The same for index sequences ``seqs`` (S, N), in one mapped CasADi call -> (S,)."""
        S = seqs.shape[0]
        fn = self._state_part_maps.get(S)
        if fn is None:
            fn = self._state_part_maps[S] = self._state_part_fn.map(S)
        decisions = self.system.inputs[seqs].reshape(S, -1).T                      # (N m, S)
        state = np.asarray(fn(decisions, params)).reshape(S)
        return state + self._exact_tables(params)[np.arange(self.horizon), seqs].sum(axis=1)

    def _decision_from_sequence(self, idx):
        return self.system.inputs[idx].T.reshape(-1, order="F")

    def relaxed_objective(self, k: int, m, P, values) -> float:
        """The objective IPOPT maximises at continuous inputs ``values`` (N, m) (or (N,) for scalar
        inputs): g^u interpolated over U with its kinks rounded (``KINK_SMOOTHING``)."""
        vals = as_float_array(values, "values")
        if vals.size != self.horizon * self.system.input_dim:
            raise ValueError(f"values must be {self.horizon} inputs of dimension {self.system.input_dim} "
                             f"((N, m) or (N,)), got shape {vals.shape}")
        vals = vals.reshape(self.horizon, self.system.input_dim)
        return float(self._objective_fn(vals.T.reshape(-1, order="F"), self._params(k, *self._checked_gaussian(k, m, P))))

    def _neighbours(self, u0: np.ndarray) -> np.ndarray:
        """Indices of the members of U enclosing u0 per component (the two nearest if none)."""
        U = self.system.inputs
        ok = np.ones(U.shape[0], dtype=bool)
        # a relaxed value on a member is that member, within the input tolerance (relative: U
        # in small units, 4e-13 apart, had every member "next to" any value with 1e-12 absolute)
        tol = self.system.input_tolerance(u0)
        for c in range(U.shape[1]):
            levels = np.unique(U[:, c])
            lo = levels[levels <= u0[c] + tol[c]]
            hi = levels[levels >= u0[c] - tol[c]]
            allowed = [lv for lv in (lo.max() if lo.size else None, hi.min() if hi.size else None) if lv is not None]
            ok &= np.isin(U[:, c], allowed)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            idx = np.argsort(np.linalg.norm(U - u0[None], axis=1))[:2]
        return idx

    def _round(self, x: np.ndarray, params) -> tuple:
        """From a relaxed plan x: the candidate first inputs (members of U next to x's first
        input), their sequences' exact-table values, and the best sequence."""
        U = self.system.inputs
        relaxed = x.reshape(self.horizon, self.system.input_dim)
        nearest = np.argmin(np.linalg.norm(U[None, :, :] - relaxed[:, None, :], axis=2), axis=1)
        cands = self._neighbours(relaxed[0])
        if self.rounding == "nearest":
            later = [nearest[n:n + 1] for n in range(1, self.horizon)]
        else:   # "bracket": every combination of each stage's bracketing members and its nearest one
            cands = np.union1d(cands, nearest[:1])
            later = [np.union1d(self._neighbours(relaxed[n]), nearest[n:n + 1]) for n in range(1, self.horizon)]
        seqs = np.array(list(itertools.product(cands, *later)), dtype=int).reshape(-1, self.horizon)
        values = self._sequence_values(seqs, params)            # first-input-major, as cands
        per_first = values.reshape(len(cands), -1)
        scores = [float(v) for v in per_first.max(axis=1)]
        return cands, scores, seqs[int(np.argmax(values))]

    def _decide_gaussian(self, k, m, P) -> Choice:
        N = self.horizon
        params = self._params(k, m, P)
        usual = self._default_x0 if self._warm is None else self._shift(
            self._warm.reshape(N, -1).T).T.reshape(-1)
        win, values, first = None, [], None
        scale = self.objective_scale(params)
        for s, x0 in enumerate(self._start_points(usual)):
            x, status, success, stats = self._solve(x0, params, {"lbx": self._lb, "ubx": self._ub}, scale)
            if first is None:
                first = status, stats
            if not success or x is None or not np.all(np.isfinite(x)):
                values.append(None)
                continue
            cands, scores, seq = self._round(x, params)
            values.append(max(scores))
            if win is None or max(scores) > win[1]:      # ties keep the earlier start
                win = (s, max(scores), x, status, stats, cands, scores, seq)
        status, stats = first if win is None else win[3:5]
        diagnostics = {"solver_status": status, "solver_constructions": self.solver_constructions,
                       "iterations": int(stats.get("iter_count", -1)) if stats else -1, "objective_scale": scale,
                       **self._start_diagnostics(None if win is None else win[0], values)}
        if win is None:
            reason = f"IPOPT failed ({status})" if self.starts == 1 else \
                f"no solve of {self.starts} starts succeeded (the usual start: IPOPT failed ({status}))"
            return self._fallback(k, m, P, reason, diagnostics)
        _, value, x, _, _, cands, scores, seq = win
        self._previous_plan = seq
        self._warm = x                      # warm start from the winning relaxed optimum itself
        diagnostics.update(relaxed_value=float(self._objective_fn(x, params)),
                           relaxed_first_input=x.reshape(N, -1)[0].tolist(),
                           candidates=[int(i) for i in cands], candidate_values=scores,
                           sequence=[int(i) for i in seq])
        return Choice(input_index=int(seq[0]), predicted_value=value, diagnostics=diagnostics)


#: Bonmin reads this file in the working directory at every solve (CasADi gives no way to turn
#: that off); its settings would override the controller's, and an invalid line aborts the process.
BONMIN_OPTIONS_FILE = "bonmin.opt"


def _refuse_bonmin_options_file() -> None:
    if os.path.exists(BONMIN_OPTIONS_FILE):
        raise FileExistsError(f"ekf-bonmin: {os.path.abspath(BONMIN_OPTIONS_FILE)} exists, and Bonmin reads it at "
                              "every solve, where its settings would override this controller's (an invalid "
                              "line aborts the process); rename it, or run from another directory")


def _bonmin_options(options: Mapping) -> tuple[dict, dict]:
    """Split nlpsol options into (the rest, Bonmin's own options merged from "bonmin.*" keys
    and a "bonmin" dict)."""
    rest, bonmin = {}, {}

    def put(name, value, given_as):
        if name in bonmin and bonmin[name] != value:
            raise ValueError(f"solver_options: Bonmin option {name!r} is given twice with different values "
                             f"({bonmin[name]!r}, and {value!r} as {given_as})")
        bonmin[name] = value

    for key, value in options.items():
        if key == "bonmin":
            if not isinstance(value, Mapping):
                raise TypeError(f"solver_options: 'bonmin' must be a mapping of Bonmin options, "
                                f"got {type(value).__name__}")
            for name, v in value.items():
                put(name, v, f"'bonmin'[{name!r}]")
        elif isinstance(key, str) and key.startswith("bonmin."):
            put(key[len("bonmin."):], value, repr(key))
        elif isinstance(key, str) and key.startswith("ipopt."):
            raise ValueError(f"solver_options: {key!r}: ekf-bonmin's NLP solves are IPOPT inside Bonmin, which "
                             f"takes IPOPT's options among its own: give it as 'bonmin.{key[len('ipopt.'):]}'")
        else:
            rest[key] = value
    return rest, bonmin


#: Seconds one step's Bonmin solve may take before it stops (and the step falls back to the
#: exhaustive search); ``solver_options={"bonmin.time_limit": ...}`` overrides it.
SOLVE_TIME_LIMIT_S = 60.0

#: Seconds a construction-time option probe may take (its problem has one variable).
PROBE_TIME_LIMIT_S = 2.0


def _bonmin_refusal(bonmin: Mapping) -> str | None:
    """Bonmin's reason for refusing the options ``bonmin`` on a one-variable MINLP, or None.

    Bonmin reads its options at every solve, before it looks at the problem, and raises on an
    unknown name, an invalid value or a wrong type; a solve that merely fails is no refusal.
    """
    x = ca.SX.sym("x")
    # a short time limit, so that a setting that makes Bonmin search for long (it reads all
    # options before it starts) does not hold up the construction
    probe = ca.nlpsol("ekf_bonmin_option_probe", "bonmin", {"x": x, "f": (x - 0.4) ** 2},
                      {"discrete": [True], "print_time": False, "error_on_fail": False,
                       "bonmin": {**dict(bonmin), "time_limit": PROBE_TIME_LIMIT_S}})
    log = io.StringIO()
    try:
        with _interrupt_after_solve() as gate, _stdout_silenced(capture=log):
            with gate.live():
                probe(x0=0.0, lbx=0.0, ubx=1.0)
    except RuntimeError as exc:
        last = str(exc).strip().splitlines()[-1].strip()
        reason = last.split(": ", 1)[-1] if ".cpp:" in last else last
        detail = next((line.strip() for line in log.getvalue().splitlines() if "Option:" in line), None)
        return f"{reason} {detail}" if detail else reason
    return None


def _solver_error(exc: RuntimeError) -> str:
    """A solver's exception in one line: CasADi's first line (which function failed) and its
    last (why), without the source locations."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()] or ["(no message)"]
    first = re.sub(r"\s+(at\s+)?\S+\.cpp:\d+:?$", "", lines[0]).strip()
    cause = lines[-1].split(": ", 1)[-1] if ".cpp:" in lines[-1] else lines[-1]
    text = first if len(lines) == 1 or cause in first else f"{first} ... {cause}"
    return f"solver error: {text}"[:300]


@register_controller("ekf-bonmin")
class EKFBonminNMPC(_EKFNMPCBase):
    """EKF-linearised NMPC over the discrete inputs, solved by Bonmin as a MINLP.

    With B-BB, one integer index per stage when U is an evenly spaced scalar grid with g^u affine
    over it; otherwise one-hot binaries per stage (``formulation`` says which; module docstring).

    Settings: ``horizon``, ``estimator`` (default EKFEstimator), ``algorithm`` ("B-BB" or
    "B-Hyb"), ``solver_options`` (extra nlpsol/Bonmin options, e.g. {"bonmin.time_limit": 5};
    for B-BB they override ``BBB_OPTIONS``), ``starts`` (Bonmin solves per step, 1 to |U| + 1,
    each warm-started from another sequence, as ekf-ipopt's; module docstring). An unknown or
    invalid Bonmin option raises ValueError at construction.
    """

    name = "ekf-bonmin"
    ALGORITHMS = ("B-BB", "B-Hyb")

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None, algorithm: str = "B-BB",
                 solver_options: Mapping | None = None, starts: int = 1):
        if algorithm not in self.ALGORITHMS:
            raise ValueError(f"algorithm must be one of {self.ALGORITHMS}, got {algorithm!r}")
        self.algorithm = algorithm
        super().__init__(system, reward, horizon=horizon, estimator=estimator, solver_options=solver_options,
                         starts=starts)

    # formulation ---------------------------------------------------------------------
    def _ordinal_inputs(self) -> bool:
        """Whether U is an evenly spaced scalar grid and every stage's g^u is affine over it (at
        every time: a time-variant reward's later tables are unknown here, so one with input
        tables is not, one without is when U is)."""
        U = self.system.inputs
        if U.shape[1] != 1 or U.shape[0] < 2:
            return False
        if any(not isinstance(t, np.ndarray) for t in self._input_tables):   # parameters (time-variant)
            return False
        ranks = np.arange(U.shape[0])
        order = np.argsort(U[:, 0], kind="stable")
        rows = [U[order, 0]] + [t[order] for t in self._input_tables]
        for v in rows:
            affine = v[0] + (v[-1] - v[0]) / (v.size - 1) * ranks
            if not np.allclose(v, affine, rtol=0.0, atol=1e-12 * (float(np.abs(v).max()) or 1.0)):
                return False
        return bool(np.all(np.diff(rows[0]) > 0))

    def _formulate(self):
        sysm, N = self.system, self.horizon
        nu = sysm.n_inputs
        if self.algorithm == "B-BB" and self._ordinal_inputs():   # B-Hyb: one-hot, as before
            self.formulation = "index"
            self._order = np.argsort(sysm.inputs[:, 0], kind="stable")     # z -> index into U
            self._rank = np.argsort(self._order)                           # index into U -> z
            s = sysm.inputs[self._order, 0]
            du = (s[-1] - s[0]) / (nu - 1)
            tables = [t[self._order] for t in self._input_tables]       # numbers (``_ordinal_inputs``)
            slopes = [(t[-1] - t[0]) / (nu - 1) for t in tables]
            z = ca.SX.sym("z", N)
            J = self._objective_sym(lambda n: float(s[0]) + du * z[n],
                                    lambda n: float(tables[n][0]) + float(slopes[n]) * z[n])
            self._n_discrete = N
            self._cold_x0 = np.full(N, 0.5 * (nu - 1))
            self._bounds = {"lbx": 0.0, "ubx": float(nu - 1)}
            return z, J, None
        self.formulation = "one-hot"
        b = ca.SX.sym("b", nu, N)
        U = ca.DM(sysm.inputs)                                        # (nu, m)
        tables = [ca.DM(t) if isinstance(t, np.ndarray) else t for t in self._input_tables]   # or parameters
        J = self._objective_sym(lambda n: ca.mtimes(U.T, b[:, n]), lambda n: ca.dot(tables[n], b[:, n]))
        g = ca.sum1(b).T                                              # (N,): one input per stage
        self._n_discrete = nu * N
        self._cold_x0 = np.full(nu * N, 1.0 / nu)
        self._bounds = {"lbx": 0.0, "ubx": 1.0, "lbg": 1.0, "ubg": 1.0}
        return ca.vec(b), J, g

    def _decision_from_sequence(self, idx):
        if self.formulation == "index":
            return self._rank[np.asarray(idx, dtype=int)].astype(float)
        onehot = np.zeros((self.system.n_inputs, self.horizon))
        onehot[idx, np.arange(self.horizon)] = 1.0
        return onehot.reshape(-1, order="F")

    def _sequence_from_decision(self, x: np.ndarray) -> np.ndarray:
        if self.formulation == "index":
            return self._order[np.round(x).astype(int)]
        return np.argmax(x.reshape(self.horizon, self.system.n_inputs), axis=1).astype(int)

    # options -------------------------------------------------------------------------
    def _solver_plugin_and_options(self):
        quiet = {key: 0 for key in ("print_level", "bb_log_level", "nlp_log_level", "oa_log_level",
                                    "milp_log_level", "lp_log_level", "fp_log_level", "oa_cuts_log_level")}
        bonmin = {"algorithm": self.algorithm, "sb": "yes", "time_limit": SOLVE_TIME_LIMIT_S, **quiet,
                  **(BBB_OPTIONS if self.algorithm == "B-BB" else {})}
        return "bonmin", {"discrete": [True] * self._n_discrete, "print_time": False, "error_on_fail": False,
                          "bonmin": bonmin}

    def _merged_options(self, opts: dict) -> dict:
        rest, user = _bonmin_options(self._extra_options)
        given = {**rest, **{f"bonmin.{key}": value for key, value in user.items()}}
        for key, values, algorithms, what in BONMIN_REFUSED:
            value = given.get(key)
            if isinstance(value, str):
                value = value.strip().lower()
            if key in given and self.algorithm in algorithms and (values is None or value in values):
                shown = key if values is None else f"{key}={given[key]!r}"
                raise ValueError(f"solver_options: {shown} is refused with {self.algorithm} ({what})")
        return {**opts, **rest, "bonmin": {**opts["bonmin"], **user}}

    def _build_solver(self, x, f, g):
        _refuse_bonmin_options_file()          # before the option probe, which would read it
        solver = super()._build_solver(x, f, g)
        self._check_bonmin_options()
        return solver

    def _solve(self, x0, params, bounds: dict, scale: float):
        _refuse_bonmin_options_file()          # the working directory may have changed since
        return super()._solve(x0, params, bounds, scale)

    def _check_bonmin_options(self) -> None:
        """Raise ValueError naming the ``solver_options`` key(s) Bonmin refuses (one probe solve
        of a one-variable MINLP; one more per Bonmin option given only if that one fails)."""
        own = self._solver_plugin_and_options()[1]["bonmin"]
        user = _bonmin_options(self._extra_options)[1]
        if "time_limit" in user:            # the probe replaces it with its own: checked here
            try:
                check_positive_float(user["time_limit"], "bonmin.time_limit")
            except (TypeError, ValueError):
                raise ValueError(f"solver_options: 'bonmin.time_limit' must be a positive number of seconds, got "
                                 f"{user['time_limit']!r} (Bonmin would fail every solve, and every step fall back)"
                                 ) from None
        reason = _bonmin_refusal({**own, **user})
        if reason is None:
            return
        if not user:
            raise RuntimeError(f"ekf-bonmin: this Bonmin build refuses the controller's own options ({reason})")
        culprits = [key for key, value in user.items() if _bonmin_refusal({**own, key: value}) is not None]
        names = ", ".join(repr(f"bonmin.{key}") for key in (culprits or user))
        raise ValueError(f"solver_options: Bonmin refused {names} ({reason})")

    def _quiet(self):
        return _stdout_silenced()

    # step ----------------------------------------------------------------------------
    def _decide_gaussian(self, k, m, P) -> Choice:
        N = self.horizon
        params = self._params(k, m, P)
        if self._warm is None:
            usual = self._cold_x0
        else:
            usual = self._shift(self._warm.reshape(N, -1).T).T.reshape(-1)
        win, values, first = None, [], None
        scale = self.objective_scale(params)
        for s, x0 in enumerate(self._start_points(usual)):
            x, status, success, _ = self._solve(x0, params, self._bounds, scale)
            if not success or x is None or not np.all(np.isfinite(x)):
                failure = f"Bonmin failed ({status})"
            elif np.max(np.abs(x - np.round(x))) > 1e-6:
                failure = f"Bonmin returned a non-integral point ({status})"
            else:
                failure = None
            if first is None:
                first = status, failure
            if failure is not None:
                values.append(None)
                continue
            seq = self._sequence_from_decision(x)
            value = self._sequence_value(seq, params)
            values.append(value)
            if win is None or value > win[1]:            # ties keep the earlier start
                win = (s, value, status, seq)
        diagnostics = {"solver_status": first[0] if win is None else win[2],
                       "solver_constructions": self.solver_constructions,
                       "algorithm": self.algorithm, "formulation": self.formulation, "objective_scale": scale,
                       **self._start_diagnostics(None if win is None else win[0], values)}
        if win is None:
            reason = first[1] if self.starts == 1 else \
                f"no solve of {self.starts} starts succeeded (the usual start: {first[1]})"
            return self._fallback(k, m, P, reason, diagnostics)
        _, value, _, seq = win
        self._remember(seq)
        diagnostics.update(sequence=[int(i) for i in seq])
        return Choice(input_index=int(seq[0]), predicted_value=value, diagnostics=diagnostics)
