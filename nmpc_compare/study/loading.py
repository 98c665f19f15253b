"""Finding a study: a registered experiment name, or the path of a Python file defining one.

A file defines its study as a module-level ``study`` (a ``Study``) or a ``make_study()``
function returning one; it can import the modules in its own folder (the folder is put first
on ``sys.path`` when the file is loaded, in every process that loads it). Registered
experiments live in the ``experiments`` package (``experiments.EXPERIMENTS`` maps a name to
the module that defines it the same way).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
import traceback

from ._text import one_line
from .definition import Study, StudyError, _content_hash

__all__ = ["load_experiment", "experiment_names"]


def experiment_names() -> list[str]:
    """Names of the registered experiments."""
    return sorted(_registered())


def _registered() -> dict:
    """The registered experiments, {name: module}; StudyError if a user's module named
    ``experiments`` shadows nmpc-compare's."""
    from ..interface import ShadowedPackageError, builtin_package
    try:
        return builtin_package("experiments").EXPERIMENTS
    except ShadowedPackageError as exc:
        raise StudyError(str(exc)) from None


def _study_from_module(module, where: str, path: str | None = None) -> Study:
    """The study a module defines; ``path``: the user's study file it was loaded from (whose
    ``make_study()`` raising is the user's error, said in one line naming the file's line;
    a registered experiment's is this package's, with its traceback)."""
    # A make_study imported from elsewhere (say, to build on a registered experiment) does not
    # hide the file's own ``study``; a file that defines both is ambiguous.
    make = getattr(module, "make_study", None)
    own_make = make is not None and getattr(make, "__module__", None) == module.__name__
    if own_make and hasattr(module, "study"):
        raise StudyError(f"{where} defines both a module-level 'study' and a 'make_study()' function; keep one")
    if hasattr(module, "study"):
        study = module.study
    elif make is not None:
        if path is None:
            study = make()
        else:
            try:
                study = make()
            except (Exception, SystemExit) as exc:
                raise StudyError(f"the study file {path}: make_study() raised{_where_in(exc, path)}: "
                                 f"{one_line(exc)}") from exc
    else:
        raise StudyError(f"{where} defines neither a module-level 'study' nor a 'make_study()' function")
    if not isinstance(study, Study):
        raise StudyError(f"{where} must define a Study, got {type(study).__name__}")
    return study


def _check_sibling_names(folder: str, path: str) -> None:
    """Refuse a study folder with a module whose name is taken by a module already imported
    from elsewhere (this package's own, the standard library's, another study folder's):
    Python keeps one module per name in a process, so the study would silently get the other."""
    from ..interface import ShadowedPackageError, builtin_package
    for own in ("baselines", "experiments"):          # so that a sibling cannot shadow them later
        try:
            builtin_package(own)
        except ShadowedPackageError:   # a user's own package of that name, already imported: theirs
            pass
    for entry in sorted(os.listdir(folder)):
        full = os.path.join(folder, entry)
        if entry.endswith(".py") and full != path:
            name = entry[:-3]
        elif os.path.isfile(os.path.join(full, "__init__.py")):
            name = entry
        else:
            continue
        where = getattr(sys.modules.get(name), "__file__", None)
        if where is not None and os.path.dirname(os.path.abspath(where)) not in (folder, full):
            raise StudyError(f"the study file {path}: the module {name!r} next to it has the name of a module "
                             f"already imported from {where}; Python keeps one module per name in a process, "
                             f"so rename it")


def _import_file(path: str):
    # The file's folder goes first on sys.path, as for ``python file.py``, so that the study
    # can import the modules next to it, here and in every worker process (which re-loads the
    # study from its file through this same function), during the import and later (factories
    # may import lazily).
    folder = os.path.dirname(path)
    _check_sibling_names(folder, path)
    if folder not in sys.path:
        sys.path.insert(0, folder)
    # A stable module name per file, so that functions defined there have a stable reference.
    digest = hashlib.sha256(path.encode()).hexdigest()[:12]
    name = f"_nmpc_study_{os.path.splitext(os.path.basename(path))[0]}_{digest}"
    name = "".join(ch if ch.isalnum() or ch == "_" else "_" for ch in name)
    # The same file again is the module imported before, unless the file changed since: an
    # edited study file is what the next load in this process sees (as a new process would).
    try:
        content = _content_hash(path)
    except OSError as exc:
        raise StudyError(f"cannot read the study file {path}: {exc.strerror or exc}") from None
    loaded = sys.modules.get(name)
    if loaded is not None and getattr(loaded, "__nmpc_content__", None) == content:
        return loaded
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise StudyError(f"cannot import the study file {path}")
    module = importlib.util.module_from_spec(spec)
    module.__nmpc_content__ = content
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException as exc:
        if loaded is not None:              # the module imported before stays
            sys.modules[name] = loaded
        else:
            del sys.modules[name]
        if not isinstance(exc, (Exception, SystemExit)):  # Ctrl-C and the like go on as they are
            raise
        # one line for the command line: the error and where in the study file it arose
        raise StudyError(f"the study file {path} failed to load{_where_in(exc, path)}: {one_line(exc)}") from exc
    return module


def _where_in(exc: BaseException, path: str) -> str:
    """" (line N)" of the last frame of ``exc``'s traceback in the file ``path``, or ""."""
    where = [f for f in traceback.extract_tb(exc.__traceback__) if os.path.abspath(f.filename) == path]
    return f" (line {where[-1].lineno})" if where else ""


def load_experiment(source: str) -> Study:
    """The study registered as ``source``, or defined in the Python file ``source``.

    The returned study remembers its source, so that worker processes re-load it from there.
    """
    if not isinstance(source, str) or not source:
        raise StudyError(f"experiment must be a registered name or a path to a .py file, got {source!r}")
    is_path = source.endswith(".py") or os.sep in source
    EXPERIMENTS = {} if is_path else _registered()      # a path needs no registry (nor ours)
    if source in EXPERIMENTS:
        from ..interface import _load_builtin
        shadowed = _load_builtin()       # the registered experiments use the built-in controllers
        if shadowed:
            raise StudyError(f"experiment {source!r} needs the built-in controllers: {shadowed}")
        module = importlib.import_module(EXPERIMENTS[source])
        study = _study_from_module(module, f"experiment {source!r}")
        return study.replace(source=source)
    if is_path:
        path = os.path.abspath(source)
        if not os.path.isfile(path):
            raise StudyError(f"no study file {source!r}")
        study = _study_from_module(_import_file(path), source, path)
        return study.replace(source=path)
    known = ", ".join(sorted(EXPERIMENTS)) or "none"
    hint = f"; did you mean {source}.py?" if os.path.isfile(f"{source}.py") else ""
    raise StudyError(f"unknown experiment {source!r}; registered: {known} (or give the path of a .py file){hint}")
