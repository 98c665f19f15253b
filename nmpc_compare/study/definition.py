"""What a study is: a frozen definition, validated at construction, with a stable identity.

A study compares controllers on one noisy system in R Monte Carlo runs of T steps. Every
controller sees, in run r, the same initial state and the same process- and measurement-noise
sequences (common random numbers), derived from one ``SeedSequence(seed)``:

    run r                 SeedSequence(seed, spawn_key=(r,))       (= SeedSequence(seed).spawn(R)[r])
      initial state       child 0 of run r
      process noise       child 1: eps_w (T, d) standard normal
      measurement noise   child 2: eps_v (T, p) standard normal
      controller rng      child 3: the same for every controller, so comparisons stay paired

Separate children keep a run's first T steps identical when the study is made longer.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
import unicodedata
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from .._hashing import significant
from .._validation import as_float_array, check_index, check_positive_int, check_spd

__all__ = ["Study", "ControllerSpec", "UniformBox", "GaussianInitial", "StudyError", "run_seed_sequence",
           "run_noise"]


#: The problem fingerprint's version: 3 rounds each number to 40 significant bits (about 12
#: digits), 2 rounded to 12 decimals (a model in SI units, its variances near 1e-13, lost its
#: noise), 1 had no points in the initial box and the region.
FINGERPRINT_VERSION = 3


class StudyError(ValueError):
    """A study that cannot be run as asked (unknown experiment or controller, bad counts, a
    system or reward factory that fails or does not fit, an output directory holding another
    study). The CLI turns it into exit status 2."""


def _json_canonical(value) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def _short_hash(text: str, n: int = 16) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:n]


@dataclass(frozen=True)
class UniformBox:
    """Initial states uniform in the box [low, high] (d,)."""

    low: tuple
    high: tuple

    def __post_init__(self):
        low = as_float_array(self.low, "low", ndim=1)
        high = as_float_array(self.high, "high", shape=low.shape)
        if np.any(high < low):
            raise ValueError(f"high must be >= low in every coordinate, got low={low.tolist()}, high={high.tolist()}")
        object.__setattr__(self, "low", tuple(float(v) for v in low))
        object.__setattr__(self, "high", tuple(float(v) for v in high))

    @property
    def dim(self) -> int:
        return len(self.low)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One initial state (d,)."""
        return rng.uniform(np.array(self.low), np.array(self.high))

    def describe(self) -> dict:
        return {"type": "uniform", "low": list(self.low), "high": list(self.high)}


@dataclass(frozen=True)
class GaussianInitial:
    """Initial states from the Gaussian N(mean (d,), cov (d, d)).

    ``low`` and ``high``, the box mean ± 3 standard deviations per axis, stand for where the
    states are wherever a study needs a box: the points that identify its system, and the DP
    grid's check that it covers the initial states."""

    mean: tuple
    cov: tuple

    def __post_init__(self):
        mean = as_float_array(self.mean, "mean", ndim=1)
        cov = as_float_array(self.cov, "cov", shape=(mean.size, mean.size))
        check_spd(cov, "cov")
        object.__setattr__(self, "mean", tuple(float(v) for v in mean))
        object.__setattr__(self, "cov", tuple(tuple(float(v) for v in row) for row in cov))

    @property
    def dim(self) -> int:
        return len(self.mean)

    @property
    def low(self) -> tuple:
        return tuple(m - 3.0 * s for m, s in zip(self.mean, np.sqrt(np.diag(self.cov))))

    @property
    def high(self) -> tuple:
        return tuple(m + 3.0 * s for m, s in zip(self.mean, np.sqrt(np.diag(self.cov))))

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """One initial state (d,): mean + L z, L the lower Cholesky factor of cov, z standard normal."""
        return np.array(self.mean) + np.linalg.cholesky(np.array(self.cov)) @ rng.standard_normal(self.dim)

    def describe(self) -> dict:
        return {"type": "gaussian", "mean": list(self.mean), "cov": [list(row) for row in self.cov]}


def initial_from_description(described: dict):
    """The initial distribution a study's ``describe()["initial"]`` stored (UniformBox or
    GaussianInitial), or None for a type this code does not know."""
    kind = (described or {}).get("type")
    if kind == "uniform":
        return UniformBox(described["low"], described["high"])
    if kind == "gaussian":
        return GaussianInitial(described["mean"], described["cov"])
    return None


