"""Gaps found by the third mutation-testing campaign (session 16, on 5e22b88): each test checks
one property against an independent reference (a DP written out in plain numpy, a count made by
hand, a documented refusal or rule), and fails on the mutant it was written for (the
campaign over the DP controller nmpc_compare/controllers/dp.py (value-function build, online
tables, per-start-time paths, fallback, grid rules, file checks), nmpc_compare/interface.py and
nmpc_compare/_sequences.py: 113 mutants, 88 killed before, these 19 tests for 21 of the other
25 (the 2 of _sequences.py were of dead code, since removed), 2 equivalent: state_values(n = N)
refused by J's own stage check instead, and the finite-sum shortcut of nan_where_not_finite,
which only saves time)."""

import numpy as np
import pytest

from nmpc_compare import FixedGrid, GaussianMixture, MixtureFunction, Reward, StageReward, System, TimeVariantReward
from nmpc_compare.controllers import DynamicProgrammingController, ValueFunction, build_value_function
from nmpc_compare.controllers import dp as dp_module

U = (-1.0, 0.0, 1.0)
Q, R = 0.3 ** 2, 0.2 ** 2
GRID = FixedGrid.box([-3.0], [7.0], [41])          # spacing 0.25 = 0.83 noise std


def npdf(x, m, v):
    return np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2.0 * np.pi * v)


def integrator(**kw):
    kw.setdefault("process_noise", [[Q]])
    return System(dynamics=kw.pop("dynamics", lambda x, u: x + u), state_dim=1, inputs=list(U),
                  measurement_noise=[[R]], **kw)


def peak(r, s2=1.0, w=1.0):
    return MixtureFunction(gm_weights=[w], gm_means=[[r]], gm_covs=[[[s2]]])


def hand_dp_1d(a, var, stages, terminal, horizon, k0=0, grid=GRID):
    """The DP controller's step for a scalar state, written out: ``a(x, u, k)``, ``var(x, u, k)``
    the model; ``stages[n]`` = (gm terms [(v, m, s2)], input table) of stage n of the plan at k0;
    ``terminal`` its gm terms. Backups on the grid points mu_j (weights omega_j):
    best_n(mu_j) = max_u table_n(u) + E{g_{n+1}(x')} + sum_i omega_i best_{n+1}(mu_i) N(mu_i; a, var)
    with x' ~ N(a(mu_j, u, k0 + n), var(mu_j, u, k0 + n)); online from N(mean, v0) with the 5
    Gauss-Hermite nodes. Returns step(mean, v0) -> (V (|U|,), grid mass (|U|,))."""
    mu, omega = grid.points[:, 0], grid.weights
    Ua = np.asarray(U)

    def expect(terms, m, c):
        return sum(v * npdf(m, c0, c + s2) for v, c0, s2 in terms)

    g_next, best = terminal, None
    for n in range(horizon - 1, 0, -1):
        m = a(mu[:, None], Ua[None, :], k0 + n)                          # (G, |U|)
        c = var(mu[:, None], Ua[None, :], k0 + n) + 0 * m
        z = expect(g_next, m, c)
        if best is not None:
            z = z + np.einsum("i,jui->ju", omega * best, npdf(mu[None, None, :], m[..., None], c[..., None]))
        best = np.max(np.asarray(stages[n][1], float)[None, :] + z, axis=1)
        g_next = stages[n][0]
    z1, w1 = np.polynomial.hermite_e.hermegauss(5)
    alpha = w1 / w1.sum()

    def step(mean, v0):
        p = mean + np.sqrt(v0) * z1
        m = a(p[None, :], Ua[:, None], k0)                                # (|U|, L)
        c = var(p[None, :], Ua[:, None], k0) + 0 * m
        now = expect(stages[0][0], mean, v0) + np.asarray(stages[0][1], float)
        if horizon == 1:
            return now + expect(terminal, m, c) @ alpha, np.ones(len(U))
        kern = npdf(mu[None, None, :], m[..., None], c[..., None])        # (|U|, L, G)
        later = expect(g_next, m, c) + kern @ (omega * best)
        return now + later @ alpha, (kern @ omega) @ alpha

    return step


# ------------------------------------------------------------------ value-function files
def _tv_system(late=0.0):
    """x' = x + u + 0.1 k (+ ``late`` k (k - 1)): with late != 0 the model differs from k = 2 on."""
    return integrator(dynamics=lambda x, u, k: x + u + 0.1 * k + late * k * (k - 1), time_variant=True)


