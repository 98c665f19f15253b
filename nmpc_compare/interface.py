"""The one controller interface every controller implements, and the registry of them.

A closed loop drives a controller like this::

    ctrl = make_controller("stochastic-tree", system, reward, horizon=4)
    ctrl.reset(seed)                      # new run: explicit generator or seed
    for k in range(T):
        decision = ctrl.step(k, y_k)      # measurement y_k (p,) -> Decision
        apply(decision.input)

``Controller.step`` validates the measurement, asks the controller's state estimator for the
belief, lets the subclass decide (``_decide``), tells the estimator which input was applied,
and wraps everything into a ``Decision`` with the wall time spent.
"""

from __future__ import annotations

import abc
import inspect
import math
import numbers
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from ._validation import check_positive_int, check_time_step
from .rewards import REWARD_TYPES, Reward
from .systems import System, first_not_finite

__all__ = ["Decision", "Choice", "Controller", "register_controller", "make_controller", "controller_defaults",
           "controller_constants", "controller_settings",
           "controller_names", "as_generator", "make_estimator", "builtin_package", "ShadowedPackageError",
           "EXHAUSTIVE_MEMORY_LIMIT"]

#: The most memory (bytes) an exhaustive search over U^N may need for its deepest level; larger
#: searches are refused when the controller is built, not by a MemoryError inside numpy.
#: Raise it here for a machine that has the memory (and the time: cost grows as |U|^N).
EXHAUSTIVE_MEMORY_LIMIT = 4 * 2 ** 30


def search_fits(n_inputs: int, horizon: int, bytes_per_sequence: float) -> bool:
    """Whether |U|^N sequences of ``bytes_per_sequence`` each fit in EXHAUSTIVE_MEMORY_LIMIT
    (compared in integers: no overflow at any horizon)."""
    return n_inputs ** horizon * math.ceil(bytes_per_sequence) <= EXHAUSTIVE_MEMORY_LIMIT


def nan_where_not_finite(value: np.ndarray, states: np.ndarray) -> np.ndarray:
    """``value`` (B, ...) with NaN where a state of ``states`` (B, ..., d) is not finite: a state
    the model sent to infinity has reward 0 there, and a search would score it so; NaN makes
    the step say where the model is not defined. One sum first (inf and NaN reach it; 1 µs),
    the elementwise mask only where it is not finite: the mask costs a fifth of a particle step."""
    if math.isfinite(states.sum()):
        return value
    return np.where(np.isfinite(states).all(axis=-1), value, np.nan)


@dataclass(frozen=True)
class Decision:
    """What a controller did at one step.

    input : the applied input value (m,), always a member of U.
    input_index : its index in ``system.inputs``. Exact ties go to the first maximiser in U's
        order (of the sequences in U^N, lexicographically) for the search controllers
        (deterministic, stochastic-tree, stochastic-dp, particle); the EKF baselines apply what
        their solver reaches (on a flat objective, the start it began from).
    predicted_value : the controller's own estimate, by its own model, of the N-step reward of its
        plan from the belief f_k at time k (the number it maximised, not a measured reward):
        E{ sum_{n=0}^{N-1} [g_n^x(x_{k+n}) + g_n^u(u_{k+n})] + g_N(x_{k+N}) }, stage n counted
        from k and g_N the terminal reward. It includes E{g_0^x(x_k)} under the belief, which
        no input changes. Per controller:

        - stochastic-tree: the closed-form value (hybrid-density prediction) of the best
          open-loop sequence of U^N.
        - stochastic-dp: E{g_0^x} + g_0^u(u) + E{J_1} for the chosen u, J_1 being the offline
          value function on its grid (a feedback value: later inputs adapt to the state); on a
          fallback, the tree search's value (over the fallback's horizon, which may be shorter).
        - particle: the sample mean of its S particles' totals for the best sequence (its
          standard error is ``diagnostics["value_standard_error"]``).
        - deterministic: the noise-free total along the best sequence from the belief's mean
          (g^x evaluated at points, no expectations).
        - ekf-ipopt, ekf-bonmin: the EKF-linearised objective (belief collapsed to N(mean, cov))
          of the applied sequence of U^N, with g^u from the exact table: the best the solver's
          rounded or integer solutions reached (on a fallback, that of the fallback's sequence).
    wall_time_s : wall-clock seconds spent in the step (estimation included).
    fell_back, fallback_reason : whether the controller used its fallback, and why.
    diagnostics : free, read-only mapping of controller-specific figures.
    cpu_time_s : CPU seconds of the calling thread within the span of ``wall_time_s``
        (``time.thread_time``): it moves much less than the wall time when other work on the
        machine takes the core, which delays long steps more than short ones. (Work the step
        hands to other threads is not counted; a study runs BLAS on one thread.)
    offline_time_s : wall-clock seconds of the offline work done for this step before its
        clock started (``_prepare``: e.g. the DP's value functions for a new start time of a
        time-variant reward); 0 for a controller without ``_prepare``, NaN if not measured.
    """

    input: np.ndarray
    input_index: int
    predicted_value: float
    wall_time_s: float
    fell_back: bool = False
    fallback_reason: str | None = None
    diagnostics: Mapping[str, Any] = field(default_factory=dict)
    cpu_time_s: float = math.nan
    offline_time_s: float = math.nan