def _without_numpy(value):
    """``value`` with every numpy array and scalar inside mappings and lists replaced by the
    Python lists and numbers it holds (other values as they are)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {k: _without_numpy(v) for k, v in value.items()}
    if type(value) in (list, tuple) and any(isinstance(v, (np.ndarray, np.generic, Mapping, list, tuple))
                                                for v in value):
        return type(value)(_without_numpy(v) for v in value)
    return value


#: A controller label's longest UTF-8 encoding: its runs' folder, label-hash, is one file name
#: (at most 255 bytes on common file systems).
MAX_LABEL_BYTES = 200
#: The most runs and steps a study may have: more is a typo (a study of 1e6 runs of the
#: robot's six controllers takes a week on 2 cores, and T = 1e6 steps a 100 MB file a run).
MAX_RUNS = 1_000_000
MAX_STEPS = 1_000_000


@dataclass(frozen=True)
class ControllerSpec:
    """A controller of the study: registry ``name``, keyword ``settings``, and a unique ``label``
    (default: the name) under which it appears in results and reports."""

    name: str
    settings: Mapping[str, Any] = field(default_factory=dict)
    label: str | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise TypeError(f"controller name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.settings, Mapping):
            raise TypeError(f"settings of controller {self.name!r} must be a mapping, got {type(self.settings).__name__}")
        odd = [k for k in self.settings if not isinstance(k, str)]
        if odd:             # keyword arguments of the controller's factory
            raise TypeError(f"settings of controller {self.name!r} must have setting names (str) as keys, "
                            f"got {odd[0]!r}")
        # numpy arrays and scalars as the lists and numbers they hold (a prior's mean and
        # covariance are naturally arrays; study.json stores them as lists either way)
        object.__setattr__(self, "settings", _without_numpy(self.settings))
        try:
            json.dumps(dict(self.settings), allow_nan=False)
        except ValueError:        # study.json is strict JSON: it has no NaN or infinity
            raise ValueError(f"settings of controller {self.name!r} must be finite numbers, strings, "
                             f"booleans, None, lists or mappings of them; got a NaN or infinity in "
                             f"{dict(self.settings)!r}") from None
        except TypeError as exc:
            raise TypeError(f"settings of controller {self.name!r} must be JSON-serialisable ({exc})") from None
        object.__setattr__(self, "settings", MappingProxyType(dict(self.settings)))
        label = self.name if self.label is None else self.label
        if not isinstance(label, str) or not label or "/" in label or "\0" in label:
            raise ValueError(f"controller label must be a non-empty string without '/', got {label!r}")
        if any(unicodedata.category(c) == "Cc" for c in label) or label != label.strip():
            # a newline split the run's closing lines and every row of the report's tables
            raise ValueError(f"controller label must not hold control characters (a newline, a tab) or "
                             f"begin or end with a space, got {label!r}")
        if len(label.encode()) > MAX_LABEL_BYTES:       # its runs' folder is label-hash: a file name
            raise ValueError(f"controller label must be at most {MAX_LABEL_BYTES} bytes long (its runs' folder "
                             f"is named after it), got {len(label.encode())}: {label[:40]!r}...")
        object.__setattr__(self, "label", label)

    @property
    def own_horizon(self) -> int | None:
        """The horizon its settings give it (an integer ``horizon``), or None: the study's."""
        n = self.settings.get("horizon")
        return int(n) if isinstance(n, (int, np.integer)) and not isinstance(n, bool) else None

    @property
    def key(self) -> str:
        """Directory key of its results: the label and a hash of (name, settings). It depends
        on nothing else (not on the registry, nor on the process), so every process finds the
        same runs; the controller's defaults are checked through the manifest instead."""
        return f"{self.label}-{_short_hash(_json_canonical([self.name, dict(self.settings)]), 10)}"

    def defaults(self) -> dict:
        """The keyword defaults of the registered controller that its settings leave in force."""
        from ..interface import controller_defaults

        return {k: v for k, v in controller_defaults(self.name).items() if k not in self.settings}

    def constants(self) -> dict:
        """The package constants that shape the registered controller's results, and the content
        (a hash) of every file or folder a setting names, such as a saved DP value function: the
        setting is only its path, and the file can be rebuilt under it."""
        from ..interface import controller_constants

        found = controller_constants(self.name)
        code = _user_code_hash(self.name)
        if code is not None:
            found["source code"] = code
        found.update(self.setting_contents())
        return found

    def setting_contents(self) -> dict:
        """{"content of setting 'name'": hash} of every setting that names files or folders
        (their values, ``_content_hash``); empty if none does."""
        found = {}
        for k, v in sorted(self.settings.items()):
            paths = _setting_paths(v)
            if paths:
                found[f"{_CONTENT} {k!r}"] = "/".join(_content_hash(p, values=True) for p in paths)
        return found

    def files_signature(self) -> tuple:
        """(path, size, mtime, ctime, inode) of each file the settings name, a folder's included: a
        cheap stat that tells a file saved again since (then ``setting_contents`` says whether
        its values changed)."""
        out = []
        for path in [p for v in self.settings.values() for p in _setting_paths(v)]:
            try:
                files = [path] if os.path.isfile(path) else sorted(
                    os.path.join(path, n) for n in os.listdir(path))
            except OSError:          # removed since it was found (the content check says so)
                continue
            for f in files:
                try:
                    st = os.stat(f)
                except OSError:
                    continue
                out.append((f, st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino))
        return tuple(out)

    def legacy_content(self, name: str) -> str | None:
        """The hash an earlier version recorded for the constant ``name`` ("content of setting
        'value_function'": the files' bytes, which a value function saved again with the same
        values changes), or None if ``name`` is not such an entry or its files are gone."""
        if not name.startswith(_CONTENT + " "):
            return None
        paths = _setting_paths(self.settings.get(name[len(_CONTENT) + 1:].strip("'\"")))
        return "/".join(_content_hash(p) for p in paths) if paths else None

    def describe(self) -> dict:
        return {"label": self.label, "name": self.name, "settings": dict(self.settings)}

    def __reduce__(self):
        return (ControllerSpec, (self.name, dict(self.settings), self.label))


