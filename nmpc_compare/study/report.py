"""The report of a study, rebuilt from the stored runs alone: report.md, summary.json, figures.

Figures (PNG, drawn by ``figures.py`` on matplotlib's Agg canvas, no display needed):

- ``trajectories.png``  one run's states (the paper's Fig. 4a) and applied inputs over the steps
- ``step_reward.png``   that run's reward per step, and the mean per step over all runs (Fig. 4b)
- ``differences.png``   distribution of the paired differences of the average step reward
- ``reward.png``        the stage reward g_0^x (Fig. 3), when the study's system can be loaded
                        (from 3-D on: over the first two coordinates, with one run's paths)
- ``value_function.png`` the DP value function J_1 and its stage-0 input, when a ``stochastic-dp``
  controller takes part (a curve and a strip for a 1-D state, maps for 2-D; report.md says
  why it is left out otherwise)

report.md also lists the controllers stored in ``runs/`` that the last command left out of
the study's definition (and how to include them), and, for controllers that record the
diagnostic ``max_abs_lost_mass`` (the tree search), its median and maximum over the stored
steps with a warning above ``LOST_MASS_WARNING``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import re
import shlex
from dataclasses import dataclass

import numpy as np

from .definition import ControllerSpec, StudyError, initial_from_description
from .statistics import StudyStatistics, study_statistics
from .._files import atomic_write, dumps_strict
from .._validation import check_positive_int
from ._text import one_line
from .figures import (NOTE_LIMIT, _draw, _draw_value_function, _example_run, _fig_differences, _fig_reward,
                      _fig_step_reward, _fig_trajectories, _trajectory_box, reward_peaks)
from .store import MANIFEST, ResultStore, atomic_write_text, stored_beliefs

__all__ = ["write_report", "summary_dict", "load_results", "lost_mass_summary", "stored_elsewhere",
           "stored_runs_beyond", "reward_decimals", "LostMassSummary", "StoredController", "LOST_MASS_WARNING"]

#: The per-step diagnostic of the closed-form prediction's lost mass (the tree search records it).
LOST_MASS_KEY = "max_abs_lost_mass"
#: Above this largest |lost mass| of a step the report warns that the closed-form prediction is
#: unreliable. docs/hybrid_densities.md: on the robot the default 5 x 5 Gauss-Hermite placement
#: loses 0.23 after four steps with a 3.0 % covariance error (the robot-wall study's steps stay
#: at 0.23-0.25), and the 5 x 5 grid at c = 2.5, the paper's choice, 0.12 with 5.7 %; the 5 x 5
#: grid at c = 3.0, which the page rejects, loses 0.37 with an 11.6 % error. 0.3 lies between.
LOST_MASS_WARNING = 0.3


def _num(x):
    """A float for JSON; non-finite values (e.g. a p-value of a degenerate test) become null."""
    x = float(x)
    return x if math.isfinite(x) else None


def load_results(out):
    """(definition, {label: [RunRecord or None] * runs}, StudyStatistics) of a stored study."""
    store = ResultStore(out)
    definition = store.manifest()["definition"]
    records = store.records(definition)
    return definition, records, study_statistics(records, definition["baseline"])


@dataclass(frozen=True)
class StoredController:
    """A controller with runs stored in ``runs/`` that the study's definition does not name:
    its label, registry name and settings (from one of its run files), folder key, and the
    number of its stored run files."""

    label: str
    name: str
    settings: dict
    key: str
    runs: int


def _nameable(study, c: StoredController) -> bool:
    """Whether ``--controllers`` naming ``c.label`` gives back its stored runs (its key): the
    study file's controller of that label, or else the registered name at its defaults."""
    specs = {s.label: s for s in study.controllers} if study is not None else {}
    spec = specs.get(c.label, ControllerSpec(c.label))
    return spec.key == c.key


_RUN_FILE = re.compile(r"r\d+\.json")


def stored_elsewhere(out, definition: dict) -> tuple:
    """The controllers of ``out/runs/`` that ``definition`` leaves out (StoredController, by label).

    Every folder there belongs to this study (the store refuses another study's runs), so
    these are the study's controllers that an earlier command ran and the last one did not
    name; folders without a run file (made by an execution killed before its first run) are
    not counted."""
    store = ResultStore(out)
    reported = {ControllerSpec(c["name"], c["settings"], c["label"]).key for c in definition["controllers"]}
    try:
        keys = sorted(os.listdir(store.runs_dir))
    except OSError:             # no runs/ yet
        return ()
    found = []
    for key in keys:
        folder = os.path.join(store.runs_dir, key)
        if key in reported or not os.path.isdir(folder):
            continue
        files = sorted(n for n in os.listdir(folder) if _RUN_FILE.fullmatch(n))
        if not files:
            continue
        label, name, settings = key.rsplit("-", 1)[0], None, None     # the folder is <label>-<hash>
        try:
            with open(os.path.join(folder, files[0])) as fh:
                data = json.load(fh)
            label, name, settings = str(data["label"]), str(data["name"]), dict(data["settings"])
        except (OSError, ValueError, KeyError, TypeError):     # a damaged file: the folder's name
            pass
        found.append(StoredController(label, name or label, settings or {}, key, len(files)))
    return tuple(sorted(found, key=lambda c: (c.label, c.key)))


@dataclass(frozen=True)
class LostMassSummary:
    """One controller's per-step ``max_abs_lost_mass`` over its stored steps that record it:
    the number of such steps, the median and maximum of the finite values, how many exceed
    ``threshold`` and how many are not finite."""

    label: str
    steps: int
    median: float
    max: float
    above: int
    non_finite: int
    threshold: float = LOST_MASS_WARNING
    state_dim: int = 2

    @property
    def unreliable(self) -> bool:
        return self.above > 0 or self.non_finite > 0