@dataclass(frozen=True)
class Choice:
    """What a subclass's ``_decide`` returns; ``Controller.step`` turns it into a Decision."""

    input_index: int
    predicted_value: float
    fell_back: bool = False
    fallback_reason: str | None = None
    diagnostics: Mapping[str, Any] = field(default_factory=dict)


def as_generator(rng) -> np.random.Generator:
    """A Generator from a Generator, a SeedSequence, an int seed, or None (fresh entropy)."""
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng < 0:
        raise ValueError(f"rng must be a non-negative int seed (or a Generator, SeedSequence or None), got {rng}")
    if rng is None or isinstance(rng, (np.random.SeedSequence, int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(rng)
    raise TypeError(f"rng must be a numpy Generator, SeedSequence, int seed or None, got {type(rng).__name__}")


class Controller(abc.ABC):
    """Base of every controller: validation, estimation, timing, and the Decision object.

    Subclasses set ``name`` and implement ``_decide(k, belief) -> Choice``; they may override
    ``_reset`` for per-run state. ``estimator`` is any object with ``reset(rng)``,
    ``update(k, y) -> GaussianMixture`` and ``applied(k, u)`` (see ``nmpc_compare.estimators``),
    or one of the names ``"measurement"`` (the paper's belief N(y_k, R), the default), ``"ekf"``
    and ``"ukf"``, or a mapping {"name": ..., **settings} such as an EKF's prior
    (``make_estimator``) — names and mappings keep a study's controller settings plain data.
    """

    name: str = "controller"
    #: The estimator built when ``estimator=None``: a name of ``make_estimator``. A subclass
    #: that builds another in its ``__init__`` says so here, so that reports name its belief.
    default_estimator: str = "measurement"

    def _check_search_size(self, bytes_per_sequence: float, setting: str | None = None) -> None:
        """Refuse an exhaustive search over U^N whose deepest level would not fit in
        ``EXHAUSTIVE_MEMORY_LIMIT`` (``bytes_per_sequence``: the controller's estimate;
        ``setting``: what sets that size, e.g. "points_per_axis (L = 5^3 = 125 components)")."""
        nu, N = self.system.n_inputs, self.horizon
        if not search_fits(nu, N, bytes_per_sequence):
            gib = math.log10(bytes_per_sequence / 2 ** 30) + N * math.log10(nu)     # no float overflow
            each = f"{bytes_per_sequence / 2 ** 20:.3g} MiB"
            if setting is not None and not search_fits(nu, 1, bytes_per_sequence):   # even N = 1 does not fit
                name = setting.split()[0]
                raise ValueError(
                    f"{name}: {self.name} holds about {each} per input sequence with {setting}, so even "
                    f"the |U| = {nu} sequences of one step need more than the "
                    f"{EXHAUSTIVE_MEMORY_LIMIT / 2 ** 30:.3g} GiB of nmpc_compare.interface.EXHAUSTIVE_MEMORY_LIMIT; "
                    f"give a smaller {name}")
            cause = f" with {setting}" if setting is not None else ""
            smaller = f", give a smaller {setting.split()[0]}" if setting is not None else ""
            raise ValueError(
                f"horizon: {self.name} searches all |U|^N = {nu}^{N} = 10^{N * math.log10(nu):.1f} input "
                f"sequences of about {each} each{cause}, which needs about 10^{gib:.1f} GiB, more than the "
                f"{EXHAUSTIVE_MEMORY_LIMIT / 2 ** 30:.3g} GiB of nmpc_compare.interface.EXHAUSTIVE_MEMORY_LIMIT; "
                f"shorten the horizon{smaller}, or use stochastic-dp, whose online cost does not grow with N")

    def __init__(self, system: System, reward: Reward, *, horizon: int = 4, estimator=None):
        if not isinstance(system, System):
            raise TypeError(f"system must be a System, got {type(system).__name__}")
        if not isinstance(reward, REWARD_TYPES):
            raise TypeError(f"reward must be a Reward or TimeVariantReward, got {type(reward).__name__}")
        if system.n_inputs < 2:
            raise ValueError(f"system: its input set U has the single member {system.inputs[0].tolist()}, so a "
                             f"controller has nothing to choose; give the system at least two inputs")
        self.horizon = check_positive_int(horizon, "horizon")
        reward.check(system.state_dim, system.n_inputs, self.horizon)
        self.system = system
        self.reward = reward
        if isinstance(estimator, type):         # its methods exist, unbound: it would fail at reset
            name = {cls: n for n, cls in _estimator_classes().items()}.get(estimator)
            raise TypeError(f"estimator must be an estimator object or a name, got the class "
                            f"{estimator.__name__}: give {estimator.__name__}(system)"
                            + (f" or the name {name!r}" if name else ""))
        if estimator is None or isinstance(estimator, (str, Mapping)):
            estimator = make_estimator(self.default_estimator if estimator is None else estimator, system)
        for method in ("reset", "update", "applied"):
            if not callable(getattr(estimator, method, None)):
                raise TypeError(f"estimator must have a {method}() method, got {type(estimator).__name__}")
        self.estimator = estimator
        self.rng = np.random.default_rng(0)
        self._reset_called = False

    def plan_reward(self, k: int) -> Reward:
        """The reward of the plan that starts at time k (stages k … k + N - 1 of a
        ``TimeVariantReward``; the reward itself otherwise)."""
        k = check_time_step(k)
        return self.reward.at(k, self.horizon)

    def reset(self, rng=None) -> None:
        """Start a new run. ``rng``: Generator, SeedSequence or int seed; all randomness comes from it
        (None: fresh entropy from the OS, so a run with a randomised controller does not repeat)."""
        self.rng = as_generator(rng)
        self.estimator.reset(self.rng)
        self._reset()
        self._reset_called = True
        self._last_step = None               # the k of the run's last step
        self._failed_step = None             # the k of a step that raised after its filter's update

    def _reset(self) -> None:
        """Per-run state of a subclass (none by default)."""

    def _prepare(self, k: int) -> None:
        """Offline work a subclass needs before deciding at time k (none by default); it is
        done before the step's clock starts."""

    def step(self, k: int, measurement) -> Decision:
        """Decide the input at time step k from the new measurement y_k (p,)."""
        if not self._reset_called:
            raise RuntimeError(f"{self.name}: call reset(rng) before the first step")
        k = check_time_step(k)
        last = getattr(self, "_last_step", None)
        failed = getattr(self, "_failed_step", None)
        if failed is not None:
            raise RuntimeError(f"{self.name}: step({failed}) raised after its estimator "
                               f"({type(self.estimator).__name__}) had filtered y_{failed}, so the run cannot "
                               f"go on from it; call reset(rng) to start a new run")
        if last is not None and k != last + 1 and getattr(self.estimator, "sequential", False):
            raise ValueError(f"{self.name}: step({k}) out of order: its estimator "
                             f"({type(self.estimator).__name__}) filters from step to step, and after "
                             f"step({last}) the run's next step is step({last + 1}); call reset(rng) to "
                             f"start a new run")
        y = self.system.check_measurement(measurement)
        offline = 0.0
        if getattr(self._prepare, "__func__", None) is not Controller._prepare:   # (one given to the instance too)
            t_off = time.perf_counter()
            self._prepare(int(k))              # offline work for time k: not part of the step time
            offline = time.perf_counter() - t_off
        t0 = time.perf_counter()
        c0 = time.thread_time()                # (0.6 µs a call, in the wall time's span: CPU <= wall)
        sequential = getattr(self.estimator, "sequential", False)
        try:
            belief = self.estimator.update(int(k), y)
        except SystemError as exc:
            interrupt = _interrupt_in(exc)
            if interrupt is not None:    # Ctrl-C inside a C extension's call (CasADi's DM.__array__)
                raise interrupt from None
            raise
        try:
            choice = self._decide(int(k), belief)
            decision = self._decision(k, choice, belief, t0, c0, offline)
        except BaseException as exc:
            if sequential:       # the filter holds y_k and waits for u_k: a retry would filter twice
                self._failed_step = int(k)
            interrupt = _interrupt_in(exc) if isinstance(exc, SystemError) else None
            if interrupt is not None:
                raise interrupt from None
            raise
        return decision

    def _decision(self, k: int, choice, belief, t0: float, c0: float, offline: float) -> Decision:
        """The Decision of ``choice`` at step k, checked, with the input told to the estimator."""
        if not isinstance(choice, Choice):
            raise TypeError(f"{self.name}: _decide must return a Choice, got {type(choice).__name__} at step {k}")
        v = choice.predicted_value
        if isinstance(v, np.ndarray) and v.ndim == 0 and v.dtype.kind in "iuf":
            v = v[()]                               # a 0-d array of a number
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (numbers.Real, np.floating, np.integer)):
            raise TypeError(f"{self.name}: the Choice's predicted_value must be a real number, got {v!r} at step {k}")
        if not np.isfinite(choice.predicted_value):
            raise FloatingPointError(f"{self.name}: the predicted value at step {k} is not finite "
                                     f"({choice.predicted_value}); {_where_not_finite(self.system, k, belief)}")
        idx = checked_input_index(choice.input_index, self.system.n_inputs, k, f"{self.name}: ")
        u = self.system.inputs[idx]
        self.estimator.applied(int(k), u)
        self._last_step = int(k)
        cpu = time.thread_time() - c0
        t1 = time.perf_counter()
        return Decision(input=u.copy(), input_index=int(choice.input_index),
                        predicted_value=float(choice.predicted_value), wall_time_s=t1 - t0,
                        fell_back=bool(choice.fell_back), fallback_reason=choice.fallback_reason,
                        diagnostics=MappingProxyType(dict(choice.diagnostics)), cpu_time_s=cpu,
                        offline_time_s=offline)

    @abc.abstractmethod
    def _decide(self, k: int, belief) -> Choice:
        """Choose an input index from the belief (a GaussianMixture)."""


def checked_input_index(idx, n_inputs: int, k: int, who: str = "") -> int:
    """``idx`` if it indexes one of U's n_inputs members, else ValueError naming it and step k
    (-1 would wrap to U's last member; an index past U would raise from inside numpy)."""
    if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or not 0 <= idx < n_inputs:
        raise ValueError(f"{who}input_index must be an integer in [0, {n_inputs}), got {idx!r} at step {k}")
    return int(idx)


def _interrupt_in(exc: BaseException):
    """The KeyboardInterrupt (Ctrl-C, or the CLI's SIGTERM) that a C extension turned into
    "SystemError: ... returned a result with an exception set", if that is what ``exc`` is."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, KeyboardInterrupt):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


def _where_not_finite(system: System, k: int, belief) -> str:
    """Where a non-finite prediction comes from, as far as the belief tells (error path): the
    model a, its Jacobian da/dx (the EKF baselines linearise there) and Q at the belief's mean,
    then a and Q at points of its spread (the Dirac points and particles of the first
    prediction sit there), before "further along the horizon"."""
    try:
        x = np.asarray(belief.mean(), dtype=float)
    except Exception:             # an estimator's own belief type without a mean
        return "check the model, noise and reward"
    if not np.all(np.isfinite(x)):
        return f"the belief's mean is {x.tolist()} (the estimator diverged?)"
    checks = (("a(x, u)", system.mean_next), ("da/dx", system.jacobian_x), ("Q(x, u)", system.process_cov))
    for u in system.inputs:
        for what, fn in checks:
            with np.errstate(all="ignore"):
                value = fn(x, u, k)
            if not np.all(np.isfinite(value)):
                return (f"the system's {what} is {value.tolist()} at x = {x.tolist()} (the belief's mean), "
                        f"u = {u.tolist()}")
    try:
        cov = np.asarray(belief.cov(), dtype=float)
        scale, axes = np.linalg.eigh(cov)
    except Exception:
        scale = None
    if scale is not None and np.all(np.isfinite(scale)):
        steps = np.sqrt(np.clip(scale, 0.0, None))[:, None] * axes.T          # (d, d): one std per axis
        for c in (1.0, 2.0, 3.0):
            points = x + c * np.concatenate([steps, -steps])                   # (2d, d)
            found = first_not_finite(system, points, k, checks[::2])
            if found is not None:
                what, _, at, u = found
                return (f"the system's {what} is not finite at x = {at.tolist()}, {c:g} standard deviation(s) "
                        f"from the belief's mean x = {x.tolist()}, u = {u.tolist()}: the belief's spread reaches "
                        f"where the model is not defined")
    if scale is not None:       # after the spread's points: a model undefined there is named first
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        if np.any(np.spacing(np.abs(x)) > 1e-2 * std):    # its spread's points keep 2 digits or fewer
            return (f"the belief's mean x = {x.tolist()} is so large against its standard deviations "
                    f"{std.tolist()} that float64 barely tells the points of its spread apart (its spacing "
                    f"there is {np.spacing(np.abs(x)).tolist()}): check the measurement and the estimator")
    return (f"a(x, u), da/dx and Q(x, u) are finite at the belief's mean x = {x.tolist()} and up to 3 standard "
            f"deviations from it for every u, so it arises further along the horizon: check where the "
            f"model, noise and reward are defined")


#: What each estimator name plans from, for reports and listings.
ESTIMATOR_BELIEFS = {"measurement": "N(y_k, R), the current measurement alone",
                     "ekf": "an EKF over every measurement so far",
                     "ukf": "a UKF over every measurement so far"}


def estimator_of(name: str, settings: Mapping) -> str | None:
    """The name of the estimator that the controller registered as ``name`` plans from with
    ``settings`` ("measurement", "ekf", "ukf"), the class name of an estimator object, or None
    where it cannot be told: a controller not registered here, or whose default is neither in
    its signature nor declared (``default_estimator``) by a class that builds its own."""
    spec = settings.get("estimator") if isinstance(settings, Mapping) else None
    _load_builtin()                 # the baselines register when first asked for (any of them)
    factory = _REGISTRY.get(name)
    if spec is None and factory is not None:
        spec = next((p.default for p in _setting_parameters(factory) or [] if p.name == "estimator"
                     and p.default is not inspect.Parameter.empty), None)
    if spec is None and isinstance(factory, type) and issubclass(factory, Controller):
        # declared by a subclass, or no subclass builds its own (an __init__ might)
        builder = next(c for c in factory.__mro__ if "__init__" in c.__dict__)
        declared = next(c for c in factory.__mro__ if "default_estimator" in c.__dict__)
        if declared is not Controller or builder is Controller:
            spec = factory.default_estimator
    if isinstance(spec, Mapping):
        spec = spec.get("name")
    if spec is None or isinstance(spec, str):
        return spec
    return type(spec).__name__


def estimator_name(estimator) -> str:
    """The name of an estimator object as ``make_estimator`` knows it ("measurement", "ekf",
    "ukf"), else its class's name: what a study records as a controller's belief."""
    known = {cls: name for name, cls in _estimator_classes().items()}
    return known.get(type(estimator), type(estimator).__name__)


def _estimator_classes() -> dict:
    from .estimators import MeasurementBelief
    from .kalman import EKFEstimator, UKFEstimator
    return {"measurement": MeasurementBelief, "ekf": EKFEstimator, "ukf": UKFEstimator}


def make_estimator(spec, system: System):
    """The estimator named by ``spec``: "measurement", "ekf" or "ukf" with their defaults, or a
    mapping {"name": one of those, **its settings} — plain data, so that a study can give an
    EKF its prior: {"name": "ekf", "initial_mean": [...], "initial_cov": [[...]]}."""
    known = _estimator_classes()
    settings = {}
    if isinstance(spec, Mapping):
        settings = dict(spec)
        if "name" not in settings:
            raise ValueError(f"estimator: a mapping needs a 'name' (one of {', '.join(known)}), got {spec!r}")
        name = settings.pop("name")
    else:
        name = spec
    if not isinstance(name, str) or name not in known:
        raise ValueError(f"estimator: unknown estimator {name!r}; known: {', '.join(known)}")
    allowed = [p for p in inspect.signature(known[name]).parameters if p != "system"]
    unknown = sorted(map(repr, set(settings) - set(allowed)))
    if unknown:
        raise ValueError(f"estimator {name!r} has no setting {', '.join(unknown)}; "
                         f"its settings: {', '.join(allowed) or 'none'}")
    return known[name](system, **settings)


_REGISTRY: dict[str, Callable[..., Controller]] = {}


def register_controller(name: str, factory: Callable[..., Controller] | None = None):
    """Register ``factory(system, reward, **settings) -> Controller`` under ``name``.

    Usable as a decorator on a Controller subclass.
    """
    def _register(f):
        if not isinstance(name, str) or not name:
            raise ValueError("name must be a non-empty string")
        if not callable(f):
            raise TypeError(f"factory must be callable (a Controller subclass or a function "
                            f"(system, reward, **settings) -> Controller), got {type(f).__name__}")
        _REGISTRY[name] = f
        return f
    return _register if factory is None else _register(factory)


class ShadowedPackageError(ImportError):
    """A package nmpc-compare ships at the top level (``baselines``, ``experiments``) was imported
    from somewhere else: a folder or module of that name earlier on sys.path."""


def builtin_package(name: str):
    """Import nmpc-compare's own top-level package ``name`` ("baselines" or "experiments"), or
    raise ShadowedPackageError naming the module that took its name (a user's folder next to a
    script, say: it would otherwise hide the built-in controllers or experiments silently)."""
    import importlib
    try:
        module = importlib.import_module(name)
    except ImportError as exc:
        raise ImportError(f"nmpc-compare's built-in package {name!r} could not be imported "
                          f"({type(exc).__name__}: {exc}); reinstall nmpc-compare") from exc
    if not getattr(module, "NMPC_COMPARE_BUILTIN", False):
        where = getattr(module, "__file__", None) or list(getattr(module, "__path__", []) or [])
        raise ShadowedPackageError(
            f"the module {name!r} imported from {where} is not nmpc-compare's built-in {name!r}: a folder or "
            f"module of that name earlier on sys.path (the working directory or the script's folder) "
            f"shadows it; rename it, or run from another directory")
    return module


def _load_builtin() -> str | None:
    """Import the built-in controllers (importing registers them); the ShadowedPackageError's
    message if a user's module took the name ``baselines`` (its controllers are then missing,
    which only a lookup of one of them needs to say: the others work)."""
    from . import controllers  # noqa: F401
    try:
        builtin_package("baselines")
    except ShadowedPackageError as exc:
        return str(exc)
    return None


def controller_names() -> list[str]:
    """Names of every registered controller."""
    _load_builtin()
    return sorted(_REGISTRY)


def _describe_default(value):
    """A JSON value that names a default the same way in every process."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_describe_default(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return sorted((_describe_default(v) for v in value), key=repr)
    if isinstance(value, Mapping):
        return {str(k): _describe_default(v) for k, v in sorted(value.items(), key=lambda kv: repr(kv[0]))}
    name = getattr(value, "__qualname__", None)
    if name is not None:                      # a function or a class
        return f"{getattr(value, '__module__', '?')}.{name}"
    cls = type(value)
    if cls.__repr__ is not object.__repr__:   # a repr of its own: assumed to show the value
        return f"{cls.__module__}.{cls.__qualname__}: {value!r}"
    return f"{cls.__module__}.{cls.__qualname__} instance"


