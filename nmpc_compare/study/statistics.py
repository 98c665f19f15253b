"""Paired statistics of a study: every controller against the baseline, run by run.

Per controller: the mean of its completed runs' average step rewards with a 95 % t-interval.
Against the baseline, on the runs that both completed: the normalised mean (mean / the
baseline's mean on the same runs; 1.0 = baseline; only for a positive baseline mean) with the
paired 95 % interval of the difference in the same units, paired t-test
(``scipy.stats.ttest_rel``), Wilcoxon signed-rank (``scipy.stats.wilcoxon`` on the nonzero
differences, zeros dropped as Wilcoxon did; its p-value exact for up to 50 of them, else the
normal approximation: ``TestResult.method`` says which; with ties in |d| the exact null
distribution is that of the sum of midranks over all 2^n sign flips), sign test (``scipy.stats.binomtest`` on
the signs of the nonzero differences), win rate (share of paired runs with a strictly larger
reward; ties count as not winning, and are counted), and the effect size Cohen's
d_z = mean(diff) / sd(diff).
Holm's step-down correction is applied per test across the controllers compared with the
baseline (each test is one family of hypotheses, the same size for every test: a comparison
whose test is undefined counts in it, not rejected).

Between the other controllers, ``pairwise`` compares every pair (a before b in the study's
order) the same way on the runs both completed, with Holm per test across those pairs (a
second family: a reviewer asking "is DP as good as the tree search?" asks it there).

A difference within 1e-12 (``ROUNDING``) of its run's size is rounding, not a difference: the
size is the largest of the run's two |rewards|, of the mean |step reward| they are averaged
from (a run whose signed step rewards cancel to ~0 is rounded on theirs) and of the sample's
median |reward| (a floor). Such a difference is a tie, and a pair whose
differences are all ties is identical (t-test p = 1, d_z NaN); for the Wilcoxon ranks, two
magnitudes that differ by no more than their runs' rounding tie (grouped from the smallest up,
each group within rounding of its smallest member: not chained). Differences that one constant
matches up to each run's rounding (a constant shift) count as constant: no t statistic (p NaN),
d_z = ±inf, a zero-width interval. (Each run's own rounding, not the sample's largest reward:
one run of reward 1e9 would otherwise make every difference below 1e-3 in the others a tie.)
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

from .._validation import as_float_array

__all__ = ["ControllerStats", "TestResult", "PairedComparison", "StudyStatistics", "holm",
           "paired_comparison", "controller_stats", "study_statistics", "runs_frame"]

TESTS = ("ttest_rel", "wilcoxon", "sign")

#: Relative to a run's size (the module docstring): differences this small are rounding (ties).
ROUNDING = 1e-12
#: The Wilcoxon p-value is exact for at most this many nonzero differences (ties or not).
WILCOXON_EXACT_MAX = 50


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjusted p-values. A NaN entry (a test undefined for that comparison:
    one paired run, say) stays NaN and counts as a hypothesis of the family that is not
    rejected, as if its p were 1: leaving it out would shrink the family, and each test's
    family would then have its own size."""
    p = as_float_array(pvalues, "pvalues", ndim=1, allow_empty=True, finite=False)
    if np.any((p < 0) | (p > 1)):
        raise ValueError(f"pvalues must lie in [0, 1] (NaN for a missing test), got {p[(p < 0) | (p > 1)][0]}")
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    if ok.size == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    adjusted = np.minimum(1.0, np.maximum.accumulate((p.size - np.arange(ok.size)) * p[order]))
    out[order] = adjusted
    return out


@dataclass(frozen=True)
class TestResult:
    """One test of a against b: its statistic and p-value, the Holm-adjusted p-value, and how
    the p-value was computed ("exact" or "normal" for Wilcoxon; "" otherwise)."""

    test: str
    statistic: float
    pvalue: float
    pvalue_holm: float = float("nan")
    method: str = ""


