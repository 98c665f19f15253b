"""Gaps found by the fourth mutation-testing campaign (s16, mutB): the comparison report
(report.md's tables and notes, summary.json), the paired statistics, the Kalman filters and the
closed-form accuracy check. Each test checks one property against an independent reference
(scipy.stats called directly, Holm's procedure and a Kalman filter written out here, exact
values of a linear-Gaussian study, a value counted by hand from the records) and fails on the
mutant it was written for (102 mutants of report.py, statistics.py, kalman.py and accuracy.py:
67 killed before, these 18 tests (19 cases) for 30 of the rest, 4 equivalent, 1 left)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from nmpc_compare.study import study_statistics
from nmpc_compare.study.report import _markdown, summary_dict

from .records import run_record
from .test_report_figures import _column

_DEFINITION = {"experiment": "x", "runs": 8, "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
               "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}

# Run averages (every step of a run gets its run's value, so the average is that value).
BASE = np.array([0.50, 0.62, 0.41, 0.55, 0.47, 0.58, 0.44, 0.52])
A_DELTA = np.array([0.05, 0.03, 0.0, -0.02, 0.04, -0.01, 0.06, -0.025])     # 4 wins, 1 tie, 3 losses
B_DELTA = np.array([0.011, -0.004, 0.007, 0.002, -0.009, 0.013, 0.005, 0.008])
F_FAILED, F_MISSING = 1, 6                                                   # controller f: one failed, one not run


def _records():
    a = BASE + A_DELTA
    a[2] = BASE[2]                       # an exact tie
    b = BASE + B_DELTA
    f = BASE + 0.02 + 0.01 * np.sin(np.arange(8))
    recs = {"base": [run_record("base", r, [v] * 3) for r, v in enumerate(BASE)],
            "a": [run_record("a", r, [v] * 3) for r, v in enumerate(a)],
            "b": [run_record("b", r, [v] * 3) for r, v in enumerate(b)],
            "f": [None if r == F_MISSING else run_record("f", r, [v] * 3, status="failed" if r == F_FAILED else "ok")
                  for r, v in enumerate(f)]}
    return recs, {"a": a, "b": b, "f": f}


def _holm(p):
    """Holm's step-down adjusted p-values, written out."""
    p = np.asarray(p, float)
    order = np.argsort(p)
    out, running = np.empty_like(p), 0.0
    for i, j in enumerate(order):
        running = max(running, (p.size - i) * p[j])
        out[j] = min(1.0, running)
    return out


def _references():
    """scipy's p-values of every controller against the baseline on the runs both completed,
    and Holm's adjustment of each test across them."""
    _, x = _records()
    ok = {"a": np.arange(8), "b": np.arange(8), "f": np.array([r for r in range(8) if r not in (F_FAILED, F_MISSING)])}
    ref = {}
    for label in ("a", "b", "f"):
        xa, xb = x[label][ok[label]], BASE[ok[label]]
        d = xa - xb
        nz = d[d != 0]
        ref[label] = {"ttest_rel": stats.ttest_rel(xa, xb).pvalue,
                      "wilcoxon": stats.wilcoxon(nz, method="exact").pvalue,
                      "sign": stats.binomtest(int(np.sum(nz > 0)), nz.size).pvalue,
                      "d": d, "xa": xa, "xb": xb}
    for test in ("ttest_rel", "wilcoxon", "sign"):
        adjusted = _holm([ref[label][test] for label in ("a", "b", "f")])
        for label, q in zip(("a", "b", "f"), adjusted):
            ref[label][test + "_holm"] = q
    return ref


# ------------------------------------------------------------------ summary.json
def test_summary_json_counts_failed_runs_not_missing_ones_and_gives_the_baseline_no_wins():
    """f failed in one run and two were not run: summary.json's failed_runs is 1 (mutant: the
    missing count); the baseline never beats itself (win_rate 0), a's win rate is its 4 wins
    of 8 paired runs, counted by hand."""
    records, _ = _records()
    records["f"][7] = None                       # 1 failed, 2 missing
    summary = summary_dict(_DEFINITION, study_statistics(records, "base"))
    c = summary["controllers"]
    assert c["f"]["failed_runs"] == 1 and c["a"]["failed_runs"] == 0 == c["base"]["failed_runs"]
    assert c["base"]["win_rate"] == 0.0 and c["a"]["win_rate"] == pytest.approx(4 / 8)