def controller_defaults(name: str) -> dict:
    """The keyword defaults of the controller registered as ``name`` (but for system, reward
    and the horizon a study sets itself), {} for an unknown name.

    Defaults are described the same way in every process (functions and classes by their
    qualified name, sets sorted), so a study can record them and notice when they change.
    """
    _load_builtin()
    factory = _REGISTRY.get(name)
    if factory is None:
        return {}
    params = _setting_parameters(factory)
    return {p.name: _describe_default(p.default) for p in params or ()
            if p.kind is not p.VAR_KEYWORD and p.default is not p.empty and p.name != "horizon"}


def controller_constants(name: str) -> dict:
    """The package constants that shape the results of the controller registered as ``name``
    (its factory's ``result_constants()``, e.g. ekf-ipopt's kink rounding), {} if none: a
    study records them next to the defaults and refuses to mix runs made with other values."""
    _load_builtin()
    fn = getattr(_REGISTRY.get(name), "result_constants", None)
    return {str(k): _describe_default(v) for k, v in fn().items()} if callable(fn) else {}


def _setting_parameters(factory) -> list | None:
    """The parameters of ``factory(system, reward, **settings)`` that settings can give by name
    (all but the first two positional ones, and ``**kwargs`` if it has one), or None when it
    shows no signature."""
    try:
        params = list(inspect.signature(factory).parameters.values())
    except (TypeError, ValueError):   # pragma: no cover - a builtin without a signature
        return None
    return [p for i, p in enumerate(params) if p.kind is p.KEYWORD_ONLY or p.kind is p.VAR_KEYWORD
            or (p.kind is p.POSITIONAL_OR_KEYWORD and i >= 2)]


