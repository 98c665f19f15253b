"""The DP controller (stochastic-dp) with a reward that depends on the time k (TimeVariantReward):
one value function per start time k, built from the plan reward.at(k, N), against a DP written
out here, a DP rebuilt every step with the plain Reward of that plan, and its saved files."""

import itertools

import numpy as np
import pytest

from nmpc_compare import FixedGrid, GaussianMixture, MixtureFunction, Reward, StageReward, System, TimeVariantReward
from nmpc_compare.controllers import DynamicProgrammingController, ValueFunction, build_value_function
from nmpc_compare.controllers import dp as dp_module
from tests.test_time_variant_reward import exact_values   # the same integrator, reward and Q

Q = 0.3 ** 2                              # process noise variance
R = 0.2 ** 2                              # measurement noise variance
S2 = 1.0                                  # the reward peak's variance
TABLE = np.array([-0.02, 0.0, -0.03])     # g^u over U = {-1, 0, 1}
U = (-1.0, 0.0, 1.0)
N = 3
GRID = FixedGrid.box([-3.0], [7.0], [41])     # spacing 0.25 = 0.83 noise std


def reference(k: int, jump: int = 5) -> float:
    """The reference the reward peaks at: 0 until k = ``jump``, then 3."""
    return 0.0 if k < jump else 3.0


def integrator():
    return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=list(U), process_noise=[[Q]],
                  measurement_noise=[[R]], name="integrator")


def peak(r: float) -> MixtureFunction:
    return MixtureFunction(gm_weights=[1.0], gm_means=[[r]], gm_covs=[[[S2]]])


def tracking(jump: int = 5):
    return TimeVariantReward(lambda k: StageReward(peak(reference(k, jump)), input_table=TABLE))


def npdf(x, m, v):
    return np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2.0 * np.pi * v)


def hand_dp(k0: int, var=None, grid: FixedGrid = GRID, horizon: int = N):
    """The DP of the plan that starts at k0, written out as a finite Markov chain over the grid
    points mu_i (weights omega_i), for x' = x + u + w, w ~ N(0, var(x)) (``var``: None for Q):
        b_n(mu_i) = max_u g^u(u) + N(mu_i + u; r_{k0+n+1}, var(mu_i) + S2)
                    + sum_j omega_j b_{n+1}(mu_j) N(mu_j; mu_i + u, var(mu_i)),
    J_n = g_{k0+n}^x + sum_i omega_i b_n(mu_i) delta(x - mu_i). Returns ({n: omega b_n}, step):
    step(mean, v) -> (V(u), grid mass per u) of the online step at time k0 from N(mean, v), with
    the 5 Gauss-Hermite nodes p_l (weights alpha_l) and x' ~ N(p_l + u, var(p_l))."""
    var = (lambda x: np.full(np.shape(x), Q)) if var is None else var
    mu, omega = grid.points[:, 0], grid.weights
    m = mu[:, None] + np.asarray(U)[None, :]                              # (G, |U|)
    v = var(mu)[:, None]
    best, weights = None, {}
    for n in range(horizon - 1, 0, -1):
        z = npdf(m, reference(k0 + n + 1), v + S2)
        if best is not None:
            z = z + np.einsum("j,iuj->iu", omega * best, npdf(mu[None, None, :], m[..., None], v[..., None]))
        best = np.max(TABLE[None, :] + z, axis=1)
        weights[n] = omega * best
    z1, w1 = np.polynomial.hermite_e.hermegauss(5)
    alpha = w1 / w1.sum()

    def step(mean, v0):
        p = mean + np.sqrt(v0) * z1                                       # (L,)
        ml, ql = p[None, :] + np.asarray(U)[:, None], var(p)[None, :]     # (|U|, L)
        kern = npdf(mu[None, None, :], ml[..., None], ql[..., None])      # (|U|, L, G)
        later = npdf(ml, reference(k0 + 1), ql + S2) + kern @ weights[1]
        now = npdf(mean, reference(k0), v0 + S2) + TABLE
        return now + later @ alpha, (kern @ omega) @ alpha

    return weights, step


@pytest.fixture(scope="module")
def tv_dp():
    return DynamicProgrammingController(integrator(), tracking(), horizon=N, grid=GRID)


def _stages(vf):
    return [(J.gm_weights, J.gm_means, J.gm_covs, J.dm_weights, J.dm_points) for J in vf.stages]