def _user_code_hash(name: str) -> str | None:
    """A hash of the code of a controller registered from outside this package (a user's own,
    say in a study file): editing it changes its results, which must not be stored next to the
    earlier ones. The code is the factory's source and that of what it uses from its own module
    (``_code_closure``). None for the package's controllers (their constants are recorded
    instead) and for a factory whose source cannot be read."""
    from ..interface import _REGISTRY, _load_builtin
    _load_builtin()
    factory = _REGISTRY.get(name)
    module = getattr(factory, "__module__", "") or ""
    if factory is None or module.split(".")[0] in ("nmpc_compare", "baselines"):
        return None
    parts = _code_closure(factory)
    return _short_hash("\n".join(parts), 16) if parts else None


def _code_closure(obj) -> list:
    """The source of ``obj`` (a function or class) and of the functions and classes of its own
    module that it refers to by global name, followed transitively (base classes included), and
    the values of the plain module constants they read (numbers, strings, arrays, and tuples,
    lists, dicts and sets of them): an edit to a helper the controller calls, or to a table it
    reads, is an edit to the controller. Sorted, for a stable hash."""
    import inspect
    import types

    module = sys.modules.get(getattr(obj, "__module__", None) or "")
    home = getattr(obj, "__module__", None)
    parts, seen, todo = set(), set(), [obj]

    def names_of(code):                       # global names a code object and its nested ones read
        out = set(code.co_names)
        for const in code.co_consts:
            if isinstance(const, types.CodeType):
                out |= names_of(const)
        return out

    while todo:
        item = todo.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        try:
            parts.add(inspect.getsource(item))
        except (OSError, TypeError):
            continue
        codes = []
        if inspect.isclass(item):
            todo += [b for b in item.__bases__ if getattr(b, "__module__", None) == home]
            for member in vars(item).values():
                func = getattr(member, "__func__", member)            # staticmethod, classmethod
                if isinstance(member, property):
                    func = member.fget
                if isinstance(func, types.FunctionType):
                    codes.append(func.__code__)
        elif isinstance(item, types.FunctionType):
            codes.append(item.__code__)
        for name in sorted(set().union(*map(names_of, codes)) if codes else ()):
            value = getattr(module, name, None) if module is not None else None
            if (inspect.isfunction(value) or inspect.isclass(value)) and value.__module__ == home:
                todo.append(value)
            else:
                plain = _plain_value(value)
                if plain is not None:
                    parts.add(f"{name} = {plain}")
    return sorted(parts)


def _plain_value(value, depth: int = 0) -> str | None:
    """A canonical text of a plain module constant: numbers, strings, None, arrays (by digest),
    and tuples, lists, dicts and sets of them (a configuration table); None for anything else."""
    if isinstance(value, (bool, int, float, complex, str, bytes)) or (isinstance(value, tuple) and depth == 0):
        return repr(value)           # (a tuple at the top as the code before dicts and lists gave it)
    if value is None:
        return "None"
    if isinstance(value, np.ndarray):
        digest = hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()[:16]
        return f"array {value.dtype} {value.shape} {digest}"
    if depth > 8 or not isinstance(value, (tuple, list, dict, set, frozenset)):
        return None
    if isinstance(value, dict):
        items = [(_plain_value(k, depth + 1), _plain_value(v, depth + 1)) for k, v in value.items()]
        if any(k is None or v is None for k, v in items):
            return None
        return "{" + ", ".join(f"{k}: {v}" for k, v in sorted(items)) + "}"
    members = [_plain_value(v, depth + 1) for v in value]
    if any(m is None for m in members):
        return None
    if isinstance(value, (set, frozenset)):
        members = sorted(members)
    return f"{type(value).__name__}[" + ", ".join(members) + "]"


#: The constants' entry of a file or folder that a setting names.
_CONTENT = "content of setting"


def _setting_paths(value) -> list:
    """The existing files or folders a setting's value names: a path, or the paths of a mapping
    (e.g. {start time: file})."""
    paths = [value] if isinstance(value, str) else [p for p in value.values() if isinstance(p, str)] \
        if isinstance(value, Mapping) else []
    return [p for p in paths if p and os.path.exists(p)]


def _content_hash(path: str, values: bool = False) -> str:
    """A hash of a file's bytes, or of a folder's files (names and bytes, in sorted order): its
    ``*.npz`` files if it has any (what a DP controller reads from a folder), else all of them.
    ``values``: a ``*.npz`` file (a saved DP value function) by its arrays' names, dtypes, shapes
    and values and its JSON header without ``_DERIVED_HEADER_KEYS``, so that the same values
    saved again (time-stamped zip entries, another build time) hash the same."""
    h = hashlib.sha256()
    if os.path.isfile(path):
        files = [path]
    else:
        names = sorted(n for n in os.listdir(path) if os.path.isfile(os.path.join(path, n)))
        files = [os.path.join(path, n) for n in ([n for n in names if n.endswith(".npz")] or names)]
    for f in files:
        h.update(os.path.relpath(f, path).encode())
        if not (values and f.endswith(".npz") and _hash_npz_values(f, h)):
            with open(f, "rb") as fh:
                h.update(fh.read())
    return h.hexdigest()[:16]


#: Header entries of a saved value function that are not its values: its build time, the
#: checksum of its arrays (hashed themselves), the model's digest at the grid points (since
#: fingerprint version 4; the DP checks it against the study's model). Left out, a file saved
#: before them and saved again with the same values hashes as it did.
_DERIVED_HEADER_KEYS = ("build_time_s", "values", "system_on_grid")


