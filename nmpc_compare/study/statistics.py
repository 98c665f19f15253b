"""Paired statistics of a study: every controller against the baseline, run by run.

Per controller: the mean of its runs' average step rewards with a 95 % t-interval, and the
mean normalised by the baseline's (1.0 = baseline). Against the baseline, on the runs that
both completed: paired t-test (``scipy.stats.ttest_rel``), Wilcoxon signed-rank
(``scipy.stats.wilcoxon``), sign test (``scipy.stats.binomtest`` on the signs of the nonzero
differences), win rate (share of paired runs with a strictly larger reward), and the effect
size Cohen's d_z = mean(diff) / sd(diff). Holm's step-down correction is applied per test
across the controllers compared with the baseline (each test is one family of hypotheses).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

__all__ = ["ControllerStats", "TestResult", "PairedComparison", "StudyStatistics", "holm",
           "paired_comparison", "controller_stats", "study_statistics"]

TESTS = ("ttest_rel", "wilcoxon", "sign")


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjusted p-values (NaN entries are left out and stay NaN)."""
    p = np.asarray(pvalues, dtype=float)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    m = ok.size
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out[order] = adjusted
    return out


@dataclass(frozen=True)
class TestResult:
    """One test of a against b: its statistic and p-value, and the Holm-adjusted p-value."""

    test: str
    statistic: float
    pvalue: float
    pvalue_holm: float = float("nan")


@dataclass(frozen=True)
class ControllerStats:
    """One controller's runs: mean average step reward, its 95 % CI, the normalised mean
    (1.0 = baseline), the number of completed and failed runs, and the median step time."""

    label: str
    n_ok: int
    n_failed: int
    n_missing: int
    mean_reward: float
    ci95: tuple
    normalized: float
    step_time_median_s: float
    fallback_share: float


@dataclass(frozen=True)
class PairedComparison:
    """Controller ``a`` against the baseline ``b`` on their ``n_pairs`` jointly completed runs."""

    a: str
    b: str
    n_pairs: int
    mean_difference: float
    ci95_difference: tuple
    win_rate: float
    wins: int
    ties: int
    losses: int
    cohen_dz: float
    ttest: TestResult
    wilcoxon: TestResult
    sign: TestResult

    def tests(self) -> tuple:
        return (self.ttest, self.wilcoxon, self.sign)


def _nan_ci():
    return (float("nan"), float("nan"))


def _mean_ci(x: np.ndarray) -> tuple:
    if x.size < 2:
        return _nan_ci()
    if np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    ci = stats.ttest_1samp(x, 0.0).confidence_interval(0.95)
    return (float(ci.low), float(ci.high))


def paired_comparison(a: str, b: str, xa, xb) -> PairedComparison:
    """Compare the paired samples xa (a's run rewards) and xb (b's) of equal length."""
    xa, xb = np.asarray(xa, dtype=float), np.asarray(xb, dtype=float)
    if xa.shape != xb.shape or xa.ndim != 1:
        raise ValueError(f"xa and xb must be paired 1-D samples of equal length, got {xa.shape} and {xb.shape}")
    diff = xa - xb
    n = diff.size
    nan = float("nan")
    wins, losses = int(np.sum(diff > 0)), int(np.sum(diff < 0))
    ties = n - wins - losses
    nonzero = wins + losses
    sd = float(np.std(diff, ddof=1)) if n >= 2 else nan
    if n >= 2 and sd > 0:
        t = stats.ttest_rel(xa, xb)
        ttest = TestResult("ttest_rel", float(t.statistic), float(t.pvalue))
        dz = float(np.mean(diff) / sd)
    else:
        # zero variance of the differences: no t statistic (identical, or a constant shift)
        ttest = TestResult("ttest_rel", nan, 1.0 if n >= 2 and np.all(diff == 0) else nan)
        dz = nan if n < 2 or np.all(diff == 0) else float(np.sign(np.mean(diff)) * np.inf)
    if nonzero >= 1:
        w = stats.wilcoxon(xa, xb)
        wilcoxon = TestResult("wilcoxon", float(w.statistic), float(w.pvalue))
        s = stats.binomtest(wins, nonzero, 0.5)
        sign = TestResult("sign", float(wins), float(s.pvalue))
    else:
        wilcoxon = TestResult("wilcoxon", nan, 1.0 if n else nan)
        sign = TestResult("sign", 0.0, 1.0 if n else nan)
    return PairedComparison(a=a, b=b, n_pairs=n, mean_difference=float(np.mean(diff)) if n else nan,
                            ci95_difference=_mean_ci(diff), win_rate=wins / n if n else nan,
                            wins=wins, ties=ties, losses=losses, cohen_dz=dz,
                            ttest=ttest, wilcoxon=wilcoxon, sign=sign)