def test_summary_json_intervals_and_p_values_are_scipys():
    """summary.json's ci95 of each controller is scipy's t-interval of its completed runs'
    averages (mutant: both ends the low one), and its comparisons' pvalue the raw scipy p-value
    with pvalue_holm Holm's across the three controllers (mutant: pvalue the Holm one)."""
    records, x = _records()
    summary = summary_dict(_DEFINITION, study_statistics(records, "base"))
    for label, values in (("base", BASE), ("a", x["a"]), ("f", np.delete(x["f"], [F_FAILED, F_MISSING]))):
        ci = stats.ttest_1samp(values, 0.0).confidence_interval(0.95)
        assert summary["controllers"][label]["ci95"] == pytest.approx([ci.low, ci.high], rel=1e-10)
    ref = _references()
    rows = {(c["a"], c["test"]): c for c in summary["comparisons"]}
    assert len(rows) == 9
    for label in ("a", "b", "f"):
        for test in ("ttest_rel", "wilcoxon", "sign"):
            row = rows[(label, test)]
            assert row["b"] == "base"
            assert row["pvalue"] == pytest.approx(ref[label][test], rel=1e-9)
            assert row["pvalue_holm"] == pytest.approx(ref[label][test + "_holm"], rel=1e-9)


# ------------------------------------------------------------------ report.md's table
def test_the_report_table_row_gives_scipys_p_values_holms_and_the_hand_counted_win_rate():
    """Every number of a's row in report.md's comparison table against its reference: the
    wins / ties / losses counted by hand (4 / 1 / 3), each test's raw p-value from scipy and its
    Holm-adjusted one written out here, the 95 % t-interval of its runs, d_z = mean / sd of the
    differences."""
    records, x = _records()
    text = _markdown(_DEFINITION, study_statistics(records, "base"), [], None)
    ref = _references()["a"]

    def cell(column, row="| `a` |"):
        return _column(text, "| controller |", column, row)
    assert cell("win rate (wins / ties / losses)") == "50 % (4 / 1 / 3)"
    for column, test in (("p t-test (Holm)", "ttest_rel"), ("p Wilcoxon (Holm)", "wilcoxon"), ("p sign (Holm)", "sign")):
        assert cell(column) == f"{ref[test]:.3g} ({ref[test + '_holm']:.3g})"
    ci = stats.ttest_1samp(x["a"], 0.0).confidence_interval(0.95)
    assert cell("95 % CI (reward)") == f"[{ci.low:.4f}, {ci.high:.4f}]"
    d = ref["d"]
    assert cell("d_z") == f"{np.mean(d) / np.std(d, ddof=1):.2f}"
    assert cell("failed", "| `f` |") == "1" and cell("runs ok", "| `f` |") == "6"


def test_a_constant_loss_has_d_z_minus_infinity_in_the_table():
    """A controller worse than the baseline by the same 0.1 in every run: d_z is -inf (the
    differences' mean is negative, their sd 0), shown as -∞ (mutant: ∞)."""
    records = {"base": [run_record("base", r, [v] * 3) for r, v in enumerate(BASE)],
               "down": [run_record("down", r, [v - 0.1] * 3) for r, v in enumerate(BASE)],
               "up": [run_record("up", r, [v + 0.1] * 3) for r, v in enumerate(BASE)]}
    text = _markdown(_DEFINITION, study_statistics(records, "base"), [], None)
    assert _column(text, "| controller |", "d_z", "| `down` |") == "-∞"
    assert _column(text, "| controller |", "d_z", "| `up` |") == "∞"


def test_the_report_lists_a_controllers_single_failed_run_with_its_error():
    """f failed in exactly one run: the failed-runs list names it with that run's error (mutant:
    only controllers with more than one failure listed)."""
    records, _ = _records()
    text = _markdown(_DEFINITION, study_statistics(records, "base"), [], None)
    assert f"- `f`: 1 failed; run {F_FAILED}: boom" in text.splitlines()


def test_a_constant_shift_over_two_paired_runs_is_explained():
    """Two runs, better by exactly 0.125 in both: a constant shift (t-test undefined, d_z ∞),
    which the report explains (mutant: only from three pairs on)."""
    records = {"base": [run_record("base", r, [v] * 3) for r, v in enumerate([0.5, 0.75])],
               "up": [run_record("up", r, [v + 0.125] * 3) for r, v in enumerate([0.5, 0.75])]}
    text = _markdown({**_DEFINITION, "runs": 2}, study_statistics(records, "base"), [], None)
    assert _column(text, "| controller |", "d_z", "| `up` |") == "∞"
    assert any(line.startswith("**Constant differences:** `up`: every paired difference") for line in text.splitlines())