def lost_mass_summary(records: dict, threshold: float = LOST_MASS_WARNING) -> tuple:
    """LostMassSummary of every controller of {label: [RunRecord or None]} whose stored per-step
    diagnostics carry ``max_abs_lost_mass`` (others, such as the DP or the deterministic NMPC,
    are left out); the steps of failed runs before their failure count too."""
    out = []
    dim = next((r.states.shape[1] for recs in records.values() for r in recs if r is not None), 2)
    for label, recs in records.items():
        values = [d[LOST_MASS_KEY] for r in recs if r is not None for d in r.diagnostics
                  if isinstance(d, dict) and LOST_MASS_KEY in d]
        if not values:
            continue
        a = np.array([v if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan
                      for v in values], dtype=float)
        finite = np.abs(a[np.isfinite(a)])
        out.append(LostMassSummary(label=label, steps=int(a.size),
                                   median=float(np.median(finite)) if finite.size else float("nan"),
                                   max=float(np.max(finite)) if finite.size else float("nan"),
                                   above=int(np.count_nonzero(finite > threshold)),
                                   non_finite=int(a.size - finite.size), threshold=float(threshold),
                                   state_dim=int(dim)))
    return tuple(out)


#: Every figure a report may draw.
FIGURES = ("trajectories.png", "step_reward.png", "differences.png", "reward.png", "value_function.png")


def summary_dict(definition: dict, stats: StudyStatistics) -> dict:
    """The machine-readable summary, in the format of issue 5."""
    controllers = {}
    for c in stats.controllers:
        cmp_ = next((p for p in stats.comparisons if p.a == c.label), None)
        win = 0.0 if cmp_ is None else cmp_.win_rate       # the baseline never beats itself
        controllers[c.label] = {
            "mean_reward": _num(c.mean_reward), "normalized": _num(c.normalized),
            "ci95": [_num(c.ci95[0]), _num(c.ci95[1])], "win_rate": _num(win),
            "failed_runs": int(c.n_failed), "step_time_median_s": _num(c.step_time_median_s),
        }
    comparisons = [{"a": p.a, "b": p.b, "test": t.test, "statistic": _num(t.statistic),
                    "pvalue": _num(t.pvalue), "pvalue_holm": _num(t.pvalue_holm)}
                   for p in stats.comparisons for t in p.tests()]
    return {"experiment": definition["experiment"], "runs": int(definition["runs"]),
            "steps": int(definition["steps"]), "seed": int(definition["seed"]),
            "baseline": definition["baseline"], "controllers": controllers, "comparisons": comparisons}


# ------------------------------------------------------------------------ markdown
def _fmt_p(p) -> str:
    if p is None or not math.isfinite(p):
        return "–"
    return f"{p:.3g}" if p >= 1e-300 else "< 1e-300"


def _fmt_dz(dz) -> str:
    if math.isnan(dz):
        return "–"
    return f"{dz:.2f}" if math.isfinite(dz) else ("∞" if dz > 0 else "-∞")


_WILCOXON_METHODS = {"exact": "exact (at most 50 nonzero differences; tied magnitudes share their mean rank)",
                     "normal": "from the normal approximation (more than 50 nonzero differences)"}


def reward_decimals(stats: StudyStatistics) -> int:
    """Decimals that show the controllers' mean rewards to four significant digits: 4 for
    rewards of order 0.1 or more (the robot's), more for smaller ones (a normalised Gaussian in
    several dimensions peaks far below 1, and 0.0000 would hide every difference)."""
    scale = max((abs(c.mean_reward) for c in stats.controllers if math.isfinite(c.mean_reward)), default=0.0)
    if scale <= 0.0:
        return 4
    return int(min(12, max(4, 3 - math.floor(math.log10(scale)))))


def _cell(label: str) -> str:
    """A label as code in a table cell: a | in it would split the cell (GFM), so it is escaped."""
    return f"`{label}`".replace("|", "\\|")


def _fmt_pct_ci(ci) -> str:
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}] %" if math.isfinite(ci[0]) else "–"


def _initial_text(initial: dict) -> str:
    if initial.get("type") == "uniform":
        box = " x ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in zip(initial["low"], initial["high"]))
        return f"initial states uniform on {box}"
    if initial.get("type") == "gaussian":
        cov = np.array(initial["cov"])
        mean = ", ".join(f"{m:.4g}" for m in initial["mean"])
        std = ", ".join(f"{s:.4g}" for s in np.sqrt(np.diag(cov)))
        corr = "" if np.count_nonzero(cov - np.diag(np.diag(cov))) == 0 else ", correlated"
        return f"initial states Gaussian with mean ({mean}) and standard deviations ({std}){corr}"
    return f"initial states {initial}"


def _pairwise_lines(stats: StudyStatistics) -> list:
    """The table of every pair of the controllers other than the baseline (a minus b)."""
    if not stats.pairwise:
        return []
    lines = ["## Between the other controllers", "",
             "Each pair paired on the runs both completed, a minus b; the 95 % CI is the paired "
             "t-interval of the difference a - b in reward units (0 = equal); p-values Holm-adjusted "
             "per test across these pairs (a family of its own).", "",
             "| a | b | pairs | mean difference a - b | 95 % CI of a - b | a wins / ties / b wins "
             "| p t-test (Holm) | p Wilcoxon (Holm) | p sign (Holm) | d_z |",
             "|" + "|".join(["---"] * 10) + "|"]
    n = reward_decimals(stats)
    for p in stats.pairwise:
        diff = f"{p.mean_difference:+.{n}f}" if math.isfinite(p.mean_difference) else "–"
        ci = (f"[{p.ci95_difference[0]:+.{n}f}, {p.ci95_difference[1]:+.{n}f}]"
              if math.isfinite(p.ci95_difference[0]) else "–")
        tests = " | ".join(f"{_fmt_p(t.pvalue)} ({_fmt_p(t.pvalue_holm)})" for t in p.tests())
        lines.append(f"| {_cell(p.a)} | {_cell(p.b)} | {p.n_pairs} | {diff} | {ci} | {p.wins} / {p.ties} / {p.losses} "
                     f"| {tests} | {_fmt_dz(p.cohen_dz)} |")
    lines += _constant_note([f"`{p.a}` - `{p.b}`" for p in stats.pairwise if _is_shift(p)], "", "the interval")
    return lines + [""]