@dataclass(frozen=True)
class ControllerStats:
    """One controller's runs: mean average step reward and its 95 % CI (over its completed runs),
    the normalised mean (1.0 = baseline; on the runs both completed, NaN unless the baseline's
    mean there is positive), the number of completed, failed and missing runs, the median step
    time, and the share of steps that fell back.

    Compute time, over every stored step (a failed run's steps before it failed included):
    ``step_time_median_s`` the median wall time of a step, ``step_cpu_time_median_s`` the median
    CPU time of its thread; ``offline_time_s`` the offline work done before steps' clocks started,
    summed (over every worker that did it); ``build_time_median_s`` the median construction time
    over the ``n_builds`` runs that built their process's instance. Those three are recorded by
    ``n_timed_runs`` of the ``n_stored_runs`` stored runs (files written before they were
    recorded have none; NaN and 0 builds where no run has them)."""

    label: str
    n_ok: int
    n_failed: int
    n_missing: int
    mean_reward: float
    ci95: tuple
    normalized: float
    step_time_median_s: float
    fallback_share: float
    first_error: str | None = None      # "run r: message" of its first failed run
    top_fallback: str | None = None     # "n of m: reason", its most frequent kind of fallback
    step_cpu_time_median_s: float = float("nan")
    offline_time_s: float = float("nan")
    build_time_median_s: float = float("nan")
    n_builds: int = 0
    n_timed_runs: int = 0
    n_stored_runs: int = 0


@dataclass(frozen=True)
class PairedComparison:
    """Controller ``a`` against the baseline ``b`` on their ``n_pairs`` jointly completed runs.

    ``normalized`` = mean(a) / mean(b) on those runs and ``normalized_ci95`` = 1 + the paired
    95 % interval of the difference / mean(b) (the baseline's mean taken as known: the t-test on
    that scale); ``ratio_ci95`` is a 95 % interval for the ratio of the two means itself, by the
    delta method (se = sd(a - R b) / (sqrt(n) mean(b)), t quantile on n - 1 degrees of freedom),
    which also carries the baseline mean's sampling error. All NaN unless mean(b) > 0, since a
    ratio to a non-positive mean does not order controllers. ``baseline_ci95``: the 95 %
    t-interval of mean(b) on the paired runs (where it holds 0, the ratio can take any size).
    """

    a: str
    b: str
    n_pairs: int
    baseline_mean: float
    mean_difference: float
    ci95_difference: tuple
    normalized: float
    normalized_ci95: tuple
    win_rate: float
    wins: int
    ties: int
    losses: int
    cohen_dz: float
    ttest: TestResult
    wilcoxon: TestResult
    sign: TestResult
    ratio_ci95: tuple = (float("nan"), float("nan"))
    baseline_ci95: tuple = (float("nan"), float("nan"))

    def tests(self) -> tuple:
        return (self.ttest, self.wilcoxon, self.sign)


def _nan_ci():
    return (float("nan"), float("nan"))


def _is_constant(x: np.ndarray, scale: float = 0.0) -> bool:
    """Whether the sample (n >= 2) is constant up to rounding: its sd (ddof=1) at most ROUNDING
    of its largest magnitude or of ``scale`` (the magnitude of what it was computed from)."""
    return float(np.std(x, ddof=1)) <= ROUNDING * max(float(np.max(np.abs(x))), scale)


