"""Tests that close gaps found by a mutation-testing campaign (one mutated line at a time that
the rest of the suite did not notice). Each test compares a number of nmpc_compare with an
independent reference: scipy densities summed term by term, an exact Kalman/product-rule value,
an exhaustive search, scipy.stats called directly, or a value computed by hand."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.stats import multivariate_normal as mvn

from nmpc_compare import GaussianMixture, MixtureFunction, expectation

from .records import run_record


# ----------------------------------------------------------------------------- references
def _gm_expect_dm_reference(density, v, p):
    """E_f{sum_j v_j delta(x - p_j)} = sum_ij w_i v_j N(p_j; m_i, C_i), with scipy."""
    return sum(w * vj * mvn(m, c).pdf(pj) for w, m, c in zip(density.weights, density.means, density.covs)
               for vj, pj in zip(v, p))


def _gm_expect_gm_reference(w, m, c, v, n, dcov):
    """sum_ij w_i v_j N(m_i; n_j, C_i + D_j), with scipy."""
    return sum(wi * vj * mvn(nj, ci + dj).pdf(mi) for wi, mi, ci in zip(w, m, c) for vj, nj, dj in zip(v, n, dcov))


def _density():
    covs = np.array([[[0.5, 0.1], [0.1, 0.3]], [[0.2, -0.05], [-0.05, 0.4]], [[0.3, 0.0], [0.0, 0.6]]])
    return GaussianMixture([0.5, 0.3, 0.2], [[0.0, 0.0], [1.0, -0.5], [-0.7, 0.8]], covs)


# ----------------------------------------------------------------------------- mixtures.py
def test_sum_of_functions_with_dirac_parts_keeps_both_dirac_parts():
    """(f + g) with a DM part in each: E{f + g} = E{f} + E{g}, both from scipy (mutant: the
    second DM part's weights negated)."""
    density = _density()
    f = MixtureFunction(dm_weights=[1.0, -0.5], dm_points=[[0.2, 0.1], [1.0, 0.0]])
    g = MixtureFunction(gm_weights=[0.7], gm_means=[[0.5, 0.5]], gm_covs=[np.eye(2) * 0.4],
                        dm_weights=[2.0, 0.3], dm_points=[[-0.5, 0.5], [0.0, -1.0]])
    want = (_gm_expect_dm_reference(density, [1.0, -0.5], [[0.2, 0.1], [1.0, 0.0]])
            + _gm_expect_dm_reference(density, [2.0, 0.3], [[-0.5, 0.5], [0.0, -1.0]])
            + _gm_expect_gm_reference(density.weights, density.means, density.covs, [0.7], [[0.5, 0.5]],
                                      [np.eye(2) * 0.4]))
    assert expectation(density, f + g) == pytest.approx(want, rel=1e-10)


def test_scaling_a_function_scales_its_dirac_part_too():
    """factor * g for a g with GM and DM parts: factor times the scipy value of E{g}."""
    density = _density()
    g = MixtureFunction(gm_weights=[0.7], gm_means=[[0.5, 0.5]], gm_covs=[np.eye(2) * 0.4],
                        dm_weights=[2.0, -0.3], dm_points=[[-0.5, 0.5], [0.0, -1.0]])
    want = (_gm_expect_dm_reference(density, [2.0, -0.3], [[-0.5, 0.5], [0.0, -1.0]])
            + _gm_expect_gm_reference(density.weights, density.means, density.covs, [0.7], [[0.5, 0.5]],
                                      [np.eye(2) * 0.4]))
    assert expectation(density, g.scaled(-2.5)) == pytest.approx(-2.5 * want, rel=1e-10)


def test_expectation_under_components_sharing_one_broadcast_covariance():
    """expect_under_gm with one weight vector (L,) and a broadcast covariance (the documented
    constant-noise case): the weights pair with their own components (scipy, term by term)."""
    w = np.array([0.6, 0.3, 0.1])
    m = np.array([[0.0, 0.0], [1.5, -0.5], [-1.0, 1.0]])
    C = np.array([[0.4, 0.1], [0.1, 0.2]])
    c = np.broadcast_to(C, (3, 2, 2))
    g = MixtureFunction(gm_weights=[1.0, -0.4], gm_means=[[1.0, 0.0], [-0.5, 0.5]],
                        gm_covs=[np.eye(2) * 0.3, [[0.5, 0.0], [0.0, 0.2]]],
                        dm_weights=[0.8], dm_points=[[0.5, -0.2]])
    want = (_gm_expect_gm_reference(w, m, [C] * 3, g.gm_weights, g.gm_means, g.gm_covs)
            + sum(wi * 0.8 * mvn(mi, C).pdf([0.5, -0.2]) for wi, mi in zip(w, m)))
    assert float(g.expect_under_gm(w, m, c)) == pytest.approx(want, rel=1e-10)


# ----------------------------------------------------------------------------- kernels.py
def test_density_in_five_dimensions_matches_scipy():
    """pdf and logpdf of a 5-D mixture with full covariances (the general d > 4 kernel) against
    scipy's multivariate_normal, summed by hand."""
    rng = np.random.default_rng(11)
    d = 5
    covs = []
    for _ in range(2):
        a = rng.standard_normal((d, d))
        covs.append(a @ a.T / d + 0.3 * np.eye(d))
    means = rng.standard_normal((2, d))
    density = GaussianMixture([0.35, 0.65], means, np.array(covs))
    x = rng.standard_normal((7, d))
    want = 0.35 * mvn(means[0], covs[0]).pdf(x) + 0.65 * mvn(means[1], covs[1]).pdf(x)
    np.testing.assert_allclose(density.pdf(x), want, rtol=1e-10)
    np.testing.assert_allclose(density.logpdf(x), np.log(want), rtol=1e-10)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_point_beyond_every_component_has_density_zero_and_log_density_minus_infinity():
    """So far out that the squared Mahalanobis distance overflows: scipy gives pdf 0 and
    logpdf -inf there, not NaN (next to an ordinary point, checked against scipy too)."""
    density = GaussianMixture([0.4, 0.6], [[0.0, 0.0], [1.0, 1.0]], [np.eye(2), 2.0 * np.eye(2)])
    x = np.array([[1e200, 0.0], [0.5, -0.5]])
    want = 0.4 * mvn([0.0, 0.0], np.eye(2)).pdf(x) + 0.6 * mvn([1.0, 1.0], 2.0 * np.eye(2)).pdf(x)
    assert want[0] == 0.0
    got = density.pdf(x)
    assert got[0] == 0.0 and got[1] == pytest.approx(want[1], rel=1e-12)
    log_got = density.logpdf(x)
    assert log_got[0] == -np.inf and log_got[1] == pytest.approx(np.log(want[1]), rel=1e-12)


@pytest.mark.parametrize("s", [1e-3, 3e-3])
def test_dirac_kernel_a_few_thousand_widths_from_the_other_points_keeps_ten_digits(s):
    """One shared covariance (a one-component belief) and Dirac points 10 apart, i.e. a few
    thousand kernel widths: the kernel of the point in reach equals scipy's density to 1e-11
    (the expanded quadratic form would lose about eps x (distance / width)^2 ~ 1e-8 here)."""
    pts = np.array([[0.0, 0.0], [10.0, 10.0], [-10.0, 10.0], [7.0, -3.0]])
    g = MixtureFunction(dm_weights=[1.0, 2.0, -1.0, 0.5], dm_points=pts)
    m = np.array([0.37 * s, -0.61 * s])
    C = np.array([[1.0, 0.3], [0.3, 0.8]]) * s * s
    exact = mvn(m, C).pdf(pts[0])                        # the others are > 3000 widths away
    assert expectation(GaussianMixture.gaussian(m, C), g) == pytest.approx(exact, rel=1e-11)


# ----------------------------------------------------------------------------- transition.py
@pytest.mark.parametrize("rule, n, spread", [("grid", 5, 2.5), ("grid", 4, 1.5), ("gauss-hermite", 3, 2.5)])
def test_signed_lost_mass_and_prediction_follow_the_written_out_hybrid_prediction(rule, n, spread):
    """Two robot steps (a Gaussian, then the mixture it becomes) against the hybrid prediction
    written out in tests/hybrid_reference.py: weights, means, covariances and the lost mass
    1 - sum_i omega_i f(mu_i) with its sign (positive: the grid of ±2.5 std misses the tails)."""
    from nmpc_compare import HybridTransition, OnlinePlacement
    from nmpc_compare.examples.robot_wall import robot_wall_system
    from tests.hybrid_reference import ROBOT_Q, ROBOT_R, reference_predict, robot_dynamics

    system = robot_wall_system()
    tr = HybridTransition(system, OnlinePlacement(n, spread, rule))
    density = GaussianMixture.gaussian([3.0, 0.3], ROBOT_R)
    ref = ([1.0], [np.array([3.0, 0.3])], [ROBOT_R])
    for u in (-0.2, 0.2):
        pred = tr.predict(density, [u])
        children, lost = reference_predict(ref, robot_dynamics, ROBOT_Q, [u], rule=rule, n=n, spread=spread)
        ref = children[0]
        assert pred.lost_mass == pytest.approx(lost, rel=1e-9, abs=1e-13)
        # the same mixture (its components may come in another order: eigenvector signs)
        probe = np.array([[2.0, 0.0], [3.0, 0.2], [4.0, 0.3], [5.0, 0.1], [3.5, -0.1]])
        want = sum(w * mvn(m, c).pdf(probe) for w, m, c in zip(*ref))
        np.testing.assert_allclose(pred.density.pdf(probe), want, rtol=1e-9)
        np.testing.assert_allclose(pred.density.mean(), sum(w * np.asarray(m) for w, m in zip(ref[0], ref[1])),
                                   rtol=1e-10)
        density = pred.density
    if rule == "grid" and spread == 2.5:
        # by hand: one axis of the grid sums h N(z_i; 0, 1) over z = 0, ±1.25, ±2.5 to 0.9988
        h = 1.25
        axis = h * sum(np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi) for z in (-2.5, -1.25, 0.0, 1.25, 2.5))
        assert tr.predict(GaussianMixture.gaussian([3.0, 0.3], ROBOT_R), [0.0]).lost_mass == pytest.approx(
            1.0 - axis ** 2, rel=1e-9)
        assert 1.0 - axis ** 2 > 0