def test_a_value_function_is_refused_for_a_system_that_differs_only_at_the_last_time_of_its_plan():
    """The plan at k0 = 0 of N = 3 reads a_k at k = 0 (online), 1 and 2 (the backups); a model
    changed at k = 2 alone changes J_2, so the file must be refused for it."""
    reward = Reward(StageReward(peak(2.0)))
    vf = build_value_function(_tv_system(), reward, 3, GRID, k0=0)
    other = _tv_system(late=0.05)
    np.testing.assert_array_equal(other.mean_next(np.array([1.0]), np.array([0.0]), 1), [1.1])   # same at k = 1
    assert other.mean_next(np.array([1.0]), np.array([0.0]), 2)[0] == pytest.approx(1.3)          # not at k = 2
    vf.check_matches(_tv_system(), reward, GRID, 3, k0=0)
    with pytest.raises(ValueError, match="another system"):
        vf.check_matches(other, reward, GRID, 3, k0=0)


def test_a_fingerprint_version_3_file_tells_apart_models_whose_variances_are_near_1e_13():
    """Version 3 rounds to significant bits: noise variances 1e-13 and 3e-13 (a model in SI
    units) are different models, as they were not when rounded to 10 decimals (version 2)."""
    grid = FixedGrid.box([-1e-5], [1e-5], [41])
    reward = Reward(StageReward(peak(0.0, s2=1e-12)))
    a = integrator(process_noise=[[1e-13]])
    b = integrator(process_noise=[[3e-13]])
    vf = build_value_function(a, reward, 2, grid)
    v3 = dataclasses_replace(vf, dp_module._fingerprint(a, reward, grid, 2, version=3))
    v3.check_matches(a, reward, grid, 2)
    with pytest.raises(ValueError, match="another system"):
        v3.check_matches(b, reward, grid, 2)


def dataclasses_replace(vf, meta):
    import dataclasses
    return dataclasses.replace(vf, meta=meta)


def test_a_file_of_fingerprint_version_2_is_read_and_accepted_for_its_own_system(tmp_path):
    """Files written at version 2 record "fingerprint": 2 and are checked as version 2 (every
    input at every probe point), not as version 1 (one random input per point)."""
    system, reward = integrator(), Reward(StageReward(peak(2.0)))
    vf = build_value_function(system, reward, 3, GRID)
    old = dataclasses_replace(vf, dp_module._fingerprint(system, reward, GRID, 3, version=2))
    path = tmp_path / "v2.npz"
    old.save(path)
    loaded = ValueFunction.load(path, system, reward)
    assert loaded.meta["fingerprint"] == 2
    dp = DynamicProgrammingController(system, reward, horizon=3, value_function=str(path))
    b = GaussianMixture.gaussian([1.0], [[R]])
    np.testing.assert_array_equal(dp.input_values(0, b)[0],
                                  DynamicProgrammingController(system, reward, horizon=3, grid=GRID).input_values(0, b)[0])


def test_loading_with_another_horizon_is_refused_naming_the_horizon(tmp_path):
    system, reward = integrator(), Reward(StageReward(peak(2.0)))
    path = tmp_path / "vf.npz"
    build_value_function(system, reward, 3, GRID).save(path)
    ValueFunction.load(path, system, reward, horizon=3)
    with pytest.raises(ValueError, match="another horizon"):
        ValueFunction.load(path, system, reward, horizon=4)


def test_a_time_variant_plan_of_another_horizon_is_refused_for_its_horizon_alone():
    """The reward is hashed as the plan of the file's own horizon, so that a file of N = 3
    asked for N = 4 is "another horizon", not another reward."""
    system = integrator()
    reward = TimeVariantReward(lambda k: StageReward(peak(0.5 * k)))
    vf = build_value_function(system, reward, 3, GRID, k0=1)
    with pytest.raises(ValueError, match=r"another horizon \(file"):
        vf.check_matches(system, reward, GRID, 4, k0=1)


# ------------------------------------------------------------------ the build and the online step
def _var_x(x, u, k):
    return Q * (1.0 + 0.05 * np.asarray(x) ** 2)