def _rounding(xa: np.ndarray, xb: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Each pair's rounding: ROUNDING times the largest of its two values' magnitudes, its
    ``scale`` (the magnitude of what they were computed from: a run reward that is the mean of
    step rewards cancelling to ~0 is rounded on their size, not its own) and the sample's
    median magnitude (a floor for pairs whose scale is unknown)."""
    size = np.maximum(np.abs(xa), np.abs(xb))
    if scale is not None:
        size = np.maximum(size, scale)
    return ROUNDING * np.maximum(size, float(np.median(size)) if size.size else 0.0)


def _constant_within(x: np.ndarray, tol: np.ndarray) -> bool:
    """Whether one constant lies within tol_i of every x_i (the sample is constant up to each
    entry's own rounding)."""
    return bool(x.size) and float(np.max(x - tol)) <= float(np.min(x + tol))


def _tie_magnitudes(nonzero: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """The nonzero differences with magnitudes equal up to rounding set to the smallest of
    them, signs kept: in increasing order, a magnitude joins the group of the smallest one not
    yet grouped (its anchor) if it is no further from the anchor than their two roundings.
    Anchored, not chained: neighbours each within rounding of the next would otherwise tie
    magnitudes any number of roundings apart (40 differences 1.5e-3 apart on rewards of 1e9,
    whose rounding is 1e-3, were one tie, and the Wilcoxon test the sign test)."""
    m = np.abs(nonzero)
    order = np.argsort(m, kind="stable")
    ms, ts = m[order], tol[order]
    snapped = np.empty_like(ms)
    anchor = 0
    for i in range(ms.size):
        if ms[i] - ms[anchor] > ts[i] + ts[anchor]:
            anchor = i
        snapped[i] = ms[anchor]
    out = np.empty_like(m)
    out[order] = snapped
    return np.sign(nonzero) * out


def _signed_rank_null(doubled_ranks: np.ndarray) -> np.ndarray:
    """The null distribution of W+ = the sum of the ranks of the positive differences when each
    sign is + or - with probability 1/2: P(2 W+ = j) for j = 0 ... sum(doubled_ranks), from the
    doubled (integer) midranks. The product of the n factors (1 + z^r) / 2, one rank at a time."""
    pmf = np.zeros(int(doubled_ranks.sum()) + 1)
    pmf[0] = 1.0
    top = 0
    for r in doubled_ranks:                  # n <= WILCOXON_EXACT_MAX factors
        pmf[r:top + r + 1] += pmf[:top + 1].copy()
        pmf[:top + r + 1] *= 0.5
        top += r
    return pmf


def _wilcoxon_exact_ties(nonzero: np.ndarray) -> TestResult:
    """The exact two-sided Wilcoxon p-value with tied magnitudes (midranks): scipy's exact
    distribution assumes distinct ranks, and its permutation method enumerates 2^n flips."""
    ranks = stats.rankdata(np.abs(nonzero))
    doubled = np.rint(2.0 * ranks).astype(np.int64)         # midranks are multiples of 1/2
    pmf = _signed_rank_null(doubled)
    w2 = int(doubled[nonzero > 0].sum())
    tail = min(float(pmf[:w2 + 1].sum()), float(pmf[w2:].sum()))
    statistic = min(w2, int(doubled.sum()) - w2) / 2.0        # min(W+, W-), as scipy reports it
    return TestResult("wilcoxon", statistic, min(1.0, 2.0 * tail), method="exact")


def _wilcoxon(nonzero: np.ndarray) -> TestResult:
    """The Wilcoxon signed-rank test of the nonzero differences, with the p-value's method
    chosen here (not by scipy's "auto", whose choice counted the dropped zeros and has changed
    between versions)."""
    n = nonzero.size
    ties = np.unique(np.abs(nonzero)).size < n
    if n > WILCOXON_EXACT_MAX:
        w = stats.wilcoxon(nonzero, method="asymptotic")
        return TestResult("wilcoxon", float(w.statistic), float(w.pvalue), method="normal")
    if ties:
        return _wilcoxon_exact_ties(nonzero)
    w = stats.wilcoxon(nonzero, method="exact")
    return TestResult("wilcoxon", float(w.statistic), float(w.pvalue), method="exact")


def _mean_ci(x: np.ndarray, scale: float = 0.0, constant: bool | None = None) -> tuple:
    """The 95 % t-interval of the mean of x; zero-width where x is constant (``constant``, or
    else up to ROUNDING of its largest magnitude or of ``scale``)."""
    if x.size < 2:
        return _nan_ci()
    if _is_constant(x, scale) if constant is None else constant:
        m = float(np.mean(x))
        return (m, m)
    ci = stats.ttest_1samp(x, 0.0).confidence_interval(0.95)
    return (float(ci.low), float(ci.high))


def _ratio_ci(xa: np.ndarray, xb: np.ndarray, ratio: float, mean_b: float, scale=None) -> tuple:
    """The delta-method 95 % interval of mean(a) / mean(b): the t-interval of the linearised
    residuals a - R b, divided by mean(b)."""
    residual = xa - ratio * xb
    if residual.size < 2:
        return _nan_ci()
    centred = residual - np.mean(residual)
    rounding = _rounding(xa, ratio * xb, None if scale is None else scale * max(1.0, abs(ratio)))
    constant = _constant_within(centred, rounding)
    low, high = _mean_ci(centred, constant=constant)     # centred: the half-width
    return (ratio + low / mean_b, ratio + high / mean_b)


def paired_comparison(a: str, b: str, xa, xb, scale=None) -> PairedComparison:
    """Compare the paired samples xa (a's run rewards) and xb (b's) of equal length.

    ``scale``: optional, per pair, the magnitude of what its two rewards were computed from
    (``study_statistics`` gives the larger mean |step reward| of the two runs), for the
    rounding that decides ties (module docstring)."""
    xa, xb = (as_float_array(x, name, allow_empty=True, finite=False) for x, name in ((xa, "xa"), (xb, "xb")))
    if xa.shape != xb.shape or xa.ndim != 1:
        raise ValueError(f"xa and xb must be paired 1-D samples of equal length, got {xa.shape} and {xb.shape}")
    if scale is not None:
        scale = as_float_array(scale, "scale", shape=xa.shape, allow_empty=True)
        if np.any(scale < 0):
            raise ValueError("scale must be non-negative magnitudes, one per pair")
    for x, name in ((xa, "xa"), (xb, "xb")):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} must be finite; entry {int(np.flatnonzero(~np.isfinite(x))[0])} is {x[~np.isfinite(x)][0]} "
                             f"(a failed run's NaN in runs_frame()? compare the runs both completed)")
    diff = xa - xb
    n = diff.size
    nan = float("nan")
    tol = _rounding(xa, xb, scale)                  # each run's own rounding
    signed = np.where(np.abs(diff) <= tol, 0.0, diff)      # rounding is a tie
    wins, losses = int(np.sum(signed > 0)), int(np.sum(signed < 0))
    ties = n - wins - losses
    nonzero = wins + losses
    identical = n >= 1 and nonzero == 0
    constant = n >= 2 and _constant_within(diff, tol)
    sd = float(np.std(diff, ddof=1)) if n >= 2 else nan
    if n >= 2 and not identical and not constant:
        t = stats.ttest_rel(xa, xb)
        ttest = TestResult("ttest_rel", float(t.statistic), float(t.pvalue))
        dz = float(np.mean(diff) / sd)
    else:
        # zero variance of the differences, up to rounding: no t statistic (identical, or a
        # constant shift, whose t would be rounding noise divided by rounding noise)
        ttest = TestResult("ttest_rel", nan, 1.0 if n >= 2 and identical else nan)
        dz = nan if n < 2 or identical else float(np.sign(np.mean(diff)) * np.inf)
    if nonzero >= 1:
        # magnitudes equal up to rounding are ties for the ranks too
        keep = signed != 0
        wilcoxon = _wilcoxon(_tie_magnitudes(signed[keep], tol[keep]))
        s = stats.binomtest(wins, nonzero, 0.5)
        sign = TestResult("sign", float(wins), float(s.pvalue))
    else:
        wilcoxon = TestResult("wilcoxon", nan, 1.0 if n else nan)
        sign = TestResult("sign", 0.0 if n else nan, 1.0 if n else nan)
    mean_b = float(np.mean(xb)) if n else nan
    ci_diff = _mean_ci(diff, constant=constant)
    if mean_b > 0:
        normalized = float(np.mean(xa)) / mean_b
        normalized_ci = (1.0 + ci_diff[0] / mean_b, 1.0 + ci_diff[1] / mean_b)
        ratio_ci = _ratio_ci(xa, xb, normalized, mean_b, scale)
    else:
        normalized, normalized_ci, ratio_ci = nan, _nan_ci(), _nan_ci()
    return PairedComparison(a=a, b=b, n_pairs=n, baseline_mean=mean_b,
                            mean_difference=float(np.mean(diff)) if n else nan,
                            ci95_difference=ci_diff, normalized=normalized, normalized_ci95=normalized_ci,
                            win_rate=wins / n if n else nan,
                            wins=wins, ties=ties, losses=losses, cohen_dz=dz,
                            ttest=ttest, wilcoxon=wilcoxon, sign=sign, ratio_ci95=ratio_ci,
                            baseline_ci95=_mean_ci(xb))


@dataclass(frozen=True)
class StudyStatistics:
    """Everything the report shows: per-controller statistics and the comparisons."""

    baseline: str
    controllers: tuple          # ControllerStats, in the study's order
    comparisons: tuple          # PairedComparison for every controller but the baseline
    pairwise: tuple = ()        # PairedComparison a vs b for every pair of the other controllers

    def controller(self, label: str) -> ControllerStats:
        """The statistics of the controller ``label`` (KeyError naming the study's labels if none)."""
        for c in self.controllers:
            if c.label == label:
                return c
        raise KeyError(f"no controller {label!r}; the study's: {', '.join(c.label for c in self.controllers)}")

    def comparison(self, label: str) -> PairedComparison:
        """The comparison of the controller ``label`` with the baseline."""
        for c in self.comparisons:
            if c.a == label:
                return c
        compared = ", ".join(c.a for c in self.comparisons) or "none"
        if label == self.baseline:
            raise KeyError(f"{label!r} is the baseline, which is not compared with itself; compared with it: "
                           f"{compared}")
        raise KeyError(f"no comparison for {label!r}; compared with the baseline {self.baseline!r}: {compared}")

    def to_frame(self):
        """One row per controller: its statistics and, but for the baseline, the comparison."""
        import pandas as pd
        rows = []
        for c in self.controllers:
            row = asdict(c)
            row["ci95_low"], row["ci95_high"] = row.pop("ci95")
            cmp_ = next((p for p in self.comparisons if p.a == c.label), None)
            if cmp_ is not None:
                row.update(win_rate=cmp_.win_rate, n_pairs=cmp_.n_pairs,
                           mean_difference=cmp_.mean_difference,
                           normalized_ci95_low=cmp_.normalized_ci95[0],
                           normalized_ci95_high=cmp_.normalized_ci95[1],
                           ratio_ci95_low=cmp_.ratio_ci95[0], ratio_ci95_high=cmp_.ratio_ci95[1],
                           cohen_dz=cmp_.cohen_dz)
                for t in cmp_.tests():
                    row[f"{t.test}_statistic"] = t.statistic
                    row[f"{t.test}_pvalue"] = t.pvalue
                    row[f"{t.test}_pvalue_holm"] = t.pvalue_holm
            rows.append(row)
        return pd.DataFrame(rows).set_index("label")

    def comparisons_frame(self, pairwise: bool = False):
        """One row per (comparison, test): against the baseline, or with ``pairwise`` between the
        other controllers (Holm within each family)."""
        import pandas as pd
        rows = [{"a": p.a, "b": p.b, **asdict(t)} for p in (self.pairwise if pairwise else self.comparisons)
                for t in p.tests()]
        return pd.DataFrame(rows, columns=["a", "b", "test", "statistic", "pvalue", "pvalue_holm", "method"])

    def pair(self, a: str, b: str) -> PairedComparison:
        """The comparison of ``a`` with ``b``: b the baseline, or a before b in the study's order (``pairwise``)."""
        for p in self.comparisons + self.pairwise:
            if (p.a, p.b) == (a, b):
                return p
        if any((p.a, p.b) == (b, a) for p in self.comparisons + self.pairwise):
            raise KeyError(f"no comparison of {a!r} with {b!r}, but one of {b!r} with {a!r}: pair({b!r}, {a!r}) "
                           f"(comparisons are with the baseline second, and pairwise ones ordered as in the study)")
        raise KeyError(f"no comparison of {a!r} with {b!r}; pairwise ones are ordered as in the study: "
                       f"{[(p.a, p.b) for p in self.pairwise]}")


def controller_stats(label: str, records: list, normalized: float) -> ControllerStats:
    """Statistics of one controller's run records (None for a run not stored); ``normalized``
    comes from its paired comparison (1.0 for the baseline itself)."""
    ok = [r for r in records if r is not None and r.ok]
    failures = [r for r in records if r is not None and not r.ok]
    failed = len(failures)
    first_error = (f"run {failures[0].run}: " + " ".join(str(failures[0].error).split())) if failures else None
    missing = sum(1 for r in records if r is None)
    x = np.array([r.average_reward for r in ok])
    mean = float(np.mean(x)) if x.size else float("nan")
    stored = ok + failures
    flags = np.concatenate([r.fell_back for r in ok]) if ok else np.zeros(0)
    builds = [r.build_time_s for r in stored if r.build_time_s is not None]
    offline = _stored_steps(stored, "offline_times")
    return ControllerStats(label=label, n_ok=len(ok), n_failed=failed, n_missing=missing,
                           mean_reward=mean, ci95=_mean_ci(x),
                           normalized=float(normalized),
                           step_time_median_s=_median(_stored_steps(stored, "step_times")),
                           fallback_share=float(np.mean(flags)) if flags.size else float("nan"),
                           first_error=first_error, top_fallback=_top_fallback(ok),
                           step_cpu_time_median_s=_median(_stored_steps(stored, "step_cpu_times")),
                           offline_time_s=float(np.sum(offline)) if offline.size else float("nan"),
                           build_time_median_s=_median(np.asarray(builds, dtype=float)), n_builds=len(builds),
                           n_timed_runs=sum(r.step_cpu_times is not None for r in stored),
                           n_stored_runs=len(stored))


def _stored_steps(records: list, field: str) -> np.ndarray:
    """The finite values of a per-step timing over the records' computed steps (a failed run's
    steps before it failed; none where the files do not record that timing)."""
    parts = [getattr(r, field)[:r.steps_done] for r in records if getattr(r, field) is not None]
    values = np.concatenate(parts) if parts else np.zeros(0)
    return values[np.isfinite(values)]


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if values.size else float("nan")


def _top_fallback(records) -> str | None:
    """The most frequent fallback reason over the runs' steps, as "n of m: reason" (reasons
    that differ only in their numbers count as one kind; the first one of it is shown)."""
    import re
    from collections import Counter
    reasons = [why for r in records for why, fell in zip(r.fallback_reasons, r.fell_back) if fell and why]
    if not reasons:
        return None
    kinds = Counter(re.sub(r"\d+(\.\d+)?(e[-+]?\d+)?", "#", why) for why in reasons)
    kind, count = kinds.most_common(1)[0]
    example = next(why for why in reasons if re.sub(r"\d+(\.\d+)?(e[-+]?\d+)?", "#", why) == kind)
    return f"{count} of {len(reasons)}: {example}"


def _paired(a: str, b: str, ra: list, rb: list) -> PairedComparison:
    pairs = [(x.average_reward, y.average_reward, max(_step_size(x), _step_size(y))) for x, y in zip(ra, rb)
             if x is not None and y is not None and x.ok and y.ok]
    return paired_comparison(a, b, np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]),
                             scale=np.array([p[2] for p in pairs]))