def test_one_point_per_axis_places_the_mean_with_weight_one_over_its_gaussian_density():
    """points_per_axis = 1 in 2-D: one Dirac point at the density's mean with omega =
    1 / N(mean; mean, C) (scipy), so that a Gaussian loses no mass and a mixture f loses
    1 - omega f(mean); the prediction is N(a(mean, u), Q)."""
    from nmpc_compare import HybridTransition, OnlinePlacement
    from nmpc_compare.examples.robot_wall import robot_wall_system
    from tests.hybrid_reference import ROBOT_Q, ROBOT_R, reference_moments, robot_dynamics

    system = robot_wall_system()
    tr = HybridTransition(system, OnlinePlacement(1))
    pred = tr.predict(GaussianMixture.gaussian([3.0, 0.3], ROBOT_R), [0.2])
    assert pred.lost_mass == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(pred.density.means[0], robot_dynamics([3.0, 0.3], 0.2), rtol=1e-12)
    w = [0.3, 0.7]
    means = [np.array([2.5, 0.2]), np.array([3.5, 0.4])]
    covs = [ROBOT_R, 2.0 * ROBOT_R]
    mean, cov = reference_moments((w, means, covs))
    omega = 1.0 / mvn(mean, cov).pdf(mean)
    f_mean = sum(wi * mvn(mi, ci).pdf(mean) for wi, mi, ci in zip(w, means, covs))
    pred = tr.predict(GaussianMixture(w, means, covs), [0.0])
    assert pred.lost_mass == pytest.approx(1.0 - omega * f_mean, rel=1e-10)
    np.testing.assert_allclose(pred.density.means[0], robot_dynamics(mean, 0.0), rtol=1e-12)
    np.testing.assert_allclose(pred.density.covs[0], ROBOT_Q, rtol=1e-12)