def _is_shift(p) -> bool:
    """Whether a comparison's differences are one constant up to rounding (d_z infinite)."""
    return p.n_pairs >= 2 and math.isinf(p.cohen_dz)


def _constant_note(names: list, whose: str, interval: str) -> list:
    """The note on comparisons ``names`` whose paired differences are a constant shift."""
    if not names:
        return []
    return ["", f"**Constant differences:** {', '.join(names)}: every paired difference{whose} is the same up "
            f"to rounding (a constant shift), so the t-test is undefined (its p-value tends to 0; shown as –), "
            f"d_z is infinite and {interval} has zero width."]


def _with_option(command: str | None, option: str, value: str) -> str | None:
    """``command`` (an ``nmpc-compare run`` command line) with ``option`` set to ``value``
    instead of what it gave; None for any other command."""
    try:
        argv = shlex.split(command or "")
    except ValueError:
        return None
    if argv[:2] != ["nmpc-compare", "run"]:
        return None
    kept, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == option:
            skip = True
        elif not a.startswith(option + "="):
            kept.append(a)
    return " ".join(shlex.quote(a) for a in kept + [option, value])


def _with_controllers(command: str | None, labels: list) -> str | None:
    """``command`` with ``--controllers`` naming ``labels`` instead of the controllers it named."""
    return _with_option(command, "--controllers", ",".join(labels))


def stored_runs_beyond(out, definition: dict) -> dict:
    """{label: the run numbers at or past the definition's ``runs`` stored for it} for the
    definition's controllers that have any (an earlier command with more runs)."""
    store, runs, found = ResultStore(out), int(definition["runs"]), {}
    for c in definition["controllers"]:
        try:
            names = os.listdir(os.path.join(store.runs_dir, ControllerSpec(c["name"], c["settings"], c["label"]).key))
        except OSError:
            continue
        beyond = sorted(r for r in (int(n[1:-5]) for n in names if _RUN_FILE.fullmatch(n)) if r >= runs)
        if beyond:
            found[c["label"]] = beyond
    return found


def _run_list(runs: list) -> str:
    """Run numbers as ranges: 2-5, 7."""
    parts, start = [], None
    for i, r in enumerate(runs):
        if start is None:
            start = r
        if i + 1 == len(runs) or runs[i + 1] != r + 1:
            parts.append(f"{start}" if start == r else f"{start}-{r}")
            start = None
    return ", ".join(parts)


def _completeness_lines(definition, stats: StudyStatistics, command: str | None, beyond: dict) -> list:
    """Whether the report covers every (controller, run) pair of its study, and of what is stored."""
    lines = []
    missing = sum(c.n_missing for c in stats.controllers)
    total = int(definition["runs"]) * len(stats.controllers)
    if missing:
        again = f"`{command}` again" if command else "the study again"
        lines += [f"**Incomplete: {missing} of {total} (controller, run) pairs are not computed** (the study "
                  "was stopped, or is still running): every number and figure below is of the stored runs only "
                  f"(per controller in the table's \"runs ok\" and \"failed\"). Running {again} computes "
                  "the rest and none of the stored runs again.", ""]
    if beyond:
        runs = int(definition["runs"])
        top = max(r for stored in beyond.values() for r in stored) + 1
        again = _with_option(command, "--runs", str(top))
        which = "; ".join(f"`{label}` run{'s' if len(stored) > 1 else ''} {_run_list(stored)}"
                          for label, stored in beyond.items())
        lines += [f"**More runs stored than this report covers:** {which}, from an earlier command with more "
                  f"runs; this report covers the {runs} run{'s' if runs != 1 else ''} of the last command "
                  "(study.json records its definition)."
                  + (" To report them, give the same command with `--runs` (it computes only the runs "
                     "not yet stored):" if again else
                     f" To report them, run the study again with `runs={top}`.")]
        lines += ["", f"    {again}", ""] if again else [""]
    return lines


def _stored_elsewhere_lines(definition, stored: tuple, command: str | None, study=None) -> list:
    """Which stored controllers this report leaves out, and the command that includes them."""
    if not stored:
        return []
    labels = [c["label"] for c in definition["controllers"]]
    # --controllers can name these; the others need their settings back in the study
    by_label = [c for c in stored if c.label not in labels and _nameable(study, c)]
    other = [c for c in stored if c not in by_label]

    def runs(c):
        return f"{c.runs} run{'s' if c.runs != 1 else ''} stored"
    lines = ["**Stored but not in this report:** "
             + "; ".join([f"`{c.label}` ({runs(c)})" for c in by_label]
                         + [f"`{c.label}` (`{c.name}` with settings {json.dumps(c.settings, sort_keys=True)}; {runs(c)})"
                            for c in other])
             + ". This report covers the controllers that the last run on this directory named "
               "(study.json records that run's definition)."]
    if by_label:
        wanted = labels + [c.label for c in by_label]      # (one stored key per label gets here)
        again = _with_controllers(command, wanted)
        if again:
            lines[0] += (" To include them, give the same command with `--controllers` naming them too "
                         "(it computes no run that is already stored):")
            lines += ["", f"    {again}"]
        else:
            lines[0] += (" To include them, run the study again with them among its controllers "
                         f"(`study.replace(controllers=[...])` naming {', '.join(f'`{w}`' for w in wanted)}); "
                         "no run already stored is computed again.")
    if other:
        lines += ["", "(A controller listed with its settings was stored under a label that the study "
                  "now gives other settings, or none: to report it, add `(name, settings, label)` with "
                  "those settings to the study's controllers.)"]
    return lines + [""]