def _step_size(record) -> float:
    """The mean |step reward| of a run: the size its average reward is rounded on."""
    rewards = np.asarray(record.rewards, dtype=float)
    return float(np.mean(np.abs(rewards))) if rewards.size else 0.0


def _with_holm(comps: list) -> tuple:
    """The comparisons with Holm-adjusted p-values per test, across them (one family)."""
    adjusted = {t: holm([getattr(c, _attr(t)).pvalue for c in comps]) for t in TESTS}
    final = []
    for i, c in enumerate(comps):
        upd = {_attr(t): dataclasses.replace(getattr(c, _attr(t)), pvalue_holm=float(adjusted[t][i]))
               for t in TESTS}
        final.append(PairedComparison(**{**asdict_shallow(c), **upd}))
    return tuple(final)


def study_statistics(records: dict, baseline: str) -> StudyStatistics:
    """Statistics from {label: [RunRecord or None] * runs} with ``baseline`` among the labels."""
    if baseline not in records:
        raise ValueError(f"baseline {baseline!r} is not among the controllers {list(records)}")
    base = records[baseline]
    base_ok = [r for r in base if r is not None and r.ok]
    base_mean = float(np.mean([r.average_reward for r in base_ok])) if base_ok else float("nan")
    others = [label for label in records if label != baseline]
    comps = [_paired(label, baseline, records[label], base) for label in others]
    by_label = {c.a: c.normalized for c in comps}
    # the baseline is 100 % only where something is normalised to it (each comparison divides by
    # its mean on the runs they share, which can be <= 0 while its mean over all is not)
    scaled = base_mean > 0 and (not comps or any(np.isfinite(c.normalized) for c in comps))
    per = tuple(controller_stats(label, recs, 1.0 if scaled else float("nan")) if label == baseline
                else controller_stats(label, recs, by_label[label]) for label, recs in records.items())
    pairwise = [_paired(a, b, records[a], records[b]) for i, a in enumerate(others) for b in others[i + 1:]]
    return StudyStatistics(baseline=baseline, controllers=per, comparisons=_with_holm(comps),
                           pairwise=_with_holm(pairwise))


def runs_frame(records: dict):
    """The average step reward of every run, one row per run and one column per controller
    (pandas DataFrame, index ``run``; NaN for a run failed or not computed), from
    {label: [RunRecord or None] * runs} such as ``ResultStore(out).records()``: the paired
    samples behind every comparison, for a test or plot of one's own."""
    import pandas as pd
    runs = max((len(recs) for recs in records.values()), default=0)
    columns = {label: [r.average_reward if r is not None and r.ok else np.nan for r in recs]
               + [np.nan] * (runs - len(recs)) for label, recs in records.items()}
    return pd.DataFrame(columns, index=pd.RangeIndex(runs, name="run"))


def _attr(test: str) -> str:
    return {"ttest_rel": "ttest", "wilcoxon": "wilcoxon", "sign": "sign"}[test]


def asdict_shallow(obj) -> dict:
    from dataclasses import fields
    return {f.name: getattr(obj, f.name) for f in fields(obj)}