def test_a_box_grid_with_one_point_on_an_axis_puts_it_mid_box_with_the_whole_width():
    """FixedGrid.box with counts 1 on an axis: the point at the box's middle on that axis and
    the whole width as its cell (by hand)."""
    from nmpc_compare import FixedGrid

    grid = FixedGrid.box([0.0, 1.0], [2.0, 5.0], [3, 1])
    np.testing.assert_array_equal(grid.points, [[0.0, 3.0], [1.0, 3.0], [2.0, 3.0]])
    np.testing.assert_allclose(grid.weights, [1.0 * 4.0] * 3, rtol=1e-15)
    np.testing.assert_allclose(grid.spacing, [1.0, 4.0], rtol=1e-15)


def test_aliasing_is_the_largest_deviation_given_by_poisson_summation():
    """A 1-D grid of spacing h and a kernel of std s: by Poisson summation
    sum_i h N(mu_i; m, s^2) - 1 = 2 sum_k exp(-2 pi^2 k^2 s^2 / h^2) cos(2 pi k (m - mu_0) / h),
    whose largest magnitude (at m on a grid point) the 2000 random probes come within 1e-4 of."""
    from nmpc_compare import FixedGrid

    h, s = 1.0, 0.4
    grid = FixedGrid.box([0.0], [50.0], [51])
    amplitude = 2.0 * sum(np.exp(-2.0 * np.pi ** 2 * k ** 2 * s ** 2 / h ** 2) for k in range(1, 6))
    got = grid.aliasing([[s * s]], n_probe=2000, rng=np.random.default_rng(5))
    assert got == pytest.approx(amplitude, rel=2e-3)
    assert got <= amplitude * (1 + 1e-9)


