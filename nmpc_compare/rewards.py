"""Rewards g_n(x, u) = g_n^x(x) + g_n^u(u) over an N-step horizon, plus a terminal g_N(x).

g_n^x is a signed ``MixtureFunction`` (GM part, DM part or both); g_n^u is a table over the
finite input set U. Stage rewards may differ per stage n (a sequence) or be the same for all
(``Reward``), or depend on the time k (``TimeVariantReward``: a reference to track, a schedule);
``reward.at(k, N)`` is the ``Reward`` of the plan that starts at time k, in both cases.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ._validation import as_float_array, check_index
from .mixtures import GaussianMixture, MixtureFunction

__all__ = ["StageReward", "Reward", "TimeVariantReward", "REWARD_TYPES"]


def _as_function(g, name: str) -> MixtureFunction:
    if isinstance(g, GaussianMixture):
        return g.as_function()
    if not isinstance(g, MixtureFunction):
        raise TypeError(f"{name} must be a MixtureFunction (or GaussianMixture), got {type(g).__name__}")
    return g


@dataclass(frozen=True, eq=False)
class StageReward:
    """g(x, u) = state(x) + input_table[index of u]. ``input_table`` (|U|,) or None for zero."""

    state: MixtureFunction
    input_table: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "state", _as_function(self.state, "state"))
        if self.input_table is not None:
            # a copy, frozen: the caller's array stays theirs (a buffer a schedule refills, say)
            table = np.array(as_float_array(self.input_table, "input_table", ndim=1))
            table.setflags(write=False)
            object.__setattr__(self, "input_table", table)

    def input_values(self, n_inputs: int) -> np.ndarray:
        """g^u over U as (|U|,), zeros when there is no input part."""
        if self.input_table is None:
            return np.zeros(n_inputs)
        return self.input_table


class Reward:
    """Stage rewards for n = 0 … N-1 and a terminal reward for n = N.

    ``stage``: one ``StageReward`` (or MixtureFunction) for every n, or a sequence indexed by n
    that must cover the horizon. ``terminal``: a MixtureFunction; defaults to the state part
    of the last stage reward (g_N = g^x, as in the paper). A controller with a shorter horizon
    N' (the DP's fallback tree search, a controller's own ``horizon``) uses stages 0 … N'-1 and
    the same terminal: that of the last *listed* stage by default, not stage N''s.
    """

    def __init__(self, stage, terminal: MixtureFunction | None = None):
        if isinstance(stage, (StageReward, MixtureFunction, GaussianMixture)):
            stages = (stage if isinstance(stage, StageReward) else StageReward(stage),)
            self._repeat = True
        elif isinstance(stage, Sequence) and not isinstance(stage, (str, bytes)):
            if len(stage) == 0:
                raise ValueError("stage must hold at least one stage reward")
            stages = tuple(s if isinstance(s, StageReward) else StageReward(s) for s in stage)
            self._repeat = False
        else:
            raise TypeError("stage must be a StageReward, a MixtureFunction or a sequence of them, "
                            f"got {type(stage).__name__}")
        dims = {s.state.dim for s in stages}
        terminal = stages[-1].state if terminal is None else _as_function(terminal, "terminal")
        dims.add(terminal.dim)
        if len(dims) != 1:
            raise ValueError(f"stage and terminal rewards must share one state dimension, got {sorted(dims)}")
        self._stages = stages
        self.terminal = terminal

    @property
    def dim(self) -> int:
        return self.terminal.dim

    @property
    def is_stage_dependent(self) -> bool:
        return not self._repeat

    #: The same stage rewards for every plan, whatever time k it starts at.
    time_variant = False

    def at(self, k: int, horizon: int) -> Reward:
        """The reward of the plan that starts at time k: this one, at every k."""
        return self

    def stage(self, n: int) -> StageReward:
        """The stage reward g_n."""
        if type(n) is not int or n < 0:
            n = check_index(n, "n", "a stage index, a non-negative integer")
        if self._repeat:
            return self._stages[0]
        if not 0 <= n < len(self._stages):
            raise ValueError(f"the reward defines stages 0..{len(self._stages) - 1}, asked for stage {n}")
        return self._stages[n]

    def check(self, state_dim: int, n_inputs: int, horizon: int) -> None:
        """Refuse a reward that does not fit a system (dimension, input table) or a horizon."""
        if self.dim != state_dim:
            raise ValueError(f"reward has state dimension {self.dim} but the system's state has {state_dim}")
        if not self._repeat and len(self._stages) < horizon:
            raise ValueError(f"reward defines {len(self._stages)} stage(s) but the horizon is {horizon}")
        for n in range(1 if self._repeat else horizon):
            table = self.stage(n).input_table
            if table is not None and table.shape != (n_inputs,):
                raise ValueError(f"input_table of stage {n} must have one entry per input ({n_inputs}), "
                                 f"got shape {table.shape}")


def _structure(stage: StageReward, terminal: MixtureFunction) -> tuple:
    f = stage.state
    return (f.dim, f.n_gm, f.n_dm, None if stage.input_table is None else stage.input_table.shape,
            terminal.n_gm, terminal.n_dm)


def _structure_text(s: tuple) -> str:
    table = "no input table" if s[3] is None else f"an input table of shape {s[3]}"
    return (f"state dimension {s[0]}, {s[1]} GM and {s[2]} DM component(s), {table}; "
            f"terminal {s[4]} GM and {s[5]} DM component(s)")


class TimeVariantReward:
    """Rewards that depend on the time k: g_k(x, u) = g_k^x(x) + g_k^u(u), e.g. a reference r_k
    to track or a schedule (warmer by day, cooler by night).

    ``stage``: a function k -> StageReward (or MixtureFunction) for every time k >= 0.
    ``terminal``: a function k -> MixtureFunction, or None for the state part of ``stage(k)``.
    The plan that starts at time k has the stage rewards stage(k), ..., stage(k + N - 1) and the
    terminal reward terminal(k + N): ``at(k, N)``, a ``Reward``; a study scores the true state at
    time k with stage(k). Every time must have the structure of time 0 (state dimension, number
    of GM and DM components, input table or not; a component can have weight 0), so that
    what a controller builds once (a CasADi solver, say) holds at every k; a time that breaks it
    is refused, naming k. Each time is evaluated once and kept (the functions must not depend on
    anything but k); the DP builds one value function per start time, as for a time-variant
    system (shared between start times whose plans are the same, on a time-invariant system).
    """

    time_variant = True
    #: Times kept (their stage and terminal rewards); beyond it the cache starts again.
    MAX_KEPT = 100_000

    def __init__(self, stage: Callable[[int], StageReward | MixtureFunction],
                 terminal: Callable[[int], MixtureFunction] | None = None):
        if isinstance(stage, (list, tuple)):
            raise TypeError(f"stage must be a function k -> StageReward (or MixtureFunction), got a "
                            f"{type(stage).__name__}: for a table over time give lambda k: table[k]; a "
                            f"list of stages of one plan (n = 0, 1, ...) is a Reward")
        if not callable(stage) or isinstance(stage, (StageReward, MixtureFunction, Reward)):
            raise TypeError(f"stage must be a function k -> StageReward (or MixtureFunction), "
                            f"got {type(stage).__name__}; a reward that does not depend on k is a Reward")
        if terminal is not None and (not callable(terminal) or isinstance(terminal, MixtureFunction)):
            raise TypeError(f"terminal must be a function k -> MixtureFunction or None, got {type(terminal).__name__}")
        self._stage_fn, self._terminal_fn = stage, terminal
        self._times: dict[int, tuple[StageReward, MixtureFunction]] = {}
        self._plans: dict[tuple[int, int], Reward] = {}
        self._lock = threading.Lock()
        self._structure = None
        self._structure = _structure(*self._time(0))

    def _time(self, k: int) -> tuple[StageReward, MixtureFunction]:
        """(stage(k), terminal(k)), evaluated and checked once."""
        hit = self._times.get(k)
        if hit is not None:
            return hit
        name = getattr(self._stage_fn, "__name__", type(self._stage_fn).__name__)   # not <locals> paths
        try:
            g = self._stage_fn(k)
        except Exception as exc:
            raise ValueError(f"stage: {name}({k}) raised {type(exc).__name__}: {exc}") from exc
        if isinstance(g, GaussianMixture):
            g = g.as_function()
        if isinstance(g, MixtureFunction):
            g = StageReward(g)
        if not isinstance(g, StageReward):
            raise TypeError(f"stage: {name}({k}) must return a StageReward or MixtureFunction, "
                            f"got {type(g).__name__}")
        if self._terminal_fn is None:
            t = g.state
        else:
            tname = getattr(self._terminal_fn, "__name__", type(self._terminal_fn).__name__)
            try:
                t = self._terminal_fn(k)
            except Exception as exc:
                raise ValueError(f"terminal: {tname}({k}) raised {type(exc).__name__}: {exc}") from exc
            t = _as_function(t, f"terminal: {tname}({k})")
            if t.dim != g.state.dim:
                raise ValueError(f"terminal: {tname}({k}) has state dimension {t.dim} but stage({k}) has "
                                 f"{g.state.dim}")
        if self._structure is not None and _structure(g, t) != self._structure:
            which = "terminal" if _structure(g, t)[:4] == self._structure[:4] else "stage"
            raise ValueError(f"{which}: the reward at time k = {k} ({_structure_text(_structure(g, t))}) does not "
                             f"have the structure of time 0 ({_structure_text(self._structure)}); give every "
                             f"time the same components (a component may have weight 0)")
        with self._lock:
            if len(self._times) >= self.MAX_KEPT:
                self._times.clear()
                self._plans.clear()
            self._times[k] = (g, t)
        return g, t

    @property
    def dim(self) -> int:
        return self._structure[0]

    def __getattr__(self, name):
        # only for names not found: a controller written for a plain Reward (reward.stage(n))
        if name in ("stage", "terminal"):
            raise AttributeError(f"{type(self).__name__!r} has no {name}: its rewards depend on the time k; the "
                                 f"plan that starts at time k is .at(k, N), a Reward with .{name} (in a "
                                 f"controller: self.plan_reward(k).{name}), and time k's own is "
                                 f".{name}_at(k)")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def stage_at(self, k: int) -> StageReward:
        """The stage reward g_k of time k (what a study scores the state at time k with)."""
        return self._time(_check_time(k))[0]

    def terminal_at(self, k: int) -> MixtureFunction:
        """The terminal reward g_N at time k (that of the plans that start at k - N)."""
        return self._time(_check_time(k))[1]

    def at(self, k: int, horizon: int) -> Reward:
        """The ``Reward`` of the plan that starts at time k: stages k … k + N - 1, terminal k + N."""
        k = _check_time(k)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        key = (k, int(horizon))
        hit = self._plans.get(key)
        if hit is None:
            try:
                stages = [self._time(k + n)[0] for n in range(horizon)]
                terminal = self._time(k + horizon)[1]
            except (ValueError, TypeError) as exc:     # say why that time: a table too short, say
                raise type(exc)(f"{exc} (the plan that starts at time k = {k} with horizon {horizon} needs the "
                                f"stages of times {k} … {k + horizon - 1} and the terminal reward of time "
                                f"{k + horizon})") from exc
            hit = Reward(stages, terminal=terminal)
            with self._lock:
                self._plans[key] = hit
        return hit

    def check(self, state_dim: int, n_inputs: int, horizon: int) -> None:
        """Refuse a reward that does not fit a system or a horizon (its first plan, which has the
        structure of every other)."""
        self.at(0, horizon).check(state_dim, n_inputs, horizon)

    def __getstate__(self):
        # the functions and time 0's structure; the times evaluated so far are not sent along
        # (a worker evaluates again what it needs): a long study's cache would be megabytes
        state = dict(self.__dict__)
        state.update(_lock=None, _times={0: self._times[0]} if 0 in self._times else {}, _plans={})
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()


def _check_time(k) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ValueError(f"k must be a non-negative integer time, got {k!r}")
    return int(k)


#: What a controller takes as its reward.
REWARD_TYPES = (Reward, TimeVariantReward)