def test_five_paired_runs_still_get_the_few_runs_note():
    """With 5 paired runs, all wins, the smallest two-sided sign/Wilcoxon p is 2^-4 = 0.0625
    (scipy's binomtest), above 0.05: the report says so (mutant: the note only below 5)."""
    runs = 5
    records = {"base": [run_record("base", r, [0.5] * 3) for r in range(runs)],
               "a": [run_record("a", r, [0.6 + 0.01 * r] * 3) for r in range(runs)]}
    smallest = stats.binomtest(runs, runs).pvalue
    assert smallest == pytest.approx(0.0625) and smallest > 0.05
    text = _markdown({**_DEFINITION, "runs": runs}, study_statistics(records, "base"), [], None)
    (note,) = [ln for ln in text.splitlines() if ln.startswith("**Few paired runs")]
    assert note.startswith("**Few paired runs:** `a` on 5. ") and f"({smallest:.3g} for n = 5;" in note


def test_a_baseline_mean_of_exactly_zero_is_said_to_be_not_normalised():
    """The baseline's paired mean is exactly 0 (rewards -0.5, 0.5, -0.25, 0.25): no ratio, and the
    note says why (mutant: only for a negative mean, leaving the blank ratio unexplained)."""
    base = [-0.5, 0.5, -0.25, 0.25]
    assert sum(base) == 0.0
    records = {"base": [run_record("base", r, [v] * 3) for r, v in enumerate(base)],
               "a": [run_record("a", r, [v + 0.1 * (r + 1)] * 3) for r, v in enumerate(base)]}
    text = _markdown({**_DEFINITION, "runs": 4}, study_statistics(records, "base"), [], None)
    assert _column(text, "| controller |", "normalised", "| `a` |") == "–"
    note = next(line for line in text.splitlines() if line.startswith("**Not normalised:**"))
    assert "`a` (0)" in note


# ------------------------------------------------------------------ accuracy.py
def _belief(run, error, spread, max_error, regret, se, held, first_cf, first_mc):
    from nmpc_compare.accuracy import BeliefAccuracy
    return BeliefAccuracy(run=run, measurement=(0.0,), max_abs_lost_mass=0.1 * (run + 1), error_at_choice=error,
                          max_abs_error=max_error, value_spread=spread, mc_se=0.001, first_input_closed_form=first_cf,
                          first_input_monte_carlo=first_mc, regret=regret, regret_se=se, regret_held_out=held,
                          regret_held_out_se=0.01, state=(0.0,), belief_mean=(0.0,), belief_cov=((1.0,),), inputs=(),
                          sequence=(first_cf,), value_closed_form=0.0, value_monte_carlo=0.0)


def test_the_accuracy_summary_by_hand():
    """Three beliefs made by hand: |error| / spread = 0.2, 0.05, 0.3 (median 0.2); max error /
    spread = 0.5, 0.2, 0.6 (median 0.5); the same first input in 2 of 3; regrets 0.03, 0.015,
    0.02 (max 0.03) with se 0.01, so 2 above 2 se (0.015 is 1.5 se); held-out mean 0.005/3."""
    from nmpc_compare.accuracy import AccuracyReport
    beliefs = (_belief(0, -0.02, 0.1, 0.05, 0.03, 0.01, 0.01, 1, 1),
               _belief(1, 0.01, 0.2, 0.04, 0.015, 0.01, -0.005, 0, 2),
               _belief(2, 0.03, 0.1, 0.06, 0.02, 0.004, 0.0, 2, 2))
    report = AccuracyReport(experiment="x", controller="stochastic-tree", settings={}, horizon=2, samples=100,
                            seed=0, beliefs=beliefs)
    s = report.summary()
    assert s["error_over_spread_median"] == pytest.approx(0.2)
    assert s["max_error_over_spread_median"] == pytest.approx(0.5)
    assert s["same_first_input"] == pytest.approx(2 / 3) == report.agreement
    assert s["significant_regrets"] == 2
    assert s["regret_max"] == pytest.approx(0.03) and s["regret_mean"] == pytest.approx(0.065 / 3)
    assert s["regret_held_out_mean"] == pytest.approx(0.005 / 3)
    assert s["abs_error_at_choice_max"] == pytest.approx(0.03) and s["lost_mass_max"] == pytest.approx(0.3)