# ------------------------------------------------------------------ the offline build
def test_the_build_at_k0_is_the_build_of_the_plain_reward_of_the_plan_at_k0():
    system, reward = integrator(), tracking()
    built = {}
    for k0 in (0, 2, 3, 5, 6):
        vf = build_value_function(system, reward, N, GRID, k0=k0)
        plain = build_value_function(system, reward.at(k0, N), N, GRID)
        for a, b in zip(_stages(vf), _stages(plain)):
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)
        assert vf.start_time == k0 and plain.start_time is None
        assert {key: vf.meta[key] for key in ("system", "reward", "grid", "horizon")} == \
               {key: plain.meta[key] for key in ("system", "reward", "grid", "horizon")}
        built[k0] = vf
    # the plans of 0, 2, 3 and 5 differ (the jump at 5 enters as the terminal of k0 = 2, as
    # stage 2 of k0 = 3), and so do their J_1 on the grid, g_1^x + b_1 (3 and 5 share b_1, their
    # plans agreeing from stage 2 on, but not g_1^x: times 4 and 6); 5 and 6 see 3 throughout
    def J1(vf):
        return vf.J(1).evaluate_gm(GRID.points) + vf.J(1).dm_weights[-GRID.n_points:] / GRID.weights

    for a, b in itertools.combinations((0, 2, 3, 5), 2):
        assert np.max(np.abs(J1(built[a]) - J1(built[b]))) > 1e-2, (a, b)
    np.testing.assert_array_equal(built[5].J(1).dm_weights, built[6].J(1).dm_weights)
    assert built[5].meta["reward"] == built[6].meta["reward"]     # only the start time tells them apart


def _varying(x):
    return Q * (1.0 + 0.05 * np.asarray(x) ** 2)


#: a grid whose points are not evenly spaced (pairwise kernels, no windowed sum), its weights
#: the half distances to the neighbours
_POINTS = np.linspace(-3.0, 7.0, 41) + 0.03 * np.sin(np.arange(41.0))
UNEVEN = FixedGrid(_POINTS[:, None], np.gradient(_POINTS))


@pytest.mark.parametrize("noise, grid", [("constant", GRID), ("state-dependent", GRID), ("state-dependent", UNEVEN)])
def test_the_value_functions_on_the_grid_are_those_of_a_dp_written_out(noise, grid):
    # constant noise: the separable fast paths; state-dependent on the even grid: the windowed
    # kernel; on the uneven grid: pairwise kernels (the GM part g_1^x of J_1 taken separately)
    var = None if noise == "constant" else _varying
    system = integrator() if var is None else System(
        dynamics=lambda x, u: x + u, state_dim=1, inputs=list(U), measurement_noise=[[R]],
        process_noise=lambda x, u: Q * (1.0 + 0.05 * x[0] ** 2))
    dp = DynamicProgrammingController(system, tracking(), horizon=N, grid=grid)
    for k0 in (0, 2, 3, 4):
        vf, fast, _, _, windowed, _ = dp._tables_at(k0)
        assert (fast is not None, windowed is not None) == (noise == "constant", var is not None and grid is GRID)
        hand, step = hand_dp(k0, var, grid)
        for n in range(1, N):
            np.testing.assert_allclose(vf.J(n).dm_weights[-grid.n_points:], hand[n], rtol=1e-10, atol=1e-14)
            assert vf.J(n).gm_means[0, 0] == reference(k0 + n)       # g_n^x: the stage reward of time k0 + n
        assert vf.J(N).gm_means[0, 0] == reference(k0 + N) and vf.J(N).n_dm == 0
        # the online step at k0: stage 0 of time k0, J_1 of the plan that starts at k0
        for mean in (-0.4, 0.5, 2.0):
            got, mass = dp.input_values(k0, GaussianMixture([1.0], [[mean]], [[[R]]]))
            want, want_mass = step(mean, R)
            np.testing.assert_allclose(got, want, rtol=1e-9)
            np.testing.assert_allclose(mass, want_mass, rtol=1e-9)


