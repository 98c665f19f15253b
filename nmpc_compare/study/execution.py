"""Running a study: one closed loop per (controller, run) (``closed_loop.py``), serially, on a
local process pool, or on a Dask distributed cluster — with the same results whatever the
executor. Controllers are built once per worker process (cached by study, name and settings)."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import multiprocessing
import os
import pickle
import threading
import sys
import time
import uuid
from collections.abc import Iterable
from concurrent.futures import FIRST_COMPLETED, CancelledError, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from ._signals import hold_signals, release_signals
from .closed_loop import _blank, _check_stored_runs_replay, _controller, _one_blas_thread, run_closed_loop
from .definition import _CONTENT, Study, StudyError, run_noise
from .store import ResultStore, RunRecord

__all__ = ["run_closed_loop", "run_study", "StudyOutcome", "check_controllers"]


def check_controllers(study: Study) -> None:
    """Refuse a study naming a controller that is not registered."""
    from ..interface import _load_builtin, controller_names
    shadowed = _load_builtin()
    known = controller_names()
    unknown = [s.name for s in study.controllers if s.name not in known]
    if unknown:
        raise StudyError(f"unknown controller(s) {', '.join(unknown)}; registered: {', '.join(known)}"
                         + (f"; {shadowed}" if shadowed else ""))


def preflight(study: Study) -> dict:
    """Build every controller once here, so that bad settings, and a DP grid that covers none
    of the study's initial states, are refused with a clear message before any run starts;
    every refusing controller is named, not only the first. Returns {result key: the name of
    the estimator it built} (``estimator_name``), the belief each plans from."""
    from ..interface import estimator_name
    study.identity          # the system's own problems are the system's, not a controller's
    refused: dict = {}              # why -> the labels refused for it (one sentence for several)
    beliefs: dict = {}
    for spec in study.controllers:
        if (spec.own_horizon or 0) > study.horizon:          # its plans reach further than the identity's
            study.check_reward_reach(spec.own_horizon, f"controller {spec.label!r}")
        try:
            ctrl = _controller(study, spec)
            belief = _belief_of(ctrl, estimator_name)
            if belief is not None:
                beliefs[spec.key] = belief
            check = getattr(ctrl, "check_initial_states", None)
            if check is not None and hasattr(study.initial, "low"):
                check(study.initial.low, study.initial.high)
        except (ValueError, TypeError, OSError) as exc:   # OSError: e.g. a saved file not found
            why, itself = str(exc), f"controller {spec.name!r} "
            if spec.label == spec.name and why.startswith(itself):      # (not named twice)
                why = why[len(itself):]
            refused.setdefault(f": {why}", []).append(spec.label)
        except Exception as exc:    # e.g. a missing optional dependency (ImportError) of a user's controller
            refused.setdefault(f" could not be built ({type(exc).__name__}: {exc})", []).append(spec.label)
    if refused:
        def named(label):           # the baseline runs even where --controllers leaves it out
            return repr(label) + (" (the study's baseline, always run; the study file's baseline= "
                                  "chooses another)" if label == study.baseline else "")
        raise StudyError("; ".join(f"controller{'s' if len(labels) > 1 else ''} "
                                   f"{', '.join(named(label) for label in labels)}{why}"
                                   for why, labels in refused.items()))
    return beliefs


def _belief_of(ctrl, estimator_name) -> str | None:
    """The name of the estimator a built controller plans from, if it has one that is an
    estimator (reset, update, applied); None otherwise (a controller of its own making)."""
    try:
        est = getattr(ctrl, "estimator", None)
        if all(callable(getattr(est, m, None)) for m in ("reset", "update", "applied")):
            return estimator_name(est)
    except Exception:        # an estimator property that raises: the report claims no belief
        pass
    return None


#: In the error of a pair whose process died computing it.
_DIED = "died computing this pair"
_TIMED_OUT = "TimeoutError: the closed loop took longer than"


def _died_record(study: Study, label: str, run: int, why: str) -> RunRecord:
    """The failed record of a pair whose worker process died computing it (a crash in native code)."""
    spec = study.spec(label)
    system, _ = study.problem
    x0 = run_noise(study, run, system.state_dim, system.measurement_dim).x0
    return RunRecord(label=label, key=spec.key, name=spec.name, settings=dict(spec.settings), run=run,
                     status="failed", error=why, traceback=None, steps_done=0, study=study.identity,
                     **_blank(study, system, x0))


def _task(study: Study, label: str, run: int, running: str | None = None,
          started_topic: str | None = None) -> RunRecord:
    """One (controller, run) closed loop; module-level, so that process pools and Dask workers can
    import it. ``running``: a folder where the pair is marked while it is computed (process
    pools: which pairs were in flight when a worker died). ``started_topic``: on a Dask worker
    with a run timeout, the event topic on which the pair announces where and that its closed
    loop starts (``_DaskTimeout``)."""
    stale = study.__dict__.get("stale")          # its study file was edited while it ran
    if stale:
        raise StudyError(stale)
    if running is None:
        if started_topic is not None:
            from distributed import get_worker
            from distributed.utils import sync
            _build_first(study, label)
            worker = get_worker()
            # sent and acknowledged before the closed loop starts (Worker.log_event only queues it
            # on the worker's event loop, which a hang that holds the GIL would never let run)
            sync(worker.loop, worker.scheduler.log_event, topic=started_topic,
                 msg={"label": label, "run": int(run), "worker": worker.address, "pid": os.getpid()})
            state = getattr(worker.state.tasks.get(worker.get_current_task()), "state", None)
            if state in (None, "cancelled"):
                # cancelled while it built (a study that stopped early): a cancelled Dask task
                # runs on, and a closed loop that hangs would keep this worker's thread for good
                raise RuntimeError(f"the pair ({label!r}, run {run}) was cancelled while its controller was built")
        return run_closed_loop(study, label, run)
    marker = _marker(study, label, run, running)
    # the marker names the process and, once its controller is built (not counted by a run
    # timeout), since when the closed loop runs; a crash while building is then also the pair's
    _write_marker(marker, "-")
    try:
        _build_first(study, label)
        _write_marker(marker, repr(time.monotonic()))
        return run_closed_loop(study, label, run)
    finally:
        with contextlib.suppress(FileNotFoundError):     # (a stop for its time removes it)
            os.unlink(marker)


def _build_first(study: Study, label: str) -> None:
    """Build (once per process and thread) the controller of ``label`` before its closed loop's
    clock starts: a run timeout does not count the build."""
    try:
        with _one_blas_thread():
            _controller(study, study.spec(label))
    except Exception:     # run_closed_loop records why, as a failed run
        pass


def _write_marker(path: str, started: str) -> None:
    # CLOCK_MONOTONIC, shared by the processes of a machine and not stepped by NTP
    with open(path, "w") as fh:
        fh.write(f"{os.getpid()} {started}")


# ------------------------------------------------------------------------- executors
@dataclass(frozen=True)
class StudyOutcome:
    """What ``run_study`` did, counted in (controller, run) pairs: computed now, found done,
    failed among those computed now; and whether it stopped early (``fail_fast``).
    ``retried`` of the computed ones had been stored as failed (``retry_failed``).
    ``wall_time_s``: computing the pairs; ``preflight_s``: building and checking every
    controller once before (a DP's offline build, CasADi solvers)."""

    computed: int
    skipped: int
    failed: int
    stopped_early: bool
    wall_time_s: float
    retried: int = 0
    preflight_s: float = 0.0


def _serial(study, todo, running: str, suspects: set):
    """Compute the pairs here, one after the other, each marked in ``running`` while it runs.
    A pair in ``suspects`` was in flight when an earlier serial execution died (killed, or a
    crash in native code that took this process with it): it runs alone in a child process,
    so that a crash is recorded as failed instead of ending every execution at that pair.
    Where no child can compute it (a study that does not pickle, a script without the main
    guard), it runs here as any other pair."""
    isolate = True
    for label, run in todo:
        record = None
        if (label, run) in suspects and isolate:
            try:
                record = _alone(study, (label, run), running)
            except _NoChild:
                isolate = False
        yield record if record is not None else _task(study, label, run, running)


class _NoChild(Exception):
    """A child process could not compute a pair at all (it did not start, or the study did not
    pickle): nothing is known of the pair."""


def _marker(study, label: str, run: int, running: str) -> str:
    return os.path.join(running, f"{study.spec(label).key}.r{run}")


def _in_flight(study, running: str) -> list:
    """The (label, run) pairs marked in ``running``, in run order."""
    keys = {study.spec(label).key: label for label in study.labels}
    pairs = [(keys[key], int(run)) for key, _, run in
             (name.rpartition(".r") for name in os.listdir(running)) if key in keys and run.isdigit()]
    return sorted(pairs, key=lambda p: (p[1], study.labels.index(p[0])))


def _stop_overdue(study, running: str, timeout_s: float, pairs, processes):
    """The failed records of the ``pairs`` whose closed loop has run longer than ``timeout_s``,
    after stopping (SIGKILL) the worker process computing each, looked up among the pool's
    ``processes`` ({pid: Process}) when it is stopped: a hung solver need not return to Python."""
    now, pairs = time.monotonic(), set(pairs)
    for label, run in _in_flight(study, running):
        if (label, run) not in pairs:
            continue
        marker = _marker(study, label, run, running)
        try:
            with open(marker) as fh:
                pid, started = fh.read().split()
            pid, started = int(pid), float(started)
        except (OSError, ValueError):          # finished meanwhile, not yet written, or building
            continue
        process = processes.get(pid)
        if now - started <= timeout_s or process is None:
            continue
        with contextlib.suppress(Exception):
            process.kill()                     # (a Process that has exited is not signalled)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(marker)
        yield _died_record(study, label, run, f"{_TIMED_OUT} run_timeout_s = {timeout_s:g} s (--run-timeout); "
                                              f"its worker process was stopped")


def _alone(study, pair, running: str, timeout_s: float | None = None) -> RunRecord:
    """The record of ``pair`` computed alone in a child process; failed, with why, if the child
    dies computing it. Raises ``_NoChild`` if the child never started on it."""
    try:
        pickle.dumps(study)
    except Exception as exc:          # a lambda factory of a study made in Python, say
        raise _NoChild(f"the study cannot be sent to a child process ({type(exc).__name__}: {exc})") from None
    try:
        with contextlib.closing(_pool_pass(study, [pair], 1, running, timeout_s)) as alone_pass:
            return next(alone_pass)                  # (closing: its pool shuts down here)
    except BrokenProcessPool as exc:
        if not os.path.exists(_marker(study, *pair, running)):      # it died before starting on the pair
            raise _NoChild(f"the child process died before computing the pair ({exc})") from None
        os.unlink(_marker(study, *pair, running))
        return _died_record(study, *pair, f"the worker process {_DIED} "
                                          f"(BrokenProcessPool: {exc}); a crash in native code?")


def _main_is_reimported() -> bool:
    """Whether worker processes re-import this process's ``__main__``: a user's script or ``-m``
    module (not the ``nmpc-compare`` command, whose entry script calls the CLI)."""
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if path is None:
        return False
    spec = getattr(main, "__spec__", None)
    if spec is not None and (spec.name or "").startswith("nmpc_compare"):
        return False
    return os.path.splitext(os.path.basename(path))[0] != "nmpc-compare"


_GUARD_HINT = ('put the code that calls run_study or write_report under `if __name__ == "__main__":` in '
               'the script (worker processes re-import the main script)')


def _guard_hint() -> str:
    """What to add to a start-up failure of the workers when they re-import a user's script."""
    return f"; if the script has no guard, {_GUARD_HINT}" if _main_is_reimported() else ""


def _gone(pid: int) -> bool:
    """Whether the process ``pid`` is gone (a zombie, killed but not yet reaped by its own
    parent, is gone too)."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):   # PermissionError: the pid was reused
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):      # no /proc (not Linux): os.kill is all there is
        return False


def _die_with_parent(pid: int) -> None:
    """In a pool worker on Linux: have the kernel kill it (SIGKILL) when its parent process
    ends (``PR_SET_PDEATHSIG``), which needs no Python thread: a closed loop that hangs in
    native code holding the GIL keeps ``_watch_parent``'s from ever running. A fork server's
    worker's parent is the fork server, which ends when the study's process ``pid`` does (its
    "alive" pipe at EOF) unless a worker holds that pipe too: every worker gets a copy, which
    it never uses (a fork server for its own children would be a new one), and lets go of
    here. So the study's death ends the fork server, and that ends the workers. A parent
    gone before this took effect is seen after. Does nothing where prctl cannot be called."""
    if not sys.platform.startswith("linux"):
        return
    import signal
    try:
        import ctypes
        parent = os.getppid()
        if ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0:   # 1: PR_SET_PDEATHSIG
            return
    except Exception:           # (no libc to be found, say): the watching thread is all there is
        return
    with contextlib.suppress(Exception):
        from multiprocessing import forkserver
        server = forkserver._forkserver
        fd = server._forkserver_alive_fd
        if fd is not None and server._forkserver_pid is None:     # inherited, not of a fork server it started
            server._forkserver_alive_fd = None
            os.close(fd)
    if os.getppid() != parent or _gone(pid):
        os._exit(1)


def _watch_parent(pid: int) -> None:
    """In a pool worker: exit when the study's process ``pid`` is gone (killed with SIGKILL, it
    cannot stop its workers, which would otherwise wait for work forever, holding its stdout,
    or compute a hung closed loop forever): on Linux by the kernel (``_die_with_parent``),
    elsewhere, and as well, by a thread that looks every second."""
    _die_with_parent(pid)

    def watch():
        while True:
            time.sleep(1.0)
            if _gone(pid):
                os._exit(1)
    threading.Thread(target=watch, daemon=True, name="nmpc-compare-parent-watch").start()


def _pool(study, todo, workers, running: str, timeout_s: float | None = None):
    """Yield the pairs' records from a pool of ``workers`` processes. When a worker dies (a crash
    in native code), the pairs it and the others were computing are run again one at a time in
    a pool of their own: the one that kills its worker again is recorded as failed, with why;
    the study goes on with the rest in a new pool. A pair computed for longer than
    ``timeout_s`` is recorded as failed and its worker stopped (which breaks the pool: the
    others in flight are then run again as after a crash)."""
    left = dict.fromkeys(todo)                   # ordered
    while left:
        stopped = False                          # a worker stopped for its time broke the pass
        try:
            for record in _pool_pass(study, list(left), workers, running, timeout_s):
                stopped = stopped or (record.error or "").startswith(_TIMED_OUT)
                # (a pair stopped for its time that returned just then comes twice: the first counts)
                if left.pop((record.label, record.run), False) is None:
                    yield record
        except BrokenProcessPool as exc:
            in_flight = [pair for pair in _in_flight(study, running) if pair in left]
            if not in_flight and stopped:         # only the stopped one was in flight: go on
                continue
            if not in_flight:       # died before computing anything: a start-up problem
                raise BrokenProcessPool(f"a worker process of the study died ({exc}){_guard_hint()}") from exc
            for pair in in_flight:
                try:
                    record = _alone(study, pair, running, timeout_s)
                except _NoChild as alone:
                    raise BrokenProcessPool(f"a worker process of the study died ({alone}){_guard_hint()}") from exc
                del left[pair]
                yield record


def _check_sendable(study: Study) -> None:
    """Refuse, before any pair starts, a study the worker processes cannot be sent: a lambda or
    closure as the system or reward factory of a study made in a script (a study file's are
    sent by its path)."""
    import pickle
    try:
        pickle.dumps(study)
    except (pickle.PicklingError, AttributeError, TypeError) as exc:
        raise StudyError(f"the study cannot be sent to the worker processes ({type(exc).__name__}: {exc}): give "
                         f"its system and reward as module-level functions (or a functools.partial of one), "
                         f"not a lambda or a function defined inside another; or run it with workers=1") from None


def start_pool(ctx, workers: int, submit_all) -> tuple:
    """(executor, futures, held): a ProcessPoolExecutor of ``workers`` forkserver processes
    (``ctx``, a "forkserver" context: ``_die_with_parent`` relies on the fork server being the
    workers' parent; with "fork" or "spawn" the parent-death signal would follow the thread
    that started each worker) given its tasks by ``submit_all(executor) -> futures`` with SIGINT and SIGTERM
    held back (``hold_signals``). The caller releases them (``release_signals(held)``) inside
    the ``with executor`` block, where leaving early stops its workers."""
    held = hold_signals()
    try:
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_watch_parent,
                                 initargs=(os.getpid(),))
        return ex, submit_all(ex), held
    except BaseException:
        release_signals(held)
        raise


def _pool_pass(study, todo, workers, running: str, timeout_s: float | None = None):
    # A fork server imports the package (CasADi, scipy) once; each worker forks from it ready.
    # (Plain fork would copy this process's threads' locks; spawn would re-import per worker.)
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["nmpc_compare.study.execution", "nmpc_compare.controllers", "baselines"])
    for label, run in todo:        # its pairs' markers of a pass that broke (no one else's)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(_marker(study, label, run, running))
    ex, pending, held = start_pool(ctx, workers, lambda ex: {ex.submit(_task, study, label, run, running)
                                                             for label, run in todo})
    with ex:
        try:
            release_signals(held)        # a Ctrl-C or SIGTERM held back arrives here, inside the try
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED,
                                         timeout=None if timeout_s is None else min(1.0, timeout_s / 4))
                for fut in finished:
                    yield fut.result()
                if timeout_s is not None:
                    yield from _stop_overdue(study, running, timeout_s, todo,
                                             getattr(ex, "_processes", None) or {})
        finally:
            if pending:
                # Left early (--fail-fast, an error, Ctrl-C, SIGTERM, which reaches this process
                # only): stop the workers, or leaving the pool would wait for the pairs in
                # flight, forever for a hung one (they are not finished: nothing stored is
                # lost). Cancel none: the executor's thread fails them as its pool breaks, and
                # one it found cancelled raised InvalidStateError there (CPython 3.11's
                # terminate_broken), a traceback on stderr and workers left running.
                for proc in list((getattr(ex, "_processes", None) or {}).values()):
                    with contextlib.suppress(Exception):
                        proc.kill()


#: Seconds to wait for a Dask scheduler to answer (the handshake gets half as long again).
CONNECT_TIMEOUT_S = 20


def _connect(address):
    """(client, owned): a ``distributed.Client`` for ``address`` (or the given client)."""
    try:
        from distributed import Client
    except ImportError:  # pragma: no cover - optional dependency
        raise StudyError("--scheduler needs dask.distributed: pip install '.[dist]' in a clone of "
                         "nmpc-compare, or the dask[distributed] package") from None
    if isinstance(address, Client):
        return address, False
    if hasattr(address, "scheduler_address"):            # a cluster object (LocalCluster, ...)
        address = address.scheduler_address
    if not isinstance(address, str):
        raise TypeError(f"scheduler must be a Dask scheduler address (str), a cluster or a distributed.Client, "
                        f"got {type(address).__name__}")
    # in a thread: against something that accepts the connection but is no scheduler (the
    # dashboard's port, any HTTP server) the handshake waits forever, whatever the timeout
    box: dict = {}

    def connect():
        try:
            box["client"] = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
        except BaseException as exc:     # handed to the caller
            box["error"] = exc
    thread = threading.Thread(target=connect, daemon=True, name="nmpc-compare-dask-connect")
    thread.start()
    thread.join(1.5 * CONNECT_TIMEOUT_S)
    if thread.is_alive():
        raise StudyError(f"no Dask scheduler answered at {address!r} (--scheduler) within {1.5 * CONNECT_TIMEOUT_S:g} s: "
                         f"something accepted the connection but did not speak Dask's protocol (the "
                         f"dashboard's port instead of the scheduler's?)")
    exc = box.get("error")
    if isinstance(exc, (OSError, TimeoutError, ValueError)):   # ValueError: a malformed address
        raise StudyError(f"cannot connect to the Dask scheduler (--scheduler) at {address!r}: {exc}") from None
    if isinstance(exc, Exception):   # an answer Dask could not read: an HTTP server's 400 read as a
        raise StudyError(            # frame length of exabytes (MemoryError), say
            f"no Dask scheduler at {address!r} (--scheduler): something answered there, but not in Dask's "
            f"protocol ({type(exc).__name__}: {str(exc)[:200]}); is it a web server, a proxy or the "
            f"dashboard's port instead of the scheduler's?") from None
    if exc is not None:
        raise exc
    return box["client"], True


class _DaskTimeout:
    """Stops the pairs a Dask cluster computes for longer than ``timeout_s``. Each pair's task
    announces, once its controller is built (not counted), on which worker its closed loop
    starts: an event on a topic of this execution's own, sent before the loop starts (a hang
    that holds the GIL cannot keep it back) and timed here when it arrives. A pair still
    unfinished ``timeout_s`` later is cancelled, so that the scheduler does not compute it
    again, and its worker process is killed by its nanny, which starts a new one (a hung solver
    need not return to Python); the other pairs that worker was computing are computed again by
    the scheduler, as after a crash. A study that stops early (``close``) stops the workers of
    the pairs whose closed loops run, as the local pool does: a hung one would keep its
    worker's thread for good."""

    @staticmethod
    def check_nannies(client) -> None:
        """Refuse a cluster with workers that no nanny can stop and start again."""
        workers = client.scheduler_info()["workers"]
        without = sorted(addr for addr, info in workers.items() if not info.get("nanny"))
        if without:
            raise StudyError(f"run_timeout_s (--run-timeout) on Dask stops a pair by having the nanny of its "
                             f"worker kill the worker process and start a new one, and {len(without)} of the "
                             f"cluster's {len(workers)} workers {'has' if len(without) == 1 else 'have'} none "
                             f"(e.g. {without[0]}: started with --no-nanny, or a LocalCluster with "
                             f"processes=False): start the workers with a nanny, or leave out the timeout")

    def __init__(self, client, study: Study, timeout_s: float):
        self.client, self.study, self.timeout_s = client, study, float(timeout_s)
        self.topic = f"nmpc-compare-started-{uuid.uuid4().hex}"
        # (label, run) -> (monotonic time of the announcement, worker address, its process id)
        self._started: dict = {}
        self._lock = threading.Lock()       # (the announcements arrive in the client's thread)
        self.stopped: dict = {}             # (label, run) -> its failed record, once stopped
        self.current: dict = {}             # (label, run) -> its latest future, until its record is taken
        self._checked = time.monotonic()
        started, lock = self._started, self._lock

        def announced(event) -> None:       # (holds no reference to this object or the futures)
            msg = event[1]
            with lock:
                started[(msg["label"], int(msg["run"]))] = (time.monotonic(), msg["worker"], msg["pid"])
        client.subscribe_topic(self.topic, announced)

    def taken(self, pair) -> None:
        """The record of ``pair`` was taken: forget it (and let its result go)."""
        with self._lock:
            self._started.pop(pair, None)
        self.current.pop(pair, None)

    def _worker_pid(self, worker: str, known) -> object:
        """The process id of ``worker``'s current process, from its nanny: None if it is not
        among the ``known`` worker addresses any more, ``_UNKNOWN`` if its nanny did not answer."""
        if worker not in known:
            return None
        try:
            return next(iter(self.client.run(_nanny_worker_pid, workers=[worker], nanny=True).values()), None)
        except Exception:          # (asked again at the next check)
            return _UNKNOWN

    def _forget(self, pair, entry) -> None:
        with self._lock:                    # not a newer announcement of the pair
            if self._started.get(pair) == entry:
                del self._started[pair]

    def close(self, early: bool) -> None:
        """Unsubscribe; if the study stops ``early`` (its futures cancelled first, so that none
        is computed again), stop the worker processes whose pairs announced their closed loops:
        a cancelled Dask task runs on, and a hung one would keep its worker's thread for good."""
        try:
            if early and self.client.status == "running":      # (not with the scheduler lost)
                with self._lock:
                    running = {(worker, pid) for _, worker, pid in self._started.values()}
                for worker, pid in sorted(running):
                    with contextlib.suppress(Exception):       # gone meanwhile, say
                        self.client.run(_kill_worker_process, pid, workers=[worker], nanny=True)
        finally:
            with contextlib.suppress(Exception):    # (the scheduler may be gone)
                self.client.unsubscribe_topic(self.topic)
            with self._lock:
                self._started.clear()
            self.current.clear()
            self.stopped.clear()

    def check(self) -> None:
        """Stop the pairs overdue (looked at once every min(1, timeout_s / 4) s at most)."""
        from distributed.comm.core import CommClosedError
        if time.monotonic() - self._checked < min(1.0, self.timeout_s / 4):
            return
        now = time.monotonic()
        with self._lock:
            late = [(pair, entry) for pair, entry in self._started.items() if now - entry[0] > self.timeout_s]
        try:
            self._stop(late, why=f"{_TIMED_OUT} run_timeout_s = {self.timeout_s:g} s (--run-timeout)")
        except (CommClosedError, TimeoutError, OSError) as exc:
            raise StudyError(_lost_connection(exc)) from None
        self._checked = time.monotonic()

    def _stop(self, pairs, why: str | None) -> None:
        """Stop the ``pairs`` ([(pair, announcement)]) still computed where they announced: cancel
        each, and have its worker's nanny kill the worker process; with ``why``, record each as
        failed with it."""
        if not pairs:
            return
        processing = self.client.processing()     # (of the workers there: one may have died meanwhile)
        known, pids = set(self.client.scheduler_info()["workers"]), {}
        by_worker: dict = {}
        for pair, entry in pairs:
            _, worker, pid = entry
            fut = self.current.get(pair)
            # finished meanwhile, or taken away when its worker died (computed again elsewhere,
            # or by a new worker process at the same address, it announces its new start)
            if fut is None or fut.done() or fut.key not in processing.get(worker, ()):
                self._forget(pair, entry)
                continue
            if worker not in pids:           # (one question per worker, however many pairs it has)
                pids[worker] = self._worker_pid(worker, known)
            now_pid = pids[worker]
            if now_pid is _UNKNOWN:
                continue
            if now_pid != pid:
                self._forget(pair, entry)
            else:
                by_worker.setdefault(worker, []).append((pair, fut, pid))
        for worker, stopping in by_worker.items():
            self.client.cancel([fut for _, fut, _ in stopping])       # first: not to be computed again
            try:      # by its nanny: a worker whose hung solver holds the GIL cannot answer
                self.client.run(_kill_worker_process, stopping[0][2], workers=[worker], nanny=True)
                how = "its Dask worker process was stopped"
            except Exception as exc:           # gone meanwhile, say
                how = f"stopping its Dask worker {worker} failed ({type(exc).__name__}: {' '.join(str(exc).split())})"
            if why is not None:
                for (label, run), _, _ in stopping:
                    self.stopped[(label, run)] = _died_record(self.study, label, run, f"{why}; {how}")