# ------------------------------------------------------------------ kalman.py
# A linear system whose process noise changes with the time step: both filters are then the
# exact Kalman filter with Q_k in the prediction from k to k + 1, written out here.
TQ_F = np.array([[1.0, 0.2], [-0.1, 0.9]])
TQ_B = np.array([0.0, 1.0])
TQ_R = np.array([[0.3, 0.05], [0.05, 0.2]])


def _tq_Q(k):
    return np.array([[0.02 + 0.03 * k, 0.01], [0.01, 0.05 / (1.0 + k)]])


def _tq_system():
    import casadi as ca
    from nmpc_compare import System
    F = ca.DM(TQ_F)
    return System(dynamics=lambda x, u, k: ca.mtimes(F, x) + ca.vertcat(0, u), state_dim=2, inputs=(-1.0, 0.0, 1.0),
                  process_noise=lambda x, u, k: ca.vertcat(ca.horzcat(0.02 + 0.03 * k, 0.01),
                                                           ca.horzcat(0.01, 0.05 / (1.0 + k))),
                  measurement_noise=TQ_R, time_variant=True)


@pytest.mark.parametrize("which", ["ekf", "ukf"])
def test_the_filters_predict_with_the_process_noise_of_the_current_step(which):
    """Q_k grows with k: after five steps both filters equal the hand-written Kalman filter
    (y = x + v, first belief N(y_0, R)) that adds Q_k from k to k + 1 (mutants: the EKF adds
    Q_0 at every step, the UKF Q_{k+1})."""
    from nmpc_compare.kalman import EKFEstimator, UKFEstimator
    system = _tq_system()
    est = EKFEstimator(system) if which == "ekf" else UKFEstimator(system)
    rng = np.random.default_rng(5)
    ys = rng.normal(size=(6, 2))
    us = [np.array([v]) for v in (1.0, -1.0, 0.0, 1.0, 1.0, 0.0)]
    m, P = ys[0].copy(), TQ_R.copy()
    for k, y in enumerate(ys):
        b = est.update(k, y)
        if k > 0:
            S = P + TQ_R
            K = P @ np.linalg.inv(S)
            m, P = m + K @ (y - m), P - K @ S @ K.T
        np.testing.assert_allclose(b.means[0], m, atol=1e-10)
        np.testing.assert_allclose(b.covs[0], P, atol=1e-10)
        est.applied(k, us[k])
        m, P = TQ_F @ m + TQ_B * us[k][0], TQ_F @ P @ TQ_F.T + _tq_Q(k)


def test_the_ukf_uses_the_beta_it_is_given():
    """beta weights the centre sigma point's covariance: the UKF with beta = 0.5 on
    test_kalman's nonlinear general system equals its plain-numpy UKF with that beta (mutant:
    beta fixed at 2), which differs from beta = 2's there."""
    from nmpc_compare.kalman import UKFEstimator
    from .test_kalman import GeneralModel, assert_runs_equal, general_system, run_adapter, simulate, ukf_reference
    system = general_system()
    prior = (np.array([0.5, -0.2]), np.array([[0.3, 0.05], [0.05, 0.2]]))
    ys, us = simulate(system, [0.7, -0.1], 10, seed=7)
    want = ukf_reference(GeneralModel(), prior, ys, us, 1.0, 0.5, 0.0)
    got = run_adapter(UKFEstimator(system, beta=0.5, initial_mean=prior[0], initial_cov=prior[1]), ys, us)
    assert_runs_equal(got, want, 1e-10)
    other = ukf_reference(GeneralModel(), prior, ys, us, 1.0, 2.0, 0.0)
    assert max(np.max(np.abs(p1 - p2)) for (_, p1), (_, p2) in zip(want, other)) > 1e-4