def _hash_npz_values(path: str, h) -> bool:
    """Feed ``h`` the values of the npz archive ``path`` (see ``_content_hash``); False, with
    ``h`` untouched, if it is not one numpy can read (then its bytes are what counts)."""
    part = hashlib.sha256()
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):      # an .npy under that name
            return False
        with data:
            for name in sorted(data.files):
                arr = data[name]
                if name == "header":
                    header = json.loads(bytes(arr).decode())
                    for key in _DERIVED_HEADER_KEYS:
                        header.pop(key, None)
                    arr = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
                part.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
                part.update(np.ascontiguousarray(arr).tobytes())
    except (OSError, ValueError, TypeError, KeyError, UnicodeDecodeError, AttributeError):
        return False
    h.update(part.digest())
    return True


def _as_spec(c) -> ControllerSpec:
    if isinstance(c, ControllerSpec):
        return c
    if isinstance(c, str):
        return ControllerSpec(c)
    if isinstance(c, (tuple, list)) and len(c) in (2, 3) and isinstance(c[0], str):
        return ControllerSpec(*c)          # (name, settings) or (name, settings, label)
    raise TypeError(f"each controller must be a name, a (name, settings) pair, a (name, settings, label) "
                    f"triple or a ControllerSpec, got {c!r}")


def _reference(fn) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', type(fn).__name__)}"