#: ``_DaskTimeout._worker_pid`` when a nanny did not answer.
_UNKNOWN = object()


def _lost_connection(exc: BaseException) -> str:
    why = " ".join(str(exc).split())            # one line
    return (f"lost the connection to the Dask scheduler ({type(exc).__name__}: {why}); "
            f"the runs stored so far are kept: re-run the same command to continue")


def _nanny_worker_pid(dask_worker=None):
    """Run by ``client.run(nanny=True)`` in a Dask nanny: the process id of its worker."""
    process = getattr(getattr(dask_worker, "process", None), "process", None)
    return None if process is None else process.pid


def _kill_worker_process(pid: int, dask_worker=None):
    """Run by ``client.run(nanny=True)`` in a Dask nanny: SIGKILL its worker process if it is
    still ``pid``; the nanny then starts a new one (a new worker joins)."""
    import signal
    if _nanny_worker_pid(dask_worker) == pid:
        os.kill(pid, signal.SIGKILL)


def _dask(study, todo, client, fail_fast: bool = False, timeout_s: float | None = None):
    """Records of the pairs in ``todo`` computed on a Dask cluster, as they finish.

    A pair whose workers die (``KilledWorker``, once the scheduler's allowed failures are used
    up) may be innocent: the scheduler also counts a death against the pairs queued on that
    worker. So those pairs are computed again one at a time, as the local pool does; a pair
    whose workers die alone is recorded as failed, with why. With ``fail_fast`` a suspect is
    computed again at once (not after the others), so that a study stops at its first crash.
    With ``timeout_s``, a pair computed for longer is recorded as failed and its worker
    stopped (``_DaskTimeout``). A pair's future is let go once its record is taken: a worker
    lost later takes no finished result with it (which the scheduler would compute again).
    Results are collected in the background (``fetch``): a worker that cannot hand one over (its
    next pair hangs holding the GIL, and its event loop with it) does not hold up the timeout's
    checks; the results the client gathers in one request with its (from other workers, too)
    are late by at most the timeout, after which it is stopped and what it held is computed
    again. (Without a timeout such a hang is waited for, as the local pool waits.)"""
    from distributed import KilledWorker, as_completed
    from distributed.comm.core import CommClosedError
    futures = {}                                   # the futures whose records are not yet taken
    watch = None if timeout_s is None else _DaskTimeout(client, study, timeout_s)
    quiet = _RescheduledGather()
    logging.getLogger("distributed.client").addFilter(quiet)

    def submit(label, run):
        fut = client.submit(_task, study, label, run, None, None if watch is None else watch.topic, pure=False)
        futures[fut] = (label, run)
        if watch is not None:
            watch.current[(label, run)] = fut
        return fut

    def fetch(fut):
        """Start collecting the result of the finished ``fut`` in the client's event loop: a
        concurrent future. Never waited for here: a worker that holds the result may not
        answer (a hang of its next pair that holds the GIL); stopped for its time (``watch``),
        the scheduler computes the result again elsewhere and the collection goes on there."""
        return asyncio.run_coroutine_threadsafe(client.gather(fut, asynchronous=True), client.loop.asyncio_loop)

    def finished(futs):
        """(future, its collected result: a done concurrent future) of the ``futs``, as each's
        result is collected, stopping the overdue pairs meanwhile (with ``watch``)."""
        ac, fetching = as_completed(futs), {}
        try:
            while fetching or not ac.is_empty():
                for fut in ac.next_batch(block=False) if ac.has_ready() else ():
                    fetching[fut] = fetch(fut)
                collected = [fut for fut, got in fetching.items() if got.done()]
                for fut in collected:
                    yield fut, fetching.pop(fut)
                if not collected:
                    time.sleep(0.05)
                if watch is not None:
                    watch.check()
        finally:
            for got in fetching.values():          # (left early: collected by no one)
                got.cancel()

    def outcome(fut, got, alone: bool):
        """(pair, its record: None for a suspect), from ``got``, its collected result."""
        pair = futures.pop(fut)
        try:
            if watch is not None and pair in watch.stopped:
                return pair, watch.stopped.pop(pair)
            try:
                return pair, got.result()
            except KilledWorker as exc:   # its workers died computing it, as often as the scheduler allows
                if not alone:
                    return pair, None
                return pair, _died_record(study, *pair, f"the Dask workers {_DIED} "
                                                        f"(KilledWorker: {exc}); a crash in native code?")
            except (CommClosedError, TimeoutError, CancelledError, OSError) as exc:   # Cancelled: "scheduler-connection-lost";
                # OSError: the gather still connecting when the scheduler went ("Timed out trying to connect")
                raise StudyError(_lost_connection(exc)) from None
        finally:
            if watch is not None:
                watch.taken(pair)
            fut.release()

    def alone(label, run):
        fut = submit(label, run)
        for _, got in finished([fut]):
            pass
        return outcome(fut, got, alone=True)[1]

    early = True
    try:
        suspects = []
        for fut, got in finished([submit(label, run) for label, run in todo]):
            pair, record = outcome(fut, got, alone=False)
            if record is not None:
                yield record
            elif fail_fast:
                yield alone(*pair)
            else:
                suspects.append(pair)
        for label, run in suspects:
            yield alone(label, run)
        early = False
    finally:
        try:
            try:
                client.cancel([f for f in futures if not f.done()])    # first: none starts again
            except (CommClosedError, TimeoutError, OSError):  # the scheduler is gone: nothing to cancel there
                pass
            if watch is not None:
                watch.close(early)
        finally:
            logging.getLogger("distributed.client").removeFilter(quiet)


