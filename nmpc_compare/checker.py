"""Does a controller fit the interface a study relies on? (The idea of Gymnasium's env checker.)

``check_controller(name)`` builds the registered controller and drives it in short closed loops
on the true system; it raises ``ControllerCheckError`` naming the first property that fails:

1. it builds with ``make_controller(name, system, reward, horizon=..., **settings)`` and has
   ``reset(rng)`` and ``step(k, y)``;
2. every step returns a well-formed decision: ``input`` (m,) the member ``inputs[input_index]``
   of U, a finite float ``predicted_value``, a non-negative ``wall_time_s``, ``fell_back`` a
   bool with a ``fallback_reason`` exactly when it fell back, and a mapping of ``diagnostics``;
3. the same seed gives the same decisions from two fresh instances (all randomness comes from
   the generator given to ``reset``) and after another run of the same instance (no state
   leaks from one run to the next): what makes a study's comparisons paired and repeatable;
4. a measurement of the wrong shape or with NaN is refused with a ValueError.

Run it on your own controller before a long study; the conformance test runs it on every
built-in one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ._validation import check_positive_int
from .interface import make_controller

__all__ = ["ControllerCheckError", "check_controller"]


class ControllerCheckError(AssertionError):
    """A controller does not fit the interface; the message names the property and the step."""


def _closed_loop(ctrl, system, box, seed: int, steps: int, name: str) -> list:
    """Decisions of one short closed loop on the true system, from a state drawn in ``box``."""
    rng = np.random.default_rng(seed)
    x = box.sample(rng)
    ctrl.reset(np.random.default_rng(seed + 1000))
    decisions = []
    for k in range(steps):
        try:
            y = system.simulate_measurement(x, k, rng.standard_normal(system.measurement_dim))
        except Exception as exc:
            raise ControllerCheckError(f"{name}: the check could not simulate the system's measurement at "
                                       f"x = {x.tolist()} ({type(exc).__name__}: {exc}); give initial=") from exc
        try:
            d = ctrl.step(k, y)
        except Exception as exc:
            raise ControllerCheckError(f"{name}: step {k} raised {type(exc).__name__}: {exc}") from exc
        _check_decision(d, system, name, k)
        decisions.append(d)
        try:
            x = system.simulate_step(x, np.asarray(d.input, dtype=float), k, rng.standard_normal(system.state_dim))
        except Exception as exc:
            raise ControllerCheckError(f"{name}: the check could not simulate the system at x = {x.tolist()} "
                                       f"({type(exc).__name__}: {exc}); give initial= states where it is "
                                       f"defined") from exc
    return decisions


def _box(system, initial):
    """The distribution the check's initial states are drawn from: a UniformBox, or a study's
    GaussianInitial itself (its ``low``/``high``, mean ± 3 std, bound the fingerprint's points)."""
    from .study.definition import GaussianInitial, UniformBox
    if initial is None:
        if system.region is not None:
            lo, hi = system.region
            initial = (lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo))      # the middle half of the region
        else:
            initial = (-np.ones(system.state_dim), np.ones(system.state_dim))
    if isinstance(initial, (UniformBox, GaussianInitial)):
        box = initial
    elif isinstance(initial, (str, bytes)) or not hasattr(initial, "__len__") or len(initial) != 2:
        raise TypeError(f"initial must be a UniformBox, a GaussianInitial or (low, high) of the initial "
                        f"states, got {initial!r}")
    else:
        box = UniformBox(*(np.atleast_1d(b) for b in initial))
    if box.dim != system.state_dim:
        raise ValueError(f"initial must be a box of the system's {system.state_dim} states, got {box.dim}")
    return box


def _check_decision(d, system, name: str, k: int) -> None:
    def fail(what):
        raise ControllerCheckError(f"{name}: step {k}: {what}")
    for attr in ("input", "input_index", "predicted_value", "wall_time_s", "fell_back", "fallback_reason",
                 "diagnostics"):
        if not hasattr(d, attr):
            fail(f"the decision has no {attr!r} (step must return a Decision; Controller.step makes one)")
    idx = d.input_index
    if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)) or not 0 <= idx < system.n_inputs:
        fail(f"input_index must be an integer in [0, {system.n_inputs}), got {idx!r}")
    u = np.asarray(d.input, dtype=float)
    if u.shape != (system.input_dim,) or not np.array_equal(u, system.inputs[idx]):
        fail(f"input {u.tolist()} is not inputs[{idx}] = {system.inputs[idx].tolist()}")
    v = d.predicted_value
    if isinstance(v, bool) or not isinstance(v, (float, int, np.floating, np.integer)) or not math.isfinite(v):
        fail(f"predicted_value must be a finite number, got {v!r}")
    t = d.wall_time_s
    if isinstance(t, bool) or not isinstance(t, (float, int, np.floating)) or not t >= 0:
        fail(f"wall_time_s must be a non-negative number, got {t!r}")
    if not isinstance(d.fell_back, (bool, np.bool_)):
        fail(f"fell_back must be a bool, got {d.fell_back!r}")
    if bool(d.fell_back) != (d.fallback_reason is not None) or not (
            d.fallback_reason is None or isinstance(d.fallback_reason, str)):
        fail(f"fallback_reason must be a str exactly when fell_back (fell_back={d.fell_back!r}, "
             f"fallback_reason={d.fallback_reason!r})")
    if not isinstance(d.diagnostics, Mapping):
        fail(f"diagnostics must be a mapping, got {type(d.diagnostics).__name__}")