@dataclass(frozen=True)
class Study:
    """A Monte Carlo comparison of controllers on one system.

    experiment : the study's name (reports, default output directory).
    system, reward : zero-argument callables returning the ``System`` and the ``Reward``. Each
        worker process rebuilds them, in one of two ways. A study with a ``source`` (what
        ``load_experiment`` and the CLI return for a registered name or a study file) is
        re-loaded from there, and the worker uses the factories of the study it finds; any
        callable then works, a lambda or closure included (``system=lambda: pendulum()``).
        (``replace(system=...)`` or ``replace(reward=...)`` drops the source, so that the
        workers use the new factories, not the file's.) A study without
        a source is pickled, so its factories must be importable by name: module-level
        functions of an importable module (or a ``functools.partial`` of one); a lambda then
        fails when the study is sent to a worker.
    initial : the distribution of initial states (``UniformBox`` or ``GaussianInitial``).
    controllers : names, (name, settings) pairs, (name, settings, label) triples or
        ``ControllerSpec``; the label (default: the name) must be unique, so one controller at
        two settings needs two labels: ``("stochastic-tree", {"points_per_axis": 9}, "tree-9")``.
        ``horizon`` is passed to every controller unless its settings set their own.
    baseline : the label every other controller is compared with (default: the first).
    runs, steps, seed, horizon : R, T, the one seed of the study, N.
    """

    experiment: str
    system: Callable
    reward: Callable
    initial: UniformBox | GaussianInitial
    controllers: tuple
    baseline: str | None = None
    runs: int = 100
    steps: int = 40
    seed: int = 0
    horizon: int = 4
    source: str | None = field(default=None, compare=False)

    def __post_init__(self):
        if (not isinstance(self.experiment, str) or not self.experiment.strip() or "/" in self.experiment
                or "\\" in self.experiment or self.experiment in (".", "..")
                or not self.experiment.isprintable() or self.experiment != self.experiment.strip()):
            # the CLI's default output directory is out/EXPERIMENT
            raise ValueError(f"experiment must be a non-empty printable name without '/', '\\' or outer "
                             f"spaces, and not '.' or '..', got {self.experiment!r}")
        if isinstance(self.source, os.PathLike):
            object.__setattr__(self, "source", os.fspath(self.source))
        if self.source is not None and not isinstance(self.source, str):
            raise TypeError(f"source must be a registered experiment's name or a study file's path (str), "
                            f"got {type(self.source).__name__}")
        for name in ("system", "reward"):
            value = getattr(self, name)
            if not callable(value):
                raise TypeError(f"{name} must be a zero-argument callable returning the {name}, got a "
                                f"{type(value).__name__}: pass the function that builds it ({name}=make_{name}, "
                                f"not make_{name}()), so that every worker process can rebuild it")
        if not isinstance(self.initial, (UniformBox, GaussianInitial)):
            raise TypeError(f"initial must be a UniformBox or a GaussianInitial, got {type(self.initial).__name__}")
        if isinstance(self.controllers, (str, bytes)) or not hasattr(self.controllers, "__iter__"):
            raise TypeError("controllers must be a sequence of names, (name, settings) pairs, "
                            "(name, settings, label) triples or ControllerSpecs")
        if isinstance(self.controllers, (Mapping, set, frozenset)):
            # a mapping iterates over its keys alone (the settings would be lost), and a set in no
            # fixed order (the first controller is the default baseline)
            pairs = " (list(controllers.items()) of a {name: settings} dict)" if isinstance(self.controllers, Mapping) else ""
            raise TypeError(f"controllers must be a sequence (list or tuple) of names, (name, settings) pairs, "
                            f"(name, settings, label) triples or ControllerSpecs{pairs}, got a "
                            f"{type(self.controllers).__name__}")
        specs = tuple(_as_spec(c) for c in self.controllers)
        if not specs:
            raise ValueError("controllers must name at least one controller")
        labels = [s.label for s in specs]
        if len(set(labels)) != len(labels):
            repeated = sorted({label for label in labels if labels.count(label) > 1})
            raise ValueError(f"controller labels must be unique, got {labels}; give each controller "
                             f"labelled {' or '.join(map(repr, repeated))} a label of its own: "
                             f"(name, settings, label) or ControllerSpec(name, settings, label)")
        object.__setattr__(self, "controllers", specs)
        baseline = labels[0] if self.baseline is None else self.baseline
        if baseline not in labels:
            raise ValueError(f"baseline {baseline!r} is not one of the controllers {labels}")
        object.__setattr__(self, "baseline", baseline)
        for name in ("runs", "steps", "horizon"):
            object.__setattr__(self, name, check_positive_int(getattr(self, name), name))
        for name, most in (("runs", MAX_RUNS), ("steps", MAX_STEPS)):   # (a typo's 1e20 overflowed numpy,
            if getattr(self, name) > most:                              # 1e8 runs listed its pairs for minutes)
                raise ValueError(f"{name} must be at most {most:.0e} (MAX_{name.upper()}), got {getattr(self, name)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))

    # ----------------------------------------------------------------- facts
    @property
    def labels(self) -> list[str]:
        return [s.label for s in self.controllers]

    def spec(self, label: str) -> ControllerSpec:
        for s in self.controllers:
            if s.label == label:
                return s
        raise KeyError(f"no controller labelled {label!r} in the study; its labels: {', '.join(self.labels)}")

    def replace(self, **changes) -> "Study":
        """A new study with some fields changed (validated again).

        A new system or reward drops the ``source`` (unless one is given): worker processes
        re-load a study from its source, which would give them the source's system and reward.
        The new factories are then pickled, so they must be importable by name."""
        if self.source is not None and "source" not in changes and any(
                k in changes and changes[k] is not getattr(self, k) for k in ("system", "reward")):
            changes["source"] = None
        return dataclasses.replace(self, **changes)

    @functools.cached_property
    def problem(self):
        """(system, reward), built once per process and study.

        A factory that raises, or returns something other than a System / Reward, or a
        reward that does not fit the system, gives a StudyError naming the study and factory.
        """
        return _build_problem(self.system, self.reward, self._where())

    def _where(self) -> str:
        if self.source is None:
            return f"study {self.experiment!r}"
        if self.source.endswith(".py") or os.sep in self.source:
            return f"the study file {self.source}"
        return f"experiment {self.source!r}"

    def describe(self) -> dict:
        """The definition as JSON-friendly data (stored in the manifest)."""
        return {
            "experiment": self.experiment,
            "system": _reference(self.system), "reward": _reference(self.reward),
            "initial": self.initial.describe(),
            "controllers": [s.describe() for s in self.controllers],
            "baseline": self.baseline, "runs": self.runs, "steps": self.steps,
            "seed": self.seed, "horizon": self.horizon, "source": self.source,
        }

    @functools.cached_property
    def identity(self) -> str:
        """Hash of what fixes the meaning of run r: everything but the run count and the controllers.

        A study with more runs or other controllers on the same system, reward, initial
        distribution, steps, seed, horizon and baseline extends the same results; anything
        else is another study. The system and reward enter through a fingerprint of their
        numbers and of the dynamics evaluated at fixed points, so that editing them changes it.
        """
        return identity_of(self.describe(), self.problem_fingerprint())

    def problem_fingerprint(self, version: int = FINGERPRINT_VERSION) -> str:
        """The fingerprint of its system and reward (``_problem_fingerprint``, of ``version``); a
        time-variant system at every time a run or its plans reach: 0 … T + N - 2, a
        time-variant reward at 0 … T + N - 1 (the last plan's terminal reward)."""
        self.check_reward_reach(self.horizon)
        return _problem_fingerprint(*self.problem, box=(self.initial.low, self.initial.high),
                                    times=range(self.steps + self.horizon - 1), version=version,
                                    reward_times=range(self.steps + self.horizon),
                                    reach_steps=self.steps + self.horizon)

    def reach_fingerprint(self, spec) -> str | None:
        """For a controller whose own ``horizon`` setting N_c exceeds the study's N, on a
        time-variant system or reward: the fingerprint of both at the times only its plans
        reach (system T + N - 1 … T + N_c - 2, reward T + N … T + N_c - 1), which the study's
        identity does not cover; else None. The results store keeps it per controller and
        refuses to add runs next to ones made with other values there."""
        own = spec.own_horizon
        if own is None or own <= self.horizon:
            return None
        system, reward = self.problem
        if not (system.time_variant or reward.time_variant):
            return None
        T, N = self.steps, self.horizon
        # (version 2, as the manifests store it: its absolute rounding is covered, for the runs'
        # own states, by the store's replay of stored runs)
        return _problem_fingerprint(system, reward, box=(self.initial.low, self.initial.high),
                                    times=range(T + N - 1, T + own - 1), reward_times=range(T + N, T + own),
                                    version=2)

    def check_reward_reach(self, horizon: int, who: str = "") -> None:
        """Evaluate a time-variant reward at every time 0 … T + N - 1 that the runs and plans of
        horizon N reach; one that raises or changes its structure there is a StudyError saying
        which time and why it is needed (``who``: the controller whose own horizon it is)."""
        reward = self.problem[1]
        if not reward.time_variant:
            return
        last = self.steps + horizon - 1
        try:
            for k in range(last + 1):
                reward.stage_at(k), reward.terminal_at(k)
        except (ValueError, TypeError) as exc:
            by = f"the horizon of {who}" if who else "horizon"
            factory = getattr(self.reward, "__qualname__", "reward")
            raise StudyError(f"{self._where()}: the reward factory {factory}() gives a "
                             f"time-variant reward, which a study evaluates at every time 0 … {last} "
                             f"(steps {self.steps} + {by} {horizon} - 1: the last plan's terminal "
                             f"reward): {exc}") from exc.__cause__    # the user's own exception, if any

    def legacy_identity(self, version: int = 1) -> str:
        """The identity an earlier fingerprint ``version`` gave this study: 1, the code before the
        box points (its system is not checked where the states are); 2, before the rounding
        relative to each number's size (numbers below 5e-13 were 0). A manifest that stored it is
        this study's, and is upgraded."""
        return identity_of(self.describe(), self.problem_fingerprint(version))

    def identities(self) -> tuple:
        """Its identity and those earlier fingerprint versions gave it, newest first."""
        return (self.identity,) + tuple(self.legacy_identity(v) for v in range(FINGERPRINT_VERSION - 1, 0, -1))

    def __reduce__(self):
        # A study loaded from a registered name or a file is re-loaded from there in a worker
        # process (its factories may live in a module the worker cannot import by name).
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("system", "reward")}
        # the identity, once computed, travels along: a worker would recompute it for every
        # task (it evaluates a time-variant system at every time of the study)
        identity = self.__dict__.get("identity")
        if self.source is not None:
            return (_rebuild_from_source, (self.source, fields, identity))
        return (_rebuild, (_portable(self.system), _portable(self.reward), fields, identity))