@dataclass(frozen=True)
class StudyStatistics:
    """Everything the report shows: per-controller statistics and the comparisons."""

    baseline: str
    controllers: tuple          # ControllerStats, in the study's order
    comparisons: tuple          # PairedComparison for every controller but the baseline

    def controller(self, label: str) -> ControllerStats:
        return next(c for c in self.controllers if c.label == label)

    def comparison(self, label: str) -> PairedComparison:
        return next(c for c in self.comparisons if c.a == label)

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
                           mean_difference=cmp_.mean_difference, cohen_dz=cmp_.cohen_dz)
                for t in cmp_.tests():
                    row[f"{t.test}_statistic"] = t.statistic
                    row[f"{t.test}_pvalue"] = t.pvalue
                    row[f"{t.test}_pvalue_holm"] = t.pvalue_holm
            rows.append(row)
        return pd.DataFrame(rows).set_index("label")

    def comparisons_frame(self):
        """One row per (controller, test)."""
        import pandas as pd
        rows = [{"a": p.a, "b": p.b, **asdict(t)} for p in self.comparisons for t in p.tests()]
        return pd.DataFrame(rows, columns=["a", "b", "test", "statistic", "pvalue", "pvalue_holm"])


def controller_stats(label: str, records: list, baseline_mean: float) -> ControllerStats:
    """Statistics of one controller's run records (None for a run not stored)."""
    ok = [r for r in records if r is not None and r.ok]
    failed = sum(1 for r in records if r is not None and not r.ok)
    missing = sum(1 for r in records if r is None)
    x = np.array([r.average_reward for r in ok])
    mean = float(np.mean(x)) if x.size else float("nan")
    times = np.concatenate([r.step_times for r in ok]) if ok else np.zeros(0)
    flags = np.concatenate([r.fell_back for r in ok]) if ok else np.zeros(0)
    return ControllerStats(label=label, n_ok=len(ok), n_failed=failed, n_missing=missing,
                           mean_reward=mean, ci95=_mean_ci(x),
                           normalized=mean / baseline_mean if baseline_mean else float("nan"),
                           step_time_median_s=float(np.median(times)) if times.size else float("nan"),
                           fallback_share=float(np.mean(flags)) if flags.size else float("nan"))


def study_statistics(records: dict, baseline: str) -> StudyStatistics:
    """Statistics from {label: [RunRecord or None] * runs} with ``baseline`` among the labels."""
    if baseline not in records:
        raise ValueError(f"baseline {baseline!r} is not among the controllers {list(records)}")
    base = records[baseline]
    base_ok = [r for r in base if r is not None and r.ok]
    base_mean = float(np.mean([r.average_reward for r in base_ok])) if base_ok else float("nan")
    per = tuple(controller_stats(label, recs, base_mean) for label, recs in records.items())
    comps = []
    for label, recs in records.items():
        if label == baseline:
            continue
        pairs = [(a.average_reward, b.average_reward) for a, b in zip(recs, base)
                 if a is not None and b is not None and a.ok and b.ok]
        xa = np.array([p[0] for p in pairs])
        xb = np.array([p[1] for p in pairs])
        comps.append(paired_comparison(label, baseline, xa, xb))
    # Holm per test, across the controllers compared with the baseline
    adjusted = {t: holm([getattr(c, _attr(t)).pvalue for c in comps]) for t in TESTS}
    final = []
    for i, c in enumerate(comps):
        upd = {_attr(t): TestResult(t, getattr(c, _attr(t)).statistic, getattr(c, _attr(t)).pvalue,
                                    float(adjusted[t][i])) for t in TESTS}
        final.append(PairedComparison(**{**asdict_shallow(c), **upd}))
    return StudyStatistics(baseline=baseline, controllers=per, comparisons=tuple(final))


def _attr(test: str) -> str:
    return {"ttest_rel": "ttest", "wilcoxon": "wilcoxon", "sign": "sign"}[test]


def asdict_shallow(obj) -> dict:
    from dataclasses import fields
    return {f.name: getattr(obj, f.name) for f in fields(obj)}
