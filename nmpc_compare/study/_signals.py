"""Holding SIGINT and SIGTERM back while a process pool starts its workers and takes its tasks."""

from __future__ import annotations

import signal
import threading

__all__ = ["hold_signals", "release_signals"]

_HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def hold_signals():
    """Hold SIGINT and SIGTERM back (they arrive at ``release_signals``) while a process pool
    starts its workers and takes its tasks; returns what ``release_signals`` needs. A signal
    inside ``submit`` left a worker forked but not yet known to the pool (which then printed a
    traceback), or the pool waiting for pairs in flight outside the ``try`` that stops its
    workers (forever for a hung one). The signals' Python handlers are replaced by one that
    notes them (a thread's signal mask would not do: the kernel hands a process's signal to
    any thread that does not block it, tqdm's monitor thread say); once released, that
    handler passes a signal on to the original one, so that a handler left in place by a
    signal between two replacements swallows nothing. From the main thread only, where
    Python runs its handlers; the fork server starts first."""
    from multiprocessing import forkserver
    forkserver.ensure_running()
    if threading.current_thread() is not threading.main_thread():
        return None
    state = {"before": {sig: signal.getsignal(sig) for sig in _HELD_SIGNALS}, "caught": [], "released": False}

    def defer(signum, frame):
        if state["released"]:
            _pass_on(state["before"].get(signum), signum, frame)
        else:
            state["caught"].append(signum)
    try:
        for sig in _HELD_SIGNALS:
            signal.signal(sig, defer)
    except BaseException:
        release_signals(state)
        raise
    return state


def _pass_on(handler, signum, frame) -> None:
    """Do what the original ``handler`` of a signal would have done with it."""
    if callable(handler):
        handler(signum, frame)
    elif handler != signal.SIG_IGN:                 # SIG_DFL (or one set outside Python)
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)


def release_signals(held) -> None:
    """Restore the handlers ``hold_signals`` replaced, then deliver the signals it held back."""
    if held is None:
        return
    held["released"] = True
    for sig, handler in held["before"].items():
        signal.signal(sig, signal.SIG_DFL if handler is None else handler)
    for sig in dict.fromkeys(held["caught"]):
        signal.raise_signal(sig)
