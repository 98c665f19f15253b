"""Rewards g_n(x, u) = g_n^x(x) + g_n^u(u) over an N-step horizon, plus a terminal g_N(x).

g_n^x is a signed ``MixtureFunction`` (GM part, DM part or both); g_n^u is a table over the
finite input set U. Stage rewards may differ per stage n (a sequence) or be the same for all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._validation import as_float_array
from .mixtures import GaussianMixture, MixtureFunction

__all__ = ["StageReward", "Reward"]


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
            table = as_float_array(self.input_table, "input_table", ndim=1)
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
    of the last stage reward (g_N = g^x, as in the paper).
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

    def stage(self, n: int) -> StageReward:
        """The stage reward g_n."""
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
