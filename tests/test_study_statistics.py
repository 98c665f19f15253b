"""Statistics against hand formulas and known examples."""

import math

import numpy as np
import pytest
from scipy import stats

from nmpc_compare.study import holm, paired_comparison, study_statistics
from .records import run_record


def test_holm_known_example():
    p = [0.01, 0.04, 0.03, 0.005]
    # sorted 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, 0.04*1 = 0.04 -> monotone 0.06
    assert np.allclose(holm(p), [0.03, 0.06, 0.06, 0.02])
    assert np.allclose(holm([0.5, 0.9]), [1.0, 1.0])
    # an undefined test stays NaN and counts in the family, not rejected: m = 3, by hand
    # 0.01 * 3 = 0.03, 0.02 * 2 = 0.04 (it was left out, m = 2: 0.02, 0.02)
    out = holm([0.01, np.nan, 0.02])
    assert np.isnan(out[1]) and np.allclose(out[[0, 2]], [0.03, 0.04])
    assert np.isnan(holm([np.nan, np.nan])).all()
    assert holm([]).shape == (0,)


def test_holm_gives_every_test_the_same_family_when_a_comparison_has_one_paired_run():
    """A review: with one paired run, a controller's t-test is undefined (NaN) while its Wilcoxon
    and sign tests have p = 1; the t-test family shrank to the other controller alone, whose
    t-test p then went unadjusted while its other two tests were doubled."""
    rng = np.random.default_rng(5)
    base = rng.uniform(0.2, 0.3, 12)
    good = base + 0.05 + rng.normal(0, 0.01, 12)
    records = {"base": [run_record("base", r, [base[r]] * 2) for r in range(12)],
               "good": [run_record("good", r, [good[r]] * 2) for r in range(12)],
               "lone": [run_record("lone", r, [base[r] + 0.1] * 2, status="ok" if r == 0 else "failed")
                        for r in range(12)]}
    s = study_statistics(records, "base")
    lone, g = s.comparison("lone"), s.comparison("good")
    assert lone.n_pairs == 1 and math.isnan(lone.ttest.pvalue) and math.isnan(lone.ttest.pvalue_holm)
    p_t = stats.ttest_rel(good, base).pvalue
    p_w = stats.wilcoxon(good - base).pvalue
    p_s = stats.binomtest(12, 12).pvalue
    assert g.ttest.pvalue_holm == pytest.approx(min(1.0, 2 * p_t), rel=1e-12)    # a family of two
    assert g.wilcoxon.pvalue_holm == pytest.approx(min(1.0, 2 * p_w), rel=1e-12)
    assert g.sign.pvalue_holm == pytest.approx(min(1.0, 2 * p_s), rel=1e-12)


def test_a_comparison_without_paired_runs_has_no_sign_statistic_and_the_baseline_no_scale():
    base = [0.5, 0.6, 0.4]
    records = {"base": [run_record("base", r, [x] * 2) for r, x in enumerate(base)],
               "dead": [run_record("dead", r, [0.0] * 2, status="failed") for r in range(3)]}
    s = study_statistics(records, "base")
    dead = s.comparison("dead")
    assert dead.n_pairs == 0 and math.isnan(dead.sign.statistic) and math.isnan(dead.sign.pvalue)
    # nothing is normalised to the baseline, so it is not "100 %" either (it was 1.0)
    assert math.isnan(s.controller("base").normalized)
    # the baseline's mean on the runs shared with a controller, with its t-interval
    records["half"] = [run_record("half", r, [0.7] * 2, status="ok" if r else "failed") for r in range(3)]
    half = study_statistics(records, "base").comparison("half")
    assert half.baseline_mean == pytest.approx(0.5)
    ci = stats.ttest_1samp([0.6, 0.4], 0.0).confidence_interval(0.95)
    assert half.baseline_ci95 == pytest.approx((ci.low, ci.high), rel=1e-12)
    assert study_statistics(records, "base").controller("base").normalized == 1.0


def test_holm_against_a_loop_implementation():
    rng = np.random.default_rng(1)
    for _ in range(20):
        p = rng.uniform(0, 0.2, rng.integers(1, 9))
        order = np.argsort(p)
        m = p.size
        ref = np.empty(m)
        running = 0.0
        for i, j in enumerate(order):
            running = max(running, min(1.0, (m - i) * p[j]))
            ref[j] = running
        assert np.allclose(holm(p), ref)


def test_paired_t_by_hand():
    xb = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    d = np.array([0.3, 0.1, 0.4, -0.1, 0.5, 0.2])
    c = paired_comparison("a", "b", xb + d, xb)
    n = d.size
    t = d.mean() / (d.std(ddof=1) / math.sqrt(n))
    assert c.ttest.statistic == pytest.approx(t, rel=1e-10)
    assert c.ttest.pvalue == pytest.approx(2 * stats.t.sf(abs(t), n - 1), rel=1e-10)
    assert c.cohen_dz == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-10)
    assert c.mean_difference == pytest.approx(d.mean())
    half = stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / math.sqrt(n)
    assert c.ci95_difference == pytest.approx((d.mean() - half, d.mean() + half), rel=1e-10)
    assert (c.wins, c.losses, c.ties, c.win_rate) == (5, 1, 0, 5 / 6)


