"""The ``nmpc-compare`` command.

    nmpc-compare run EXPERIMENT [--runs R] [--steps T] [--seed S] [--workers W]
                     [--scheduler ADDRESS] [--controllers a,b,...] [--out DIR] [--fail-fast]
                     [--retry-failed] [--run-timeout SECONDS] [--no-progress]
    nmpc-compare report DIR [--to OUT]
    nmpc-compare list
    nmpc-compare bench [--quick] [--json FILE]
    nmpc-compare accuracy EXPERIMENT [--beliefs B] [--samples S] [--controller LABEL] [--seed S] [--time K] [--json FILE]

EXPERIMENT is a registered name (``nmpc-compare list``) or the path of a Python file that
defines a module-level ``study`` or ``make_study()``. Bad arguments exit with status 2 and
one line on stderr; a study stopped by ``--fail-fast`` exits with status 1, and so does a
command that runs out of memory (one line too).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shlex
import sys
import time

__all__ = ["main"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):          # one line, no usage dump
        raise _UsageError(message) from None     # (argparse raises it handling its own error)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _at_most(most: int, constant: str):
    """An argparse type: a positive integer of at most ``most`` (the study's ``constant``)."""
    def parse(text: str) -> int:
        value = _positive(text)
        if value > most:
            raise argparse.ArgumentTypeError(f"expected at most {most:.0e} ({constant}), got {value}")
        return value
    return parse


def _nonnegative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text}")
    return value