class _RescheduledGather(logging.Filter):
    """Drops the client's warning that it could not collect a result and has it computed
    again: the result was on a worker stopped for its time (``_dask``'s ``fetch``), and the
    study goes on with it computed elsewhere."""

    def filter(self, record):
        return not str(record.msg).startswith("Couldn't gather")


def run_study(study: Study, out, *, workers: int | None = None, scheduler=None, fail_fast: bool = False,
              retry_failed: bool = False, progress: bool = False, command: str | None = None,
              run_timeout_s: float | None = None) -> StudyOutcome:
    """Run every (controller, run) of ``study`` not yet stored in ``out``; store each as it finishes.

    workers : local processes (default: the number of CPUs). 1 runs the pairs in this process,
        except one that was in flight when an earlier execution died, or that is retried after
        its process died: it runs in a child process, so that a crash is recorded as failed.
    scheduler : a Dask scheduler address (or a ``distributed.Client``); overrides ``workers``.
    fail_fast : stop at the first failed run (the others stay stored).
    retry_failed : compute the runs stored as failed again (a failed run is otherwise final);
        each one's new record replaces the old. A run is computed from its own random numbers,
        so a retry that succeeds gives what an uninterrupted study would have stored.
    progress : a tqdm bar on stderr.
    command : the command line, kept in the manifest for the report.
    run_timeout_s : seconds a (controller, run) closed loop may take (its controller's build,
        once per process, not counted); one that takes longer is recorded as failed
        ("TimeoutError: ...") and its worker process stopped, and the study goes on. With it,
        workers=1 computes in one child process instead of this one. On Dask the pair's worker
        process is killed by its nanny, which starts a new one (workers without a nanny are
        refused); the other pairs it was computing are computed again.

    ``study`` is a ``Study`` (``load_experiment`` reads one from a name or a file) and ``out``
    a path. Worker processes re-import the main script, so a script calling this with more
    than one worker needs ``if __name__ == "__main__":`` (without it, this raises in the worker).
    """
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        # this is a worker process importing the main script again, which calls run_study again
        raise RuntimeError(f"run_study was called while a worker process was starting: {_GUARD_HINT}")
    if not isinstance(study, Study):
        hint = f" (load it with load_experiment({study!r}))" if isinstance(study, (str, os.PathLike)) else ""
        raise TypeError(f"study must be a Study, got {type(study).__name__}{hint}")
    if not isinstance(out, (str, os.PathLike)):
        raise TypeError(f"out must be the path of the output directory (str or os.PathLike), got {out!r}")
    check_controllers(study)
    system, _ = study.problem
    if study.initial.dim != system.state_dim:
        raise StudyError(f"the initial distribution has dimension {study.initial.dim} "
                         f"but the system's state has {system.state_dim}")
    if workers is None:
        workers = os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise StudyError(f"workers must be a positive integer, got {workers!r}")
    if run_timeout_s is not None:
        if isinstance(run_timeout_s, bool) or not isinstance(run_timeout_s, (int, float, np.integer, np.floating)) \
                or not math.isfinite(run_timeout_s) or run_timeout_s <= 0:
            raise StudyError(f"run_timeout_s must be a positive number of seconds, got {run_timeout_s!r}")
    client, own_client = _connect(scheduler) if scheduler is not None else (None, False)
    try:
        if client is not None and run_timeout_s is not None:
            _DaskTimeout.check_nannies(client)
        return _execute(study, out, workers=workers, client=client, fail_fast=fail_fast,
                        retry_failed=bool(retry_failed), progress=progress, command=command,
                        timeout_s=None if run_timeout_s is None else float(run_timeout_s))
    finally:
        if own_client:
            with _quiet_cancelled_reconnect():
                client.close()