def _approximation_lines(summaries: tuple) -> list:
    """The lost mass of the closed-form predictions per controller, with a warning above the threshold."""
    if not summaries:
        return []
    threshold = summaries[0].threshold
    lines = ["## Approximation diagnostics", "",
             "Lost mass of the closed-form hybrid-density prediction (docs/hybrid_densities.md): 1 minus "
             "the mass the Dirac points of a prediction capture (> 0: tails missed, < 0: over-counted, "
             "by more than the whole mass where it is below -1: points spaced much wider than the process "
             "noise each count a whole kernel's mass, and the prediction is renormalised); "
             "per step the largest |lost mass| over the step's search tree. It is a hint, calibrated "
             "on one study, the 2-D robot-wall: there the default Gauss-Hermite placement stays near 0.23 "
             f"(a 3 % covariance error after four steps), and {threshold:g} is flagged. It neither bounds "
             "nor ranks the error. It grows with the belief's spread against the process noise and with "
             "the dimension, and can then run high where the prediction is accurate (a review's 2-D point "
             "robot, its measurement noise twice as wide as its process noise, lost 0.74 at every step, "
             "with closed-form errors below 1 % of the spread between sequences). With "
             "`placement=\"moment-matched\"` it is the lost mass of a Gaussian on its own nodes, 0, "
             "which measures nothing, though that placement is the one that keeps the predicted spread "
             "where the process noise is much narrower than the belief (docs/hybrid_densities.md, "
             "\"Narrow process noise\"). And it does not see a reward narrower than the points' spacing "
             "(a Dirac part). What it means for this study's values and decisions is measured "
             "by `nmpc-compare accuracy EXPERIMENT` (the closed form against Monte Carlo from the study's "
             "beliefs).", "",
             f"| controller | steps | median | max | steps above {threshold:g} |", "|---|---|---|---|---|"]

    def num(x):
        if not math.isfinite(x):
            return "–"
        text = f"{x:.3g}"
        if x < threshold <= float(text):       # 0.2999915 is not "0.3" next to "0 steps above 0.3"
            text = f"{x:.6g}"
        return text
    for c in summaries:
        bad = f" ({c.non_finite} not finite)" if c.non_finite else ""
        lines.append(f"| {_cell(c.label)} | {c.steps} | {num(c.median)} | {num(c.max)} | {c.above}{bad} |")
    for c in summaries:
        if c.above and not c.non_finite and c.state_dim > 2:
            # the threshold is the robot's (2-D): in 3-D a review saw every step above it, on
            # studies where ``accuracy`` found the closed form's choices right
            lines += ["", f"**`{c.label}`'s lost mass is above {threshold:g}** in {c.above} of its {c.steps} "
                      f"steps (max |lost mass| {num(c.max)}). With {c.state_dim} state dimensions that is "
                      "common where the prediction is accurate (the threshold is calibrated on the 2-D "
                      "robot): check with `nmpc-compare accuracy EXPERIMENT` before raising "
                      "`points_per_axis` (n^d points per node)."]
        elif c.unreliable:
            worst = f"max |lost mass| {num(c.max)} > {threshold:g}" if c.above else "non-finite lost mass"
            lines += ["", f"**Warning: `{c.label}`'s closed-form prediction may be unreliable** in "
                      f"{c.above + c.non_finite} of its {c.steps} steps ({worst}; on the robot, a placement "
                      "that lost 0.37 after four steps had an 11.6 % covariance error), or accurate all the "
                      "same (above). Measure which with `nmpc-compare accuracy EXPERIMENT`; if it is not, "
                      "the remedies: more points per axis "
                      "(`points_per_axis`, n^d points per node); with process noise much narrower than the "
                      "belief, where more points may not help, `placement=\"moment-matched\"` or the DP "
                      "controller (its grid is spaced for the noise); docs/own_study.md, \"Is the closed form "
                      "accurate for this system?\"."]
    return lines + [""]


def _fmt_seconds(t: float) -> str:
    """A time as the report's tables give it: "0.24 ms", "1.23 s", "–" for none."""
    if not math.isfinite(t):
        return "–"
    return f"{1e3 * t:.2f} ms" if t < 1.0 else f"{t:.2f} s"


def _compute_time_lines(stats: StudyStatistics) -> list:
    """What a step's time includes and what it leaves out, per controller: its median wall and
    CPU time, its construction and the offline work before its steps."""
    lines = ["**Compute time**, over every stored step (a failed run's steps before it failed "
             "included). A step's time is `Controller.step`'s: the estimator's update and the decision. "
             "Its wall time grows with the machine's other load, and more for long steps than for short "
             "ones (a step longer than the scheduler's time slice waits for the core); the CPU time of "
             "the step's thread moves much less, and is the one to compare between controllers on a "
             "shared machine (work a controller hands to other threads is not in it; a study runs BLAS "
             "on one thread). Neither includes the construction of a worker's controller (where the DP "
             "builds the value functions of a time-invariant problem and the EKF baselines their "
             "CasADi solvers; once per worker process and thread, timed in the run that first used it) "
             "or the offline work in `_prepare` before a step's clock starts (the DP looks up its value "
             "functions there at every step, and builds them for the new start times of a time-variant "
             "reward); the last two columns give them, the offline work summed over every worker that "
             "did it. A worker's first construction also carries its process's one-time costs "
             "(imports, compiling the system's functions), and its first step those of the kernels' "
             "first calls: compare a controller's constructions with each other, not across controllers "
             "(the first built in a process pays most), and read the medians as robust to these, not "
             "free of them.", "",
             "| controller | median step time (wall) | median step time (CPU) | construction (median, builds) "
             "| offline work before steps (total) |", "|---|---|---|---|---|"]
    for c in stats.controllers:
        build = f"{_fmt_seconds(c.build_time_median_s)} ({c.n_builds})" if c.n_builds else "–"
        offline = ("none" if c.offline_time_s == 0.0 else _fmt_seconds(c.offline_time_s))
        cpu = _fmt_seconds(c.step_cpu_time_median_s)
        if 0 < c.n_timed_runs < c.n_stored_runs:
            cpu += f" ({c.n_timed_runs} of {c.n_stored_runs} runs)"
        lines.append(f"| {_cell(c.label)} | {_fmt_seconds(c.step_time_median_s)} | {cpu} | {build} | {offline} |")
    if any(c.n_timed_runs < c.n_stored_runs for c in stats.controllers):
        lines += ["", "(–, and \"n of m runs\": runs stored before CPU times, constructions and offline "
                  "work were recorded have none, so those columns cover only the runs made since.)"]
    return lines + [""]