# ----------------------------------------------------------------------------- rewards.py
def _g():
    return MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)])


def test_a_stage_beyond_the_sequence_is_refused_by_name():
    from nmpc_compare import Reward, StageReward

    reward = Reward([StageReward(_g()), StageReward(_g().scaled(2.0))])
    assert reward.stage(1).state.gm_weights[0] == 2.0
    with pytest.raises(ValueError, match="defines stages 0..1, asked for stage 2"):
        reward.stage(2)


def test_a_reward_with_fewer_stages_than_the_horizon_is_refused_at_construction():
    """Two stages cannot cover a horizon of 3: refused when the controller is built (not at
    its first step)."""
    from nmpc_compare import Reward, StageReward
    from nmpc_compare.controllers import StochasticTreeSearch
    from nmpc_compare.examples.robot_wall import robot_wall_system

    reward = Reward([StageReward(_g()), StageReward(_g())])
    with pytest.raises(ValueError, match="2 stage\\(s\\) but the horizon is 3"):
        reward.check(2, 3, 3)
    with pytest.raises(ValueError, match="horizon is 3"):
        StochasticTreeSearch(robot_wall_system(), reward, horizon=3)


def test_a_later_stage_whose_input_table_does_not_fit_the_inputs_is_refused():
    """A one-entry table at stage 1 would broadcast over all three inputs unnoticed."""
    from nmpc_compare import Reward, StageReward

    reward = Reward([StageReward(_g(), [0.0, 0.0, 0.0]), StageReward(_g(), [0.5])])
    with pytest.raises(ValueError, match="input_table of stage 1 must have one entry per input \\(3\\)"):
        reward.check(2, 3, 2)


def test_a_time_whose_stage_changes_its_number_of_dirac_components_is_refused():
    """With a terminal function of its own (whose structure does not change), a stage whose DM
    part grows at k = 3 is refused, naming the stage and k."""
    from nmpc_compare import TimeVariantReward

    def stage(k):
        n = 1 if k < 3 else 2
        return MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]],
                               dm_weights=[0.5] * n, dm_points=[[float(i)] for i in range(n)])

    def terminal(k):
        return MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])

    r = TimeVariantReward(stage, terminal)
    r.at(0, 2)
    with pytest.raises(ValueError, match=r"stage: the reward at time k = 3 \(.*2 DM.*structure of time 0 \(.*1 DM"):
        r.at(1, 2)


# ----------------------------------------------------------------------------- study/statistics.py
def test_holm_adjusted_p_values_are_capped_at_one():
    """By hand: p = (0.6, 0.7, 0.01) -> sorted 0.01 x 3 = 0.03, 0.6 x 2 = 1.2 -> 1, 0.7 x 1
    (kept monotone: 1)."""
    from nmpc_compare.study.statistics import holm

    np.testing.assert_allclose(holm([0.6, 0.7, 0.01]), [1.0, 1.0, 0.03], rtol=1e-15)