class _CancelledReconnect(logging.Filter):
    """Drops the client's log of its reconnection attempt being cancelled: closing a client
    whose scheduler died logs that CancelledError's traceback at ERROR, after which the study
    names the lost connection in one line itself."""

    def filter(self, record):
        return not (record.exc_info and record.exc_info[0] is not None
                    and issubclass(record.exc_info[0], asyncio.CancelledError))


@contextlib.contextmanager
def _quiet_cancelled_reconnect():
    log, quiet = logging.getLogger("distributed.client"), _CancelledReconnect()
    log.addFilter(quiet)
    try:
        yield
    finally:
        log.removeFilter(quiet)


def _execute(study, out, *, workers, client, fail_fast, retry_failed, progress, command, timeout_s) -> StudyOutcome:
    t0 = time.perf_counter()
    beliefs = preflight(study)
    built = time.perf_counter() - t0
    store = ResultStore(out)
    with store.lock():
        outcome = _execute_locked(study, store, workers=workers, client=client, fail_fast=fail_fast,
                                  retry_failed=retry_failed, progress=progress, command=command,
                                  timeout_s=timeout_s, beliefs=beliefs)
    return dataclasses.replace(outcome, preflight_s=built)


def _to_do(study, store, retry_failed: bool) -> tuple[list, dict]:
    """The (label, run) pairs to compute, in run order; and {pair: stored error} of those stored
    as failed (computed again with ``retry_failed``)."""
    todo, again = [], {}
    for r in range(study.runs):
        for label in study.labels:
            key = study.spec(label).key
            if not store.has(key, r):
                todo.append((label, r))
            elif retry_failed:
                stored = store.read(key, r)
                if not stored.ok:
                    todo.append((label, r))
                    again[(label, r)] = stored.error or ""
    return todo, again