def _controller_lines(definition, built: dict | None = None) -> list:
    """What each label of the table is: its registry name and the settings the study gives it,
    and the belief it plans from: ``built`` {result key: estimator name} as the study recorded
    its controllers' (the manifest's "beliefs"), else as far as its name and settings tell."""
    given = definition.get("controllers") or []
    if not given:
        return []
    lines = ["**Controllers** (the registry name and the settings the study gives; every other setting "
             "is the controller's default, which `nmpc-compare list` shows; the horizon is the study's "
             f"N = {definition['horizon']} unless a setting says otherwise):", ""]
    from ..interface import ESTIMATOR_BELIEFS, _load_builtin, estimator_of
    from .definition import ControllerSpec
    _load_builtin()
    beliefs = {}
    for c in given:
        settings = json.dumps(c["settings"], sort_keys=True) if c["settings"] else "defaults"
        key = ControllerSpec(c["name"], c["settings"], c["label"]).key
        est = (built or {}).get(key) or estimator_of(c["name"], c["settings"])
        beliefs[c["label"]] = est
        belief = f"; plans from {ESTIMATOR_BELIEFS.get(est, f'its estimator {est!r}')}" if est else ""
        lines.append(f"- `{c['label']}`: `{c['name']}`, {settings}{belief}")
    if len({b for b in beliefs.values() if b is not None}) > 1:
        groups: dict = {}
        for label, est in beliefs.items():
            if est is not None:
                groups.setdefault(est, []).append(f"`{label}`")
        lines += ["", "**Different beliefs:** " + "; ".join(
            f"{', '.join(labels)} plan{'s' if len(labels) == 1 else ''} from "
            f"{ESTIMATOR_BELIEFS.get(est, f'the estimator {est!r}')}" for est, labels in groups.items())
            + ". A difference between controllers of different beliefs is also one of their estimators "
            "(with noisy measurements a filter can be worth more than the planner); to compare the "
            "planners alone, give them the same `estimator` setting (docs/baselines.md, Estimators)."]
    return lines + [""]


