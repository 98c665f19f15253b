"""Noisy discrete-time systems with a finite input set, defined once with CasADi symbols.

    x_{k+1} = a_k(x_k, u_k) + w_k,   w_k ~ N(0, Q_k(x_k, u_k))
    y_k     = h_k(x_k) + v_k,        v_k ~ N(0, R)

From the one symbolic definition come batched numeric evaluation (many points and inputs
per call, no Python loop per point), the Jacobian da/dx for the EKF baseline, and the
CasADi functions themselves for the NLP baselines.

Shapes: a state is (d,), an input (m,), a measurement (p,); batch axes lead and broadcast.
"""

from __future__ import annotations

import inspect
import math
import os
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ._numpy_replay import NumpyForm
from ._validation import as_float_array, check_spd, check_time_step

__all__ = ["System"]


def _arity(fn) -> int | None:
    """How many of (x, u, k) a user's callable takes: its positional parameters, or a
    casadi.Function's inputs; None where its signature does not say (``*args``: a decorator
    without functools.wraps, say; a builtin)."""
    if isinstance(fn, ca.Function):
        return fn.n_in()
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind == p.VAR_POSITIONAL for p in params):
        return None
    return sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params)


def _call_sym(fn, *args):
    """Call a user's symbolic callable with as many of (x, u, k) as it takes (all of them, then
    one fewer, where its signature does not say), CasADi's notice about numpy functions on
    symbols silenced: numpy.sin and the like give the CasADi expression, which is what a model
    is written with."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function was called on a casadi value",
                                category=FutureWarning)
        n = _arity(fn)
        if n is not None:
            return fn(*args[:n])
        try:
            return fn(*args)
        except TypeError as first:
            try:
                return fn(*args[:-1])
            except TypeError as second:
                raise TypeError(f"its parameters could not be read from its signature (*args), and it failed "
                                f"with {len(args)} arguments ({first}) and with {len(args) - 1} ({second}); give "
                                f"a function of named parameters (functools.wraps keeps a decorated "
                                f"function's)") from second


def first_not_finite(system, points: np.ndarray, k: int, checks) -> tuple | None:
    """(what, value, x, u) at the first of ``points`` (P, d), for the first u of U and the first
    (what, fn) of ``checks`` (such as ("a(x, u)", system.mean_next)) whose value is not finite;
    None if all are (an error path: says where a model is not defined)."""
    for u in system.inputs:
        for what, fn in checks:
            with np.errstate(all="ignore"):
                value = fn(points, u, k)
            bad = ~np.isfinite(value.reshape(len(points), -1)).all(axis=1)
            if bad.any():
                return what, value[bad][0], points[bad][0], u
    return None


def _evaluate_symbolic(fn, name: str, called_with: str, *args, column: bool = True):
    """The user's callable ``name`` on the symbols ``args`` as one SX (a column from a list or
    tuple of entries if ``column``); ValueError in one line naming it if it raises."""
    try:
        out = _call_sym(fn, *args)
        if column and isinstance(out, (list, tuple)):
            return ca.vertcat(*out)
        return out if isinstance(out, ca.SX) else ca.SX(out)
    except Exception as exc:  # e.g. CasADi's out-of-bounds index when u or x has too few entries
        why = " ".join(str(exc).split())            # one line (CasADi's assertions span two)
        if not isinstance(exc, RuntimeError) or not why:          # CasADi's own errors are RuntimeErrors
            why = f"{type(exc).__name__}: {why}" if why else type(exc).__name__   # KeyError: 'b'
        where = _user_frame(exc)
        if "truth value of a CasADi" in why:
            why += " (x, u and k are CasADi symbols: use casadi.if_else, casadi.fmax/fmin or smooth functions " \
                   "instead of Python's if, max and min)"
        elif "indices must be integers" in why and "SX" in why:
            why += " (x, u and k are CasADi symbols: a table over k is casadi.pw_const(k, times[1:], values) " \
                   "or casadi.interpolant; index x and u with integers)"
        raise ValueError(f"{name} could not be evaluated with {called_with}: {why}"
                         + (f" (at {where})" if where else "")) from exc


def _user_frame(exc: BaseException) -> str:
    """"file:line in function" of the innermost frame of ``exc``'s traceback outside this
    package and CasADi (the user's own model code), or ""."""
    import traceback
    skipped = tuple(os.path.dirname(os.path.abspath(f)) + os.sep for f in (__file__, ca.__file__))   # ours, CasADi's
    frames = [f for f in traceback.extract_tb(exc.__traceback__)
              if not os.path.abspath(f.filename).startswith(skipped)]
    if not frames:
        return ""
    f = frames[-1]
    return f"{f.filename}:{f.lineno} in {f.name}"


def _names(names, what: str, count: int, of: str, default: tuple) -> tuple:
    """``names`` (a tuple or list of ``count`` str; empty: ``default``) as a tuple, refused
    naming ``what`` otherwise."""
    if isinstance(names, (str, bytes)) or not isinstance(names, (tuple, list)) \
            or not all(isinstance(n, str) for n in names):
        raise TypeError(f"{what} must be a sequence (tuple or list) of names (str), got {names!r}")
    if names and len(names) != count:
        raise ValueError(f"{what} must name {of}, got {len(names)}")
    return tuple(names) or default


def _refuse_nan_constant(expr, name: str) -> None:
    """Refuse an expression holding a NaN constant: ``math.sin(x[0])`` and the other ``math``
    functions convert a CasADi symbol with float(), which gives NaN, so the model would be NaN."""
    fn = ca.Function("probe", ca.symvar(expr), [expr])
    for i in range(fn.n_instructions()):
        if fn.instruction_id(i) == ca.OP_CONST and math.isnan(fn.instruction_constant(i)):
            raise ValueError(f"{name} holds the constant NaN, which makes the model NaN; most often a "
                             f"function of the math module (math.sin, math.exp, ...) turned a CasADi "
                             f"symbol into NaN: use numpy's (np.sin) or CasADi's (casadi.sin) instead")


#: Two input values a and b of a component are the same within INPUT_RTOL max(|a|, |b|) plus
#: INPUT_RTOL times the smallest nonzero |value| U has in that component (1 if it has none):
#: relative, so that inputs in small units (2e-13 A apart) and values 12 decades apart (0, 1e-6,
#: 1e6) stay apart, while a computed 0.3 - 0.1 - 0.2 is the member 0.
INPUT_RTOL = 1e-12


def _input_floor(arr: np.ndarray) -> np.ndarray:
    """The absolute part (m,) of the input tolerance of U (|U|, m) (``INPUT_RTOL``)."""
    mags = np.where(arr != 0.0, np.abs(arr), np.inf).min(axis=0)
    return INPUT_RTOL * np.where(np.isfinite(mags), mags, 1.0)


def _same_inputs(a: np.ndarray, b: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """Whether input values a and b (broadcast, last axis m) are one, component by component."""
    return np.abs(a - b) <= INPUT_RTOL * np.maximum(np.abs(a), np.abs(b)) + floor


def _duplicate_pairs(arr: np.ndarray) -> list:
    """Pairs (a, b), a < b, of rows equal within the input tolerance in every component (for
    more than 1024 rows, exact duplicates only: the pairwise comparison would be too large)."""
    if arr.shape[0] <= 1024:
        close = np.all(_same_inputs(arr[:, None, :], arr[None, :, :], _input_floor(arr)), axis=-1)   # (|U|, |U|)
        return [(int(a), int(b)) for a, b in zip(*np.nonzero(np.triu(close, k=1)))]
    order = np.lexsort(arr.T[::-1])
    same = np.flatnonzero(np.all(arr[order[1:]] == arr[order[:-1]], axis=1))
    return [tuple(sorted((int(order[i]), int(order[i + 1])))) for i in same]


def _validate_inputs(inputs) -> np.ndarray:
    if isinstance(inputs, (str, bytes)) or inputs is None:
        raise TypeError(f"inputs must be an array of input values (|U|,) or (|U|, m), got {type(inputs).__name__}")
    arr = as_float_array(inputs, "inputs", allow_empty=True)   # text, ragged rows, objects, NaN refused
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"inputs must have shape (|U|,) or (|U|, m), got {np.shape(inputs)}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError("inputs must hold at least one input value (the input set U is empty)")
    if arr.shape[0] == 1 and arr.shape[1] > 1:
        raise ValueError(f"inputs has shape {arr.shape}: one input value of dimension {arr.shape[1]}, "
                         f"so there would be nothing to choose; for {arr.shape[1]} scalar inputs give a flat "
                         f"list {arr[0].tolist()}, for vector inputs one row per member")
    pairs = _duplicate_pairs(arr)
    if pairs:             # System.input_index could not tell them apart
        shown = ", ".join(f"rows {a} and {b} ({arr[a].tolist()}, {arr[b].tolist()})" for a, b in pairs[:3])
        raise ValueError(f"inputs must not contain duplicated input values (equal within {INPUT_RTOL:g} "
                         f"relative): {shown}")
    arr.setflags(write=False)
    return arr


def _shape_error(name: str, size: int, shape: tuple) -> ValueError:
    return ValueError(f"{name} must have shape (..., {size}), got {shape}")


def _broadcast_shape(a: tuple, b: tuple) -> tuple:
    """np.broadcast_shapes for two shapes, without its overhead on the hot path."""
    if a == b:
        return a
    n = max(len(a), len(b))
    a, b = (1,) * (n - len(a)) + a, (1,) * (n - len(b)) + b
    out = []
    for i, j in zip(a, b):
        if i != j and i != 1 and j != 1:
            raise ValueError(f"x and u batch shapes {a} and {b} do not broadcast")
        out.append(j if i == 1 else i)
    return tuple(out)


def _check_noise_batch(q: np.ndarray, x, u, k) -> None:
    """Refuse process-noise matrices (..., d, d) from a callable that are not symmetric positive
    definite (the kernels read one triangle, the EKF the symmetric part: an asymmetric Q would
    mean different things to different controllers)."""
    d = q.shape[-1]
    if d > 1:
        if d == 2:      # the one pair of off-diagonal entries (a hot path for state-dependent noise)
            gap, scale = np.abs(q[..., 0, 1] - q[..., 1, 0]), np.maximum(np.abs(q[..., 0, 0]), np.abs(q[..., 1, 1]))
        else:
            gap = np.max(np.abs(q - np.swapaxes(q, -1, -2)), axis=(-1, -2))
            scale = np.max(np.abs(q), axis=(-1, -2))
        asym = gap > 1e-9 * scale
        if np.any(asym):
            bad = np.unravel_index(int(np.argmax(asym)), asym.shape) if np.ndim(asym) else ()
            xb = np.broadcast_to(np.asarray(x, dtype=float), asym.shape + np.shape(x)[-1:])[bad]
            ub = np.broadcast_to(np.asarray(u, dtype=float), asym.shape + np.shape(u)[-1:])[bad]
            raise ValueError(f"process_noise(x, u, k) is not symmetric at x={xb.tolist()}, u={ub.tolist()}, "
                             f"k={k}: {q[bad].tolist()}")
    if d == 1:
        ok = q[..., 0, 0] > 0
    elif d == 2:
        a, b, c = q[..., 0, 0], 0.5 * (q[..., 0, 1] + q[..., 1, 0]), q[..., 1, 1]
        ok = (a > 0) & (a * c - b * b > 0)
    elif d == 3:         # Sylvester's criterion on the symmetric part: the leading minors positive
        a, c, f = q[..., 0, 0], q[..., 1, 1], q[..., 2, 2]
        b = 0.5 * (q[..., 0, 1] + q[..., 1, 0])
        e = 0.5 * (q[..., 0, 2] + q[..., 2, 0])
        g = 0.5 * (q[..., 1, 2] + q[..., 2, 1])
        ok = (a > 0) & (a * c - b * b > 0) & (a * (c * f - g * g) - b * (b * f - g * e) + e * (b * g - c * e) > 0)
    else:
        ok = np.linalg.eigvalsh(0.5 * (q + np.swapaxes(q, -1, -2)))[..., 0] > 0
    ok = ok & np.all(np.isfinite(q), axis=(-1, -2))
    if not np.all(ok):
        bad = np.unravel_index(int(np.argmin(ok)), ok.shape) if np.ndim(ok) else ()
        xb = np.broadcast_to(np.asarray(x, dtype=float), ok.shape + np.shape(x)[-1:])[bad]
        ub = np.broadcast_to(np.asarray(u, dtype=float), ok.shape + np.shape(u)[-1:])[bad]
        raise ValueError(f"process_noise(x, u, k) is not positive definite at x={xb.tolist()}, "
                         f"u={ub.tolist()}, k={k}: {q[bad].tolist()}")


def _check_noise(cov: np.ndarray, name: str) -> None:
    """check_spd, and for a singular (semi-definite) noise covariance the usual remedy."""
    try:
        check_spd(cov, name)
    except ValueError as exc:
        evals = np.linalg.eigvalsh(0.5 * (cov + cov.T)) if np.all(np.isfinite(cov)) else None
        if evals is None or evals[0] < -1e-12 * max(abs(evals[-1]), 1e-300) or "symmetric" in str(exc):
            raise
        raise ValueError(f"{exc}: a channel without noise is not supported (the densities are Gaussians); "
                         f"give it a small variance of its own (say 1e-6 of the others) and check the "
                         f"closed form's accuracy with 'nmpc-compare accuracy'") from None


@dataclass(frozen=True, eq=False)
class System:
    """A noisy nonlinear system with a finite input set U.

    Parameters
    ----------
    dynamics : callable ``(x, u[, k]) -> casadi expression (d,)``; called once with symbols:
        ``x`` is a (d, 1) CasADi symbol, and ``u`` a scalar symbol for m = 1 (``u`` and ``u[0]``
        are the same) or an (m, 1) column for m > 1 (there ``x[0] + u`` has m entries); ``k``
        is a scalar symbol too, so a table over time is ``casadi.pw_const(k, times[1:], values)``
        (or ``casadi.interpolant``) and a switch ``casadi.if_else(k < 5, a, b)``, not ``table[k]``
        or a Python ``if``. Write it with numpy (``np.sin``) or CasADi (``casadi.sin``)
        functions; ``math`` ones give NaN.
    state_dim : d.
    inputs : the finite input set, (|U|,) for scalar inputs or (|U|, m).
    process_noise : constant Q (d, d), or a callable ``(x, u[, k]) -> (d, d)`` CasADi expression
        for inhomogeneous (state/input/time dependent) noise; positive definite (the hybrid
        densities are Gaussians in x': a noise-free channel needs a small variance of its own).
    measurement_noise : R (p, p), positive definite.
    measurement : callable ``(x[, k]) -> (p,)``; default the identity y = x + v.
    time_variant : declare that ``dynamics`` or ``process_noise`` depends on k (a bool).
        Required when one does (checked on the CasADi expressions at construction); allowed
        when none does, where it only makes the DP controller build one value function per
        start time. A ``measurement`` h_k may depend on k either way.
    name, state_names, input_names : labels for reports and plots (state_names one per state,
        default x0, x1, ...; input_names one per input component, default u for m = 1, else
        u[0], u[1], ...).
    region : optional (lower (d,), upper (d,)) box where states are expected to stay; the
        default extent of the dynamic-programming grid.
    """

    dynamics: object
    state_dim: int
    inputs: np.ndarray
    process_noise: object
    measurement_noise: np.ndarray
    measurement: object = None
    time_variant: bool = False
    name: str = "system"
    state_names: tuple = ()
    region: tuple | None = None
    input_names: tuple = ()
    _fns: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        d = self.state_dim
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 1:
            raise ValueError(f"state_dim must be a positive integer, got {d!r}")
        if not callable(self.dynamics):
            raise TypeError("dynamics must be a callable (x, u[, k]) returning a CasADi expression")
        if not isinstance(self.time_variant, (bool, np.bool_)):
            raise TypeError(f"time_variant must be a bool, got {self.time_variant!r}")
        object.__setattr__(self, "time_variant", bool(self.time_variant))
        if not isinstance(self.name, str):
            raise TypeError(f"name must be a str, got {self.name!r}")
        inputs = _validate_inputs(self.inputs)
        object.__setattr__(self, "inputs", inputs)
        m = inputs.shape[1]
        x = ca.SX.sym("x", d)
        u = ca.SX.sym("u", m)
        k = ca.SX.sym("k")
        u_arg = u if m > 1 else u[0]
        called_with = f"a state of size {d} and an input of size {m}"
        a_expr = _evaluate_symbolic(self.dynamics, "dynamics", called_with, x, u_arg, k)
        if a_expr.shape != (d, 1):
            raise ValueError(f"dynamics must return {d} values (state_dim), got shape {a_expr.shape} "
                             f"(called with a state of size {d} and an input of size {m}, "
                             f"{'a scalar' if m == 1 else 'a vector'})")
        _refuse_nan_constant(a_expr, "dynamics")
        fns = self._fns
        fns["batches"] = {}      # (x shape, u shape) -> batch shape, for pairs already checked
        fns["a"] = ca.Function("a", [x, u, k], [a_expr], ["x", "u", "k"], ["x_next"])
        fns["A"] = ca.Function("A", [x, u, k], [ca.jacobian(a_expr, x)], ["x", "u", "k"], ["A"])

        if callable(self.process_noise):
            q_expr = _evaluate_symbolic(self.process_noise, "process_noise", called_with, x, u_arg, k,
                                        column=False)
            _refuse_nan_constant(q_expr, "process_noise")
            if q_expr.shape != (d, d):
                raise ValueError(f"process_noise must return a ({d}, {d}) matrix, got {q_expr.shape}")
            fns["Q"] = ca.Function("Q", [x, u, k], [q_expr], ["x", "u", "k"], ["Q"])
            fns["Q_const"] = None
            fns["Q_diagonal"] = all(q_expr[i, j].is_zero() for i in range(d) for j in range(d) if i != j)
        else:
            q = as_float_array(self.process_noise, "process_noise", shape=(d, d))
            _check_noise(q, "process_noise")
            q.setflags(write=False)
            object.__setattr__(self, "process_noise", q)
            fns["Q"] = ca.Function("Q", [x, u, k], [ca.SX(ca.DM(q))], ["x", "u", "k"], ["Q"])
            fns["Q_const"] = q
            fns["Q_diagonal"] = bool(np.count_nonzero(q - np.diag(np.diag(q))) == 0)
            q_expr = None
            fns["Q_views"] = {}

        if self.measurement is None:
            h_expr = x
        else:
            if not callable(self.measurement):
                raise TypeError("measurement must be a callable (x[, k]) returning a CasADi expression")
            h_expr = _evaluate_symbolic(self.measurement, "measurement", f"a state of size {d}", x, k)
            _refuse_nan_constant(h_expr, "measurement")
        if h_expr.shape[1] != 1:
            raise ValueError(f"measurement must return a column of values, got shape {h_expr.shape}")
        p = h_expr.shape[0]
        fns["h"] = ca.Function("h", [x, k], [h_expr], ["x", "k"], ["y"])
        fns["H"] = ca.Function("H", [x, k], [ca.jacobian(h_expr, x)], ["x", "k"], ["H"])
        r = as_float_array(self.measurement_noise, "measurement_noise", shape=(p, p))
        _check_noise(r, "measurement_noise")
        r.setflags(write=False)
        object.__setattr__(self, "measurement_noise", r)
        fns["identity_measurement"] = self.measurement is None
        if not self.time_variant:       # a k-dependence would be silently frozen at k = 0 by the DP
            # (the measurement may depend on k either way: the filters evaluate h_k at every k)
            on_k = [label for label, expr in (("dynamics", a_expr), ("process_noise", q_expr))
                    if expr is not None and ca.depends_on(expr, k)]
            if on_k:
                verb = "depends" if len(on_k) == 1 else "depend"
                who = on_k[0] if len(on_k) == 1 else ", ".join(on_k[:-1]) + " and " + on_k[-1]
                raise ValueError(f"{who} {verb} on k; pass time_variant=True")
        unused = [c for c in range(m) if not ca.depends_on(a_expr, u[c])
                  and (q_expr is None or not ca.depends_on(q_expr, u[c]))]
        if m == 1 and unused:         # the inputs would change nothing but an input reward
            raise ValueError("dynamics: the input u affects neither the dynamics nor the process noise, so no "
                             "input could change the state; write the dynamics as a function of (x, u) (or "
                             "(x, u, k)) that uses u")
        if m > 1:      # a component that changes nothing: most likely U given transposed, (m, |U|)
            if unused:
                hint = (f" (with {m} components and {inputs.shape[0]} members, was it given transposed?)"
                        if m > inputs.shape[0] else "")
                raise ValueError(f"inputs: component(s) {unused} of the {m}-dimensional inputs affect neither the "
                                 f"dynamics nor the process noise{hint}; inputs must be (|U|, m), one row per "
                                 f"member of U, each of the m components used by the model")
        # numpy replays of the SX functions for fast batched evaluation (None: use CasADi)
        fns["np"] = {key: NumpyForm.compile(fns[key]) for key in ("a", "A", "Q", "h")}
        object.__setattr__(self, "state_names", _names(self.state_names, "state_names", d, f"{d} states",
                                                       tuple(f"x{i}" for i in range(d))))
        object.__setattr__(self, "input_names", _names(
            self.input_names, "input_names", m, f"the {m} component(s) of an input",
            ("u",) if m == 1 else tuple(f"u[{j}]" for j in range(m))))
        if self.region is not None:
            if not isinstance(self.region, (tuple, list)) or len(self.region) != 2:
                raise ValueError("region must be a pair (lower, upper) of state-sized arrays")
            lo = as_float_array(self.region[0], "region lower", shape=(d,))
            hi = as_float_array(self.region[1], "region upper", shape=(d,))
            if np.any(hi <= lo):
                raise ValueError(f"region upper must exceed lower on every axis, got {lo.tolist()}, {hi.tolist()}")
            object.__setattr__(self, "region", (lo, hi))

    # ----------------------------------------------------------------- basic facts
    @property
    def input_dim(self) -> int:
        return self.inputs.shape[1]

    @property
    def n_inputs(self) -> int:
        return self.inputs.shape[0]

    @property
    def measurement_dim(self) -> int:
        return self.measurement_noise.shape[0]

    def __getstate__(self):
        state = dict(self.__dict__)
        fns = state["_fns"] = dict(state["_fns"])
        if "Q_views" in fns:       # a cache of broadcast views: rebuilt on demand, not shipped
            fns["Q_views"] = {}
        fns["batches"] = {}        # likewise the cache of checked shapes
        return state

    @property
    def has_constant_noise(self) -> bool:
        return self._fns["Q_const"] is not None

    @property
    def has_diagonal_noise(self) -> bool:
        """Whether Q_k(x, u) is diagonal everywhere (off-diagonal entries structurally zero in
        the model, or zero in a constant Q): its kernels on a tensor grid factorise over the axes."""
        return self._fns["Q_diagonal"]

    @property
    def has_identity_measurement(self) -> bool:
        return self._fns["identity_measurement"]

    @property
    def casadi_functions(self) -> dict:
        """The CasADi functions ``a(x,u,k)``, ``A(x,u,k)`` (= da/dx), ``Q(x,u,k)``, ``h(x,k)``, ``H(x,k)``."""
        return {key: self._fns[key] for key in ("a", "A", "Q", "h", "H")}

    def check_state(self, x, name: str = "x") -> np.ndarray:
        """Validate one state (d,)."""
        return as_float_array(x, name, shape=(self.state_dim,))

    def check_measurement(self, y, name: str = "measurement") -> np.ndarray:
        """Validate one measurement (p,); a plain number is the measurement of a system with p = 1."""
        if type(y) is np.ndarray and y.dtype == np.float64 and y.shape == self.measurement_noise.shape[:1] \
                and (all(map(math.isfinite, y.tolist())) if y.size <= 16 else np.isfinite(y).all()):
            return y            # the common case, checked without the general conversion (and, for
            #                     a few entries, in Python: 0.3 µs, np.isfinite 1.3 µs)
        if self.measurement_dim == 1 and np.ndim(y) == 0 and np.asarray(y).dtype.kind in "iuf":
            y = [y]             # a real number (not a bool, None or a string: their kinds differ)
        return as_float_array(y, name, shape=(self.measurement_dim,))

    # ------------------------------------------------------- batched numeric forms
    def _checked_batch(self, sx: tuple, su: tuple) -> tuple:
        """The broadcast batch shape of x (..., d) and u (..., m), their last axes checked.

        The hot paths call this once per new pair of shapes and look the pair up afterwards:
        a shape check costs them one dictionary lookup, not a conversion or validation.
        """
        # a plain number is the state (input) of a one-state (one-input) system
        if (sx[-1] if sx else (1 if self.state_dim == 1 else None)) != self.state_dim:
            raise _shape_error("x", self.state_dim, sx)
        if (su[-1] if su else (1 if self.input_dim == 1 else None)) != self.input_dim:
            raise _shape_error("u", self.input_dim, su)
        batch = _broadcast_shape(sx[:-1], su[:-1])
        batches = self._fns["batches"]
        if len(batches) > 64:
            batches.clear()
        batches[(sx, su)] = batch
        return batch

    def _eval(self, key, x, u, k):
        """Evaluate function ``key`` at broadcast (x, u) -> (*batch, rows, cols)."""
        k = check_time_step(k)
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        sx, su = x.shape, u.shape
        batch = self._fns["batches"].get((sx, su))      # a pair of shapes seen before was checked
        if batch is None:
            batch = self._checked_batch(sx, su)
        replay = self._fns["np"][key]
        if replay is not None:               # broadcasts inside, without copies
            return replay(batch, x, u, float(k))[0]
        n = math.prod(batch)
        X = np.broadcast_to(x, batch + x.shape[-1:]).reshape(n, x.shape[-1])
        Uu = np.broadcast_to(u, batch + u.shape[-1:]).reshape(n, u.shape[-1])
        fn = self._fns[key]
        out = np.asarray(fn(X.T, Uu.T, float(k)))                  # (rows, n * cols)
        rows, cols = fn.size_out(0)
        return out.reshape(rows, n, cols).transpose(1, 0, 2).reshape(batch + (rows, cols))

    def mean_next(self, x, u, k: int = 0) -> np.ndarray:
        """a_k(x, u) for x (..., d), u (..., m), broadcast -> (..., d)."""
        return self._eval("a", x, u, k)[..., 0]

    def process_cov(self, x, u, k: int = 0) -> np.ndarray:
        """Q_k(x, u) for x (..., d), u (..., m), broadcast -> (..., d, d)."""
        q = self._fns["Q_const"]
        if q is not None:   # one read-only broadcast view per pair of (x, u) shapes, made once
            check_time_step(k)
            shapes = (np.shape(x), np.shape(u))
            views = self._fns["Q_views"]
            view = views.get(shapes)     # one lookup: a pair of shapes seen before was checked
            if view is None:
                batch = self._checked_batch(*shapes)
                if len(views) > 64:
                    views.clear()
                view = views[shapes] = np.broadcast_to(q, batch + q.shape)
            return view
        q = self._eval("Q", x, u, k)
        _check_noise_batch(q, x, u, k)
        return q

    def jacobian_x(self, x, u, k: int = 0) -> np.ndarray:
        """da_k/dx at (x, u), x (..., d), u (..., m) -> (..., d, d)."""
        return self._eval("A", x, u, k)

    def measure_mean(self, x, k: int = 0) -> np.ndarray:
        """h_k(x) for x (..., d) -> (..., p)."""
        k = check_time_step(k)
        x = np.asarray(x, dtype=float)
        sx = x.shape
        if not sx or sx[-1] != self.state_dim:
            raise _shape_error("x", self.state_dim, sx)
        batch = sx[:-1]
        replay = self._fns["np"]["h"]
        if replay is not None:
            return replay(batch, x, float(k))[0][..., 0]
        out = np.asarray(self._fns["h"](x.reshape(-1, x.shape[-1]).T, float(k))).T
        return out.reshape(batch + (self.measurement_dim,))

    def measurement_jacobian(self, x, k: int = 0) -> np.ndarray:
        """dh_k/dx at one state x (d,) -> (p, d)."""
        k = check_time_step(k)
        x = np.asarray(x, dtype=float)
        if x.shape != (self.state_dim,):
            raise ValueError(f"x must have shape ({self.state_dim},) (one state), got {x.shape}")
        return np.asarray(self._fns["H"](x, float(k)))

    # ---------------------------------------------------------------- simulation
    def simulate_step(self, x, u, k: int, eps) -> np.ndarray:
        """True next state a_k(x, u) + chol(Q_k(x, u)) @ eps for a standard-normal eps (d,)
        (or (..., d), broadcast with the batch axes of x and u)."""
        eps = np.asarray(eps, dtype=float)
        if not eps.shape or eps.shape[-1] != self.state_dim:
            raise _shape_error("eps", self.state_dim, eps.shape)
        mean = self.mean_next(x, u, k)
        chol = np.linalg.cholesky(self.process_cov(x, u, k))
        return mean + (chol @ eps if eps.ndim == 1 else (chol @ eps[..., None])[..., 0])

    def simulate_measurement(self, x, k: int, eps) -> np.ndarray:
        """h_k(x) + chol(R) @ eps for a standard-normal eps (p,) (or (..., p), broadcast with x)."""
        eps = np.asarray(eps, dtype=float)
        if not eps.shape or eps.shape[-1] != self.measurement_dim:
            raise _shape_error("eps", self.measurement_dim, eps.shape)
        chol = np.linalg.cholesky(self.measurement_noise)
        return self.measure_mean(x, k) + (chol @ eps if eps.ndim == 1 else (chol @ eps[..., None])[..., 0])

    def input_tolerance(self, u) -> np.ndarray:
        """(m,) per component, how far a value may be from the input value u (m,) and still be
        the same input: ``INPUT_RTOL`` |u| plus ``INPUT_RTOL`` times U's smallest nonzero
        magnitude in that component (``input_index`` and the duplicate check take the larger
        |value| of the two compared, at most 1e-12 relative more)."""
        u = np.atleast_1d(as_float_array(u, "u"))
        if u.shape != (self.input_dim,):
            raise ValueError(f"u must have shape ({self.input_dim},) (one input value), got {u.shape}")
        return INPUT_RTOL * np.abs(u) + _input_floor(self.inputs)

    def input_index(self, u) -> int:
        """Index of input value u in U; ValueError if u is not a member."""
        u = np.atleast_1d(as_float_array(u, "input", allow_empty=True))
        if u.shape != (self.input_dim,):
            raise ValueError(f"input must have shape ({self.input_dim},) (one value of U), got {u.shape}")
        hits = np.flatnonzero(np.all(_same_inputs(self.inputs, u[None, :], _input_floor(self.inputs)), axis=1))
        if hits.size == 0:
            raise ValueError(f"input {u.tolist()} is not a member of the input set {self.inputs.tolist()}")
        return int(hits[0])