class _SettingFiles:
    """The content the manifest records of the files the controllers' settings name (saved DP
    value functions), against which each record's ``setting_contents``, the files as its
    worker's controller read them, is checked before it is stored: a file saved with other
    values while the study runs (then read anew by a worker), or another file at the same path
    on a Dask worker's machine, would have runs of other values stored under a manifest that
    records these."""

    def __init__(self, study: Study, store: ResultStore):
        constants = store.manifest().get("constants", {})
        self.recorded = {spec.key: {name: value for name, value in constants.get(spec.key, {}).items()
                                    if name.startswith(_CONTENT + " ")}
                         for spec in study.controllers if spec.files_signature()}

    def check(self, record: RunRecord) -> None:
        read = record.setting_contents
        if read is None or record.key not in self.recorded or read == self.recorded[record.key]:
            return
        entries = {f"{_CONTENT} {k!r}": f"{k} = {v!r}" for k, v in dict(record.settings).items()}
        named = ", ".join(entries.get(name, name) for name in sorted(read))
        raise StudyError(
            f"run {record.run} of controller {record.label!r} was computed with files its settings name "
            f"({named}; read as {', '.join(str(v) for _, v in sorted(read.items()))}) whose values are not "
            f"those the study recorded at its start ({', '.join(sorted(self.recorded[record.key].values()))}): "
            f"the file was saved again (or removed) while the study ran, or a Dask worker's machine holds "
            f"another file at that path; the runs stored before are kept, this one is not: restore the "
            f"file, or save the new one under another path and run that study into another --out")