def test_the_ratio_interval_is_the_delta_method_interval_by_hand():
    """ratio_ci95 = R ± t_{0.975, n-1} sd(a - R b) / (sqrt(n) mean(b)), R = mean(a) / mean(b)
    (scipy.stats.t for the quantile, numpy for the rest)."""
    from scipy import stats

    from nmpc_compare.study.statistics import paired_comparison

    a = np.array([1.10, 0.95, 1.32, 1.05, 0.88, 1.21, 1.02])
    b = np.array([1.00, 1.01, 1.12, 0.97, 0.91, 1.05, 0.99])
    n = a.size
    R = a.mean() / b.mean()
    half = stats.t.ppf(0.975, n - 1) * np.std(a - R * b, ddof=1) / (np.sqrt(n) * b.mean())
    p = paired_comparison("a", "b", a, b)
    assert p.normalized == pytest.approx(R, rel=1e-14)
    assert p.ratio_ci95[0] == pytest.approx(R - half, rel=1e-12)
    assert p.ratio_ci95[1] == pytest.approx(R + half, rel=1e-12)
    half_norm = stats.t.ppf(0.975, n - 1) * np.std(a - b, ddof=1) / np.sqrt(n) / b.mean()
    d = (a - b).mean() / b.mean()
    assert p.normalized_ci95[0] == pytest.approx(1.0 + d - half_norm, rel=1e-12)
    assert p.normalized_ci95[1] == pytest.approx(1.0 + d + half_norm, rel=1e-12)


def test_a_difference_of_exactly_rounding_times_the_runs_size_is_a_tie():
    """"Within 1e-12 of the run's size" includes 1e-12 itself: run 0's size is 1 (the steps'
    scale given), its difference 1e-12 (the same float as ROUNDING x 1): a tie, not a win."""
    from nmpc_compare.study.statistics import ROUNDING, paired_comparison

    assert ROUNDING * 1.0 == 1e-12
    p = paired_comparison("a", "b", [1e-12, 1.0, 0.5], [0.0, 1.0, 0.5], scale=[1.0, 1.0, 0.5])
    assert (p.wins, p.ties, p.losses) == (0, 3, 0)
    assert p.sign.pvalue == 1.0 and p.win_rate == 0.0
    # twice that is a win
    p = paired_comparison("a", "b", [2e-12, 1.0, 0.5], [0.0, 1.0, 0.5], scale=[1.0, 1.0, 0.5])
    assert (p.wins, p.ties, p.losses) == (1, 2, 0)


@pytest.mark.parametrize("shift, dz", [(-0.5, -np.inf), (0.25, np.inf)])
def test_a_constant_shift_has_an_infinite_effect_of_its_own_sign(shift, dz):
    """a = b + shift on every run: sd(diff) = 0, so d_z = mean / sd is ±inf with the shift's
    sign, the t statistic undefined (NaN) and the interval the point (shift, shift)."""
    from nmpc_compare.study.statistics import paired_comparison

    b = np.array([1.0, 2.0, 4.0, 8.0])
    p = paired_comparison("a", "b", b + shift, b)
    assert p.cohen_dz == dz
    assert np.isnan(p.ttest.statistic)
    assert p.ci95_difference == (pytest.approx(shift, rel=1e-12), pytest.approx(shift, rel=1e-12))


def _run_record(label, run, rewards, times, fell_back=None, status="ok"):
    return run_record(label, run, rewards, status, times=times, fell_back=fell_back)


def test_controller_statistics_by_hand_median_step_time_and_fallback_share():
    """The median step time over the stored steps (one slow step does not move it; a failed
    run's steps before it failed count, the failing one has none), the share of steps that fell
    back, and the mean and t-interval of the runs' averages (scipy.stats.t) — a failed run
    counts in neither of these."""
    import dataclasses

    from scipy import stats

    from nmpc_compare.study.statistics import controller_stats

    failed = _run_record("c", 3, [9.0, 9.0, 9.0], [9.0, 9.0, 9.0], [True, True, True], status="failed")
    recs = [_run_record("c", 0, [1.0, 2.0, 3.0], [0.01, 0.02, 5.0], [False, True, False]),
            _run_record("c", 1, [2.0, 2.0, 2.0], [0.03, 0.04, 0.05]),
            _run_record("c", 2, [4.0, 4.0, 5.0], [0.06, 0.07, 0.08], [True, True, False]),
            dataclasses.replace(failed, steps_done=1),          # failed in its step 1
            None]
    s = controller_stats("c", recs, 1.0)
    assert s.step_time_median_s == pytest.approx(0.055, rel=1e-12)      # median of 9 + 1 times
    assert s.fallback_share == pytest.approx(3 / 9, rel=1e-12)
    avg = np.array([2.0, 2.0, 13.0 / 3.0])
    half = stats.t.ppf(0.975, 2) * avg.std(ddof=1) / np.sqrt(3)
    assert s.mean_reward == pytest.approx(avg.mean(), rel=1e-12)
    assert s.ci95 == (pytest.approx(avg.mean() - half, rel=1e-12), pytest.approx(avg.mean() + half, rel=1e-12))
    assert (s.n_ok, s.n_failed, s.n_missing) == (3, 1, 1)