def _count(n: int, noun: str) -> str:
    """"1 run", "3 runs"."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _markdown(definition, stats: StudyStatistics, figures: list[str], command: str | None, *,
              stored: tuple = (), approximation: tuple = (), study=None, stored_runs: dict | None = None,
              beliefs: dict | None = None) -> str:
    """report.md's text. ``stored``: the StoredController-s the definition leaves out;
    ``approximation``: the LostMassSummary-s of the controllers that record lost mass;
    ``stored_runs``: the runs stored past the definition's (``stored_runs_beyond``);
    ``beliefs``: {result key: estimator} as the study recorded them (``_controller_lines``)."""
    base = definition["baseline"]
    lines = [f"# Study `{definition['experiment']}`", ""]
    lines += [f"{_count(definition['runs'], 'run')} of {_count(definition['steps'], 'step')}, "
              f"horizon N = {definition['horizon']}, "
              f"seed {definition['seed']}, baseline `{base}`; {_initial_text(definition['initial'])}.", ""]
    if command:
        lines += ["Command:", "", f"    {command}", ""]
    lines += _completeness_lines(definition, stats, command, stored_runs or {})
    lines += _stored_elsewhere_lines(definition, stored, command, study)
    lines += ["**Average step reward** of a run: the mean over k = 0 … T-1 of the stage reward "
              "g_0(x_k, u_k) = g_0^x(x_k) + g_0^u(u_k) (for a reward that varies with time, g_k of time k) "
              "at the *true* state x_k and the applied input u_k (x_T, the state after the last input, "
              "is not scored). "
              "The table gives its mean over a controller's completed runs with a 95 % t-interval "
              "(in reward units). Everything from *normalised* on compares with the baseline, paired "
              "(the same initial state and noise in run r for every controller) on the runs both "
              "completed: the mean normalised to the baseline's mean on those runs (100 %), its "
              "normalised 95 % CI (100 % + the paired 95 % t-interval of the difference divided by "
              "the baseline's mean, taken as known: the t-test's interval on this scale, which "
              "contains 100 % exactly when the raw t-test p >= 0.05; not an interval for the ratio of "
              "the two means), the ratio's own 95 % CI (delta method: it also carries the baseline mean's "
              "sampling error, and is the one to quote for the ratio when the baseline's reward varies "
              "much between runs), the win rate with the wins, ties and losses, and two-sided p-values: "
              "raw, with the Holm-adjusted value per test across the controllers in brackets (the "
              "intervals are not adjusted). The median step time is the median wall time of a "
              "controller's step over its stored steps, measured in the worker that ran it: it moves "
              "with the machine's load and the executor (the CPU time, which moves less, and the work "
              "done outside the steps are under **Compute time** below).", ""]
    head = ("| controller | runs ok | failed | avg step reward | 95 % CI (reward) | normalised "
            "| normalised 95 % CI (100 % = equal) | ratio 95 % CI (delta method) | win rate (wins / ties / losses) "
            "| p t-test (Holm) | p Wilcoxon (Holm) | p sign (Holm) | d_z "
            "| median step time | fallbacks |")
    lines += [head, "|" + "|".join(["---"] * 15) + "|"]
    n = reward_decimals(stats)
    for c in stats.controllers:
        cmp_ = next((p for p in stats.comparisons if p.a == c.label), None)
        if cmp_ is None:
            win = ptt = pw = ps = dz = nci = rci = "–"
        else:
            nci, rci = _fmt_pct_ci(cmp_.normalized_ci95), _fmt_pct_ci(cmp_.ratio_ci95)
            win = (f"{100 * cmp_.win_rate:.0f} % ({cmp_.wins} / {cmp_.ties} / {cmp_.losses})"
                   if math.isfinite(cmp_.win_rate) else "–")
            ptt = f"{_fmt_p(cmp_.ttest.pvalue)} ({_fmt_p(cmp_.ttest.pvalue_holm)})"
            pw = f"{_fmt_p(cmp_.wilcoxon.pvalue)} ({_fmt_p(cmp_.wilcoxon.pvalue_holm)})"
            ps = f"{_fmt_p(cmp_.sign.pvalue)} ({_fmt_p(cmp_.sign.pvalue_holm)})"
            dz = _fmt_dz(cmp_.cohen_dz)
        name = _cell(c.label) + (" (baseline)" if c.label == base else "")
        norm = f"{100 * c.normalized:.1f} %" if math.isfinite(c.normalized) else "–"
        ci = f"[{c.ci95[0]:.{n}f}, {c.ci95[1]:.{n}f}]" if math.isfinite(c.ci95[0]) else "–"
        st = _fmt_seconds(c.step_time_median_s)
        fb = f"{100 * c.fallback_share:.1f} %" if math.isfinite(c.fallback_share) else "–"
        mean = f"{c.mean_reward:.{n}f}" if math.isfinite(c.mean_reward) else "–"
        lines.append(f"| {name} | {c.n_ok} | {c.n_failed} | {mean} | {ci} | {norm} | {nci} | {rci} | {win} "
                     f"| {ptt} | {pw} | {ps} | {dz} | {st} | {fb} |")
    unscaled = [f"`{p.a}` ({p.baseline_mean:.4g})" for p in stats.comparisons
                if math.isfinite(p.baseline_mean) and p.baseline_mean <= 0]
    if unscaled:
        lines += ["", "**Not normalised:** the baseline's mean reward on the runs it shares with "
                  f"{', '.join(unscaled)} is <= 0, and a ratio to it does not order the controllers; "
                  "compare the rewards, the paired tests and the win rates instead."]
    failing = [c for c in stats.controllers if c.n_failed]
    if failing:
        lines += ["", "**Failed runs** (the first of each controller; every run's error and traceback are "
                  "in runs/<controller>/r*.json):", ""]
        lines += [f"- `{c.label}`: {c.n_failed} failed; {c.first_error}" for c in failing]
    falling = [c for c in stats.controllers if c.top_fallback]
    if falling:
        lines += ["", "**Fallbacks**, the most frequent reason of each controller (steps):", ""]
        lines += [f"- `{c.label}`: {c.top_fallback}" for c in falling]
    partial = [f"`{p.a}` on {p.n_pairs}" for p in stats.comparisons if p.n_pairs < definition["runs"]]
    if partial:
        lines += ["", f"**Paired on fewer runs than the study's {definition['runs']}:** {', '.join(partial)} "
                  "(the runs both it and the baseline completed; the normalised value, the win rate and "
                  "the tests count only those, and a failed run counts as neither a win nor a loss: where "
                  "runs fail on the hard cases, read the failed column next to them). The avg step reward "
                  "and its interval are over each controller's own completed runs, so there a controller "
                  "that fails on the hard runs looks better than it is; compare on the paired columns."]
    few = [p for p in stats.comparisons if 0 < p.n_pairs <= 5]
    if few:
        n = max(p.n_pairs for p in few)
        lines += ["", f"**Few paired runs:** {', '.join(f'`{p.a}` on {p.n_pairs}' for p in few)}. With n paired "
                  f"runs the smallest two-sided p-value the Wilcoxon and sign tests can give is 2^(1-n) "
                  f"({2.0 ** (1 - n):.3g} for n = {n}; larger when zero differences drop out), so below 6 "
                  "neither can reach 0.05; with 1, the t-test is undefined. Such a study shows that the "
                  "controllers run, not which is better."]
    lines += _constant_note([f"`{p.a}`" for p in stats.comparisons if _is_shift(p)], " from the baseline",
                            "the normalised interval (it takes the baseline's mean as known; the ratio interval "
                            "carries its spread)")
    missing = sum(c.n_missing for c in stats.controllers)
    if missing:
        lines += ["", f"**{missing} (controller, run) pairs not computed yet** (re-run the same command to "
                  "complete the study)."]
    # per comparison: each ratio divides by the baseline's mean on the runs it shares with it
    unstable = [f"`{p.a}` ([{p.baseline_ci95[0]:.4g}, {p.baseline_ci95[1]:.4g}] on {p.n_pairs})"
                for p in stats.comparisons if math.isfinite(p.normalized) and p.ties < p.n_pairs
                and math.isfinite(p.baseline_ci95[0]) and p.baseline_ci95[0] <= 0.0 <= p.baseline_ci95[1]]
    if unstable:
        lines += ["", "**Normalised values unstable:** the baseline's mean reward on the runs it shares with "
                  f"{', '.join(unstable)} is positive but its 95 % interval there contains 0, so a ratio to it "
                  "can take any size; compare the rewards, the paired tests and the win rates instead."]
    methods = sorted({p.wilcoxon.method for p in stats.comparisons + stats.pairwise if p.wilcoxon.method})
    lines += ["", "win rate: share of paired runs with a strictly larger average step reward than the "
              "baseline (ties, equal within 1e-12 of the run's size, count as not winning: the larger of its two "
              "rewards and of their mean |step reward|, at least the sample's median |reward|); d_z: "
              "Cohen's effect size of the paired differences (mean / standard deviation); Wilcoxon: "
              "signed-rank test of the nonzero differences (zeros dropped), its p-value "
              + (" / ".join(_WILCOXON_METHODS[m] for m in methods) if methods
                 else "1 where every paired difference is a tie (none to rank)")
              + "; sign test: two-sided binomial on the signs of the nonzero differences; "
              "fallbacks: share of steps where the controller used its fallback.", ""]
    lines += _compute_time_lines(stats)
    lines += _controller_lines(definition, beliefs)
    lines += _pairwise_lines(stats)
    lines += _approximation_lines(approximation)
    lines += _planning_reward_lines(study, definition["horizon"], figures)
    for f in figures:
        lines += [f"![{f}]({f})", ""]
    return "\n".join(lines)


#: The versions the provenance table shows, in its columns (the manifest keeps them all).
_PROVENANCE_COLUMNS = ("nmpc-compare", "nmpc-compare source", "python", "numpy", "scipy", "casadi")


def _provenance_lines(history) -> list:
    """What made the runs: each command that opened the results (study.json's ``history``: the
    first and the latest) with its time, versions and study file hash, and the report's own versions."""
    from .._provenance import file_sha256, software
    lines = ["## Provenance", ""]
    if history:
        lines += ["The commands that ran the study in this directory (UTC; the versions each ran with; the "
                  "study file's SHA-256, first 12 digits; \"nmpc-compare source\": the same of the package's "
                  "own code, which tells commits apart where its version does not; `study.json` keeps the first "
                  "and the latest 49, with the platform; a command from before this record has no time or "
                  "versions):", "",
                  "| at | command | " + " | ".join(_PROVENANCE_COLUMNS) + " | study file |",
                  "|" + "|".join(["---"] * (3 + len(_PROVENANCE_COLUMNS))) + "|"]
        for h in history:
            soft = h.get("software") or {}
            digest = (h.get("source_sha256") or "")[:12] or "–"
            command = _cell(h.get("command") or "(from Python)")
            lines.append(f"| {h.get('at') or '–'} | {command} | "
                         + " | ".join(str(soft.get(k, "–")) for k in _PROVENANCE_COLUMNS) + f" | {digest} |")
        lines.append("")
        last = history[-1]
        path, digest = last.get("source_file"), last.get("source_sha256")
        if path:
            lines += [f"Study file of the last command: `{path}`.", ""]
        if path and digest:
            now = file_sha256(path)
            if now is None:
                lines += [f"(The study file {path} cannot be read now.)", ""]
            elif now != digest:
                lines += [f"**The study file {path} has changed since the last command** (SHA-256 now "
                          f"{now[:12]}).", ""]
    else:
        lines += ["(The runs were stored by a version that kept no record of its commands.)", ""]
    soft = software()
    lines += ["This report was written with " + ", ".join(f"{k} {v}" for k, v in soft.items() if k != "platform")
              + f", on {soft['platform']}.", ""]
    return lines