def _directory(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError(f"expected the path of a directory, got {text!r}")
    return text


def _json_file(text: str) -> str:
    from .bench import check_json_path
    try:
        check_json_path(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nmpc-compare", description="Stochastic NMPC comparisons: run studies and report them.")
    from . import __version__
    p.add_argument("--version", action="version", version=f"nmpc-compare {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="run a study (skipping the runs already stored in --out) and report it")
    r.add_argument("experiment", help="registered experiment name or path of a Python file defining a study")
    # the study's MAX_RUNS and MAX_STEPS, written out: importing them would load numpy for --help
    # (tests/test_cli_errors.py checks that they agree)
    r.add_argument("--runs", type=_at_most(1_000_000, "MAX_RUNS"), help="number of Monte Carlo runs R (default: the study's)")
    r.add_argument("--steps", type=_at_most(1_000_000, "MAX_STEPS"), help="steps per run T (default: the study's)")
    r.add_argument("--seed", type=_nonnegative, help="the study's seed (default: the study's)")
    r.add_argument("--workers", type=_positive, default=None,
                   help="local worker processes (default: number of CPUs)")
    r.add_argument("--scheduler", default=None, help="Dask scheduler address (tcp://host:port)")
    r.add_argument("--controllers", default=None,
                   help="comma-separated controller labels or registered names (the baseline is always included)")
    r.add_argument("--out", default=None, type=_directory, help="output directory (default: out/<experiment>)")
    r.add_argument("--fail-fast", action="store_true", help="stop at the first failed run")
    r.add_argument("--retry-failed", action="store_true",
                   help="compute the runs stored as failed again (otherwise a failed run is kept)")
    r.add_argument("--run-timeout", type=_positive_seconds, default=None, metavar="SECONDS",
                   help="record a (controller, run) closed loop that takes longer as failed and stop its "
                        "worker process (with --workers 1 the pairs then run in a child; on Dask its "
                        "nanny starts a new worker)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep = sub.add_parser("report", help="rebuild the report from the stored results in DIR")
    rep.add_argument("dir", type=_directory, help="an output directory of `nmpc-compare run`")
    rep.add_argument("--to", type=_directory, default=None,
                     help="write the report into this directory instead, leaving DIR as it is "
                          "(e.g. read-only storage)")
    sub.add_parser("list", help="list the registered experiments and controllers")
    b = sub.add_parser("bench", help="measure step times, horizon scaling, accuracy and study wall time")
    b.add_argument("--quick", action="store_true", help="fewer repetitions, no study wall time")
    b.add_argument("--json", default=None, type=_json_file, help="also write the figures to this JSON file")
    a = sub.add_parser("accuracy", help="the tree search's closed form against Monte Carlo, from the "
                                        "beliefs a study's runs start from (or hold at --time K)")
    a.add_argument("experiment", help="registered experiment name or path of a Python file defining a study")
    a.add_argument("--beliefs", type=_positive, default=None, metavar="B",
                   help="score the beliefs of runs 0..B-1 (default: 20, or the study's runs if fewer)")
    a.add_argument("--samples", type=_positive, default=20000, help="Monte Carlo samples per belief (default: 20000)")
    a.add_argument("--controller", default=None,
                   help="label of one of the study's stochastic-tree controllers (default: the first, "
                        "or the defaults)")
    a.add_argument("--seed", type=_nonnegative, default=0, help="seed of the Monte Carlo samples (default: 0)")
    a.add_argument("--time", type=_nonnegative, default=0, metavar="K",
                   help="the beliefs the tree search holds at step K of each run's closed loop (K steps from "
                        "the run's initial state with its noise, then the measurement y_K), scored on the "
                        "plans of time K; 0 .. the study's steps - 1 (default: 0, the first measurements)")
    a.add_argument("--json", default=None, type=_json_file, help="also write the figures to this JSON file")
    return p


def _select_controllers(study, text: str):
    from .interface import controller_names
    from .study import ControllerSpec, StudyError
    wanted = [w.strip() for w in text.split(",") if w.strip()]
    if not wanted:
        raise StudyError("--controllers names no controller")
    known = set(controller_names())
    chosen = []
    for w in wanted:
        spec = next((s for s in study.controllers if s.label == w), None)
        if spec is None:
            if w not in known:
                from .interface import _load_builtin
                shadowed = _load_builtin()
                raise StudyError(f"unknown controller {w!r}: neither a label of the study's controllers "
                                 f"({', '.join(study.labels)}) nor a registered name "
                                 f"({', '.join(sorted(known))})" + (f"; {shadowed}" if shadowed else ""))
            spec = ControllerSpec(w)
        if spec.label not in [c.label for c in chosen]:
            chosen.append(spec)
    if study.baseline not in [c.label for c in chosen]:
        chosen.insert(0, study.spec(study.baseline))
    return tuple(chosen)


def _run(args) -> int:
    from .study import load_experiment, run_study, write_report
    study = load_experiment(args.experiment)
    changes = {k: getattr(args, k) for k in ("runs", "steps", "seed") if getattr(args, k) is not None}
    if args.controllers is not None:
        changes["controllers"] = _select_controllers(study, args.controllers)
    if changes:
        study = study.replace(**changes)
    out = args.out if args.out is not None else os.path.join("out", study.experiment)
    command = "nmpc-compare " + " ".join(shlex.quote(a) for a in args.argv)
    cpus = os.cpu_count() or 1
    if args.scheduler is None and args.workers is not None and args.workers > cpus:
        # allowed (the results do not depend on it), but each worker builds its controllers
        print(f"nmpc-compare: note: --workers {args.workers} is more than this machine's {cpus} "
              f"CPU{'s' if cpus != 1 else ''}; the pairs "
              f"run no faster than with {cpus}, and every worker builds its controllers", file=sys.stderr)
    outcome = run_study(study, out, workers=args.workers, scheduler=args.scheduler,
                        fail_fast=args.fail_fast, retry_failed=args.retry_failed,
                        progress=not args.no_progress, command=command, run_timeout_s=args.run_timeout)
    # the figures in the local pool's processes too (its fork server is up after a study ran)
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    drew_here = args.scheduler or outcome.computed < 2 or workers < 2
    started = time.perf_counter()
    stats = write_report(out, study=study, workers=1 if drew_here else workers)
    report_s = time.perf_counter() - started        # statistics and figures, after the runs
    total = study.runs * len(study.controllers)
    # counted as the progress bar counts: one closed loop of one controller in one run
    again = f" ({outcome.retried} of them stored as failed before)" if outcome.retried else ""
    print(f"{study.experiment}: {outcome.computed} (controller, run) pairs computed{again}, "
          f"{outcome.skipped} already stored, "
          f"{outcome.failed} failed now, in {outcome.wall_time_s:.1f} s"
          + (f" (after {outcome.preflight_s:.1f} s building and checking the controllers)"
             if outcome.preflight_s >= 1.0 else "")
          + (f"; report, written in {report_s:.1f} s" if report_s >= 1.0 else "; report")
          + f": {os.path.join(out, 'report.md')}",
          file=sys.stderr)
    for line in summary_lines(stats, study.runs):
        print(line, file=sys.stderr)
    if any(c.n_failed for c in stats.controllers) and not args.retry_failed:
        print("  failed runs are kept as they are; --retry-failed computes them again", file=sys.stderr)
    if outcome.stopped_early:
        print(f"nmpc-compare: stopped at the first failed run (--fail-fast); "
              f"{total - outcome.skipped - outcome.computed} (controller, run) pairs not computed",
              file=sys.stderr)
        return 1
    return 0


def summary_lines(stats, runs: int) -> list:
    """The closing lines of ``run``: per controller its mean, its normalised mean (on the runs
    it and the baseline both completed, said when those are fewer than ``runs``) and its
    failures, with the first failure's message."""
    from .study.report import reward_decimals
    decimals = reward_decimals(stats)
    pairs = {p.a: p.n_pairs for p in stats.comparisons}
    lines = [f"  {'controller':<20} average step reward, normalised to the baseline, failed runs"]
    for c in stats.controllers:
        norm = f"{100 * c.normalized:6.1f} %" if math.isfinite(c.normalized) else "     – "
        if pairs.get(c.label, runs) < runs and math.isfinite(c.normalized):
            # the ratio is on the runs both completed, the mean on this controller's own
            norm += f" (on the {pairs[c.label]} runs paired with the baseline)"
        missing = f", {c.n_missing} not computed" if c.n_missing else ""
        mean = f"{c.mean_reward:.{decimals}f}" if math.isfinite(c.mean_reward) else "–"
        lines.append(f"  {c.label:<20} mean {mean}  {norm}  failed {c.n_failed}/{runs}{missing}")
        if c.first_error:
            lines.append(f"  {'':<20} first failure: {c.first_error}")
    return lines


def _report(args) -> int:
    from .study import write_report
    write_report(args.dir, to=args.to)
    print(os.path.join(args.dir if args.to is None else args.to, "report.md"))
    return 0


def _first_line(doc) -> str:
    lines = (doc or "").strip().splitlines()
    return lines[0].strip() if lines else ""


def _setting_text(name: str, key: str, default) -> str:
    """"key=default" as `list` shows it; estimator=None with the estimator it stands for."""
    from .interface import ESTIMATOR_BELIEFS, estimator_of
    text = f"{key}={default!r}"
    if key == "estimator" and default is None:
        belief = ESTIMATOR_BELIEFS.get(estimator_of(name, {}))
        if belief:
            text += f" ({belief})"
    return text


def _list(args) -> int:
    import importlib

    from .interface import _REGISTRY, controller_names, controller_settings
    from .study import experiment_names
    from .study.loading import _registered
    print("experiments:")
    for name in experiment_names():      # with the first line of the module's docstring
        try:
            what = _first_line(importlib.import_module(_registered()[name]).__doc__)
        except Exception as exc:         # listed all the same; running it says more
            what = f"(cannot be imported: {type(exc).__name__}: {exc})"
        print(f"  {name}" + (f": {what}" if what else ""))
    print("controllers:")
    from .interface import _load_builtin
    shadowed = _load_builtin()
    if shadowed:
        print(f"  (the built-in baselines are missing: {shadowed})")
    for name in controller_names():      # with their settings and defaults (--controllers, a study's settings)
        print(f"  {name}: " + ", ".join(_setting_text(name, k, v) for k, v in controller_settings(name).items()))
        what = _first_line(getattr(_REGISTRY[name], "__doc__", None))
        if what:
            print(f"      {what}")
    return 0


def _accuracy(args) -> int:
    from ._files import atomic_write, dumps_strict
    from .accuracy import check_accuracy
    from .study import StudyError, load_experiment
    study = load_experiment(args.experiment)
    try:
        result = check_accuracy(study, beliefs=args.beliefs, samples=args.samples, controller=args.controller,
                                seed=args.seed, time=args.time)
    except ValueError as exc:       # a setting of the check that does not fit this study
        raise StudyError(str(exc)) from None
    print(result.table())
    if args.json:
        atomic_write(args.json, dumps_strict(result.to_json(), indent=2) + "\n")
    return 0


def _bench(args) -> int:
    from .bench import main as bench_main
    return bench_main(quick=args.quick, json_path=args.json)


class _Terminated(KeyboardInterrupt):
    """SIGTERM (a timeout, ``docker stop``, a batch system's kill), handled as Ctrl-C is."""


#: Set (to anything but empty) to see the traceback behind a one-line error: the exception a
#: study file, a model function or a controller raised.
TRACEBACK_VARIABLE = "NMPC_COMPARE_TRACEBACK"


def _terminate(signum, frame):
    raise _Terminated


def _one_line_errors() -> tuple:
    """The exceptions answered by one line and status 2. (Evaluated when one propagates: a
    StudyError or ShadowedPackageError can only come from its module once imported, and not
    importing them keeps ``--help`` and a mistyped argument from loading numpy and CasADi.)"""
    found = [_UsageError]
    for module, name in (("nmpc_compare.study.definition", "StudyError"),
                         ("nmpc_compare.interface", "ShadowedPackageError")):
        if module in sys.modules:
            found.append(getattr(sys.modules[module], name))
    return tuple(found)


def main(argv=None) -> int:
    import signal
    import threading
    previous = args = None
    if threading.current_thread() is threading.main_thread():
        # so that the pool and its workers shut down and the finished runs stay stored
        previous = signal.signal(signal.SIGTERM, _terminate)
    args = None
    try:
        argv = list(sys.argv[1:] if argv is None else argv)
        args = _parser().parse_args(argv)
        args.argv = argv
        return {"run": _run, "report": _report, "list": _list, "bench": _bench,
                "accuracy": _accuracy}[args.command](args)
    except _one_line_errors() as exc:
        # a user's own exception behind it (a study file's), unless raised "from None"
        cause = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)
        if cause is not None and os.environ.get(TRACEBACK_VARIABLE):
            import traceback
            traceback.print_exception(cause, file=sys.stderr)
        hint = (f" ({TRACEBACK_VARIABLE}=1 shows the traceback)"
                if cause is not None and not os.environ.get(TRACEBACK_VARIABLE) else "")
        print(f"nmpc-compare: error: {exc}{hint}", file=sys.stderr)
        return 2
    except BrokenPipeError:     # the reader of the output left (`| head`): nothing to say
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # (no error at exit)
        return 141
    except OSError as exc:      # an output directory that cannot be written, a full disk, ...
        where = f" ({exc.filename})" if exc.filename else ""
        kept = "; the runs stored before it are kept" if getattr(args, "command", None) in ("run", "report") else ""
        print(f"nmpc-compare: error: {exc.strerror or exc}{where}{kept}", file=sys.stderr)
        return 2
    except MemoryError as exc:  # e.g. the report after a controller that held on to memory
        detail = f": {exc}" if str(exc) else ""
        command = getattr(args, "command", None)
        kept = "; the runs stored before it are kept" if command in ("run", "report") else ""
        if command == "run" and getattr(args, "workers", None) == 1:
            kept += " (with --workers 1 the controllers run in this process and share its memory)"
        print(f"nmpc-compare: error: out of memory (MemoryError{detail}){kept}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(f"nmpc-compare: {what}; re-run the same command to continue", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