# ------------------------------------------------------------------ the closed loop
def test_closed_loop_choices_are_those_of_a_dp_rebuilt_each_step_with_the_plan_reward():
    system, reward = integrator(), tracking()
    dp = DynamicProgrammingController(system, reward, horizon=N, grid=GRID)
    dp.reset(0)
    rng = np.random.default_rng(11)
    x, chosen = 0.0, []
    for k in range(10):
        y = np.array([x + np.sqrt(R) * rng.standard_normal()])
        d = dp.step(k, y)
        fresh = DynamicProgrammingController(system, reward.at(k, N), horizon=N, grid=GRID)
        fresh.reset(0)
        want = fresh.step(k, y)
        assert not d.fell_back and not want.fell_back
        assert d.input_index == want.input_index, k
        assert d.predicted_value == pytest.approx(want.predicted_value, rel=1e-12), k
        np.testing.assert_allclose(d.diagnostics["values"], want.diagnostics["values"], rtol=1e-12)
        chosen.append(d.input_index)
        x += U[d.input_index] + np.sqrt(Q) * rng.standard_normal()
    # while its plans see 0 only (k < 2: times up to k + N < 5) it keeps to 0 (it never climbs),
    # once the jump is in the horizon it climbs, and it ends near 3
    assert 2 not in chosen[:2] and 2 in chosen[2:5], chosen
    assert abs(x - 3.0) < 1.0, (x, chosen)
    assert sorted(dp._tables) == list(range(10))
    # a DP that planned with the rewards of k = 0 at every k would stay at 0
    static = DynamicProgrammingController(system, reward.at(0, N), horizon=N, grid=GRID)
    b = GaussianMixture([1.0], [[0.0]], [[[R]]])
    assert np.argmax(static.input_values(3, b)[0]) == 1 and np.argmax(dp.input_values(3, b)[0]) == 2


def test_state_values_use_the_plan_of_start_time_k(tv_dp):
    x = np.array([[-0.5], [0.4], [2.5]])
    for k in (0, 5, 2, 0):                  # the cached kernels of one start time must not serve another
        plain = DynamicProgrammingController(integrator(), tracking().at(k, N), horizon=N, grid=GRID)
        for n in range(N):
            np.testing.assert_allclose(tv_dp.state_values(x, n=n, k=k), plain.state_values(x, n=n, k=k),
                                       rtol=1e-12)
    assert not np.allclose(tv_dp.state_values(x, 0, 0), tv_dp.state_values(x, 0, 5))


@pytest.mark.parametrize("sequences, n_fb", [(dp_module.FALLBACK_SEQUENCES, N), (9, 2)])
def test_the_fallback_plans_with_the_reward_of_time_k(monkeypatch, sequences, n_fb):
    # a narrow grid that the belief at 3.5 is off: the step falls back to the tree search, which
    # plans with reward.at(k, N'): its stages k … k + N' - 1 and the terminal of time k + N'
    monkeypatch.setattr(dp_module, "FALLBACK_SEQUENCES", sequences)
    dp = DynamicProgrammingController(integrator(), tracking(), horizon=N, grid=FixedGrid.box([-2.0], [1.5], [15]),
                                      placement="moment-matched")
    assert dp._fallback.horizon == n_fb
    dp.reset(0)
    for k in (0, 2, 3):
        c = dp._decide(k, GaussianMixture([1.0], [[3.5]], [[[R]]]))
        assert c.fell_back and "off the DP grid" in c.fallback_reason
        exact = exact_values(k, 3.5, R, horizon=n_fb)
        assert c.predicted_value == pytest.approx(exact.max(), abs=2e-6), k
        assert c.input_index == np.unravel_index(np.argmax(exact), exact.shape)[0]


def test_the_start_time_cap_drops_built_value_functions_but_not_the_first(monkeypatch):
    system, reward = integrator(), tracking()
    dp = DynamicProgrammingController(system, reward, horizon=N, grid=GRID)
    first = dp.value_function
    dp.MAX_START_TIMES = 2
    b = GaussianMixture([1.0], [[0.3]], [[[R]]])
    want = {k: DynamicProgrammingController(system, reward.at(k, N), horizon=N, grid=GRID).input_values(k, b)[0]
            for k in range(7)}
    for k in (1, 2, 3, 4, 5, 6, 2):
        np.testing.assert_allclose(dp.input_values(k, b)[0], want[k], rtol=1e-12)
        assert dp.value_function is first and len(dp._tables) <= 1 + 2
        assert k in dp._tables
    assert 1 not in dp._tables