def _same_function(f, g) -> bool:
    return f is g or all(np.array_equal(getattr(f, a), getattr(g, a))
                         for a in ("gm_weights", "gm_means", "gm_covs", "dm_weights", "dm_points"))


def _planning_reward_lines(study, horizon: int, figures) -> list:
    """A note when the controllers plan with state rewards other than g_0^x, the one that
    reward.png draws and the runs are scored with (a stage-dependent Reward, or a terminal
    reward of its own); a time-variant reward's figure says it varies with k."""
    if study is None or "reward.png" not in figures:
        return []
    reward = study.problem[1]
    if reward.time_variant:
        return []
    g0 = reward.stage(0).state
    stages = [n for n in range(1, horizon) if not _same_function(reward.stage(n).state, g0)]
    terminal = not _same_function(reward.terminal, g0)
    if not stages and not terminal:
        return []
    parts = []
    if stages:
        parts.append(f"the state reward of plan stage{'s' if len(stages) > 1 else ''} "
                     f"n = {', '.join(map(str, stages))}")
    if terminal:
        parts.append(f"the terminal reward g_N (n = N = {horizon})")
    return [f"**reward.png draws g_0^x**, the reward the runs are scored with; the controllers plan "
            f"with other rewards as well, not drawn: {' and '.join(parts)} differ from it.", ""]


def _as_stored(study, definition: dict):
    """``study`` with the stored definition's runs, steps, seed, horizon and initial states (the
    distribution the runs were drawn from): what its identity is compared as."""
    study = study.replace(**{k: definition[k] for k in ("runs", "steps", "seed", "horizon")})
    initial = initial_from_description(definition.get("initial"))
    return study if initial is None else study.replace(initial=initial)


def _same_problem(manifest: dict, study) -> bool:
    """Whether ``study`` has the system and reward the stored runs were made with: the stored
    identity is that of the stored definition and the problem's fingerprint."""
    from .definition import identity_of
    from .definition import FINGERPRINT_VERSION
    return manifest.get("identity") in (identity_of(manifest.get("definition") or {}, study.problem_fingerprint(v))
                                        for v in range(FINGERPRINT_VERSION, 0, -1))


def write_report(out, *, study=None, command: str | None = None, workers: int = 1,
                 to=None) -> StudyStatistics:
    """Write report.md, summary.json and the figures into ``out`` from its stored runs.

    ``study``: the Study (for the reward and value-function figures); default: re-loaded from
    the source in the manifest, and those figures are left out if that is not possible.
    ``workers``: processes that draw the figures (1: in this process). As with any
    multiprocessing, a script that passes more than 1 needs ``if __name__ == "__main__":``.
    ``to``: write them into this directory instead (created if missing), leaving ``out`` as it
    is, e.g. on read-only storage; it may not hold a study's results itself.
    """
    import multiprocessing
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        from .execution import _GUARD_HINT     # a worker re-importing the main script
        raise RuntimeError(f"write_report was called while a worker process was starting: {_GUARD_HINT}")
    from .definition import Study
    if study is not None and not isinstance(study, Study):
        hint = " (load it with load_experiment(...))" if isinstance(study, (str, os.PathLike)) else ""
        raise TypeError(f"study must be a Study or None, got {type(study).__name__}{hint}")
    check_positive_int(workers, "workers")
    store = ResultStore(out)
    store.manifest()                    # a directory without a study is refused, not created
    dest = store.root if to is None else _report_destination(store, to)
    hint = (f"write the report elsewhere with `nmpc-compare report {shlex.quote(os.fspath(out))} --to DIR` "
            f"(write_report(..., to=DIR))")
    # not while a study writes runs: one snapshot of them
    with store.lock(reading=dest != store.root, hint=hint):
        return _write_report(out, study, command, workers, dest)