def _signature(decisions) -> list:
    return [(int(d.input_index), float(d.predicted_value), bool(d.fell_back)) for d in decisions]


def _first_difference(a: list, b: list) -> int:
    return next(k for k, (x, y) in enumerate(zip(a, b)) if x != y)


def check_controller(name: str, system=None, reward=None, *, settings: Mapping | None = None,
                     horizon: int = 3, steps: int = 5, seeds: tuple = (7, 8), initial=None) -> None:
    """Check the controller registered as ``name`` (see the module's docstring); raise
    ControllerCheckError at the first property that fails. ``system``, ``reward``: default the
    robot-wall example's; ``settings``: keyword settings for ``make_controller``; ``initial``: a
    ``UniformBox``, a ``GaussianInitial`` (drawn from; its ±3 std box bounds where the system is
    evaluated) or (low, high) of the initial states (default: the middle half of the
    system's region, else [-1, 1]^d), where the system and the controller are meant to work
    (a number each for a 1-D state).

    Also refused: a controller that changes the system or the reward it is given (a study
    shares them between its controllers), and a check where every step fell back (the
    controller's own decisions would not have been checked). Not checked: decisions that depend
    on the wall clock or on Python's string hashing (``PYTHONHASHSEED``), which a study's
    worker processes do not share."""
    from .rewards import REWARD_TYPES
    from .systems import System
    if system is None or reward is None:
        from .examples.robot_wall import robot_wall_reward, robot_wall_system
        system = robot_wall_system() if system is None else system
        reward = robot_wall_reward() if reward is None else reward
    # a study's zero-argument factories serve as well as what they build
    system = system() if callable(system) and not isinstance(system, System) else system
    reward = reward() if callable(reward) and not isinstance(reward, REWARD_TYPES) else reward
    if not isinstance(system, System) or not isinstance(reward, REWARD_TYPES):
        raise TypeError(f"system and reward must be a System and a Reward or TimeVariantReward (or "
                        f"zero-argument functions returning them), got {type(system).__name__} and "
                        f"{type(reward).__name__}")
    if settings is not None and not isinstance(settings, Mapping):
        raise TypeError(f"settings must be a mapping of make_controller's keyword settings, got "
                        f"{type(settings).__name__}")
    settings = dict(settings or {})
    check_positive_int(horizon, "horizon")
    check_positive_int(steps, "steps")
    if (isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__len__") or len(seeds) != 2
            or any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0 for s in seeds)
            or seeds[0] == seeds[1]):
        raise ValueError(f"seeds must be two different non-negative int seeds (the run checked twice and the "
                         f"run in between), got {seeds!r}")
    box = _box(system, initial)
    from .study.definition import StudyError, _problem_fingerprint

    def fingerprint():
        try:
            return _problem_fingerprint(system, reward, box=(box.low, box.high), times=range(steps + horizon - 1),
                                        reward_times=range(steps + horizon))
        except StudyError as exc:
            raise ControllerCheckError(f"{name}: the check could not evaluate the system ({exc}); give "
                                       f"initial= states where it is defined") from None
    before = fingerprint()

    def build():
        try:
            ctrl = make_controller(name, system, reward, **{"horizon": horizon, **settings})
        except Exception as exc:
            raise ControllerCheckError(f"{name}: it does not build with make_controller ({type(exc).__name__}: "
                                       f"{exc})") from exc
        for method in ("reset", "step"):
            if not callable(getattr(ctrl, method, None)):
                raise ControllerCheckError(f"{name}: the controller has no {method}() method")
        return ctrl

    ctrl = build()
    decisions = _closed_loop(ctrl, system, box, seeds[0], steps, name)
    first = _signature(decisions)
    if all(d.fell_back for d in decisions):
        raise ControllerCheckError(f"{name}: every step of the check fell back ({decisions[0].fallback_reason}), "
                                   f"so its own decisions were not checked; check it where it does not "
                                   f"fall back (initial=, settings=)")
    fresh = _signature(_closed_loop(build(), system, box, seeds[0], steps, name))
    if fresh != first:
        k = _first_difference(first, fresh)
        raise ControllerCheckError(f"{name}: two fresh instances gave other decisions for the same seed (step "
                                   f"{k}: {first[k]} then {fresh[k]}): randomness must come only from the "
                                   f"generator given to reset()")
    _closed_loop(ctrl, system, box, seeds[1], steps, name)         # another run in between
    after = _signature(_closed_loop(ctrl, system, box, seeds[0], steps, name))
    if after != first:
        k = _first_difference(first, after)
        raise ControllerCheckError(f"{name}: the same seed gave other decisions after another run of the same "
                                   f"instance (step {k}: {first[k]} then {after[k]}): reset() must clear what "
                                   f"a run leaves behind (and randomness come only from its generator)")
    ctrl.reset(np.random.default_rng(0))
    bad = {"of the wrong shape": np.zeros(system.measurement_dim + 1),
           "with NaN": np.full(system.measurement_dim, np.nan)}
    for what, y in bad.items():
        try:
            ctrl.step(0, y)
        except ValueError:
            continue
        except Exception as exc:
            raise ControllerCheckError(f"{name}: a measurement {what} raised {type(exc).__name__} ({exc}), "
                                       f"not ValueError") from None
        raise ControllerCheckError(f"{name}: a measurement {what} was accepted; step must refuse it "
                                   f"with a ValueError (Controller.step does)")
    if fingerprint() != before:
        raise ControllerCheckError(f"{name}: the system or the reward changed while it was built or ran; a "
                                   f"study shares them between its controllers, so a controller must not "
                                   f"change them (work on a copy)")