def controller_settings(name: str) -> dict:
    """The settings of the controller registered as ``name`` with their defaults, in the order of
    its signature: {"horizon": 4, "estimator": None, "points_per_axis": 5, ...} — what
    ``make_controller(name, system, reward, **settings)`` accepts. A setting without a default
    maps to ``inspect.Parameter.empty``; a factory taking ``**kwargs`` accepts more than it
    lists. An unknown name raises ValueError. (``controller_defaults`` is the record a study
    stores: defaults described as JSON, horizon left out, {} for an unknown name.)
    """
    params = _setting_parameters(_factory(name)) or []
    return {p.name: p.default for p in params if p.kind is not p.VAR_KEYWORD}


def _factory(name: str):
    """The factory registered as ``name``; ValueError naming the registered ones if none is."""
    shadowed = _load_builtin()
    if name not in _REGISTRY:
        if shadowed:
            raise ShadowedPackageError(f"unknown controller {name!r}: {shadowed}")
        raise ValueError(f"unknown controller {name!r}; registered: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def make_controller(name: str, system: System, reward: Reward, **settings) -> Controller:
    """Build the controller registered as ``name`` with keyword ``settings``.

    An unknown name raises ValueError, an unknown setting TypeError (naming the accepted ones).
    ``controller_settings(name)`` lists a controller's settings with their defaults; the
    controller's class docstring says what each one does.
    """
    factory = _factory(name)
    params = _setting_parameters(factory)
    if params is not None and not any(p.kind is p.VAR_KEYWORD for p in params):
        accepted = [p.name for p in params]
        unknown = sorted(set(settings) - set(accepted))
        if unknown:
            raise TypeError(f"controller {name!r} has no setting {', '.join(map(repr, unknown))}; "
                            f"its settings: {', '.join(accepted)}")
    return factory(system, reward, **settings)