# ----------------------------------------------------------------------------- controllers/dp.py
def _npdf(x, m, v):
    return np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2.0 * np.pi * v)


_TV_TABLE = np.array([-0.02, 0.0, -0.03])
_TV_U = np.array([-0.5, 0.0, 0.5])


def _tv_gain(k):
    return 1.0 + 0.5 * np.sin(0.9 * k)


def _tv_var(k):
    return (0.3 * (1.0 + 0.3 * np.sin(0.7 * k))) ** 2


def _tv_noise_system():
    """x' = x + b_k u + w, w ~ N(0, q_k): the gain and the noise both change with k."""
    import casadi as ca

    from nmpc_compare import System

    return System(dynamics=lambda x, u, k: x + (1.0 + 0.5 * ca.sin(0.9 * k)) * u, state_dim=1,
                  inputs=list(_TV_U), measurement_noise=[[1e-4]], time_variant=True,
                  process_noise=lambda x, u, k: (0.3 * (1.0 + 0.3 * ca.sin(0.7 * k))) ** 2)


def test_time_variant_noise_enters_each_backup_and_the_state_values_at_its_own_time():
    """N = 3 from k0 = 2, written out with scalar Gaussians: stage n integrates against
    N(mu + b_{k0+n} u, q_{k0+n}); J_2 = g + sum_j omega b_2(mu_j) delta, J_1 likewise, and the
    state-known values at stage 1 are Q_1(x, u) = g(x) + g^u(u) + E{J_2(x')},
    x' ~ N(x + b_{k0+1} u, q_{k0+1})."""
    from nmpc_compare import FixedGrid, Reward, StageReward
    from nmpc_compare.controllers import DynamicProgrammingController, build_value_function

    system = _tv_noise_system()
    reward = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[2.0]], gm_covs=[[[0.36]]]),
                                _TV_TABLE))
    grid = FixedGrid.box([-3.0], [7.0], [81])
    mu, omega = grid.points[:, 0], grid.weights[0]
    k0, N = 2, 3

    def expect_g(m, v):
        return _npdf(m, 2.0, 0.36 + v)

    def expect_J(b_next, m, v):          # E{g + sum_j omega b_j delta(x - mu_j)} under N(m, v)
        out = expect_g(m, v)
        if b_next is not None:
            out = out + omega * np.sum(b_next * _npdf(mu, m[..., None], v), axis=-1)
        return out

    b = {}
    b_next = None
    for n in range(N - 1, 0, -1):
        m = mu[None, :] + _tv_gain(k0 + n) * _TV_U[:, None]
        b[n] = np.max(_TV_TABLE[:, None] + expect_J(b_next, m, _tv_var(k0 + n)), axis=0)
        b_next = b[n]
    vf = build_value_function(system, reward, N, grid, k0=k0)
    for n in (1, 2):
        np.testing.assert_allclose(vf.J(n).dm_weights[-grid.n_points:], omega * b[n], rtol=1e-9, atol=1e-14)
    dp = DynamicProgrammingController(system, reward, horizon=N, grid=grid, value_function={k0: vf})
    x = np.array([0.4, 1.7, 2.9])
    m = x[:, None] + _tv_gain(k0 + 1) * _TV_U[None, :]
    want = _npdf(x, 2.0, 0.36)[:, None] + _TV_TABLE[None, :] + expect_J(b[2], m, _tv_var(k0 + 1))
    np.testing.assert_allclose(dp.state_values(x[:, None], n=1, k=k0), want, rtol=1e-9)