def test_a_dirac_stage_reward_enters_the_backups_under_state_dependent_diagonal_noise():
    """With noise that varies with x on a uniform grid, a build without the transition matrix
    (declared time-variant: one build per start time, each backup integrated afresh) sums the grid
    part of J_{n+1} windowed; the stage reward's own Dirac points (at 2 and 3.5) must still enter."""
    system = integrator(process_noise=lambda x, u: Q * (1.0 + 0.05 * x[0] ** 2), time_variant=True)
    g = MixtureFunction(gm_weights=[1.0], gm_means=[[2.0]], gm_covs=[[[1.0]]],
                        dm_weights=[0.4, 0.3], dm_points=[[2.0], [3.5]])
    table = np.array([-0.02, 0.0, -0.03])
    reward = Reward(StageReward(g, table))
    terms = [(1.0, 2.0, 1.0), (0.4, 2.0, 0.0), (0.3, 3.5, 0.0)]
    step = hand_dp_1d(lambda x, u, k: x + u, _var_x, [(terms, table)] * 3, terms, 3)
    dp = DynamicProgrammingController(system, reward, horizon=3, grid=GRID)
    assert dp._tables_at(0)[4] is not None                  # the windowed grid kernel is in use
    for x0 in (0.0, 1.5, 3.0):
        want, mass = step(x0, R)
        got, got_mass = dp.input_values(0, GaussianMixture.gaussian([x0], [[R]]))
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(got_mass, mass, rtol=1e-7)


# ------------------------------------------------------------------ cost refusals
def _varying_integrator():
    return integrator(process_noise=lambda x, u: Q * (1.0 + 0.05 * x[0] ** 2))


def _hand_window_points(system, grid):
    """Grid nodes within WINDOW_STD std of a(x, u) on average over 65 points of the grid's box and
    every input, counted directly (a scalar state), rounded up."""
    from nmpc_compare._compiled import WINDOW_STD
    nodes = grid.points[:, 0]
    counts = []
    for x in np.linspace(nodes[0], nodes[-1], 65):
        for u in U:
            m = x + u
            s = np.sqrt(Q * (1.0 + 0.05 * x ** 2))
            counts.append(np.sum((nodes >= m - WINDOW_STD * s) & (nodes <= m + WINDOW_STD * s)))
    return int(np.ceil(np.mean(counts)))


def test_the_online_cost_of_a_windowed_dp_is_its_window_points_counted_by_hand():
    """One online step against a windowed grid sum covers |U| x L x W grid points, W the window's
    nodes (not all G = 41); a build of N = 3 keeps the transition matrix, |U| G^2 pairwise kernels."""
    system = _varying_integrator()
    online, build = dp_module.dp_kernel_counts(system, GRID, 3, 5)
    W = _hand_window_points(system, GRID)
    assert 1 < W < GRID.n_points
    assert online == 3 * 5 * W
    assert build == 3 * GRID.n_points ** 2
    # N = 2: the one backup integrates the terminal reward's GM, no grid kernel; N = 1: the
    # online step predicts against the terminal reward alone
    assert dp_module.dp_kernel_counts(system, GRID, 2, 5) == (3 * 5 * W, 0)
    assert dp_module.dp_kernel_counts(system, GRID, 1, 5) == (0, 0)


def test_a_windowed_online_step_is_priced_at_the_windowed_cost(monkeypatch):
    """The online refusal counts a window point as WINDOWED_COST of a pairwise kernel: a step of
    |U| x L x W <= 3 x 5 x 41 = 615 window points costs at most 41 pairwise kernels' worth, within a
    limit of 50; counted as pairwise kernels (W > 4 here) it would be refused."""
    monkeypatch.setattr(dp_module, "MAX_ONLINE_KERNELS", 50)
    system = _varying_integrator()
    assert _hand_window_points(system, GRID) > 4
    DynamicProgrammingController(system, Reward(StageReward(peak(2.0))), horizon=3, grid=GRID)


def test_a_build_that_keeps_the_transition_matrix_is_priced_in_pairwise_kernels(monkeypatch):
    """A time-invariant build with N > 2 computes T_u[i, j] once, pairwise: |U| G^2 = 3 x 41^2 =
    5043 kernels, above a limit of 1000, whatever the windowed cost of the online step."""
    monkeypatch.setattr(dp_module, "MAX_BUILD_KERNELS", 1000)
    with pytest.raises(ValueError, match="DP build evaluates"):
        DynamicProgrammingController(_varying_integrator(), Reward(StageReward(peak(2.0))), horizon=3, grid=GRID)