def test_sign_and_wilcoxon_exact_small_cases():
    xb = np.zeros(10)
    d = np.array([1, 2, 3, 4, 5, 6, 7, 8, -0.5, -0.25])       # 8 wins, 2 losses
    c = paired_comparison("a", "b", xb + d, xb)
    # sign test: two-sided binomial, P(K >= 8) * 2 with K ~ Bin(10, 1/2)
    assert c.sign.pvalue == pytest.approx(2 * (45 + 10 + 1) / 1024)
    assert c.sign.statistic == 8
    # Wilcoxon: the losses hold ranks 1 and 2 -> W = 3; exact two-sided p = 2 * #{subsets with sum <= 3} / 2^10
    assert c.wilcoxon.statistic == 3
    # rank subsets with sum <= 3: {}, {1}, {2}, {3}, {1,2} -> 5
    assert c.wilcoxon.pvalue == pytest.approx(2 * 5 / 1024)


def test_degenerate_differences_do_not_crash():
    x = np.array([1.0, 2.0, 3.0])
    same = paired_comparison("a", "b", x, x)
    assert same.ttest.pvalue == 1.0 and same.wilcoxon.pvalue == 1.0 and same.sign.pvalue == 1.0
    assert same.win_rate == 0.0 and same.ties == 3
    shift = paired_comparison("a", "b", x + 1, x)
    assert math.isnan(shift.ttest.statistic) and shift.cohen_dz == np.inf
    with pytest.raises(ValueError, match="paired"):
        paired_comparison("a", "b", x, x[:2])


def test_near_constant_shift_is_degenerate_like_an_exact_one():
    xb = np.array([0.5, 0.4, 0.3])
    near = paired_comparison("a", "b", xb + 0.1, xb)          # 0.1 only up to rounding
    assert np.std((xb + 0.1) - xb) > 0                       # (what made t = 5e15 before)
    assert math.isnan(near.ttest.pvalue) and near.cohen_dz == np.inf
    assert near.win_rate == 1.0 and near.sign.pvalue == pytest.approx(0.25)
    # a real, small spread is still tested
    real = paired_comparison("a", "b", xb + np.array([0.1, 0.1 + 1e-6, 0.1 - 1e-6]), xb)
    assert real.ttest.pvalue == pytest.approx(stats.ttest_rel(xb + [0.1, 0.1 + 1e-6, 0.1 - 1e-6], xb).pvalue)


def test_normalised_value_and_its_paired_interval():
    rng = np.random.default_rng(4)
    xb = rng.uniform(0.4, 0.6, 30)
    xa = xb * 1.1 + rng.normal(0, 0.02, 30)
    c = paired_comparison("a", "b", xa, xb)
    assert c.normalized == pytest.approx(xa.mean() / xb.mean())
    d = xa - xb
    lo, hi = stats.t.interval(0.95, 29, loc=d.mean(), scale=stats.sem(d))
    assert c.normalized_ci95 == pytest.approx((1 + lo / xb.mean(), 1 + hi / xb.mean()))
    assert c.normalized_ci95[0] < c.normalized < c.normalized_ci95[1]
    # a ratio to a non-positive mean does not order controllers: none is given
    neg = paired_comparison("a", "b", np.array([-0.2, -0.3, -0.25]), np.array([-0.5, -0.6, -0.4]))
    assert neg.win_rate == 1.0 and math.isnan(neg.normalized) and math.isnan(neg.normalized_ci95[0])


def test_normalised_value_follows_the_pairs_when_runs_fail():
    # a loses every run both completed; its own completed runs have a higher mean than the
    # baseline's runs, because it failed on the baseline's two best runs
    base = [0.1, 0.1, 0.9, 0.9, 0.5]
    a = [None, None, 0.85, 0.85, 0.45]
    records = {"base": [run_record("base", r, [x] * 3) for r, x in enumerate(base)],
               "a": [run_record("a", r, [x] * 3) if x is not None else run_record("a", r, [0.0] * 3, status="failed")
                     for r, x in enumerate(a)]}
    s = study_statistics(records, "base")
    assert s.comparison("a").win_rate == 0.0
    assert s.controller("a").mean_reward > s.controller("base").mean_reward      # unpaired: misleading
    assert s.controller("a").normalized == pytest.approx(np.mean(a[2:]) / np.mean(base[2:]))
    assert s.controller("a").normalized < 1.0


def test_study_statistics_pairs_only_completed_runs_and_applies_holm():
    rng = np.random.default_rng(3)
    base = rng.uniform(0.2, 0.3, (8, 4))
    a = base + 0.05 + rng.normal(0, 0.01, base.shape)
    b = base + 0.001 * rng.normal(size=base.shape)
    records = {
        "base": [run_record("base", r, base[r]) for r in range(8)],
        "a": [run_record("a", r, a[r]) if r != 2 else run_record("a", r, a[r], status="failed") for r in range(8)],
        "b": [run_record("b", r, b[r]) if r != 5 else None for r in range(8)],
    }
    s = study_statistics(records, "base")
    ca, cb = s.comparison("a"), s.comparison("b")
    keep_a = [r for r in range(8) if r != 2]
    ref = stats.ttest_rel(a[keep_a].mean(1), base[keep_a].mean(1))
    assert ca.n_pairs == 7 and ca.ttest.pvalue == pytest.approx(ref.pvalue, rel=1e-12)
    assert cb.n_pairs == 7
    assert s.controller("a").n_failed == 1 and s.controller("b").n_missing == 1
    assert s.controller("a").mean_reward == pytest.approx(a[keep_a].mean())
    # normalised on the paired runs: a's run 2 failed, so the baseline's run 2 is left out too
    assert s.controller("a").normalized == pytest.approx(a[keep_a].mean() / base[keep_a].mean())
    assert s.controller("base").normalized == 1.0
    for test in ("ttest", "wilcoxon", "sign"):
        p = [getattr(ca, test).pvalue, getattr(cb, test).pvalue]
        assert np.allclose([getattr(ca, test).pvalue_holm, getattr(cb, test).pvalue_holm], holm(p))
    df = s.to_frame()
    assert list(df.index) == ["base", "a", "b"]
    assert df.loc["a", "ttest_rel_pvalue"] == ca.ttest.pvalue
    assert df.loc["base", "n_ok"] == 8
    cf = s.comparisons_frame()
    assert list(cf.columns) == ["a", "b", "test", "statistic", "pvalue", "pvalue_holm", "method"] and len(cf) == 6