def _report_destination(store: ResultStore, to) -> str:
    """The absolute directory ``to`` for the report of ``store``'s runs, made if missing."""
    if not isinstance(to, (str, os.PathLike)) or not os.fspath(to).strip():
        raise TypeError(f"to must be the path of a directory (str or os.PathLike), got {to!r}")
    dest = os.path.abspath(os.fspath(to))
    real, root = os.path.realpath(dest), os.path.realpath(store.root)
    if real == root:
        return store.root
    if os.path.commonpath([real, root]) == root:
        raise StudyError(f"the report's directory {dest} is inside the study's {store.root}, which a report "
                         f"elsewhere leaves as it is; choose another --to")
    if os.path.exists(dest) and not os.path.isdir(dest):
        raise StudyError(f"the report's directory {dest} is a file, not a directory; choose another --to")
    if os.path.exists(os.path.join(dest, MANIFEST)):
        raise StudyError(f"the report's directory {dest} holds a study's results; its report would "
                         f"no longer be theirs: choose another --to")
    try:
        os.makedirs(dest, exist_ok=True)
    except OSError as exc:
        raise StudyError(f"cannot create the report's directory {dest} ({exc.strerror or exc}); "
                         f"choose another --to") from None
    return dest


def _write_report(out, study, command, workers, dest) -> StudyStatistics:
    definition, records, stats = load_results(out)
    edited = unloadable = None
    root = ResultStore(out).root
    manifest = ResultStore(out).manifest()
    if command is None:
        command = manifest.get("command")
    try:                    # compared as the runs were made: their steps, horizon and initial states
        other = study is not None and not _same_problem(manifest, _as_stored(study, definition))
    except Exception:       # a system or reward that cannot be built: said below, as for a loaded study
        other = False
    if other:               # its reward and value-function figures would be drawn next to runs of another problem
        raise StudyError(f"the study given to write_report has another system or reward than the one the runs "
                         f"in {root} were stored for; pass that study, or none (its study file is loaded)")
    summary = summary_dict(definition, stats)
    # a directory other than ``out`` is cleared of stale figures only if it held a report: a
    # figure-named file in any other one is not this package's to delete
    ours = dest == root or any(os.path.exists(os.path.join(dest, n)) for n in ("report.md", "summary.json"))
    atomic_write_text(os.path.join(dest, "summary.json"), dumps_strict(summary, indent=2) + "\n")
    naming = study                          # whose controllers the report's commands may name
    if study is None and definition.get("source"):
        try:
            from .loading import load_experiment
            study = naming = load_experiment(definition["source"])
            study = _as_stored(study, definition)
            # a study file edited since its runs were stored would draw another reward or system
            # next to them: the figures need the same problem (the other identity fields can
            # differ, e.g. a study made with .replace(experiment=...) from the file's)
            if not _same_problem(manifest, study):
                study, edited = None, definition["source"]
        except Exception as exc:   # the report of the stored runs does not need it, but says so
            study, unloadable = None, f"{definition['source']} could not be loaded ({one_line(exc, NOTE_LIMIT)})"
    elif study is None:
        unloadable = ("the runs were stored from a Study made in Python, with no study file to load its "
                      "system and reward from; `write_report(DIR, study=study)` draws them")
    system = reward = None
    if study is not None:
        try:
            system, reward = study.problem
        except Exception as exc:
            study, unloadable = None, f"the study's system or reward could not be built ({one_line(exc, NOTE_LIMIT)})"
    state_names = list(system.state_names) if system is not None else None
    input_names = list(system.input_names) if system is not None else None
    jobs = []       # (file, function, arguments); each returns True if it drew, else falsy or why not
    run = _example_run(records, definition["runs"])
    if run is not None:
        peaks = None
        if reward is not None and reward.time_variant and reward.dim <= 2:
            peaks = reward_peaks(reward, definition["steps"], *_trajectory_box(system, definition, records, run))
        jobs.append(("trajectories.png", _fig_trajectories, (records, run, state_names, peaks, input_names)))
        jobs.append(("step_reward.png", _fig_step_reward, (records, run, bool(reward is not None and reward.time_variant))))
    if stats.comparisons:
        jobs.append(("differences.png", _fig_differences, (records, definition["baseline"], stats)))
    if system is not None:
        jobs.append(("reward.png", _fig_reward, (study, definition, records, run)))
    if study is not None:
        jobs.append(("value_function.png", _draw_value_function, (study, definition)))
    drawn = _draw([(fn, (os.path.join(dest, name),) + args) for name, fn, args in jobs], workers)
    figures = [name for (name, _, _), ok in zip(jobs, drawn) if ok is True]
    # Without the study, the reward and value-function figures of an earlier report in ``out``
    # (drawn for these very runs: another problem is another study) are kept, copied if the
    # report goes elsewhere; any other figure this report does not draw is stale (removed
    # where a report was before, ``ours``).
    kept = [name for name in ("reward.png", "value_function.png")
            if study is None and os.path.exists(os.path.join(root, name))]
    for name in FIGURES:
        if name in kept and dest != root:
            atomic_write(os.path.join(dest, name), pathlib.Path(root, name).read_bytes())
        elif name not in figures and name not in kept and ours:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(os.path.join(dest, name))
    if naming is study and study is not None and definition.get("source"):
        try:               # the file's own controllers (the caller's study may name only a few)
            from .loading import load_experiment
            naming = load_experiment(definition["source"])
        except Exception:
            pass
    text = _markdown(definition, stats, figures + kept, command, stored=stored_elsewhere(root, definition),
                     approximation=lost_mass_summary(records), study=naming,
                     stored_runs=stored_runs_beyond(root, definition), beliefs=stored_beliefs(manifest))
    why = (f"{edited} defines another study now than the one these runs were stored for" if edited
           else unloadable)
    if why and kept:
        text += (f"\n**Reward and value-function figures not redrawn:** {why}; "
                 f"{' and '.join(kept)} {'is' if len(kept) == 1 else 'are'} kept from an earlier report of these runs.\n")
    elif why:
        text += f"\n**Reward and value-function figures left out:** {why}.\n"
    for (name, _, _), why in zip(jobs, drawn):
        if isinstance(why, str):
            text += f"\n**{name} left out:** {why}.\n"
    if run is None and any(r is not None for recs in records.values() for r in recs):
        text += ("\n**trajectories.png and step_reward.png left out:** no run was completed by every "
                 "controller (they show the first such run, all controllers side by side).\n")
    text += "\n" + "\n".join(_provenance_lines(manifest.get("history")))
    atomic_write_text(os.path.join(dest, "report.md"), text + "\n")
    return stats