def _execute_locked(study, store, *, workers, client, fail_fast, retry_failed, progress, command,
                    timeout_s=None, beliefs=None) -> StudyOutcome:
    store.open(study, command, check=lambda: _check_stored_runs_replay(study, store), beliefs=beliefs)
    files = _SettingFiles(study, store)          # the contents the manifest records
    todo, again = _to_do(study, store, retry_failed)
    skipped = study.runs * len(study.labels) - len(todo)
    t0 = time.perf_counter()
    if not todo:
        source: Iterable = iter(())
    elif client is not None:
        source = _dask(study, todo, client, fail_fast, timeout_s)
    else:
        running = os.path.join(store.root, ".running")
        os.makedirs(running, exist_ok=True)
        if workers == 1 and timeout_s is None:   # here, in this process (a debugger sees it); suspects in a child
            died = {pair for pair, error in again.items() if _DIED in error}
            source = _serial(study, todo, running, set(_in_flight(study, running)) | died)
        else:                 # child processes, even for one pair: a crash never ends the study
            _check_sendable(study)
            source = _pool(study, todo, int(min(workers, len(todo))), running, timeout_s)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(todo), file=sys.stderr, unit="pair", desc=f"{study.experiment} (controller, run)",
                   dynamic_ncols=True)
    computed = failed = retried = 0
    stopped = False
    try:
        for record in source:
            files.check(record)
            store.write(record)
            computed += 1
            retried += (record.label, record.run) in again
            if bar is not None:
                bar.update(1)
            if record.status != "ok":
                failed += 1
                if bar is not None:
                    bar.set_postfix(failed=failed)
                if fail_fast:
                    stopped = True
                    break
    finally:
        if hasattr(source, "close"):
            source.close()
        if bar is not None:
            bar.close()
    return StudyOutcome(computed=computed, skipped=skipped, failed=failed, stopped_early=stopped,
                        wall_time_s=time.perf_counter() - t0, retried=retried)