def test_report_gives_no_ratio_to_a_non_positive_baseline_mean():
    from nmpc_compare.study.report import _markdown, summary_dict
    base, a = [-0.5, -0.6, -0.4], [-0.2, -0.3, -0.25]
    records = {"base": [run_record("base", r, [x] * 3) for r, x in enumerate(base)],
               "a": [run_record("a", r, [x] * 3) for r, x in enumerate(a)]}
    s = study_statistics(records, "base")
    definition = {"experiment": "neg", "runs": 3, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
                  "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}
    text = _markdown(definition, s, [], None)
    assert "Not normalised" in text and "50.5 %" not in text
    row = next(line for line in text.splitlines() if line.startswith("| `a`"))
    assert "| – |" in row and "100 %" in row                      # no ratio; the win rate stands
    summary = summary_dict(definition, s)
    assert summary["controllers"]["a"]["normalized"] is None and summary["controllers"]["base"]["normalized"] is None


def test_the_t_test_and_the_interval_agree_on_what_is_constant():
    xb = np.array([0.5, 0.7])
    c = paired_comparison("a", "b", xb + np.array([1.0, 1.0 + 1.6e-12]), xb)
    assert math.isnan(c.ttest.pvalue) and c.cohen_dz == np.inf
    assert c.ci95_difference[0] == c.ci95_difference[1]


def test_the_not_normalised_note_follows_the_paired_baseline_mean():
    from nmpc_compare.study.report import _markdown
    base = [-1.0, -1.0, 5.0, 5.0]                 # overall mean 2 > 0, on runs 0 and 1: -1
    records = {"base": [run_record("base", r, [x] * 3) for r, x in enumerate(base)],
               "a": [run_record("a", r, [-0.5] * 3) if r < 2 else run_record("a", r, [0.0] * 3, status="failed")
                     for r in range(4)],
               "b": [run_record("b", r, [x + 0.5] * 3) for r, x in enumerate(base)]}
    s = study_statistics(records, "base")
    assert math.isnan(s.controller("a").normalized) and s.controller("b").normalized == pytest.approx(2.5 / 2)
    definition = {"experiment": "x", "runs": 4, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
                  "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}
    text = _markdown(definition, s, [], None)
    note = next(line for line in text.splitlines() if line.startswith("**Not normalised:**"))
    assert "`a` (-1)" in note and "`b`" not in note


def test_the_report_says_when_comparisons_use_fewer_runs():
    from nmpc_compare.study.report import _markdown
    records = {"base": [run_record("base", r, [0.5] * 3) for r in range(4)],
               "a": [run_record("a", r, [0.6] * 3) if r != 1 else run_record("a", r, [0.0] * 3, status="failed")
                     for r in range(4)],
               "b": [run_record("b", r, [0.4 + 0.01 * r] * 3) for r in range(4)]}
    definition = {"experiment": "x", "runs": 4, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
                  "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}
    text = _markdown(definition, study_statistics(records, "base"), [], None)
    line = next(ln for ln in text.splitlines() if ln.startswith("**Paired on fewer runs"))
    assert "`a` on 3" in line and "`b`" not in line
    assert "a failed run counts as neither a win nor a loss" in line
    # the closing lines of `run` say it too: a's mean is over its own 3 runs, its ratio over
    # the 3 it shares with the baseline (an audit read 100 % next to a mean 77 % of the baseline's)
    from nmpc_compare.cli import summary_lines
    lines = summary_lines(study_statistics(records, "base"), 4)
    (a,) = [ln for ln in lines if ln.lstrip().startswith("a ")]
    (b,) = [ln for ln in lines if ln.lstrip().startswith("b ")]
    assert "120.0 % (on the 3 runs paired with the baseline)  failed 1/4" in a
    assert "paired" not in b and "failed 0/4" in b


def test_the_most_frequent_kind_of_fallback_is_reported():
    import dataclasses
    reasons = [["off the grid: mass 0.71 < 0.9", None, "off the grid: mass 0.05 < 0.9"],
               [None, "grid too coarse: mass 1.2 > 1.1", "off the grid: mass 0.3 < 0.9"]]
    recs = [dataclasses.replace(run_record("a", r, [0.5] * 3), fell_back=np.array([w is not None for w in why]),
                                fallback_reasons=why) for r, why in enumerate(reasons)]
    s = study_statistics({"base": [run_record("base", r, [0.4] * 3) for r in range(2)], "a": recs}, "base")
    assert s.controller("a").top_fallback == "3 of 4: off the grid: mass 0.71 < 0.9"
    assert s.controller("base").top_fallback is None
    assert s.controller("a").fallback_share == pytest.approx(4 / 6)


def test_pairwise_comparisons_between_the_other_controllers():
    from nmpc_compare.study.report import _markdown
    rng = np.random.default_rng(11)
    base = rng.uniform(0.2, 0.3, (9, 3))
    x = {"a": base + 0.05 + rng.normal(0, 0.01, base.shape),
         "b": base + 0.04 + rng.normal(0, 0.01, base.shape),
         "c": base + rng.normal(0, 0.01, base.shape)}
    records = {"base": [run_record("base", r, base[r]) for r in range(9)]}
    for label, v in x.items():          # b fails run 4, c has run 7 missing
        records[label] = [None if (label, r) == ("c", 7) else
                          run_record(label, r, v[r], status="failed" if (label, r) == ("b", 4) else "ok")
                          for r in range(9)]
    s = study_statistics(records, "base")
    assert [(p.a, p.b) for p in s.pairwise] == [("a", "b"), ("a", "c"), ("b", "c")]
    keep = {("a", "b"): [r for r in range(9) if r != 4], ("a", "c"): [r for r in range(9) if r != 7],
            ("b", "c"): [r for r in range(9) if r not in (4, 7)]}
    raw = {"ttest": [], "wilcoxon": [], "sign": []}
    for (a, b), rows in keep.items():
        p = s.pair(a, b)
        xa, xb = x[a][rows].mean(1), x[b][rows].mean(1)
        assert p.n_pairs == len(rows)
        assert p.mean_difference == pytest.approx(np.mean(xa - xb), rel=1e-12)
        raw["ttest"].append(stats.ttest_rel(xa, xb).pvalue)
        raw["wilcoxon"].append(stats.wilcoxon(xa, xb).pvalue)
        raw["sign"].append(stats.binomtest(int(np.sum(xa > xb)), int(np.sum(xa != xb))).pvalue)
    for test, ref in raw.items():       # Holm across the three pairs, apart from the baseline family
        got = [getattr(p, test) for p in s.pairwise]
        assert [t.pvalue for t in got] == pytest.approx(ref, rel=1e-12)
        assert [t.pvalue_holm for t in got] == pytest.approx(list(holm(ref)), rel=1e-12)
    assert s.pair("a", "base") is s.comparison("a")
    with pytest.raises(KeyError, match=r"but one of 'a' with 'b': pair\('a', 'b'\)"):
        s.pair("b", "a")
    with pytest.raises(KeyError, match="ordered as in the study"):
        s.pair("a", "zzz")
    with pytest.raises(KeyError, match=r"but one of 'a' with 'base': pair\('a', 'base'\)"):
        s.pair("base", "a")
    # a misspelt label or the baseline: a KeyError that names what there is, not a bare
    # StopIteration (which a generator or loop around the call would swallow; new-user review M1)
    assert s.controller("b").label == "b" and s.comparison("c").a == "c"
    with pytest.raises(KeyError, match="no controller 'dp'; the study's: base, a, b, c"):
        s.controller("dp")
    with pytest.raises(KeyError, match="no comparison for 'dp'; compared with the baseline 'base': a, b, c"):
        s.comparison("dp")
    with pytest.raises(KeyError, match="'base' is the baseline, which is not compared with itself"):
        s.comparison("base")
    assert len(s.comparisons_frame(pairwise=True)) == 9
    definition = {"experiment": "x", "runs": 9, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
                  "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}
    text = _markdown(definition, s, [], None)
    row = next(line for line in text.splitlines() if line.startswith("| `a` | `c` |"))
    p = s.pair("a", "c")
    assert f"| 8 | {p.mean_difference:+.4f} |" in row and f"{p.wins} / {p.ties} / {p.losses}" in row


def _exact_signed_rank_p(d):
    """Two-sided p of the signed-rank statistic by enumerating all 2^n sign flips (midranks)."""
    import itertools
    ranks = stats.rankdata(np.abs(d))
    observed, centre = ranks[d > 0].sum(), ranks.sum() / 2
    flips = [ranks[np.array(s, dtype=bool)].sum() for s in itertools.product([0, 1], repeat=d.size)]
    return np.mean(np.abs(np.array(flips) - centre) >= abs(observed - centre) - 1e-9)


def test_the_wilcoxon_p_value_is_exact_for_small_samples_with_zeros_and_ties_and_says_how():
    """A review: scipy's 'auto' counted the dropped zeros, so 18 nonzero differences and 2
    zeros got the normal approximation (0.0043 where the exact p is 0.0028)."""
    rng = np.random.default_rng(4)
    base = rng.uniform(0.3, 0.7, 20)
    d = np.round(rng.normal(0.03, 0.05, 20), 6)
    d[[3, 11]] = 0.0                                   # two runs with the same inputs: exact ties
    c = paired_comparison("a", "b", base + d, base)
    nz = (base + d - base)[np.abs(d) > 0]
    assert c.wilcoxon.method == "exact" and c.ties == 2
    assert c.wilcoxon.pvalue == pytest.approx(stats.wilcoxon(nz, method="exact").pvalue, rel=1e-12)
    # with ties in |d| among few nonzero differences: against all 2^n sign flips
    small = np.array([0.1, -0.1, 0.2, 0.3, 0.3, -0.05, 0.4, 0.0])
    c = paired_comparison("a", "b", 1.0 + small, np.ones(8))
    assert c.wilcoxon.method == "exact"
    # (against the exact values: 1 + d - 1 would break the tie of 0.1 and -0.1 by an ulp)
    assert c.wilcoxon.pvalue == pytest.approx(_exact_signed_rank_p(small[small != 0]), rel=1e-9)
    # many: the normal approximation, named
    many = rng.normal(0.02, 0.05, 80)
    c = paired_comparison("a", "b", 1.0 + many, np.ones(80))
    assert c.wilcoxon.method == "normal"
    assert c.wilcoxon.pvalue == pytest.approx(stats.wilcoxon(1.0 + many - 1.0, method="asymptotic").pvalue)


def test_the_wilcoxon_p_value_with_ties_among_17_to_50_differences_is_exact():
    """A review: with ties among 17-50 nonzero differences the normal approximation was used,
    about 10x off at p ~ 2e-5. Against all 2^n sign flips where they can be counted, against
    scipy's exact distribution without ties, and against a null counted by hand at n = 22."""
    rng = np.random.default_rng(5)
    d = np.round(rng.normal(0.4, 1.0, 16), 0)
    d = d[d != 0]
    c = paired_comparison("a", "b", 10.0 + d, np.full(d.size, 10.0))
    assert c.wilcoxon.method == "exact"
    assert c.wilcoxon.pvalue == pytest.approx(_exact_signed_rank_p(d), rel=1e-9)
    distinct = rng.normal(0.3, 1.0, 45)
    c = paired_comparison("a", "b", 5.0 + distinct, np.full(45, 5.0))
    assert c.wilcoxon.pvalue == pytest.approx(stats.wilcoxon(5.0 + distinct - 5.0, method="exact").pvalue,
                                              rel=1e-9)
    # 18 x +0.1, 2 x -0.1, 2 x +0.2: midranks 10.5 (twenty) and 21.5 (two), so under the null
    # W+ = 10.5 B + 21.5 C with B ~ Bin(20, 1/2), C ~ Bin(2, 1/2), counted exactly
    tied = np.array([0.1] * 18 + [-0.1] * 2 + [0.2] * 2)
    c = paired_comparison("a", "b", 10.0 + tied, np.full(tied.size, 10.0))
    assert c.wilcoxon.method == "exact"
    b_, c_ = np.meshgrid(np.arange(21), np.arange(3), indexing="ij")
    prob = stats.binom.pmf(b_, 20, 0.5) * stats.binom.pmf(c_, 2, 0.5)
    w, centre, observed = 10.5 * b_ + 21.5 * c_, (20 * 10.5 + 2 * 21.5) / 2, 18 * 10.5 + 2 * 21.5
    expected = prob[np.abs(w - centre) >= abs(observed - centre) - 1e-9].sum()
    assert c.wilcoxon.pvalue == pytest.approx(expected, rel=1e-9)
    assert expected == pytest.approx(1.006e-4, rel=1e-3)
    assert stats.wilcoxon(tied, method="asymptotic").pvalue > 1.5 * expected     # what it replaces
    assert c.wilcoxon.statistic == pytest.approx(stats.wilcoxon(tied, method="asymptotic").statistic)


@pytest.mark.parametrize("case", ["mostly-negative", "ties-of-opposite-signs-only", "at-the-centre"])
def test_the_exact_wilcoxon_with_ties_in_either_tail_and_at_the_centre(case):
    """A second mutation audit: the lower tail's sum, ties told by the signed values instead of
    the magnitudes, and the cap of p at 1 had all survived. Against all 2^n sign flips."""
    d = {"mostly-negative": [-0.3, -0.3, -0.1, -0.2, -0.2, 0.1, -0.4, -0.5, -0.5, 0.2, -0.6, -0.7],
         # every magnitude twice, with opposite signs: no two equal differences, but tied ranks
         "ties-of-opposite-signs-only": [0.1, -0.1, 0.2, -0.2, 0.3, -0.3, 0.4, 0.5, 0.6, 0.7, 0.8, -0.9, 0.9],
         # W+ = W-: the observed statistic is the null's centre, p = 1 (twice a tail above 1/2)
         "at-the-centre": [0.1, -0.1, 0.2, -0.2, 0.3, -0.3, 0.4, -0.4, 0.5, -0.5]}[case]
    d = np.array(d)
    c = paired_comparison("a", "b", 10.0 + d, np.full(d.size, 10.0))
    assert c.wilcoxon.method == "exact"
    # (against the exact values: 10 + d - 10 would break ties by an ulp)
    assert c.wilcoxon.pvalue == pytest.approx(_exact_signed_rank_p(d), rel=1e-9)
    if case == "at-the-centre":
        assert c.wilcoxon.pvalue == 1.0


def test_the_wilcoxon_is_exact_up_to_and_including_50_nonzero_differences():
    """50 tied differences (exact, as documented), then 51 (the normal approximation). The null
    with two tied magnitudes is W+ = r1 B + r2 C, B and C binomial: counted by hand."""
    from nmpc_compare.study.statistics import WILCOXON_EXACT_MAX
    assert WILCOXON_EXACT_MAX == 50
    for n_small, n_large in ((30, 20), (31, 20)):
        n = n_small + n_large
        # n_small magnitudes 0.1 (midrank (n_small + 1) / 2), n_large magnitudes 0.2
        small = np.array([0.1] * (n_small - 9) + [-0.1] * 9)
        large = np.array([0.2] * (n_large - 3) + [-0.2] * 3)
        d = np.concatenate([small, large])
        c = paired_comparison("a", "b", 10.0 + d, np.full(n, 10.0))
        if n > 50:
            assert c.wilcoxon.method == "normal"
            continue
        assert c.wilcoxon.method == "exact"
        r1, r2 = (n_small + 1) / 2, n_small + (n_large + 1) / 2
        b_, c_ = np.meshgrid(np.arange(n_small + 1), np.arange(n_large + 1), indexing="ij")
        prob = stats.binom.pmf(b_, n_small, 0.5) * stats.binom.pmf(c_, n_large, 0.5)
        w, centre = r1 * b_ + r2 * c_, (n_small * r1 + n_large * r2) / 2
        observed = r1 * (small > 0).sum() + r2 * (large > 0).sum()
        expected = prob[np.abs(w - centre) >= abs(observed - centre) - 1e-9].sum()
        assert c.wilcoxon.pvalue == pytest.approx(expected, rel=1e-9)


def test_the_sign_test_leaves_ties_out():
    """A mutation audit: counting ties as losses (binomtest over all pairs) had survived. 7 wins,
    1 loss and 4 ties: two-sided p = 2 (C(8,7) + C(8,8)) / 2^8, counted by hand."""
    from math import comb
    xb = np.linspace(0.2, 0.8, 12)
    diff = np.array([0.1, 0.2, 0.05, 0.3, 0.15, 0.12, 0.08, -0.1, 0.0, 0.0, 0.0, 0.0])
    c = paired_comparison("a", "b", xb + diff, xb)
    assert (c.wins, c.ties, c.losses) == (7, 4, 1)
    assert c.sign.pvalue == pytest.approx(2 * (comb(8, 7) + comb(8, 8)) / 2 ** 8, rel=1e-12)


def test_differences_at_rounding_level_are_ties_not_an_infinite_effect():
    """The same controller through another summation order: rewards equal up to an ulp. A
    review found d_z = inf, no t-test, and a win rate and rank tests computed on the noise."""
    rng = np.random.default_rng(1)
    x = rng.uniform(0.2, 0.8, 12)
    y = x + rng.choice([-1, 0, 1], 12) * np.spacing(x)
    c = paired_comparison("a", "b", y, x)
    assert (c.wins, c.ties, c.losses) == (0, 12, 0)
    assert c.ttest.pvalue == 1.0 and np.isnan(c.cohen_dz)
    assert c.wilcoxon.pvalue == 1.0 and c.sign.pvalue == 1.0
    # a real constant shift keeps its meaning: infinite effect, no t statistic
    shift = paired_comparison("a", "b", x + 0.01, x)
    assert shift.cohen_dz == np.inf and np.isnan(shift.ttest.pvalue) and shift.wins == 12


def test_magnitudes_equal_up_to_rounding_tie_in_the_wilcoxon_ranks():
    """A review: +0.1 six times and -0.1 four times, computed from 2-decimal rewards, gave 40
    different p-values over 200 data sets (ranks broken by 1e-16); they are one tie: the
    p-value is that of the sign test over all sign flips, 0.754."""
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(50):
        xb = np.round(rng.uniform(0.2, 0.9, 10), 2)
        xa = xb + np.array([0.1] * 6 + [-0.1] * 4)
        c = paired_comparison("a", "b", xa, xb)
        assert c.wilcoxon.method == "exact"
        seen.add(round(c.wilcoxon.pvalue, 12))
    assert seen == {round(stats.binomtest(6, 10).pvalue, 12)}


def test_the_ratio_interval_covers_the_ratio_of_means_where_the_normalised_one_does_not():
    """A review: with a baseline whose reward varies a lot between runs, the normalised 95 % CI
    (the t-test on the normalised scale, the baseline's mean taken as known) covered the true
    ratio of means in 39 % of simulated studies; the delta-method ``ratio_ci95`` is meant to."""
    rng = np.random.default_rng(12)
    reps, n, mu_b, sd_b, mu_d, sd_d = 800, 12, 1.0, 1.0, 0.2, 0.05
    truth = (mu_b + mu_d) / mu_b
    ratio_hits = normalised_hits = done = 0
    for _ in range(reps):
        xb = rng.normal(mu_b, sd_b, n)
        xa = xb + rng.normal(mu_d, sd_d, n)
        c = paired_comparison("a", "b", xa, xb)
        if not np.isfinite(c.normalized):
            continue
        done += 1
        ratio_hits += c.ratio_ci95[0] <= truth <= c.ratio_ci95[1]
        normalised_hits += c.normalized_ci95[0] <= truth <= c.normalized_ci95[1]
    assert done > 0.99 * reps
    assert 0.89 < ratio_hits / done < 0.97          # the delta method: close to its 95 % (0.925 here)
    assert normalised_hits / done < 0.6              # the t-test's interval is not one for the ratio
    # a ratio far from 1 (a mutation audit: dividing the half-width by mean(a), not mean(b),
    # had survived at a ratio of 1.2)
    hits = 0
    for _ in range(400):
        xb = rng.normal(1.0, 0.3, 30)
        xa = 3.0 * xb + rng.normal(0.0, 0.3, 30)
        lo, hi = paired_comparison("a", "b", xa, xb).ratio_ci95
        hits += lo <= 3.0 <= hi
    assert 0.90 < hits / 400 < 0.98
    # for equal means with little spread both agree closely (the robot-wall case)
    xb = rng.uniform(0.4, 0.6, 100)
    c = paired_comparison("a", "b", xb + rng.normal(0.05, 0.05, 100), xb)
    assert c.ratio_ci95 == pytest.approx(c.normalized_ci95, abs=0.01)


@pytest.mark.parametrize("scale, decimals", [(1.0, 4), (1e-5, 9), (0.03, 6), (300.0, 4)])
def test_the_report_shows_small_rewards_to_four_significant_digits(scale, decimals):
    """New-user review L2: rewards near 1e-5 (a normalised 3-D Gaussian) were printed as
    -0.0000 everywhere in report.md. The decimals follow the largest |mean reward|: four
    significant digits of it, and never fewer than 4 decimals (the robot's table unchanged)."""
    from nmpc_compare.study.report import _markdown
    rng = np.random.default_rng(2)
    base = scale * rng.uniform(0.2, 0.3, (6, 3))
    x = {"a": base + scale * (0.05 + rng.normal(0, 0.01, base.shape)), "b": base + scale * 0.04}
    records = {label: [run_record(label, r, v[r]) for r in range(6)] for label, v in {"base": base, **x}.items()}
    s = study_statistics(records, "base")
    definition = {"experiment": "x", "runs": 6, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
                  "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}
    text = _markdown(definition, s, [], None)
    a = s.controller("a")
    row = next(line for line in text.splitlines() if line.startswith("| `a` |"))
    assert f"| {a.mean_reward:.{decimals}f} | [{a.ci95[0]:.{decimals}f}, {a.ci95[1]:.{decimals}f}] |" in row
    shown = f"{a.mean_reward:.{decimals}f}".lstrip("-0.")       # its significant digits
    assert len(shown) == 4 if scale <= 1 else len(shown) > 4, shown
    pair = next(line for line in text.splitlines() if line.startswith("| `a` | `b` |"))
    assert f"| {s.pair('a', 'b').mean_difference:+.{decimals}f} |" in pair


def test_runs_frame_holds_the_paired_samples_run_by_run():
    """One row per run, one column per controller: each run's average step reward (the mean of
    its rewards, computed here), NaN for a failed or missing run (new-user review L6)."""
    from nmpc_compare.study import runs_frame
    rng = np.random.default_rng(8)
    rewards = {"base": rng.uniform(0, 1, (5, 4)), "a": rng.uniform(0, 1, (5, 4))}
    records = {label: [run_record(label, r, v[r], status="failed" if (label, r) == ("a", 1) else "ok")
                       for r in range(5)] for label, v in rewards.items()}
    records["a"][3] = None
    frame = runs_frame(records)
    assert list(frame.columns) == ["base", "a"] and frame.index.name == "run" and list(frame.index) == list(range(5))
    np.testing.assert_allclose(frame["base"], rewards["base"].mean(axis=1), rtol=1e-15)
    want = rewards["a"].mean(axis=1)
    want[[1, 3]] = np.nan
    np.testing.assert_allclose(frame["a"], want, rtol=1e-15)
    # the same paired samples as the comparison's
    c = study_statistics(records, "base").comparison("a")
    both = frame.dropna()
    assert c.n_pairs == len(both) and c.mean_difference == pytest.approx((both["a"] - both["base"]).mean(), rel=1e-12)


@pytest.mark.parametrize("runs", [1, 3, 6])
def test_the_report_says_when_few_paired_runs_cannot_reach_significance(runs):
    """An audit: a single-run study printed p = 1 for Wilcoxon and the sign test without a word.
    The smallest two-sided p of either over n nonzero differences is 2 / 2^n (all of one sign),
    which is what scipy gives for a controller better in every run."""
    from scipy.stats import binomtest, wilcoxon
    from nmpc_compare.study.report import _markdown
    records = {"base": [run_record("base", r, [0.5] * 3) for r in range(runs)],
               "a": [run_record("a", r, [0.6 + 0.01 * r] * 3) for r in range(runs)]}
    stats = study_statistics(records, "base")
    smallest = 2.0 ** (1 - runs)
    assert stats.comparison("a").sign.pvalue == pytest.approx(smallest) == binomtest(runs, runs).pvalue
    if runs > 1:
        assert stats.comparison("a").wilcoxon.pvalue == pytest.approx(smallest) == \
            wilcoxon(np.full(runs, 0.1) + 0.01 * np.arange(runs)).pvalue
    definition = {"experiment": "x", "runs": runs, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
                  "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}
    text = _markdown(definition, stats, [], None)
    assert f"\n{runs} run{'s' if runs > 1 else ''} of 3 steps, horizon N = 2" in text      # not "1 runs"
    notes = [ln for ln in text.splitlines() if ln.startswith("**Few paired runs")]
    if runs <= 5:
        (note,) = notes
        assert note.startswith(f"**Few paired runs:** `a` on {runs}. ") and f"({smallest:.3g} for n = {runs};" in note
    else:
        assert not notes


def test_the_report_explains_a_constant_shift():
    """A statistics audit: a controller better by exactly 0.1 in every run showed a blank t-test,
    d_z = inf and a zero-width normalised interval without a word."""
    from nmpc_compare.study.report import _markdown
    x = [0.5 + 0.01 * r for r in range(10)]
    records = {"base": [run_record("base", r, [x[r]] * 3) for r in range(10)],
               "up": [run_record("up", r, [x[r] + 0.125] * 3) for r in range(10)],
               "noisy": [run_record("noisy", r, [x[r] + 0.1 + 0.01 * (-1) ** r] * 3) for r in range(10)],
               "up2": [run_record("up2", r, [x[r] + 0.25] * 3) for r in range(10)]}
    stats = study_statistics(records, "base")
    assert math.isinf(stats.comparison("up").cohen_dz) and math.isnan(stats.comparison("up").ttest.pvalue)
    definition = {"experiment": "x", "runs": 10, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
                  "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}
    note, pairwise = [ln for ln in _markdown(definition, stats, [], None).splitlines() if ln.startswith("**Constant")]
    assert note.startswith("**Constant differences:** `up`, `up2`: every paired difference") and "noisy" not in note
    # between the others too (a review): up - up2 is constant, up - noisy and noisy - up2 are not
    assert pairwise.startswith("**Constant differences:** `up` - `up2`: every paired difference") and "noisy" not in pairwise


@pytest.mark.parametrize("outlier", [-1e9, 1e9])
def test_one_run_of_huge_reward_does_not_turn_the_other_runs_differences_into_rounding(outlier):
    """A statistics audit: rounding was judged against the largest reward of the whole sample,
    so one run of reward 1e9 (a divergent run, in both controllers) made every difference below
    1e-3 in the other runs a tie: a controller better in all 29 of them by about 5e-4 came out
    identical to the baseline (0 wins, t-test, Wilcoxon and sign p = 1, d_z NaN). Rounding is
    the run's own: against scipy.stats on the same pairs."""
    rng = np.random.default_rng(21)
    xb = rng.uniform(0.4, 0.6, 30)
    d = rng.normal(5e-4, 2e-4, 30)
    assert np.all(d[1:] > 0)
    xb[0] = outlier
    xa = xb + d
    c = paired_comparison("a", "b", xa, xb)
    # run 0's difference is below 1e-12 of its own rewards: a tie; the other 29 are wins
    assert (c.wins, c.ties, c.losses) == (29, 1, 0) and c.win_rate == pytest.approx(29 / 30)
    assert c.sign.pvalue == pytest.approx(stats.binomtest(29, 29).pvalue, rel=1e-12)
    ref = stats.ttest_rel(xa, xb)
    assert c.ttest.pvalue == pytest.approx(ref.pvalue, rel=1e-9)
    assert c.cohen_dz == pytest.approx(np.mean(xa - xb) / np.std(xa - xb, ddof=1), rel=1e-9)
    ci = ref.confidence_interval(0.95)
    assert c.ci95_difference == pytest.approx((ci.low, ci.high), rel=1e-9)
    nz = (xa - xb)[1:]
    assert c.wilcoxon.method == "exact"
    assert c.wilcoxon.pvalue == pytest.approx(stats.wilcoxon(nz, method="exact").pvalue, rel=1e-12)


def test_wilcoxon_ties_are_not_chained_across_magnitudes_many_roundings_apart():
    """A review: magnitudes were tied when each was within rounding of the next, so 40
    differences 1.5e-3 apart on rewards of 1e9 (rounding 1e-3 each) became one tie, 0.0015 and
    0.06 alike, and the Wilcoxon p-value that of the sign test (0.0022 for scipy's 0.014).
    Only magnitudes within their two roundings of a group's smallest tie: pairs here."""
    from nmpc_compare.study.statistics import _rounding, _tie_magnitudes
    rng = np.random.default_rng(0)
    n = 40
    xb = 1e9 + rng.uniform(0.0, 1.0, n)
    signs = np.where(rng.uniform(size=n) < 0.7, 1.0, -1.0)
    xa = xb + signs * (1.5e-3 + 1.5e-3 * np.arange(n))
    d, tol = xa - xb, _rounding(xa, xb)
    snapped = np.abs(_tie_magnitudes(d, tol))
    m = np.abs(d)
    far = np.abs(m[:, None] - m[None, :]) > 2 * tol.max()
    assert not np.any(far & (snapped[:, None] == snapped[None, :]))      # none of them tied
    assert np.unique(snapped).size == n // 2
    c = paired_comparison("a", "b", xa, xb)
    assert c.wilcoxon.pvalue != pytest.approx(c.sign.pvalue, rel=1e-3)
    assert c.wilcoxon.pvalue == pytest.approx(stats.wilcoxon(d).pvalue, rel=0.1)     # pairs tied: close


def test_runs_whose_step_rewards_cancel_are_rounded_on_the_steps_size():
    """A review: rounding on each run's own |average reward| fell to ~1e-29 where signed step
    rewards cancel to ~1e-17, and the same steps summed in another order (a controller identical
    up to rounding) came out 4 wins / 11 ties / 5 losses with tests run on that noise."""
    rng = np.random.default_rng(3)
    steps = [rng.normal(size=40) for _ in range(20)]
    steps = [s - s.mean() for s in steps]                     # every run cancels: |mean| ~ 1e-17
    base = {r: run_record("base", r, s) for r, s in enumerate(steps)}
    same = {r: run_record("same", r, s[::-1]) for r, s in enumerate(steps)}    # another summation order
    xa = np.array([same[r].average_reward for r in range(20)])
    xb = np.array([base[r].average_reward for r in range(20)])
    assert np.count_nonzero(xa != xb) >= 5 and np.max(np.abs(xa - xb)) < 1e-15        # rounding noise only
    bare = paired_comparison("same", "base", xa, xb)          # without the steps' size: noise counts
    assert bare.ties < 20
    stats = study_statistics({"base": list(base.values()), "same": list(same.values())}, "base")
    c = stats.comparison("same")
    assert (c.wins, c.ties, c.losses) == (0, 20, 0) and c.ttest.pvalue == 1.0 and c.sign.pvalue == 1.0
    sized = paired_comparison("same", "base", xa, xb, scale=[np.mean(np.abs(s)) for s in steps])
    assert (sized.wins, sized.ties, sized.losses) == (0, 20, 0)
    # a real difference of 1e-6 a step is still one (the steps' size is ~0.8: rounding ~1e-12)
    better = {r: run_record("better", r, s + 1e-6) for r, s in enumerate(steps)}
    c = study_statistics({"base": list(base.values()), "better": list(better.values())}, "base").comparison("better")
    assert (c.wins, c.ties, c.losses) == (20, 0, 0)
    # half the runs cancel, half do not: the sample's median size is the floor without the steps
    mixed_a = np.where(np.arange(20) % 2 == 0, xa, 0.5 + xa)
    mixed_b = np.where(np.arange(20) % 2 == 0, xb, 0.5 + xa)
    assert paired_comparison("a", "b", mixed_a, mixed_b).ties == 20
    with pytest.raises(ValueError, match="scale must be non-negative"):
        paired_comparison("a", "b", xa, xb, scale=-np.ones(20))