def _with_identity(study: "Study", identity: str | None) -> "Study":
    if identity is not None:
        study.__dict__["identity"] = identity          # the cached_property's own slot
    return study


def identity_of(definition: dict, problem: str) -> str:
    """A study's identity from its definition (``Study.describe()``, as stored) and its problem
    fingerprint: the hash of the fields that fix the meaning of run r."""
    core = {k: definition.get(k) for k in _IDENTITY_FIELDS}
    core["problem"] = problem
    return _short_hash(_json_canonical(core), 24)


#: The fields of a study's definition that fix its identity (with the system and reward).
_IDENTITY_FIELDS = ("experiment", "initial", "steps", "seed", "horizon", "baseline")


def _study_folders() -> set:
    """The folders of the study files loaded in this process."""
    return {os.path.dirname(m.__file__) for name, m in list(sys.modules.items())
            if name.startswith("_nmpc_study_") and getattr(m, "__file__", None)}


def _portable(fn):
    """A factory as a worker process can rebuild it. A study file's module (``_nmpc_study_*``)
    exists only where the file was loaded, and a module beside it is importable only with its
    folder on ``sys.path``: their functions (and ``functools.partial`` of them) go by the file's
    path and their name. A study file's lambda, closure or callable instance cannot, and is
    refused with why. Anything else is pickled as it is."""
    if isinstance(fn, functools.partial):
        inner = _portable(fn.func)
        return fn if inner is fn.func else (_FROM_FILE, "partial", inner, fn.args, dict(fn.keywords))
    owner = getattr(fn, "__module__", None) or getattr(type(fn), "__module__", None) or ""
    module = sys.modules.get(owner)
    path = getattr(module, "__file__", None)
    if module is None or path is None or owner == "__main__":
        return fn
    in_file = owner.startswith("_nmpc_study_")
    if not in_file and os.path.dirname(os.path.abspath(path)) not in _study_folders():
        return fn
    qualname = getattr(fn, "__qualname__", None)
    if not isinstance(qualname, str) or "<" in qualname:
        raise StudyError(f"the factory {fn!r} from {path} cannot be sent to worker processes: give a "
                         f"module-level function (or a functools.partial of one)")
    return (_FROM_FILE, "function", path, None if in_file else owner, qualname)


_FROM_FILE = "nmpc-compare: a factory from a study file or its folder"


def _file_refs(ref) -> list:
    """The files a portable reference rebuilds its factory from."""
    if isinstance(ref, tuple) and ref and ref[0] == _FROM_FILE:
        return _file_refs(ref[2]) if ref[1] == "partial" else [ref[2]]
    return []


def _resolved(ref):
    if not (isinstance(ref, tuple) and ref and ref[0] == _FROM_FILE):
        return ref
    if ref[1] == "partial":
        return functools.partial(_resolved(ref[2]), *ref[3], **ref[4])
    _, _, path, module_name, qualname = ref
    if module_name is None:
        from .loading import _import_file
        obj = _import_file(path)
    else:
        import importlib
        folder = os.path.dirname(os.path.abspath(path))
        if folder not in sys.path:
            sys.path.insert(0, folder)
        obj = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _rebuild(system, reward, fields, identity=None):
    study = Study(system=_resolved(system), reward=_resolved(reward), **fields)
    files = _file_refs(system) + _file_refs(reward)
    if identity is not None and files:
        _mark_if_stale(study, identity, tuple((f, _version(f)) for f in files), files[0])
    return _with_identity(study, identity)


@functools.lru_cache(maxsize=32)
def _loaded(source: str, version) -> Study:
    from .loading import load_experiment
    return load_experiment(source)


def _version(source: str):
    """What tells an edited study file apart (its content's hash); None for a registered name.
    A long-lived worker (Dask) must not keep the study of a file edited since."""
    if not (source.endswith(".py") or os.sep in source):
        return None
    try:
        return _content_hash(source)
    except OSError:
        return None            # load_experiment says why


_REBUILT_FINGERPRINTS: dict = {}