def test_the_accuracy_rows_values_and_monte_carlos_pick_against_exact_values():
    """test_accuracy's line with a Dirac terminal reward and narrow process noise (q = 0.002),
    where the closed form picks other sequences than the best: for x_0 ~ N(y_0, R), linear
    dynamics and Gaussian-mixture / Dirac rewards every sequence's value is exact by hand (scipy
    normal densities). Each row's Monte Carlo value of the chosen sequence and its error are
    those of that sequence (mutants: Monte Carlo's best's value), and Monte Carlo's first input
    is the exact best one where that is clear (mutant: the closed form's)."""
    import itertools
    from nmpc_compare.accuracy import check_accuracy
    from .test_accuracy import G, INPUTS, P0, TABLE, _dirac_study
    q = 0.002

    def gm(m, v):
        return sum(w * stats.norm(mu, np.sqrt(vv + v)).pdf(m) for w, mu, vv in zip(G["w"], G["mu"], G["var"]))

    def dirac(m, v):               # the terminal reward 1.0 delta(x) - 0.5 delta(x - 1.5)
        return stats.norm(m, np.sqrt(v)).pdf(0.0) - 0.5 * stats.norm(m, np.sqrt(v)).pdf(1.5)
    report = check_accuracy(_dirac_study(q), beliefs=4, samples=20000)
    differ = 0
    for row in report.beliefs:
        m = row.measurement[0]
        exact = np.zeros((3, 3))
        for i, j in itertools.product(range(3), repeat=2):
            m1, m2 = m + INPUTS[i], m + INPUTS[i] + INPUTS[j]
            exact[i, j] = gm(m, P0) + TABLE[i] + gm(m1, P0 + q) + TABLE[j] + dirac(m2, P0 + 2 * q)
        tol = 0.06                                          # about 4.5 Monte Carlo standard errors
        assert abs(row.value_monte_carlo - exact[row.sequence]) < tol
        assert abs(row.error_at_choice - (row.value_closed_form - exact[row.sequence])) < tol
        per_first = exact.max(axis=1)
        top = int(np.argmax(per_first))
        if per_first[top] - np.max(np.delete(per_first, top)) > tol:
            assert row.first_input_monte_carlo == top
            differ += row.first_input_closed_form != top
    assert differ >= 1                  # the closed form's first input is not the best in some belief


# ------------------------------------------------------------------ statistics.py
def test_a_run_whose_steps_cancel_is_rounded_on_the_larger_step_size_of_the_pair():
    """Controller a's steps are ±1e6 (plus the baseline's two steps): in exact arithmetic its run
    averages equal the baseline's, and what differs (up to 3e-11) is the cancellation's rounding,
    1e-12 of a's step size: every run is a tie (mutant: rounded on the smaller step size of the
    two runs, the baseline's 0.5, so rounding counts as wins and losses)."""
    base = [0.5 + 0.0137 * r for r in range(6)]
    records = {"base": [run_record("base", r, [v, v]) for r, v in enumerate(base)],
               "a": [run_record("a", r, [1e6 + 0.1 * r, -1e6 - 0.1 * r + 2 * v]) for r, v in enumerate(base)]}
    assert any(r.average_reward != v for r, v in zip(records["a"], base))      # rounding is there
    c = study_statistics(records, "base").comparison("a")
    assert (c.wins, c.ties, c.losses) == (0, 6, 0) and c.ttest.pvalue == 1.0 and math.isnan(c.cohen_dz)


# ------------------------------------------------------------------ report.md's other sections
def test_the_compute_time_table_by_hand():
    """Step times of 0.5 s are "500.00 ms" (under a second: milliseconds; mutant: seconds from
    0.1 s on); offline work of 0.5 ms in all is "0.50 ms", not "none" (mutant: none up to 1 ms);
    no run with CPU times: "–" with no "0 of m runs" (mutant)."""
    import dataclasses
    records = {"base": [run_record("base", r, [0.5] * 3, times=[0.5] * 3) for r in range(2)],
               "a": [dataclasses.replace(run_record("a", r, [0.6] * 3), step_cpu_times=np.full(3, 0.002),
                                         offline_times=np.array([0.0001, 0.0001, 0.00005]), build_time_s=0.25)
                     for r in range(2)]}
    text = _markdown({**_DEFINITION, "runs": 2}, study_statistics(records, "base"), [], None)
    header = "| controller | median step time (wall) |"
    assert _column(text, header, "median step time (wall)", "| `base` |") == "500.00 ms"
    assert _column(text, header, "median step time (CPU)", "| `base` |") == "–"
    assert _column(text, header, "offline work before steps (total)", "| `a` |") == "0.50 ms"
    assert _column(text, header, "construction (median, builds)", "| `a` |") == "250.00 ms (2)"
    assert _column(text, header, "median step time (CPU)", "| `a` |") == "2.00 ms"