def test_start_times_with_the_same_plan_share_one_build_and_record_their_own_start_time(monkeypatch, tmp_path):
    """The step reference has 6 distinct plans over k = 0 … 11 (k = 0, 1 the same: the jump
    at 5 is beyond their horizon; k >= 5 the same); on a time-invariant system each is built once."""
    system, reward = integrator(), tracking()
    builds = []
    real = dp_module.build_value_function
    monkeypatch.setattr(dp_module, "build_value_function",
                        lambda *a, **kw: (a[1] is reward and builds.append(kw.get("k0", 0))) or real(*a, **kw))
    dp = DynamicProgrammingController(system, reward, horizon=N, grid=GRID)
    b = GaussianMixture([1.0], [[0.3]], [[[R]]])
    for k in range(12):
        fresh = real(system, reward, N, GRID, k0=k)
        vf = dp.value_function_at(k)
        assert vf.start_time == k and vf.meta == fresh.meta
        for n in range(1, N + 1):
            np.testing.assert_array_equal(vf.J(n).dm_weights, fresh.J(n).dm_weights)
        want = DynamicProgrammingController(system, reward.at(k, N), horizon=N, grid=GRID).input_values(k, b)[0]
        np.testing.assert_allclose(dp.input_values(k, b)[0], want, rtol=1e-12)
    assert builds == [0, 2, 3, 4, 5]          # k = 1 is k = 0's plan, 6 … 11 are 5's
    assert dp.value_function_at(7).J(1) is dp.value_function_at(5).J(1)          # shared, not copied
    # saved and read back, each file is its own start time's
    paths = dp.save_value_functions(tmp_path / "vfs")
    again = DynamicProgrammingController(system, reward, horizon=N, value_function=tmp_path / "vfs")
    assert sorted(again._tables) == list(range(12)) and len(paths) == 12
    # a time-variant system's plans differ by their start time anyway: nothing is shared
    tv_system = System(dynamics=lambda x, u, k: x + u, state_dim=1, inputs=list(U), process_noise=[[Q]],
                       measurement_noise=[[R]], time_variant=True)
    builds.clear()
    tvs = DynamicProgrammingController(tv_system, reward, horizon=N, grid=GRID)
    for k in range(7):
        tvs.value_function_at(k)
    assert builds == [0, 1, 2, 3, 4, 5, 6]


# ------------------------------------------------------------------ saved value functions
def test_saved_value_functions_give_the_same_choices_and_are_refused_elsewhere(tmp_path, tv_dp):
    system, reward = integrator(), tracking()
    for k in range(5):
        tv_dp.value_function_at(k)
    paths = tv_dp.save_value_functions(tmp_path / "vf")
    names = {p.name for p in paths}
    assert {f"value_function_k{k}.npz" for k in range(5)} <= names
    loaded = DynamicProgrammingController(system, reward, horizon=N, value_function=tmp_path / "vf")
    assert set(loaded._kept) == {ValueFunction.load(p).start_time for p in paths}
    beliefs = [GaussianMixture([1.0], [[m]], [[[R]]]) for m in (-0.3, 0.6, 1.7)]
    for k in range(5):
        for b in beliefs:
            np.testing.assert_array_equal(loaded.input_values(k, b)[0], tv_dp.input_values(k, b)[0])
            assert loaded._decide(k, b).input_index == tv_dp._decide(k, b).input_index
    k2 = tmp_path / "vf" / "value_function_k2.npz"
    # the one of k = 2 is refused for k = 3, naming both start times
    with pytest.raises(ValueError, match=r"built for start time k = 2, not k = 3; a time-variant reward"):
        ValueFunction.load(k2, system, reward, k0=3)
    with pytest.raises(ValueError, match=r"value_function\[3\]: .*start time k = 2, not k = 3"):
        DynamicProgrammingController(system, reward, horizon=N, value_function={3: k2})
    assert DynamicProgrammingController(system, reward, horizon=N, value_function={2: k2}).value_function_at(2) \
        .start_time == 2
    # another time-variant reward (the jump at 6, which the plan of k = 2 sees at its terminal)
    with pytest.raises(ValueError, match="value function was built for another reward"):
        ValueFunction.load(k2, system, tracking(jump=6), k0=2)
    # one built for a time-invariant reward (even the plan at 2 itself) serves no time-variant one
    plain = build_value_function(system, reward.at(2, N), N, GRID)
    with pytest.raises(ValueError, match="records no start time .* the reward is time-variant"):
        DynamicProgrammingController(system, reward, horizon=N, value_function={2: plain})
    with pytest.raises(ValueError, match="records no start time .* the reward is time-variant"):
        plain.check_matches(system, reward, GRID, N, k0=2)
    # and one built for a time-variant reward serves no time-invariant one
    with pytest.raises(ValueError, match=r"built for start time k = 2 of a time-variant reward, but the "
                                         r"reward is time-invariant"):
        DynamicProgrammingController(system, reward.at(2, N), horizon=N, value_function=k2)
    with pytest.raises(ValueError, match="a mapping by start time is for a time-variant system or reward"):
        DynamicProgrammingController(system, reward.at(2, N), horizon=N, value_function={2: plain})