def _mark_if_stale(study: "Study", identity: str, version, source: str) -> None:
    """Mark a study a worker rebuilt whose identity is not the one its runs are stored under, so
    that its tasks refuse to run (``execution._task``): the study file, or a module it
    imports, was edited while the study ran, or a long-lived worker holds an older module."""
    key = (version, study.steps, study.horizon, repr(study.initial.describe()))
    if key not in _REBUILT_FINGERPRINTS:
        _REBUILT_FINGERPRINTS[key] = study.problem_fingerprint()
    if identity_of(study.describe(), _REBUILT_FINGERPRINTS[key]) != identity:
        study.__dict__["stale"] = (
            f"the study a worker rebuilt from {source} is not the one the runs are stored under: the file, "
            f"or a module it imports, was edited while the study ran, or (on a Dask cluster) a worker still "
            f"holds an older version of such a module; the runs stored so far are kept: run the command "
            f"again, after restarting the Dask workers if a module beside the study file was edited")


def _rebuild_from_source(source, fields, identity=None):
    version = _version(source)
    base = _loaded(source, version)
    study = Study(system=base.system, reward=base.reward, **fields)
    if identity is not None and version is not None:
        _mark_if_stale(study, identity, (source, version), source)
    return _with_identity(study, identity)


_PROBLEMS: dict = {}


def _factory_name(fn) -> str:
    return getattr(fn, "__qualname__", None) or type(fn).__name__


def _build_problem(system_factory, reward_factory, where: str = "the study"):
    from ..rewards import REWARD_TYPES
    from ..systems import System
    key = (system_factory, reward_factory)
    try:
        return _PROBLEMS[key]
    except (KeyError, TypeError):
        pass
    built = []
    for what, factory, cls in (("system", system_factory, System), ("reward", reward_factory, REWARD_TYPES)):
        name = _factory_name(factory)
        try:
            value = factory()
        except Exception as exc:
            raise StudyError(f"{where}: the {what} factory {name}() raised "
                             f"{type(exc).__name__}: {exc}") from exc
        if not isinstance(value, cls):
            want = " or ".join(c.__name__ for c in (cls if isinstance(cls, tuple) else (cls,)))
            raise StudyError(f"{where}: the {what} factory {name}() must return a {want}, "
                             f"got {type(value).__name__}")
        built.append(value)
    system, reward = built
    if reward.dim != system.state_dim:
        raise StudyError(f"{where}: the reward ({_factory_name(reward_factory)}()) has state dimension "
                         f"{reward.dim} but the system's state ({_factory_name(system_factory)}()) "
                         f"has {system.state_dim}")
    # (a time-variant reward: time 0's, evaluated when it was made, is the structure of every k;
    # the later times are checked with the study's reach, ``check_reward_reach``)
    if scoring_reward(reward, 0).state.n_dm:
        raise StudyError(f"{where}: the study scores true states with the stage reward g_0 of "
                         f"{_factory_name(reward_factory)}(), which needs a pointwise value: "
                         f"g_0 must not have a Dirac-mixture part")
    try:
        _PROBLEMS[key] = (system, reward)
    except TypeError:
        pass
    return system, reward


def _system_parts(system, pts, times=(0,)) -> list:
    """The system's numbers at ``pts`` (P, d) under every input, at each time of ``times``."""
    parts = [system.inputs, np.asarray(system.measurement_noise)]
    for k in times:
        parts += [system.mean_next(pts[:, None, :], system.inputs[None, :, :], k),
                  system.process_cov(pts[:, None, :], system.inputs[None, :, :], k),
                  system.measure_mean(pts, k)]
    return parts


def scoring_reward(reward, k: int):
    """The stage reward a study scores the true state and input at time k with: g_0 of the plan
    that starts at k (the reward's stage 0, or a time-variant reward's stage(k))."""
    return reward.stage_at(k) if reward.time_variant else reward.stage(0)


def _reward_parts(reward, n_inputs: int, times=(0,)) -> list:
    """The reward's numbers: its stages and terminal, a time-variant one's at each of ``times``."""
    if reward.time_variant:
        stages = [reward.stage_at(t) for t in times]
        terminals = [reward.terminal_at(t) for t in times]
    else:
        stages = [reward.stage(0)] if not reward.is_stage_dependent else [reward.stage(n) for n in range(64)
                                                                           if _has_stage(reward, n)]
        terminals = [reward.terminal]
    parts = []
    for s in stages:
        f = s.state
        parts += [f.gm_weights, f.gm_means, f.gm_covs, f.dm_weights, f.dm_points, s.input_values(n_inputs)]
    for t in terminals:
        parts += [t.gm_weights, t.gm_means, t.gm_covs, t.dm_weights, t.dm_points]
    return parts


def _reach_parts(system, box, times, steps: int) -> list:
    """The system at 32 points of the initial box grown by 3 sqrt(steps) process-noise standard
    deviations per axis (the largest at the box's centre over U): where the closed loops and
    their plans can go without a region to say so. Points where the model is not defined
    give NaN (or one NaN, if it raises) rather than an error: the box is a guess."""
    lo, hi = (np.asarray(b, dtype=float) for b in box)
    try:
        with np.errstate(all="ignore"):
            q = system.process_cov(np.broadcast_to((lo + hi) / 2, (system.n_inputs, system.state_dim)),
                                   system.inputs, 0)
            std = np.sqrt(np.max(np.diagonal(q, axis1=-2, axis2=-1), axis=0))
        grow = 3.0 * np.sqrt(max(int(steps), 1)) * std
        pts = (lo - grow) + (hi - lo + 2 * grow) * np.random.default_rng(24680).uniform(size=(32, system.state_dim))
        with np.errstate(all="ignore"):
            return _system_parts(system, pts, times)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return [np.array([np.nan])]