def test_lost_mass_at_the_threshold_is_not_above_it_and_just_below_is_not_shown_as_it():
    """A step that lost exactly 0.3 is not above 0.3 (mutant: >=); one that lost 0.2999915 is
    shown with the digits that keep it below 0.3 ("0.299992", not "0.3" next to "0 steps above
    0.3"); a NaN lost mass is counted as not finite and warned about (mutant: not counted)."""
    from nmpc_compare.study.report import lost_mass_summary
    records = {"base": [run_record("base", 0, [0.5] * 2)],
               "at": [run_record("at", 0, [0.6] * 2, diagnostics=[{"max_abs_lost_mass": 0.3}, {"max_abs_lost_mass": 0.1}])],
               "below": [run_record("below", 0, [0.6] * 2,
                                    diagnostics=[{"max_abs_lost_mass": 0.2999915}, {"max_abs_lost_mass": -0.2999915}])],
               "nan": [run_record("nan", 0, [0.6] * 2,
                                  diagnostics=[{"max_abs_lost_mass": float("nan")}, {"max_abs_lost_mass": 0.1}])]}
    summary = {s.label: s for s in lost_mass_summary(records)}
    assert summary["at"].above == 0 and summary["below"].above == 0
    text = _markdown({**_DEFINITION, "runs": 1}, study_statistics(records, "base"), [], None,
                     approximation=tuple(summary.values()))
    assert "| `below` | 2 | 0.299992 | 0.299992 | 0 |" in text.splitlines()
    assert "| `nan` | 2 | 0.1 | 0.1 | 0 (1 not finite) |" in text.splitlines()
    (warning,) = [line for line in text.splitlines() if line.startswith("**Warning:")]
    assert warning.startswith("**Warning: `nan`'s closed-form prediction may be unreliable** in 1 of its 2 steps "
                              "(non-finite lost mass;")


def test_the_gaussian_initial_states_are_described_by_their_standard_deviations():
    """Initial states N(mean, diag(0.25, 4)): standard deviations 0.5 and 2 (mutant: the
    variances)."""
    definition = {**_DEFINITION, "initial": {"type": "gaussian", "mean": [1.0, -1.0], "cov": [[0.25, 0.0], [0.0, 4.0]]}}
    records, _ = _records()
    text = _markdown(definition, study_statistics(records, "base"), [], None)
    assert "initial states Gaussian with mean (1, -1) and standard deviations (0.5, 2)." in text


def test_the_pairs_not_computed_are_counted_apart_from_the_failed_runs():
    """Two (controller, run) pairs not stored and one failed run: the report counts 2 not
    computed, of 3 x 4 (mutant: the failed ones counted)."""
    records = {"base": [run_record("base", r, [0.5] * 3) for r in range(4)],
               "a": [run_record("a", 0, [0.6] * 3), run_record("a", 1, [0.6] * 3, status="failed"), None, None],
               "b": [run_record("b", r, [0.4 + 0.01 * r] * 3) for r in range(4)]}
    text = _markdown({**_DEFINITION, "runs": 4}, study_statistics(records, "base"), [], None)
    assert "**2 (controller, run) pairs not computed yet**" in text
    assert "**Incomplete: 2 of 12 (controller, run) pairs are not computed**" in text


def test_an_identical_controller_is_not_flagged_as_an_unstable_ratio():
    """A baseline whose mean is barely positive (scipy's 95 % interval of it contains 0): the
    ratio of a controller that differs from it is unstable and flagged, that of one identical to
    it in every run is 1 whatever the mean, and is not (mutant: flagged too)."""
    tiny = [0.02, -0.015, 0.01, -0.012, 0.004, -0.006]
    ci = stats.ttest_1samp(tiny, 0.0).confidence_interval(0.95)
    assert ci.low < 0 < ci.high and np.mean(tiny) > 0
    records = {"base": [run_record("base", r, [v] * 3) for r, v in enumerate(tiny)],
               "same": [run_record("same", r, [v] * 3) for r, v in enumerate(tiny)],
               "other": [run_record("other", r, [v + 0.001 * (r % 3)] * 3) for r, v in enumerate(tiny)]}
    text = _markdown({**_DEFINITION, "runs": 6}, study_statistics(records, "base"), [], None)
    note = next(line for line in text.splitlines() if line.startswith("**Normalised values unstable:**"))
    assert "`other`" in note and "`same`" not in note