def test_a_time_variant_reward_on_a_time_invariant_system_keeps_the_constant_noise_fast_path():
    # each start time's fast path (built from its J_1) gives the general pairwise computation's
    # values and masses (which take g_1^x of its plan separately), and a plain DP's of that plan
    dp = DynamicProgrammingController(integrator(), tracking(), horizon=N, grid=GRID)
    b = GaussianMixture([0.4, 0.6], [[0.8], [1.6]], [[[R]], [[0.1]]])
    for k in (0, 2, 4):                     # g_1^x of the plan at 4 is that of time 5, after the jump
        tables = dp._tables_at(k)
        assert tables[1] is not None and tables[4] is None
        fast = dp.input_values(k, b)
        dp._tables[k] = (tables[0], None) + tables[2:]
        general = dp.input_values(k, b)
        dp._tables[k] = tables
        plain = DynamicProgrammingController(integrator(), tracking().at(k, N), horizon=N, grid=GRID)
        for got, want in zip(fast, general):
            np.testing.assert_allclose(got, want, rtol=1e-9)
        for got, want in zip(fast, plain.input_values(k, b)):
            np.testing.assert_array_equal(got, want)
    assert not np.allclose(dp.input_values(0, b)[0], dp.input_values(4, b)[0])


def test_a_reward_that_does_not_fit_is_refused_by_the_build_naming_it():
    with pytest.raises(TypeError, match="reward must be a Reward or TimeVariantReward, got dict"):
        build_value_function(integrator(), {}, N, GRID)
    wrong = TimeVariantReward(lambda k: StageReward(peak(0.0), input_table=[0.0, 1.0]))
    with pytest.raises(ValueError, match=r"input_table of stage 0 must have one entry per input \(3\)"):
        build_value_function(integrator(), wrong, N, GRID, k0=4)
    assert isinstance(tracking().at(0, N), Reward)


def test_a_study_runs_the_dp_with_a_time_variant_reward_and_scores_it_with_the_reward_of_time_k(tmp_path):
    from nmpc_compare.study import Study, UniformBox, run_study
    from nmpc_compare.study.report import load_results

    study = Study(experiment="tv-dp-integrator", system=integrator, reward=tracking, initial=UniformBox([-0.5], [0.5]),
                  controllers=["deterministic", ("stochastic-dp", {"grid": ([-3.0], [7.0], [41])})],
                  baseline="deterministic", runs=2, steps=8, seed=5, horizon=N)
    run_study(study, tmp_path / "tv", workers=1)
    _, records, _ = load_results(tmp_path / "tv")
    assert len(records["stochastic-dp"]) == 2
    for rec in records["stochastic-dp"]:
        assert rec.status == "ok"
        x = rec.states[:-1, 0]
        want = [npdf(x[k], reference(k), S2) + TABLE[rec.input_indices[k]] for k in range(8)]
        np.testing.assert_allclose(rec.rewards, want, rtol=1e-12)
        assert 2 in rec.input_indices[2:5].tolist() and rec.states[-1, 0] > 1.5    # it follows the jump


def test_a_folder_with_value_functions_of_another_schedule_names_every_start_time_refused(tmp_path):
    """Saved for the step at 5, offered for the step at 6: the plans of 2 … 5 differ (they reach
    k = 5), those of 0, 1 and 6 do not; the refusal names all four."""
    dp = DynamicProgrammingController(integrator(), tracking(5), horizon=N, grid=GRID)
    for k in range(7):
        dp.value_function_at(k)
    dp.save_value_functions(tmp_path / "vfs")
    with pytest.raises(ValueError, match=r"built for another reward .*\(4 of the 7 value functions supplied are "
                                         r"refused, those of start time 2, 3, 4, 5\)$"):
        DynamicProgrammingController(integrator(), tracking(6), horizon=N, value_function=tmp_path / "vfs")
