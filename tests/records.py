"""Run records made by hand, for the tests of statistics, reports and figures."""

from __future__ import annotations

import numpy as np

from nmpc_compare.study.store import RunRecord


def run_record(label: str, run: int, rewards, status: str = "ok", *, times=None, fell_back=None,
               reason: str = "off the grid", diagnostics=None) -> RunRecord:
    """A 2-D run of len(rewards) steps with those step rewards: zero states, inputs and
    measurements, step times ``times`` (1 ms each by default), fallback flags ``fell_back`` (with
    ``reason`` where set), and a failed one's error "boom"."""
    T = len(rewards)
    fell = np.zeros(T, bool) if fell_back is None else np.asarray(fell_back, bool)
    return RunRecord(label=label, key=label, name=label, settings={}, run=run, status=status,
                     error=None if status == "ok" else "boom", traceback=None, steps_done=T,
                     states=np.zeros((T + 1, 2)), inputs=np.zeros((T, 1)), input_indices=np.zeros(T, int),
                     measurements=np.zeros((T, 2)), rewards=np.asarray(rewards, float),
                     step_times=np.full(T, 0.001) if times is None else np.asarray(times, float),
                     predicted_values=np.zeros(T), fell_back=fell,
                     fallback_reasons=[reason if f else None for f in fell],
                     diagnostics=[None] * T if diagnostics is None else diagnostics)