def _problem_fingerprint(system, reward, box=None, times=(0,), reward_times=(0,),
                         version: int = FINGERPRINT_VERSION, reach_steps: int = 0) -> str:
    """A hash of the reward's numbers and of the system evaluated at fixed points: 8 standard
    normal points x 2 or, for a system not defined there (a noise covariance that is positive
    definite only on its domain, say), 8 points inside its region, else inside ``box`` (the
    initial states' (lower, upper)); then, from ``version`` 2 on, also at 8 points inside
    ``box`` and 8 inside the region, where the study's states are (an edit of the model that
    only acts there changes it too). Every number is rounded: to 12 decimals up to version 2,
    to 40 significant bits from 3 (``FINGERPRINT_VERSION``), which also evaluates the system
    where ``reach_steps`` steps of noise can take the states from ``box`` (``_reach_parts``: an
    edit acting only there, where the plans look ahead, changed no fingerprint). Studies keep it as their identity;
    the earlier versions recognise the manifests their code stored. A time-variant system is
    evaluated at each time of ``times`` (those its study reaches), a time-variant reward at
    each of ``reward_times``."""
    rng = np.random.default_rng(12345)
    pts = rng.standard_normal((8, system.state_dim)) * 2.0
    times = tuple(times) if system.time_variant else (0,)
    try:
        parts = _system_parts(system, pts, times)
    except (ValueError, ArithmeticError) as exc:
        domain = system.region if system.region is not None else box
        if domain is None:
            raise StudyError(f"the system cannot be evaluated at the points that identify a study ({exc}); "
                             f"give it a region where it is defined") from None
        lo, hi = (np.asarray(b, dtype=float) for b in domain)
        inside = lo + (hi - lo) * np.random.default_rng(12345).uniform(size=(8, system.state_dim))
        try:
            parts = _system_parts(system, inside, times)
        except (ValueError, ArithmeticError) as exc2:
            raise StudyError(f"the system cannot be evaluated inside its region {lo.tolist()} .. {hi.tolist()}, "
                             f"where a study identifies it: {exc2}") from None
    if version >= 2:
        for what, domain in (("the initial states' box", box), ("its region", system.region)):
            if domain is None:
                continue
            lo, hi = (np.asarray(b, dtype=float) for b in domain)
            inside = lo + (hi - lo) * np.random.default_rng(54321).uniform(size=(8, system.state_dim))
            try:
                parts += _system_parts(system, inside, times)
            except (ValueError, ArithmeticError) as exc:
                raise StudyError(f"the system cannot be evaluated inside {what} {lo.tolist()} .. {hi.tolist()}, "
                                 f"where a study identifies it: {exc}") from None
    if version >= 3 and box is not None:
        parts += _reach_parts(system, box, times, reach_steps)
    parts += _reward_parts(reward, system.n_inputs, reward_times)
    h = hashlib.sha256()
    for p in parts:
        a = np.asarray(p, dtype=float)
        a = np.ascontiguousarray(significant(a) if version >= 3 else np.round(a, 12))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:24]


def _has_stage(reward, n) -> bool:
    try:
        reward.stage(n)
        return True
    except ValueError:
        return False


# --------------------------------------------------------------- common random numbers
def run_seed_sequence(seed: int, run: int) -> np.random.SeedSequence:
    """The seed sequence of run ``run``: child ``run`` of ``SeedSequence(seed)``."""
    return np.random.SeedSequence(seed, spawn_key=(int(run),))


def _child(ss: np.random.SeedSequence, i: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(ss.entropy, spawn_key=tuple(ss.spawn_key) + (i,))


@dataclass(frozen=True)
class RunNoise:
    """Everything random in run r, shared by every controller."""

    x0: np.ndarray                       # (d,)
    process: np.ndarray                  # (T, d) standard normal
    measurement: np.ndarray              # (T, p) standard normal
    controller_seed: np.random.SeedSequence

    def controller_generator(self) -> np.random.Generator:
        """The generator a controller is reset with: the stream of ``default_rng(controller_seed)``,
        but its ``bit_generator.seed_seq`` does not expose the study's seed and run (from which
        the run's initial state and noise could be rebuilt; a controller bent on it could still
        search small seeds for the stream's state); ``spawn`` gives children of this run's own."""
        stream = np.random.PCG64(self.controller_seed)
        opaque = np.random.PCG64(np.random.SeedSequence(self.controller_seed.generate_state(4)))
        opaque.state = stream.state
        return np.random.Generator(opaque)


def run_noise(study: Study, run: int, state_dim: int, measurement_dim: int) -> RunNoise:
    """The initial state, the noise sequences and the controller's seed of run ``run``."""
    run = check_index(run, "run", "a non-negative integer (a run's number)")
    ss = run_seed_sequence(study.seed, run)
    x0 = study.initial.sample(np.random.default_rng(_child(ss, 0)))
    w = np.random.default_rng(_child(ss, 1)).standard_normal((study.steps, state_dim))
    v = np.random.default_rng(_child(ss, 2)).standard_normal((study.steps, measurement_dim))
    return RunNoise(x0=x0, process=w, measurement=v, controller_seed=_child(ss, 3))