def test_the_grid_mass_counts_the_grid_alone_when_the_reward_has_dirac_points():
    """A reward with a Dirac part, g = N(x; 2, 0.36) + 0.5 delta(x - 1), constant noise (the
    fast path), N = 2: the online values and the predicted mass on the grid written out — the
    reward's own Dirac point is part of J_1 but no part of the grid's mass."""
    from nmpc_compare import FixedGrid, Reward, StageReward, System
    from nmpc_compare.controllers import DynamicProgrammingController

    q = 0.3 ** 2
    system = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=list(_TV_U), process_noise=[[q]],
                    measurement_noise=[[1e-4]])
    g = MixtureFunction(gm_weights=[1.0], gm_means=[[2.0]], gm_covs=[[[0.36]]], dm_weights=[0.5],
                        dm_points=[[1.0]])
    grid = FixedGrid.box([-3.0], [7.0], [81])
    mu, omega = grid.points[:, 0], grid.weights[0]
    dp = DynamicProgrammingController(system, Reward(StageReward(g, _TV_TABLE)), horizon=2, grid=grid)

    def expect_g(m, v):
        return _npdf(m, 2.0, 0.36 + v) + 0.5 * _npdf(1.0, m, v)

    b1 = np.max(_TV_TABLE[:, None] + expect_g(mu[None, :] + _TV_U[:, None], q), axis=0)
    z, w = np.polynomial.hermite_e.hermegauss(5)
    alpha = w / w.sum()
    for mean, var in ((0.5, 0.05 ** 2), (2.2, 0.1 ** 2)):
        p = mean + np.sqrt(var) * z                                            # (L,)
        m = p[None, :] + _TV_U[:, None]                                        # (|U|, L)
        kern = _npdf(mu, m[..., None], q)                                      # (|U|, L, G)
        later = expect_g(m, q) + omega * kern @ b1
        want = expect_g(mean, var) + _TV_TABLE + later @ alpha
        want_mass = (omega * kern.sum(axis=-1)) @ alpha
        values, mass = dp.input_values(0, GaussianMixture.gaussian([mean], [[var]]))
        np.testing.assert_allclose(values, want, rtol=1e-9)
        np.testing.assert_allclose(mass, want_mass, rtol=1e-9)


def test_a_time_variant_grid_a_little_too_coarse_for_later_noise_is_refused():
    """q_k = 0.1 x 0.5^k, N = 3: the first plan integrates against the grid at k = 0 and 1; a
    box grid of 14 points over [-4, 4] is spaced 8/13 = 0.615, i.e. 0.615 / sqrt(0.05) = 2.75
    noise std at k = 1 (by hand), above MAX_SPACING_STD = 2.5: refused; 16 points (2.39) are not."""

    from nmpc_compare import FixedGrid, Reward, StageReward, System
    from nmpc_compare.controllers import DynamicProgrammingController

    system = System(dynamics=lambda x, u, k: x + u, state_dim=1, inputs=list(_TV_U),
                    process_noise=lambda x, u, k: 0.1 * 0.5 ** k, measurement_noise=[[0.05]],
                    time_variant=True, region=([-4.0], [4.0]))
    reward = Reward(StageReward(MixtureFunction(gm_weights=[3.0], gm_means=[[1.0]], gm_covs=[[[0.5]]])))
    assert (8.0 / 13.0) / np.sqrt(0.05) == pytest.approx(2.752, abs=1e-3)
    with pytest.raises(ValueError, match=r"too coarse for the process noise at k = 1: its spacing on axis 0 is 2.75"):
        DynamicProgrammingController(system, reward, horizon=3, grid=FixedGrid.box([-4.0], [4.0], [14]))
    assert (8.0 / 15.0) / np.sqrt(0.05) < 2.5
    DynamicProgrammingController(system, reward, horizon=3, grid=FixedGrid.box([-4.0], [4.0], [16]))