def test_a_min_grid_mass_of_one_is_accepted():
    """min_grid_mass is a share of probability mass in (0, 1]: 1 itself is allowed."""
    dp = DynamicProgrammingController(integrator(), Reward(StageReward(peak(2.0))), horizon=2, grid=GRID,
                                      min_grid_mass=1.0)
    assert dp.min_grid_mass == 1.0
    with pytest.raises(ValueError, match="min_grid_mass"):
        DynamicProgrammingController(integrator(), Reward(StageReward(peak(2.0))), horizon=2, grid=GRID,
                                     min_grid_mass=1.0 + 1e-9)


# ------------------------------------------------------------------ the controller interface
def test_an_exhaustive_search_that_needs_exactly_the_memory_limit_fits():
    """|U|^N sequences of b bytes fit when |U|^N ceil(b) is at most EXHAUSTIVE_MEMORY_LIMIT."""
    from nmpc_compare import interface
    limit = interface.EXHAUSTIVE_MEMORY_LIMIT
    assert limit == 4 * 2 ** 30
    assert interface.search_fits(2, 30, 4)               # 2^30 x 4 bytes = 4 GiB exactly
    assert interface.search_fits(2, 30, 3.2)             # ceil(3.2) = 4
    assert not interface.search_fits(2, 30, 4.01)        # ceil: 5 bytes each
    assert not interface.search_fits(2, 31, 4)


def test_step_runs_a_subclass_prepare_for_its_time_before_the_estimator_sees_the_measurement():
    """Controller.step calls ``_prepare(k)`` (the offline work, outside the step's clock) before it
    filters y_k, once per step, for a subclass that defines one."""
    from nmpc_compare.interface import Choice, Controller
    calls = []

    class Prepared(Controller):
        def _prepare(self, k):
            calls.append(("prepare", k))

        def _decide(self, k, belief):
            calls.append(("decide", k))
            return Choice(input_index=0, predicted_value=0.0)

    ctrl = Prepared(integrator(), Reward(StageReward(peak(2.0))), horizon=2)
    update = ctrl.estimator.update
    ctrl.estimator.update = lambda k, y: (calls.append(("update", k)), update(k, y))[1]
    ctrl.reset(0)
    for k in (0, 1, 2):
        ctrl.step(k, np.array([0.5]))
    assert calls == [(what, k) for k in (0, 1, 2) for what in ("prepare", "update", "decide")]


@pytest.mark.parametrize("estimator, blocked", [("ekf", True), ("measurement", False)])
def test_a_step_that_raised_blocks_the_run_only_when_its_filter_already_took_the_measurement(estimator, blocked):
    """After a step raises, a filter (EKF) holds y_k without its input: the run cannot go on
    and the next step is refused until reset. The measurement belief keeps nothing: the
    run may go on."""
    from nmpc_compare.interface import Choice, Controller

    class FailsAtOne(Controller):
        def _decide(self, k, belief):
            if k == 1:
                raise ArithmeticError("boom")
            return Choice(input_index=0, predicted_value=0.0)

    ctrl = FailsAtOne(integrator(), Reward(StageReward(peak(2.0))), horizon=2, estimator=estimator)
    ctrl.reset(0)
    ctrl.step(0, np.array([0.5]))
    with pytest.raises(ArithmeticError):
        ctrl.step(1, np.array([0.5]))
    if blocked:
        with pytest.raises(RuntimeError, match="call reset"):
            ctrl.step(2, np.array([0.5]))
        ctrl.reset(0)
        ctrl.step(0, np.array([0.5]))
    else:
        assert ctrl.step(2, np.array([0.5])).input_index == 0


def test_an_input_index_one_past_u_is_refused_naming_the_range():
    """A _decide returning |U| (one past U's last member) is refused with the range, not by an
    IndexError from inside numpy."""
    from nmpc_compare.interface import Choice, Controller

    class PastU(Controller):
        def _decide(self, k, belief):
            return Choice(input_index=3, predicted_value=0.0)

    ctrl = PastU(integrator(), Reward(StageReward(peak(2.0))), horizon=2)
    ctrl.reset(0)
    with pytest.raises(ValueError, match=r"input_index must be an integer in \[0, 3\), got 3 at step 0"):
        ctrl.step(0, np.array([0.5]))


