"""The results store: one JSON file per finished (controller, run), written atomically.

Layout of an output directory OUT::

    OUT/study.json                      manifest: identity and definition of the study
    OUT/runs/<label>-<hash>/r00012.json one finished run (status "ok" or "failed")

A file is written to a temporary name, flushed to disk and renamed (``os.replace``), so a run
file exists only when complete: a study killed at any point loses at most the runs in flight,
and re-running it recomputes exactly those. Floats are stored with ``repr`` precision, so a
stored run reads back bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, fields

import numpy as np

from .._files import atomic_write, dumps_strict, strict_json
from .._provenance import command_entry

from .definition import _CONTENT, _IDENTITY_FIELDS, Study, StudyError

__all__ = ["RunRecord", "ResultStore", "MANIFEST", "FORMAT"]

MANIFEST = "study.json"
#: Held (flock) by the execution that writes the directory.
LOCK = ".lock"
FORMAT = 1

_ARRAYS = {"states": float, "inputs": float, "input_indices": int, "measurements": float,
           "rewards": float, "step_times": float, "predicted_values": float, "fell_back": bool}
#: Arrays that files written before they were recorded do not have (None there).
_LATER_ARRAYS = {"step_cpu_times": float, "offline_times": float}
#: The scalar fields of a run file and what each may be (bool is refused where int is named).
_SCALARS = {"label": str, "key": str, "name": str, "settings": dict, "run": int, "error": (str, type(None)),
            "traceback": (str, type(None)), "steps_done": int, "study": (str, type(None)),
            "build_time_s": (int, float, type(None)), "setting_contents": (dict, type(None))}
#: What two executions of the same run do not share (``same_result`` leaves them out).
_TIMINGS = ("step_times", "step_cpu_times", "offline_times", "build_time_s")


@dataclass(frozen=True, eq=False)
class RunRecord:
    """One closed loop: (T+1, d) states, (T, m) inputs, (T,) input indices, (T, p) measurements,
    (T,) rewards at the true states, (T,) step wall times, (T,) predicted values, (T,) fallback
    flags and reasons, per-step diagnostics (their JSON-serialisable part); status "ok" or
    "failed" with the error message; ``steps_done`` steps completed before a failure;
    ``study``: the identity of the study it was computed for (None in files written before it
    was recorded), checked when a study's runs are read. Timings besides the step wall times
    (None in files written before they were recorded): (T,) ``step_cpu_times``, the CPU time of
    the step's thread; (T,) ``offline_times``, the offline work done before each step's clock
    started; ``build_time_s``, the construction of the controller, in the one run that built
    the instance its process (and thread) used (None in the others). ``setting_contents``: the
    content hashes (``ControllerSpec.setting_contents``) of the files its controller read, such
    as a saved DP value function (None if its settings name none, or in files written before).

    Stored as strict JSON: a non-finite number is null, read back as NaN in the float arrays
    and as None in the diagnostics (and +-inf reads back as NaN)."""

    label: str
    key: str
    name: str
    settings: dict
    run: int
    status: str
    error: str | None
    traceback: str | None
    steps_done: int
    states: np.ndarray
    inputs: np.ndarray
    input_indices: np.ndarray
    measurements: np.ndarray
    rewards: np.ndarray
    step_times: np.ndarray
    predicted_values: np.ndarray
    fell_back: np.ndarray
    fallback_reasons: list
    diagnostics: list
    study: str | None = None
    step_cpu_times: np.ndarray | None = None
    offline_times: np.ndarray | None = None
    build_time_s: float | None = None
    setting_contents: dict | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def average_reward(self) -> float:
        """Mean over the T steps of the stage reward at the true state (NaN for a failed run)."""
        return float(np.mean(self.rewards)) if self.ok else float("nan")

    def to_json(self) -> dict:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_json(cls, data: dict) -> "RunRecord":
        """The record of a run file; fields a later version added are left out (read, not kept).
        TypeError or ValueError where a field is not of its kind (a file damaged from outside)."""
        if not isinstance(data, dict):
            raise TypeError(f"a run file holds a JSON object, this one {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        kw = {k: v for k, v in data.items() if k in known}
        for name, kinds in _SCALARS.items():
            value = kw.get(name)
            if name in kw and not (isinstance(value, kinds) and not isinstance(value, bool)):
                raise TypeError(f"{name} is {value!r}")
        if kw.get("status") not in ("ok", "failed"):
            raise ValueError(f"status is {kw.get('status')!r}, not 'ok' or 'failed'")
        for name in ("fallback_reasons", "diagnostics"):
            if not isinstance(kw.get(name), list):
                raise TypeError(f"{name} is not a list")
        for name, dtype in _ARRAYS.items():
            kw[name] = np.asarray(kw[name], dtype=dtype)
        for name, dtype in _LATER_ARRAYS.items():
            if kw.get(name) is not None:
                kw[name] = np.asarray(kw[name], dtype=dtype)
        return cls(**kw)

    def same_result(self, other: "RunRecord") -> bool:
        """Equal in everything but the timings (which no two executions share)."""
        a, b = self.to_json(), other.to_json()
        for name in _TIMINGS:
            a.pop(name, None), b.pop(name, None)
        a.pop("traceback"), b.pop("traceback")
        a.pop("study"), b.pop("study")           # (None in files from before it was recorded)
        a.pop("setting_contents"), b.pop("setting_contents")     # (likewise; the manifest has them)
        return dumps_strict(a, sort_keys=True) == dumps_strict(b, sort_keys=True)   # NaN as stored: null


#: Commands a manifest's history keeps: the first and the latest.
HISTORY_LENGTH = 50


def _mismatch(record: RunRecord, key: str, run: int, steps: int, identities) -> str | None:
    """Why a stored record is not run ``run`` of the study of ``identities`` (its identity and
    those the store recorded it under before an upgrade of the fingerprint) with ``steps``
    steps (its controller's folder ``key``), or None."""
    if record.study is not None and record.study not in identities:
        return "was computed for another study (copied in from another output directory?)"
    if record.run != run or record.key != key:
        return f"holds run {record.run} of {record.key!r}"
    lengths = {"states": steps + 1, "inputs": steps, "input_indices": steps, "measurements": steps,
               "rewards": steps, "step_times": steps, "predicted_values": steps, "fell_back": steps,
               "fallback_reasons": steps, "diagnostics": steps, "step_cpu_times": steps, "offline_times": steps}
    for name, n in lengths.items():
        value = getattr(record, name)
        if value is None and name in _LATER_ARRAYS:
            continue
        if len(value) != n or (isinstance(value, np.ndarray) and name in ("states", "inputs", "measurements")
                               and value.ndim != 2):
            return f"is damaged ({name} has {len(value)} entries where the study's {steps} steps give {n})"
    if not 0 <= record.steps_done <= steps or (record.status == "ok" and record.steps_done != steps):
        return (f"is damaged (steps_done is {record.steps_done} in a{' completed' if record.status == 'ok' else ' failed'} "
                f"run of the study's {steps} steps)")
    if record.status == "ok" and not np.all(np.isfinite(np.asarray(record.rewards, dtype=float))):
        return "is damaged (a completed run whose rewards are not all numbers)"
    return None


def stored_beliefs(manifest: dict | None) -> dict:
    """{result key: estimator name} as a manifest recorded them ({} if none, or malformed)."""
    found = (manifest or {}).get("beliefs")
    if not isinstance(found, dict):
        return {}
    return {k: v for k, v in found.items() if isinstance(k, str) and isinstance(v, str)}


def _held_as_bytes(spec, name: str, before) -> bool:
    """Whether a stored constant ``name`` is a file content recorded by its bytes (before the
    values were) that the file still has: such a record still holds. (Only such a record: a
    constant stored as null is no match for a file that is not there.)"""
    legacy = spec.legacy_content(name)
    return legacy is not None and before == legacy


def atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` so that ``path`` is either absent/old or complete."""
    atomic_write(path, text)




def _show(field: str, value) -> str:
    if field == "initial" and isinstance(value, dict) and "low" in value and "high" in value:
        return f"U[{value['low']}, {value['high']}]"
    return repr(value)


def _differences(stored: dict, study: Study) -> str:
    """What differs between a stored definition and ``study``, in one line: the fields that fix
    the identity, stored value first; else the system or the reward."""
    current = study.describe()
    changed = [f"{k} {_show(k, stored[k])} != {_show(k, current[k])}" for k in _IDENTITY_FIELDS
               if k in stored and stored[k] != current[k]]
    if not changed:
        changed = ["the system or the reward changed (their numbers or dynamics)"]
    name = stored.get("experiment", "?")
    return f"{name}, stored != now: " + "; ".join(changed)


#: A manifest's optional records and what each must be where present ("defaults" and
#: "constants" keyed by a result key; "beliefs" is read as far as it is well formed).
_MANIFEST_PARTS = {"earlier_identities": list, "history": list, "defaults": dict, "constants": dict,
                   "command": (str, type(None))}


def _is_manifest(m) -> bool:
    d = m.get("definition") if isinstance(m, dict) else None
    return (isinstance(d, dict) and isinstance(m.get("identity"), str) and isinstance(d.get("runs"), int)
            and isinstance(d.get("controllers"), list) and isinstance(d.get("baseline"), str)
            and all(isinstance(c, dict) and {"name", "settings", "label"} <= set(c) for c in d["controllers"])
            and all(isinstance(m[k], kind) for k, kind in _MANIFEST_PARTS.items() if k in m)
            and all(isinstance(h, dict) for h in m.get("history", ()))
            and all(isinstance(i, str) for i in m.get("earlier_identities", ()))
            and all(isinstance(v, dict) for k in ("defaults", "constants") for v in m.get(k, {}).values()))


class ResultStore:
    """The runs of one study in one output directory."""

    def __init__(self, root):
        if not isinstance(root, (str, os.PathLike)):
            raise TypeError(f"the output directory must be a path (str or os.PathLike), got {root!r}")
        self.root = os.path.abspath(os.fspath(root))
        self.runs_dir = os.path.join(self.root, "runs")

    # ------------------------------------------------------------------ manifest
    @property
    def manifest_path(self) -> str:
        return os.path.join(self.root, MANIFEST)

    def manifest(self) -> dict:
        """The stored manifest; StudyError if the directory holds no study."""
        try:
            with open(self.manifest_path) as fh:
                manifest = json.load(fh)
        except FileNotFoundError:
            raise StudyError(f"{self.root} holds no study results (no {MANIFEST})") from None
        except NotADirectoryError:
            raise StudyError(f"{self.root} is not a directory") from None
        except OSError as exc:
            raise StudyError(f"cannot read {self.manifest_path}: {exc.strerror or exc}") from None
        except ValueError as exc:           # JSONDecodeError, and UnicodeDecodeError for bytes that are no text
            raise StudyError(f"{self.manifest_path} is not a valid manifest ({type(exc).__name__}: {exc})") from None
        if not _is_manifest(manifest):
            raise StudyError(f"{self.manifest_path} is not a valid manifest (a study's has an identity and a "
                             f"definition with its runs, controllers and baseline)")
        return manifest

    def _check_defaults(self, stored: dict | None, study: Study) -> None:
        """Refuse to add runs next to stored ones that were made with other controller defaults."""
        self._check_record(stored, study, "defaults", new_is_change=False, message=lambda label, what: (
            f"{self.root}: the defaults of controller {label!r} changed since its runs were stored "
            f"({what}); choose another --out, or give the old values as its settings"))

    def _check_constants(self, stored: dict | None, study: Study) -> None:
        """Refuse to add runs next to stored ones made with other package constants."""
        def message(label, what):
            if all(part.startswith(_CONTENT) for part in what.split(", ")):
                changed = f"the values in the file(s) that settings of controller {label!r} name"
            else:
                changed = f"package constants or code that shape the results of controller {label!r}"
            return (f"{self.root}: {changed} changed since its runs were stored ({what}); choose another "
                    f"--out, or delete {os.path.join(self.runs_dir, study.spec(label).key)} to compute its "
                    f"runs anew")
        self._check_record(stored, study, "constants", new_is_change=True, message=message,
                           same=_held_as_bytes)

    def _check_reach(self, stored: dict | None, study: Study) -> None:
        """Refuse to add runs of a controller whose own longer horizon reaches times of a
        time-variant system or reward that the study's identity does not cover, when those
        changed since its runs were stored (``Study.reach_fingerprint``)."""
        self._check_record(stored, study, "reach", new_is_change=True, current_of=lambda spec: _reach(study, spec),
                           message=lambda label, what: (
            f"{self.root}: the time-variant system or reward changed at times that only the own horizon of "
            f"controller {label!r} reaches (beyond those the study's identity covers: the system at 0 … "
            f"{study.steps + study.horizon - 2}, the reward at 0 … {study.steps + study.horizon - 1}) since its "
            f"runs were stored; choose another --out, or delete "
            f"{os.path.join(self.runs_dir, study.spec(label).key)} to compute its runs anew"))

    def _check_record(self, stored: dict | None, study: Study, kind: str, *, new_is_change: bool,
                      message, current_of=None, same=None) -> None:
        """Compare the stored record ``kind`` ("defaults" or "constants") of each result key that
        has runs with the current one (a manifest from before a record has none: unchecked).

        A value that differs, or a name that is gone, is a change. A name the stored record
        lacks is one only if ``new_is_change``: a setting added to the package since keeps, by
        this project's rule, the behaviour from before it in its default; a constant added to
        the record marks a behaviour that changed. ``same(spec, name, stored value)``: whether a
        stored value recorded in an earlier form still holds."""
        for spec in study.controllers:
            before = (stored or {}).get(spec.key)
            current = strict_json(current_of(spec) if current_of else getattr(spec, kind)())   # a non-finite default: null
            if before is None:
                continue
            names = set(before) | set(current) if new_is_change else set(before)
            gone = object()           # a vanished name differs even from a stored None
            changed = sorted(k for k in names if before.get(k, gone) != current.get(k, gone)
                             and not (same is not None and k in before and same(spec, k, before[k])))
            if not changed:
                continue
            folder = os.path.join(self.runs_dir, spec.key)
            if os.path.isdir(folder) and any(n.endswith(".json") for n in os.listdir(folder)):
                what = ", ".join(f"{k}: {before.get(k)!r} -> {current.get(k)!r}" for k in changed)
                raise StudyError(message(spec.label, what))

    def open(self, study: Study, command: str | None = None, check=None, beliefs: dict | None = None) -> None:
        """Create the directory for ``study``, or check that it holds results of the same study
        made with the same controller defaults. ``check``: called with no argument once the
        stored manifest passed, before it is rewritten (a refusal leaves it as it was).
        ``beliefs``: {result key: the estimator its controller built}, kept for the report."""
        stored = None
        self._refuse_file()
        if os.path.exists(self.manifest_path):
            stored = self.manifest()
            # (the earlier versions' identities are computed only for a manifest not of this one)
            if stored.get("identity") != study.identity and stored.get("identity") not in study.identities():
                raise StudyError(f"{self.root} holds the results of another study "
                                 f"({_differences(stored.get('definition') or {}, study)}); "
                                 f"choose another --out")
            self._check_defaults(stored.get("defaults"), study)
            self._check_constants(stored.get("constants"), study)
            self._check_reach(stored.get("reach"), study)
            if check is not None:
                check()
        else:
            self._refuse_foreign()
        try:
            os.makedirs(self.runs_dir, exist_ok=True)
            self._clean(self.root)       # of a manifest, summary or report write that a kill cut short
            for spec in study.controllers:
                os.makedirs(os.path.join(self.runs_dir, spec.key), exist_ok=True)
                self._clean(os.path.join(self.runs_dir, spec.key))
        except OSError as exc:      # a parent that is a file, no permission, ...
            raise StudyError(f"cannot create the output directory {self.root} "
                             f"({exc.strerror or exc}); choose another --out") from None
        # the defaults each result key's runs were made with (a manifest from before this
        # record has none: those runs cannot be checked)
        defaults = dict((stored or {}).get("defaults", {}))
        defaults.update({spec.key: spec.defaults() for spec in study.controllers})
        constants = dict((stored or {}).get("constants", {}))
        constants.update({spec.key: spec.constants() for spec in study.controllers})
        reach = dict((stored or {}).get("reach", {}))
        reach.update({spec.key: _reach(study, spec) for spec in study.controllers})
        # the beliefs of the controllers it builds now replace theirs (one built without an
        # estimator has none); those of the others stored here are kept
        kept_beliefs = {k: v for k, v in stored_beliefs(stored).items()
                        if k not in {spec.key for spec in study.controllers}}
        kept_beliefs.update(beliefs or {})
        # the identities of earlier fingerprint versions this study's runs were stored under:
        # their records keep them, and are this study's (``records``)
        earlier = sorted({*(stored or {}).get("earlier_identities", ()), (stored or {}).get("identity")}
                         - {None, study.identity})
        # every command that opened the directory, with its software and study file (the first
        # and the latest, HISTORY_LENGTH in all): a report names what made its runs
        history = list((stored or {}).get("history", ()))
        if stored and "history" not in stored and stored.get("command"):
            # a manifest from before the history: its command made the runs stored so far
            history = [{"command": stored["command"], "at": None, "software": {}, "source": None,
                        "source_file": None, "source_sha256": None, "before_history": True}]
        history = history[:1] + history[1:][-(HISTORY_LENGTH - 2):]       # the first, and the latest
        history.append(command_entry(command, study.source))
        manifest = {"format": FORMAT, "identity": study.identity, "definition": study.describe(),
                    "command": command, "defaults": defaults, "constants": constants, "reach": reach,
                    "history": history}
        if kept_beliefs:
            manifest["beliefs"] = kept_beliefs
        if earlier:
            manifest["earlier_identities"] = earlier
        atomic_write_text(self.manifest_path, dumps_strict(manifest, indent=2) + "\n")

    def _refuse_file(self) -> None:
        if os.path.exists(self.root) and not os.path.isdir(self.root):
            raise StudyError(f"{self.root} is a file, not a directory; choose another --out")

    def _refuse_foreign(self) -> None:
        """Refuse a directory that holds files but no study (it is someone else's)."""
        if os.path.isdir(self.root) and not os.path.exists(self.manifest_path) and not self._holds_nothing():
            raise StudyError(f"{self.root} is not empty and holds no study; choose another --out")

    def _holds_nothing(self) -> bool:
        """Whether the directory holds no file but the lock and temporary ones, in any folder:
        what a first execution killed before its manifest was written leaves (runs/<key>/)."""
        for _, _, files in os.walk(self.root):
            if any(not (name.startswith(".tmp-") or name == LOCK) for name in files):
                return False
        return True

    @contextlib.contextmanager
    def lock(self, *, reading: bool = False, hint: str = "choose another --out"):
        """Hold the directory for one execution at a time: a second one at the same time is
        refused (it would delete the first one's files in flight and compute its pairs again).

        ``reading``: the holder only reads the runs (a report written elsewhere): it writes
        nothing into the directory, takes the lock file shared (readers do not exclude each
        other, a study excludes them all), opened for reading (flock needs no more, and read-only
        storage allows no more), and reads unlocked if there is none (a copy of the results
        without it: a study creates it before it writes anything).
        ``hint``: what the refusal of a directory that cannot be written tells the user to do."""
        self._refuse_file()
        self._refuse_foreign()            # before the lock file is put into it
        existed = os.path.isdir(self.root)
        fh = None
        try:
            if reading and existed:
                with contextlib.suppress(FileNotFoundError):
                    fh = open(os.path.join(self.root, LOCK), "r")
            else:
                os.makedirs(self.root, exist_ok=True)
                fh = open(os.path.join(self.root, LOCK), "a+")
        except OSError as exc:
            what = "read" if reading and existed else "write to" if existed else "create"
            raise StudyError(f"cannot {what} the output directory {self.root} "
                             f"({exc.strerror or exc}); {hint}") from None
        if fh is None:            # read without a lock file: nothing can hold it
            yield
            return
        try:
            try:
                import fcntl
            except ImportError:  # pragma: no cover - not POSIX: no lock
                fcntl = None
            if fcntl is not None:
                try:
                    fcntl.flock(fh, (fcntl.LOCK_SH if reading else fcntl.LOCK_EX) | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise StudyError(f"{self.root} is being written by another run of a study right now"
                                     + ("; wait for it to finish" if reading else
                                        " (or read by a report); wait for it to finish (then re-run to "
                                        "complete), or choose another --out")) from None
            yield
        finally:
            fh.close()          # releases the lock

    @staticmethod
    def _clean(directory: str) -> None:
        # Temporary files of runs that were in flight when a previous execution was killed.
        for name in os.listdir(directory):
            if name.startswith(".tmp-"):
                try:
                    os.unlink(os.path.join(directory, name))
                except FileNotFoundError:
                    pass

    # ---------------------------------------------------------------------- runs
    def path(self, key: str, run: int) -> str:
        return os.path.join(self.runs_dir, key, f"r{run:05d}.json")

    def has(self, key: str, run: int) -> bool:
        return os.path.exists(self.path(key, run))

    def write(self, record: RunRecord) -> None:
        os.makedirs(os.path.join(self.runs_dir, record.key), exist_ok=True)
        atomic_write_text(self.path(record.key, record.run), dumps_strict(record.to_json()))

    def read(self, key: str, run: int) -> RunRecord | None:
        record, damage = self._load(key, run)
        if damage:      # written atomically, so damaged from outside: say which file, and how to repair it
            raise StudyError(f"the run file {self.path(key, run)} is damaged ({damage}); delete it and "
                             f"run the study's command again to compute that run anew")
        return record

    def _load(self, key: str, run: int) -> tuple:
        """(the stored record or None if there is none, None) or (None, why the file is damaged)."""
        try:
            with open(self.path(key, run)) as fh:
                return RunRecord.from_json(json.load(fh)), None
        except FileNotFoundError:
            return None, None
        except (ValueError, KeyError, TypeError) as exc:    # JSONDecodeError is a ValueError
            return None, f"{type(exc).__name__}: {exc}"

    def identities(self) -> set:
        """The identities under which this store's run files are accepted: the manifest's and
        those it recorded them under before an upgrade of the fingerprint."""
        manifest = self.manifest()
        return {manifest["identity"], *manifest.get("earlier_identities", ())}

    def usable(self, key: str, run: int, steps: int, identities) -> tuple:
        """(the stored record of run ``run`` of the controller folder ``key``, or None if there is
        none, None) or (None, why its file cannot be used: damaged, of other lengths than the
        study's ``steps``, or computed for a study not among ``identities``)."""
        record, damage = self._load(key, run)
        why = f"is damaged ({damage})" if damage else (record and _mismatch(record, key, run, steps, identities))
        return (None, why) if why else (record, None)

    def records(self, definition: dict | None = None) -> dict[str, list]:
        """{label: [RunRecord or None for a missing run] * runs} for the stored (or given) definition.

        A run file that is damaged, has arrays of other lengths than the study's steps, or was
        computed for another study (copied in from another output directory) is refused, all
        such files at once, naming them."""
        definition = self.manifest()["definition"] if definition is None else definition
        from .definition import ControllerSpec
        identities = self.identities()
        out, bad = {}, []
        for c in definition["controllers"]:
            spec = ControllerSpec(c["name"], c["settings"], c["label"])
            got = []
            for r in range(definition["runs"]):
                record, why = self.usable(spec.key, r, int(definition["steps"]), identities)
                if why:
                    bad.append(f"{self.path(spec.key, r)} {why}")
                got.append(record)
            out[spec.label] = got
        if bad:
            more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
            raise StudyError(f"{len(bad)} run file(s) in {self.runs_dir} cannot be used: " + "; ".join(bad[:3]) + more
                             + "; delete them and run the study's command again to compute those runs anew")
        return out


def _reach(study: Study, spec) -> dict:
    """The store's record of what a controller's own longer horizon reaches (``Study.reach_fingerprint``):
    empty for one that reaches no further than the study's identity."""
    fingerprint = study.reach_fingerprint(spec)
    return {} if fingerprint is None else {"problem beyond the study's horizon": fingerprint}