# ----------------------------------------------------------------------------- controllers/tree_search.py
def test_tree_search_adds_each_stages_own_input_table():
    """Robot, N = 3, the same GM reward at every stage and a different input table per stage:
    every sequence's value is the hybrid tree written out (tests/hybrid_reference.py) plus
    table_0[u_0] + table_1[u_1] + table_2[u_2]."""
    from nmpc_compare import Reward, StageReward
    from nmpc_compare.controllers import StochasticTreeSearch
    from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
    from tests.hybrid_reference import ROBOT_INPUTS, ROBOT_Q, ROBOT_R, reference_tree, robot_dynamics

    g = robot_wall_reward().terminal
    tables = [np.array([-0.3, 0.0, -0.1]), np.array([0.05, -0.2, 0.0]), np.array([0.0, 0.1, -0.4])]
    reward = Reward([StageReward(g, t) for t in tables], terminal=g)
    y = np.array([2.5, 0.2])
    tree = StochasticTreeSearch(robot_wall_system(), reward, horizon=3)
    got = tree.sequence_values(0, GaussianMixture.gaussian(y, ROBOT_R))
    terms = list(zip(g.gm_weights, g.gm_means, g.gm_covs))
    ref, _ = reference_tree(([1.0], [y], [ROBOT_R]), robot_dynamics, ROBOT_Q, ROBOT_INPUTS, 3, terms)
    for seq in itertools.product(range(3), repeat=3):
        want = ref[seq] + sum(tables[n][i] for n, i in enumerate(seq))
        assert got[seq] == pytest.approx(want, rel=1e-10), seq


def test_tree_search_predicts_each_level_with_the_systems_model_at_its_own_time():
    """A time-variant gain b_k: from k = 2 the tree's level n is predicted with b_{2+n}
    (the hybrid prediction written out, tests/hybrid_reference.py, level by level with the
    dynamics of each time), values against a Gaussian reward summed over the levels."""
    import casadi as ca

    from nmpc_compare import Reward, System
    from nmpc_compare.controllers import StochasticTreeSearch
    from tests.hybrid_reference import reference_expectation, reference_predict

    q, k0, N = 0.2 ** 2, 2, 3
    system = System(dynamics=lambda x, u, k: x + (1.0 + 0.5 * ca.sin(0.9 * k)) * u, state_dim=1,
                    inputs=list(_TV_U), process_noise=[[q]], measurement_noise=[[1e-4]], time_variant=True)
    g = MixtureFunction(gm_weights=[1.0], gm_means=[[1.0]], gm_covs=[[[0.3]]])
    terms = [(1.0, [1.0], [[0.3]])]
    belief = ([1.0], [np.array([0.2])], [np.array([[0.05]])])
    got = StochasticTreeSearch(system, Reward(g), horizon=N).sequence_values(
        k0, GaussianMixture.gaussian([0.2], [[0.05]]))
    level = {(): (belief, reference_expectation(belief, terms))}
    for n in range(N):
        gain = _tv_gain(k0 + n)
        nxt = {}
        for prefix, (density, value) in level.items():
            children, _ = reference_predict(density, lambda p, u: p + gain * np.asarray(u, float), np.array([[q]]),
                                            [[u] for u in _TV_U])
            for i, child in enumerate(children):
                nxt[prefix + (i,)] = (child, value + reference_expectation(child, terms))
        level = nxt
    for seq, (_, value) in level.items():
        assert got[seq] == pytest.approx(value, rel=1e-10), seq


def test_a_negative_stage_index_is_refused_also_for_a_reward_that_repeats():
    from nmpc_compare import Reward

    reward = Reward(_g())
    assert reward.stage(7) is reward.stage(0)
    with pytest.raises(ValueError, match="n must be a stage index, a non-negative integer, got -1"):
        reward.stage(-1)


def test_a_plan_of_horizon_zero_is_refused_as_such():
    from nmpc_compare import TimeVariantReward

    r = TimeVariantReward(lambda k: MixtureFunction(gm_weights=[1.0 + k], gm_means=[[0.0]], gm_covs=[[[1.0]]]))
    assert r.at(2, 1).stage(0).state.gm_weights[0] == 3.0 and r.at(2, 1).terminal.gm_weights[0] == 4.0
    with pytest.raises(ValueError, match="horizon must be a positive integer, got 0"):
        r.at(0, 0)


def test_checking_a_time_variant_reward_covers_its_whole_first_plan():
    """check(state_dim, n_inputs, N) evaluates the first plan, times 0 … N: a time 2 that
    breaks the structure is refused there (naming k = 2), before any step."""
    from nmpc_compare import TimeVariantReward

    def stage(k):
        w = [1.0] if k != 2 else [1.0, 0.0]
        return MixtureFunction(gm_weights=w, gm_means=[[0.0]] * len(w), gm_covs=[[[1.0]]] * len(w))

    TimeVariantReward(stage).check(1, 3, 1)                   # times 0 and 1: fine
    with pytest.raises(ValueError, match=r"time k = 2 \("):
        TimeVariantReward(stage).check(1, 3, 3)