def test_the_belief_a_controller_plans_from_by_default_is_named_for_reports():
    """The search controllers plan from the measurement N(y_k, R), the EKF baselines from an EKF
    (METHOD.md, baselines.md), unless a setting names another estimator."""
    from nmpc_compare.interface import controller_names, estimator_of
    controller_names()                        # registers the built-in baselines, as its callers do
    for name in ("stochastic-dp", "stochastic-tree", "particle", "deterministic"):
        assert estimator_of(name, {}) == "measurement"
    for name in ("ekf-ipopt", "ekf-bonmin"):
        assert estimator_of(name, {}) == "ekf"
    assert estimator_of("stochastic-dp", {"estimator": "ukf"}) == "ukf"
    assert estimator_of("stochastic-dp", {"estimator": {"name": "ekf"}}) == "ekf"


def test_a_non_finite_value_from_a_mean_too_large_for_its_spread_says_float64_cannot_resolve_it():
    """At x = 1e15 float64's spacing is 0.125, an eighth of the belief's std 1: the Dirac points
    of its spread keep fewer than 2 digits, which the diagnosis names (the model x + u being
    finite everywhere)."""
    from nmpc_compare.interface import _where_not_finite
    text = _where_not_finite(integrator(), 0, GaussianMixture.gaussian([1e15], [[1.0]]))
    assert np.spacing(1e15) == 0.125
    assert "float64 barely tells" in text
    assert "float64" not in _where_not_finite(integrator(), 0, GaussianMixture.gaussian([1e3], [[1.0]]))


def test_a_default_grid_of_exactly_max_grid_points_is_built(monkeypatch):
    """The robot's default grid is spaced 1.2 noise std: ceil(12 / 0.6) + 1 = 21 by
    ceil(2.6 / 0.06) + 1 = 45 points. A limit of 945 allows it (refused: *more* than the limit)."""
    from nmpc_compare.examples.robot_wall import robot_wall_system
    system = robot_wall_system()
    counts = [int(np.ceil(12.0 / (1.2 * 0.5))) + 1, int(np.ceil(2.6 / (1.2 * 0.05))) + 1]
    assert counts == [21, 45]
    monkeypatch.setattr(dp_module, "MAX_GRID_POINTS", 21 * 45)
    grid = dp_module.default_grid(system)
    assert [a.size for a in grid.axes] == counts
    monkeypatch.setattr(dp_module, "MAX_GRID_POINTS", 21 * 45 - 1)
    with pytest.raises(ValueError, match="MAX_GRID_POINTS"):
        dp_module.default_grid(system)


def test_a_single_initial_state_inside_the_grid_is_accepted():
    """check_initial_states takes the box [lower, upper]; lower == upper is one state, inside
    the grid's [-3, 7] here, and upper below lower is refused."""
    dp = DynamicProgrammingController(integrator(), Reward(StageReward(peak(2.0))), horizon=2, grid=GRID)
    dp.check_initial_states(1.0, 1.0)
    dp.check_initial_states([-3.0], [-3.0])
    with pytest.raises(ValueError, match="must not be below"):
        dp.check_initial_states(1.0, 0.5)
    with pytest.raises(ValueError, match="covers none"):
        dp.check_initial_states(7.5, 7.5)


def test_a_state_with_one_infinite_component_scores_nan():
    """nan_where_not_finite: a value becomes NaN where any component of its state is not
    finite (one is enough: the model left its domain), and is kept elsewhere."""
    from nmpc_compare.interface import nan_where_not_finite
    states = np.array([[[1.0, np.inf], [1.0, 2.0]], [[np.nan, 0.0], [3.0, 4.0]]])     # (B, 2, d)
    got = nan_where_not_finite(np.array([[1.0, 2.0], [3.0, 4.0]]), states)
    np.testing.assert_array_equal(got, [[np.nan, 2.0], [np.nan, 4.0]])


def test_estimator_of_a_baseline_is_known_in_a_fresh_process():
    """estimator_of answered None for the baselines until something had registered them (the
    report and the CLI did, first): in a fresh process it names each one's default belief."""
    import subprocess
    import sys
    code = ("from nmpc_compare.interface import estimator_of; "
            "print(*(estimator_of(n, {}) for n in ('particle', 'ekf-ipopt', 'ekf-bonmin', 'deterministic')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["measurement", "ekf", "ekf", "measurement"]
