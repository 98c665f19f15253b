"""Dynamic-programming value functions: consistency with the tree search and with simulation."""

import json
import re

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import FixedGrid, GaussianMixture, MixtureFunction, Reward, StageReward, System
from nmpc_compare.controllers import (DynamicProgrammingController, StochasticTreeSearch, ValueFunction,
                                      build_value_function)
from nmpc_compare.controllers import dp as dp_module
from nmpc_compare.controllers.dp import default_grid as default_grid_of
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from tests.hybrid_reference import normal_pdf, robot_dynamics, robot_noise

SYSTEM, REWARD = robot_wall_system(), robot_wall_reward()
STATES = np.array([[3.0, 0.3], [0.5, -0.5], [1.0, 0.0], [5.0, 0.6], [2.0, -0.3], [4.0, 0.0]])


@pytest.fixture(scope="module")
def dp4():
    return DynamicProgrammingController(SYSTEM, REWARD, horizon=4)


def beliefs():
    return [GaussianMixture.gaussian(x, SYSTEM.measurement_noise) for x in STATES]


def test_horizon_one_dp_equals_the_tree_search():
    dp = DynamicProgrammingController(SYSTEM, REWARD, horizon=1)
    tree = StochasticTreeSearch(SYSTEM, REWARD, horizon=1)
    for b in beliefs():
        values, _ = dp.input_values(0, b)
        np.testing.assert_allclose(values, tree.sequence_values(0, b), rtol=1e-12)


def test_dp_value_is_at_least_the_open_loop_tree_value(dp4):
    tree = StochasticTreeSearch(SYSTEM, REWARD, horizon=4)
    gaps = []
    for b in beliefs():
        gaps.append(dp4.input_values(0, b)[0].max() - tree.sequence_values(0, b).max())
    # Feedback can only help; the two approximations (fixed grid vs online placement) differ
    # by < 1 % of a value of order 1, so allow 0.01 below.
    assert min(gaps) > -0.01, gaps
    assert max(gaps) > 0.005          # and on this noisy system feedback does help somewhere


def integrator(std):
    """x' = x + u in 1-D with U = {-0.5, 0, 0.5}, process noise std ``std``, reward peak at 2."""
    system = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-0.5, 0.0, 0.5],
                    process_noise=[[std ** 2]], measurement_noise=[[1e-6]])
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[2.0]], gm_covs=[[[0.6 ** 2]]]))
    grid = FixedGrid.box([-2.0], [5.0], [int(7 / (1.5 * std)) + 1])
    return system, reward, grid


@pytest.mark.parametrize("horizon", [2, 3, 5])
def test_nearly_noise_free_dp_agrees_with_the_tree_for_every_horizon(horizon):
    # Without noise the open-loop optimum is the closed-loop one. The value of feedback grows
    # like the noise variance (measured: 0.035 at std 0.05, 0.004 at 0.02, N = 5); at std 0.002
    # it is ~5e-5. What remains is the grid's quadrature: spacing 1.5 std aliases by up to
    # 2 exp(-2 pi^2 / 1.5^2) = 3e-4 per stage, so values agree to 1e-3 relative.
    std = 0.002
    system, reward, grid = integrator(std)
    dp = DynamicProgrammingController(system, reward, horizon=horizon, grid=grid)
    tree = StochasticTreeSearch(system, reward, horizon=horizon)
    for x0 in (-1.0, 0.3, 1.9, 3.0):
        b = GaussianMixture.gaussian([x0], [[std ** 2]])
        v_dp, v_tree = dp.input_values(0, b)[0], tree.sequence_values(0, b)
        assert v_dp.max() == pytest.approx(v_tree.max(), rel=1e-3)
        assert np.argmax(v_dp) == np.unravel_index(np.argmax(v_tree), v_tree.shape)[0]


@pytest.mark.parametrize("x0", [[3.0, 0.3], [0.5, -0.5], [1.0, 0.0], [5.0, 0.6]])
def test_dp_value_matches_the_reward_collected_by_the_dp_policy(dp4, x0):
    """J_0(x0) against Monte Carlo of the DP feedback policy on the true system, state known.

    Tolerance: 4 Monte Carlo standard errors plus 1.5 % of |J_0|. The latter is the grid's
    quadrature error: its aliasing check (< 0.7 % per stage for the process-noise kernel)
    compounds over the three stages that use the grid.
    """
    x0 = np.array(x0)
    J0 = dp4.state_values(x0, 0)[0].max()
    rng = np.random.default_rng(11)
    M = 20000
    X, total = np.repeat(x0[None], M, axis=0), np.zeros(M)
    for n in range(4):
        u = np.argmax(dp4.state_values(X, n), axis=1)
        total += REWARD.stage(n).state.evaluate_gm(X)
        X = SYSTEM.mean_next(X, SYSTEM.inputs[u]) + rng.standard_normal(X.shape) * [0.5, 0.05]
    total += REWARD.terminal.evaluate_gm(X)
    se = total.std() / np.sqrt(M)
    assert abs(total.mean() - J0) < 4 * se + 0.015 * abs(J0)


def test_default_grid_keeps_aliasing_within_two_percent(dp4):
    assert dp4.grid.aliasing(SYSTEM.process_noise) < 0.02


def test_default_grid_values_are_converged_against_a_grid_more_than_twice_as_fine(dp4):
    # the DP's first-step values over the beliefs a robot study visits, against a grid spaced
    # 0.5 noise std (5145 points); the old default (1.8 std, 450 points) was off by a median
    # 2.5e-3 and changed 0.35 % of these decisions (2.3 % on the study's own beliefs)
    rng = np.random.default_rng(5)
    ys = np.column_stack([rng.uniform(-1, 7, 300), rng.uniform(-0.8, 0.8, 300)])
    ref = DynamicProgrammingController(SYSTEM, REWARD, horizon=4, grid=default_grid_of(SYSTEM, 0.5))
    for c in (dp4, ref):
        c.reset(np.random.default_rng(0))
    got = [dp4.step(0, y) for y in ys]
    want = [ref.step(0, y) for y in ys]
    both = [i for i in range(len(ys)) if not (got[i].fell_back or want[i].fell_back)]
    assert len(both) > 280
    err = np.array([got[i].predicted_value - want[i].predicted_value for i in both])
    assert np.median(np.abs(err)) < 5e-4
    assert all(got[i].input_index == want[i].input_index for i in both)


def _dp_by_hand(a, q, inputs, stages, terminal, axes, horizon):
    """The DP controller's online step, written out (METHOD.md §4): step(mean, cov) -> (V, mass, f_u).

    Offline, a plain recursion on the box grid with points mu_j and one cell volume omega each:
    best_n[j] = max_u (g_n^u(u) + E{J_{n+1}(x') | x' ~ N(a(mu_j, u), Q(mu_j, u))}), J_N = g_N,
    J_n = g_n^x + sum_j omega best_n[j] delta(x - mu_j). Online, for the belief N(mean, cov), the
    5 x 5 Gauss-Hermite nodes p_l (weights alpha_l) along its principal axes and, per input,
        V(u) = E{g_0^x} + g_0^u(u) + sum_l alpha_l E{J_1(x') | x' ~ N(a(p_l, u), Q(p_l, u))},
    the grid's quadrature mass of the predicted density, sum_j omega f_u(mu_j), and that density
    f_u(x') = sum_l alpha_l N(x'; a(p_l, u), Q(p_l, u)) as (alpha (L,), means (|U|, L, d), covs).
    ``stages``: (weights, means, covs, input table) of each stage n < N; ``terminal``: (w, m, c);
    ``a(x, u)``, ``q(x, u)``: the model in numpy, for points x (P, d) and one input u (m,).
    """
    d = len(axes)
    mu = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    omega = np.prod([ax[1] - ax[0] for ax in axes])
    U = np.asarray(inputs, dtype=float).reshape(len(inputs), -1)

    def expect(g, m, c):            # E{g(x')}, x' ~ N(m, c): sum_i w_i N(m; n_i, c + D_i)
        return sum(wi * normal_pdf(m, ni, c + Di) for wi, ni, Di in zip(*g))

    def on_grid(weights, m, c):     # sum_j omega weights_j N(mu_j; m, c)
        return omega * np.sum(weights * normal_pdf(mu, m[..., None, :], c[..., None, :, :]), axis=-1)

    am, qm = np.stack([a(mu, u) for u in U]), np.stack([q(mu, u) for u in U])    # (|U|, G, d (, d))
    g_next, best = terminal, None
    for n in range(horizon - 1, 0, -1):
        z = expect(g_next, am, qm) + (0.0 if best is None else on_grid(best, am, qm))      # (|U|, G)
        best = np.max(np.asarray(stages[n][3], dtype=float)[:, None] + z, axis=0)
        g_next = stages[n][:3]
    z1, w1 = np.polynomial.hermite_e.hermegauss(5)
    nodes = np.stack(np.meshgrid(*([z1] * d), indexing="ij"), axis=-1).reshape(-1, d)
    alpha = np.prod(np.stack(np.meshgrid(*([w1 / w1.sum()] * d), indexing="ij"), axis=-1).reshape(-1, d), axis=1)

    def step(mean, cov):
        evals, evecs = np.linalg.eigh(cov)
        pts = mean + nodes @ (evecs * np.sqrt(evals)).T                               # (L, d)
        ap, qp = np.stack([a(pts, u) for u in U]), np.stack([q(pts, u) for u in U])  # (|U|, L, d (, d))
        now = expect(stages[0][:3], mean, cov) + np.asarray(stages[0][3], dtype=float)
        if horizon == 1:
            return now + expect(terminal, ap, qp) @ alpha, np.ones(len(U)), (alpha, ap, qp)
        later = expect(g_next, ap, qp) + on_grid(best, ap, qp)                        # (|U|, L)
        return now + later @ alpha, on_grid(np.ones(len(mu)), ap, qp) @ alpha, (alpha, ap, qp)

    return step


def test_input_and_stage_dependent_rewards_are_honoured():
    from nmpc_compare import HybridTransition, expectation

    g = REWARD.terminal
    tables = [np.array([-0.3, 0.0, -0.3]), np.array([-0.1, 0.0, -0.2]), np.zeros(3)]
    stages = [StageReward(g, tables[0]), StageReward(g.scaled(0.5), tables[1]), StageReward(g, tables[2])]
    reward = Reward(stages, terminal=g.scaled(2.0))
    b = GaussianMixture.gaussian([3.0, 0.3], SYSTEM.measurement_noise)
    tree = StochasticTreeSearch(SYSTEM, reward, horizon=3).sequence_values(0, b)
    tr = HybridTransition(SYSTEM)
    for seq in np.ndindex(3, 3, 3):
        f, total = b, expectation(b, g)
        for n, i in enumerate(seq):
            f = tr.predict_all(f, n)[i].density
            nxt = stages[n + 1].state if n + 1 < 3 else reward.terminal
            total += tables[n][i] + expectation(f, nxt)
        assert tree[seq] == pytest.approx(total, rel=1e-10)
    # With N = 1 DP and tree use the same formula.
    dp1 = DynamicProgrammingController(SYSTEM, reward, horizon=1)
    np.testing.assert_allclose(dp1.input_values(0, b)[0],
                               StochasticTreeSearch(SYSTEM, reward, horizon=1).sequence_values(0, b), rtol=1e-12)
    # DP with these rewards, N = 3, on the default grid (21 x 45 points over the region, 1.2 noise
    # std apart): its online values are those of the DP written out here, with stage 0's table,
    # stage 1's (halved) GM in J_1 and stage 2's table in the backup.
    lo, hi = SYSTEM.region
    counts = (21, 45)
    dp3 = DynamicProgrammingController(SYSTEM, reward, horizon=3, grid=FixedGrid.box(lo, hi, counts))
    w, m, c = g.gm_weights, g.gm_means, g.gm_covs
    by_hand = _dp_by_hand(robot_dynamics, robot_noise, SYSTEM.inputs,
                          [(w, m, c, tables[0]), (0.5 * w, m, c, tables[1]), (w, m, c, tables[2])],
                          (2.0 * w, m, c), [np.linspace(lo[j], hi[j], n) for j, n in enumerate(counts)], 3)
    at_peak = GaussianMixture.gaussian([1.0, 0.0], SYSTEM.measurement_noise)
    for x in ([3.0, 0.3], [1.0, 0.0]):
        want, mass, _ = by_hand(np.array(x), SYSTEM.measurement_noise)
        got, got_mass = dp3.input_values(0, GaussianMixture.gaussian(x, SYSTEM.measurement_noise))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(got_mass, mass, rtol=1e-10)
    # at the reward's peak the turning penalty makes going straight best, and the DP value is
    # again at least the tree's
    assert np.argmax(dp3.input_values(0, at_peak)[0]) == 1
    assert dp3.input_values(0, b)[0].max() > tree.max() - 0.01


def test_saved_value_function_gives_identical_decisions(tmp_path, dp4):
    path = tmp_path / "vf.npz"
    dp4.value_function.save(path)
    loaded = DynamicProgrammingController(SYSTEM, REWARD, horizon=4, value_function=str(path))
    for b in beliefs():
        np.testing.assert_array_equal(loaded.input_values(0, b)[0], dp4.input_values(0, b)[0])


def test_corrupt_or_mismatched_value_function_files_are_refused(tmp_path, dp4):
    path = tmp_path / "vf.npz"
    dp4.value_function.save(path)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a value function")
    with pytest.raises(ValueError, match="not a readable value-function file"):
        ValueFunction.load(bad)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(ValueError, match="not a readable value-function file"):
        ValueFunction.load(truncated)
    other_system = System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.9 * ca.sin(x[1]), x[1] + u), state_dim=2,
                          inputs=[-0.2, 0.0, 0.2], process_noise=SYSTEM.process_noise,
                          measurement_noise=SYSTEM.measurement_noise, region=SYSTEM.region)
    with pytest.raises(ValueError, match="another system"):
        DynamicProgrammingController(other_system, REWARD, horizon=4, value_function=str(path))
    other_grid = FixedGrid.box([-2.0, -1.3], [10.0, 1.3], [16, 30])
    with pytest.raises(ValueError, match="another grid"):
        DynamicProgrammingController(SYSTEM, REWARD, horizon=4, value_function=str(path), grid=other_grid)
    with pytest.raises(ValueError, match="another horizon"):
        DynamicProgrammingController(SYSTEM, REWARD, horizon=3, value_function=str(path))


def _many_input_integrator(bump_at=None):
    """x' = x + u on 21 inputs; with ``bump_at`` = j, a'(x, u_j) is 0.3 larger at that input only."""
    inputs = np.linspace(-1.0, 1.0, 21)

    def dynamics(x, u):
        if bump_at is None:
            return x + u
        return x + u + ca.if_else(ca.fabs(u - inputs[bump_at]) < 1e-9, 0.3, 0.0)

    system = System(dynamics=dynamics, state_dim=1, inputs=inputs, process_noise=[[0.3 ** 2]],
                    measurement_noise=[[0.1 ** 2]], region=([-3.0], [3.0]))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0]], gm_covs=[[[0.5 ** 2]]]))
    return system, reward


def test_a_system_that_differs_at_one_input_only_is_refused(tmp_path):
    system, reward = _many_input_integrator()
    grid = default_grid_of(system)
    # an input that the old fingerprint (one random input per probe point) never looks at
    old = dp_module._fingerprint(system, reward, grid, 2, version=1)
    unprobed = next(j for j in range(21)
                    if dp_module._fingerprint(_many_input_integrator(j)[0], reward, grid, 2, version=1) == old)
    other, _ = _many_input_integrator(unprobed)
    assert not np.allclose(other.mean_next(np.array([0.0]), other.inputs[unprobed]),
                           system.mean_next(np.array([0.0]), system.inputs[unprobed]))
    path = tmp_path / "vf.npz"
    DynamicProgrammingController(system, reward, horizon=2).value_function.save(path)
    assert json.loads(bytes(np.load(path)["header"]).decode())["fingerprint"] == 4
    with pytest.raises(ValueError, match="another system"):
        DynamicProgrammingController(other, reward, horizon=2, value_function=str(path))
    # a file written before version 2 (no "fingerprint" in its header) is still read, and checked
    # the old way: for the system it was built for, and against another one at a probed input
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(bytes(arrays["header"]).decode())
    header.pop("fingerprint")
    header.update(system=old["system"], reward=old["reward"], grid=old["grid"])   # all of version 1
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    v1 = tmp_path / "v1.npz"
    np.savez(v1, **arrays)
    loaded = DynamicProgrammingController(system, reward, horizon=2, value_function=str(v1))
    assert "fingerprint" not in loaded.value_function.meta
    probed = next(j for j in range(21)
                  if dp_module._fingerprint(_many_input_integrator(j)[0], reward, grid, 2, version=1) != old)
    with pytest.raises(ValueError, match="another system"):
        DynamicProgrammingController(_many_input_integrator(probed)[0], reward, horizon=2, value_function=str(v1))
    header["fingerprint"] = 5
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(v1, **arrays)
    with pytest.raises(ValueError, match="fingerprint version 5"):
        ValueFunction.load(v1)


def test_a_value_function_file_tells_apart_systems_whose_numbers_are_small():
    """A review: rounding to 10 decimals made every variance below 5e-11 zero, so a value
    function built for a model in SI units (process-noise variance 9e-14) was accepted for one
    with 4 times that noise. Version 3 rounds to significant bits; version 2 files keep theirs."""
    def stage(std):
        return System(dynamics=lambda x, u: 0.9 * x + u, state_dim=1, inputs=[-1e-6, 0.0, 1e-6],
                      process_noise=[[std ** 2]], measurement_noise=[[(5e-7) ** 2]], region=([-2e-5], [2e-5]))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[5e-6]], gm_covs=[[[(2e-6) ** 2]]]))
    grid = FixedGrid.box([-2e-5], [2e-5], [41])
    a, b = stage(3e-7), stage(6e-7)
    assert dp_module._fingerprint(a, reward, grid, 2, version=2) == dp_module._fingerprint(b, reward, grid, 2, version=2)
    assert dp_module._fingerprint(a, reward, grid, 2) != dp_module._fingerprint(b, reward, grid, 2)
    # the rounding keeps what last-bit differences between machines would change
    from nmpc_compare._hashing import significant
    x = np.array([9e-14, -1.234567e5, 0.0, 3.0])
    np.testing.assert_array_equal(significant(x * (1 + 2.0 ** -50)), significant(x))
    assert significant(np.array([9e-14]))[0] != significant(np.array([9e-14 * (1 + 1e-9)]))[0]


def test_belief_off_the_grid_falls_back_to_the_tree_search(dp4):
    dp4.reset(0)
    d = dp4.step(0, np.array([25.0, 0.0]))        # far outside the grid's x-range [-2, 10]
    assert d.fell_back and "off the DP grid" in d.fallback_reason
    tree = StochasticTreeSearch(SYSTEM, REWARD, horizon=4)
    tree.reset(0)
    assert d.input_index == tree.step(0, np.array([25.0, 0.0])).input_index
    assert not dp4.step(1, np.array([3.0, 0.1])).fell_back


def test_grid_that_covers_no_initial_state_is_refused(dp4):
    with pytest.raises(ValueError, match="covers none of the initial states"):
        dp4.check_initial_states([20.0, -0.5], [30.0, 0.5])
    dp4.check_initial_states([0.0, -np.pi / 4], [6.0, np.pi / 4])


def test_bad_dp_settings_are_refused():
    with pytest.raises(ValueError, match="horizon"):
        build_value_function(SYSTEM, REWARD, 0)
    with pytest.raises(ValueError, match="points_per_axis"):
        DynamicProgrammingController(SYSTEM, REWARD, horizon=2, points_per_axis=0)
    with pytest.raises(ValueError, match="counts"):
        DynamicProgrammingController(SYSTEM, REWARD, horizon=2, grid=([-1.0, -1.0], [1.0, 1.0], [0, 3]))
    with pytest.raises(ValueError, match="dimension"):
        DynamicProgrammingController(SYSTEM, REWARD, horizon=2, grid=FixedGrid.box([0.0], [1.0], [5]))
    no_region = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[0.0, 1.0], process_noise=[[1.0]],
                       measurement_noise=[[1.0]])
    r1 = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]]))
    with pytest.raises(ValueError, match="no region"):
        DynamicProgrammingController(no_region, r1, horizon=2)


def test_fast_paths_agree_with_the_general_computation(dp4):
    """The constant-noise and general code paths of the online step and the offline build.

    A system whose process noise is a *callable* returning the same constant Q takes the
    general path everywhere (per-component covariances); it must give the same numbers.
    """
    q = SYSTEM.process_noise
    general_sys = System(dynamics=SYSTEM.dynamics, state_dim=2, inputs=SYSTEM.inputs,
                         process_noise=lambda x, u: ca.DM(q), measurement_noise=SYSTEM.measurement_noise,
                         region=SYSTEM.region)
    assert not general_sys.has_constant_noise
    general = DynamicProgrammingController(general_sys, REWARD, horizon=4, grid=dp4.grid)
    assert general._fast is None and dp4._fast is not None
    for J_fast, J_gen in zip(dp4.value_function.stages, general.value_function.stages):
        np.testing.assert_allclose(J_fast.dm_weights, J_gen.dm_weights, rtol=1e-9, atol=1e-15)
    for b in beliefs():
        v_fast, m_fast = dp4.input_values(0, b)
        v_gen, m_gen = general.input_values(0, b)
        np.testing.assert_allclose(v_fast, v_gen, rtol=1e-9)
        np.testing.assert_allclose(m_fast, m_gen, rtol=1e-9)
    # the state-known Q-values (report figure, J_0 checks): separable kernel vs general path
    X = np.array([[0.5, 0.1], [3.0, -0.4], [6.0, 0.7], [-1.5, 1.1]])
    for n in (0, 1, 2):
        np.testing.assert_allclose(dp4.state_values(X, n), general.state_values(X, n), rtol=1e-9, atol=1e-14)
    # a two-component belief takes the general prediction even with constant noise
    two = GaussianMixture([0.5, 0.5], [[3.0, 0.3], [3.5, 0.2]], [SYSTEM.measurement_noise] * 2)
    np.testing.assert_allclose(dp4.input_values(0, two)[0], general.input_values(0, two)[0], rtol=1e-9)


def _reference_backups(system, reward, grid, horizon):
    """J_n's grid weights by a scalar loop over grid points and inputs with scipy densities:
    b_n(mu_i) = max_u g^u + E{g_{n+1}^x(x')} + sum_j omega_j b_{n+1}(mu_j) N(mu_j; a(mu_i, u), Q(mu_i, u)).
    """
    from scipy.stats import multivariate_normal as mvn

    g = reward.terminal
    mu, omega = grid.points, grid.weights
    best_next = None
    out = []
    for n in range(horizon - 1, 0, -1):
        J_gm = reward.stage(n + 1).state if best_next is not None else g
        best = np.empty(len(mu))
        for i, x in enumerate(mu):
            vals = []
            for ui, u in enumerate(system.inputs):
                m = system.mean_next(x, u)
                q = system.process_cov(x, u)
                z = sum(v * mvn(c_mean, c_cov + q).pdf(m)
                        for v, c_mean, c_cov in zip(J_gm.gm_weights, J_gm.gm_means, J_gm.gm_covs))
                if best_next is not None:
                    z += np.sum(omega * best_next * mvn(m, q).pdf(mu))
                vals.append(reward.stage(n).input_values(system.n_inputs)[ui] + z)
            best[i] = max(vals)
        out.append(best)
        best_next = best
    return out[::-1]          # b_1 … b_{N-1}


@pytest.mark.parametrize("noise", ["diagonal", "correlated", "state-dependent"])
def test_markov_chain_build_equals_a_scalar_reference(noise):
    """The build's stored grid transition matrix (one matrix-vector product per backup) against
    a scalar loop with scipy densities, for the separable, the general constant and the
    state-dependent kernel."""
    q = SYSTEM.process_noise
    noise_arg = {"diagonal": q, "correlated": np.array([[0.25, 0.006], [0.006, 0.0025]]),
                 "state-dependent": lambda x, u: ca.diag(ca.vertcat(0.2 + 0.02 * x[0] ** 2, 0.0025))}[noise]
    system = System(dynamics=SYSTEM.dynamics, state_dim=2, inputs=SYSTEM.inputs, process_noise=noise_arg,
                    measurement_noise=SYSTEM.measurement_noise, region=SYSTEM.region)
    grid = FixedGrid.box([-1.0, -0.8], [6.0, 0.8], [8, 12])
    reward = Reward(StageReward(REWARD.terminal, input_table=[-0.01, 0.0, -0.02]))
    vf = build_value_function(system, reward, 4, grid)
    for n, ref in enumerate(_reference_backups(system, reward, grid, 4), start=1):
        np.testing.assert_allclose(vf.J(n).dm_weights[-grid.n_points:], grid.weights * ref, rtol=1e-9, atol=1e-14)


def tv_integrator(std):
    """x' = x + b_k u with a gain b_k = 1 + 0.5 sin(0.9 k) that changes with the time step."""
    system = System(dynamics=lambda x, u, k: x + (1.0 + 0.5 * ca.sin(0.9 * k)) * u, state_dim=1,
                    inputs=[-0.5, 0.0, 0.5], process_noise=[[std ** 2]], measurement_noise=[[1e-6]],
                    time_variant=True)
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[2.0]], gm_covs=[[[0.6 ** 2]]]))
    grid = FixedGrid.box([-2.0], [5.0], [int(7 / (1.5 * std)) + 1])
    return system, reward, grid


def test_time_variant_dp_builds_one_value_function_per_start_time():
    # As for the time-invariant integrator: nearly noise-free, the DP equals the open-loop tree.
    # The gain differs between start times (b_0 = 1, b_3 = 1.21, b_7 = 1.03), and so do the
    # best sequences; a DP that reused the k = 0 value function would miss it at k = 3.
    std = 0.002
    system, reward, grid = tv_integrator(std)
    dp = DynamicProgrammingController(system, reward, horizon=3, grid=grid)
    tree = StochasticTreeSearch(system, reward, horizon=3)
    for k in (0, 3, 7):
        for x0 in (-1.0, 0.3, 1.9):
            b = GaussianMixture.gaussian([x0], [[std ** 2]])
            v_dp, v_tree = dp.input_values(k, b)[0], tree.sequence_values(k, b)
            assert v_dp.max() == pytest.approx(v_tree.max(), rel=1e-3), (k, x0)
            assert np.argmax(v_dp) == np.unravel_index(np.argmax(v_tree), v_tree.shape)[0]
    assert sorted(dp._tables) == [0, 3, 7]
    assert not np.allclose(dp.value_function_at(3).J(1).dm_weights, dp.value_function_at(0).J(1).dm_weights)
    # a value function records its start time: the one of k = 0 serves k = 0 (and only k = 0)
    assert dp.value_function.start_time == 0 and dp.value_function_at(3).start_time == 3
    reused = DynamicProgrammingController(system, reward, horizon=3, grid=grid, value_function=dp.value_function)
    assert reused.value_function is dp.value_function
    with pytest.raises(ValueError, match=r"value_function\[3\]: value function was built for start time "
                                         r"k = 0, not k = 3"):
        DynamicProgrammingController(system, reward, horizon=3, grid=grid, value_function={3: dp.value_function})


def test_time_variant_dp_with_horizon_one_equals_the_tree():
    system, reward, grid = tv_integrator(0.3)
    dp = DynamicProgrammingController(system, reward, horizon=1, grid=grid)
    tree = StochasticTreeSearch(system, reward, horizon=1)
    for k in (0, 2, 5):
        b = GaussianMixture.gaussian([0.7], [[0.2]])
        np.testing.assert_allclose(dp.input_values(k, b)[0], tree.sequence_values(k, b), rtol=1e-12)


def test_time_variant_value_functions_are_built_outside_the_step_time():
    # Controller.step times _decide; the value functions of time k must exist before it starts.
    system, reward, grid = tv_integrator(0.05)
    dp = DynamicProgrammingController(system, reward, horizon=3, grid=grid)
    ready = []
    decide = dp._decide

    def watched(k, belief):
        ready.append(k in dp._tables)
        return decide(k, belief)

    dp._decide = watched
    dp.reset(0)
    for k in range(1, 6):
        dp.step(k, np.array([0.5]))
    assert ready == [True] * 5 and sorted(dp._tables) == [0, 1, 2, 3, 4, 5]


# ------------------------------------------------- saved value functions of a time-variant system
def tv_noise_integrator(std):
    """As ``tv_integrator``, and the process noise changes with k too: std_k = std (1 + 0.3 sin(0.7 k))."""
    system = System(dynamics=lambda x, u, k: x + (1.0 + 0.5 * ca.sin(0.9 * k)) * u, state_dim=1,
                    inputs=[-0.5, 0.0, 0.5], measurement_noise=[[1e-6]], time_variant=True,
                    process_noise=lambda x, u, k: (std * (1.0 + 0.3 * ca.sin(0.7 * k))) ** 2)
    return (system,) + tv_integrator(std)[1:]


def _rewrite_header(src, dst, **changes):
    """Copy a value-function file with header entries changed (None: removed)."""
    with np.load(src) as data:
        arrays = {key: data[key] for key in data.files}
    header = json.loads(bytes(arrays["header"]).decode())
    for key, value in changes.items():
        if value is None:
            header.pop(key, None)
        else:
            header[key] = value
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    with open(dst, "wb") as fh:
        np.savez(fh, **arrays)


TV_BELIEFS = [GaussianMixture.gaussian([x0], [[0.05 ** 2]]) for x0 in (-1.0, 0.3, 1.9, 3.2)]


@pytest.mark.parametrize("make", [tv_integrator, tv_noise_integrator])
def test_time_variant_value_functions_saved_and_loaded_give_identical_decisions(tmp_path, monkeypatch, make):
    system, reward, grid = make(0.05)
    assert system.has_constant_noise == (make is tv_integrator)       # the fast and the general path
    fresh = DynamicProgrammingController(system, reward, horizon=3, grid=grid)
    for k in (3, 7):
        fresh.value_function_at(k)
    paths = fresh.save_value_functions(tmp_path / "vf")
    assert [p.name for p in paths] == ["value_function_k0.npz", "value_function_k3.npz", "value_function_k7.npz"]
    loaded_vfs = {k: ValueFunction.load(tmp_path / "vf" / f"value_function_k{k}.npz", system, reward)
                  for k in (0, 3, 7)}
    assert [vf.start_time for vf in loaded_vfs.values()] == [0, 3, 7]
    # the start times give different value functions, so reusing one at another k would show
    assert not np.allclose(loaded_vfs[3].J(1).dm_weights, loaded_vfs[0].J(1).dm_weights)
    forms = {"folder": str(tmp_path / "vf"), "folder path": tmp_path / "vf",
             "mapping of paths": {k: str(tmp_path / "vf" / f"value_function_k{k}.npz") for k in (0, 3, 7)},
             "mapping of objects": loaded_vfs,
             "mapping after JSON": {"3": str(tmp_path / "vf" / "value_function_k3.npz")},
             "one file": tmp_path / "vf" / "value_function_k7.npz"}
    want_ks = {"mapping after JSON": [3], "one file": [7]}

    def no_build(*args, **kwargs):
        raise AssertionError("a supplied value function was built again")

    for form, value_function in forms.items():
        with monkeypatch.context() as mp:
            mp.setattr(dp_module, "build_value_function", no_build)
            loaded = DynamicProgrammingController(system, reward, horizon=3, value_function=value_function)
            ks = want_ks.get(form, [0, 3, 7])
            assert sorted(loaded._tables) == ks, form
            for k in ks:
                for b in TV_BELIEFS:
                    np.testing.assert_array_equal(loaded.input_values(k, b)[0], fresh.input_values(k, b)[0])
                    np.testing.assert_array_equal(loaded.input_values(k, b)[1], fresh.input_values(k, b)[1])
            loaded.reset(0)
            fresh.reset(0)
            for k in ks:
                for y in (-1.0, 0.3, 1.9):
                    d_new, d_old = loaded.step(k, np.array([y])), fresh.step(k, np.array([y]))
                    assert (d_new.input_index, d_new.predicted_value) == (d_old.input_index, d_old.predicted_value)
        # a start time that was not supplied is built on first use, as without saved ones
        b = TV_BELIEFS[1]
        np.testing.assert_array_equal(loaded.input_values(5, b)[0], fresh.input_values(5, b)[0])
        assert 5 in loaded._tables


def test_time_variant_value_function_at_the_wrong_start_time_is_refused(tmp_path):
    system, reward, grid = tv_integrator(0.05)
    vf3 = build_value_function(system, reward, 3, grid, k0=3)
    assert vf3.start_time == 3 and vf3.meta["start_time"] == 3
    path = tmp_path / "vf3.npz"
    vf3.save(path)
    for given in (vf3, path, str(path)):
        with pytest.raises(ValueError, match=r"value_function\[5\]: value function was built for start "
                                             r"time k = 3, not k = 5"):
            DynamicProgrammingController(system, reward, horizon=3, value_function={5: given})
    with pytest.raises(ValueError, match="built for start time k = 3, not k = 5"):
        vf3.check_matches(system, reward, grid, 3, k0=5)
    with pytest.raises(ValueError, match="built for start time k = 3, not k = 5"):
        ValueFunction.load(path, system, reward, k0=5)
    assert ValueFunction.load(path, system, reward).start_time == 3     # checked at the time it records
    # one value function on its own is placed at the start time it records
    alone = DynamicProgrammingController(system, reward, horizon=3, value_function=path)
    assert sorted(alone._tables) == [3]
    np.testing.assert_array_equal(alone.value_function_at(3).J(1).dm_weights, vf3.J(1).dm_weights)
    # a file whose recorded start time was edited is caught by the probes of a_k at k0 … k0 + N - 1
    edited = tmp_path / "edited.npz"
    _rewrite_header(path, edited, start_time=5)
    with pytest.raises(ValueError, match=r"value_function\[5\]: value function was built for another system"):
        DynamicProgrammingController(system, reward, horizon=3, value_function={5: edited})
    # a time-variant value function for a time-invariant system, and the other way round
    ti_system, ti_reward, ti_grid = integrator(0.05)
    with pytest.raises(ValueError, match=r"built for start time k = 3 of a time-variant system \(or of a "
                                         r"time-variant reward on another system\), but the system is "
                                         "time-invariant and so is the reward"):
        DynamicProgrammingController(ti_system, ti_reward, horizon=3, grid=grid, value_function=path)
    ti_vf = build_value_function(ti_system, ti_reward, 3, grid, k0=3)
    assert ti_vf.start_time is None                     # serves every k
    with pytest.raises(ValueError, match="value_function: value function records no start time"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=ti_vf)


def test_value_function_files_without_a_start_time_are_time_invariant_ones(tmp_path, dp4):
    """Files saved before start times were recorded have no "start_time" in their header."""
    new = tmp_path / "new.npz"
    dp4.value_function.save(new)
    old = tmp_path / "old.npz"
    _rewrite_header(new, old, start_time=None)
    with np.load(old) as data:
        assert "start_time" not in json.loads(bytes(data["header"]).decode())
    vf = ValueFunction.load(old, SYSTEM, REWARD)
    assert vf.start_time is None
    loaded = DynamicProgrammingController(SYSTEM, REWARD, horizon=4, value_function=old)
    for b in beliefs():
        np.testing.assert_array_equal(loaded.input_values(0, b)[0], dp4.input_values(0, b)[0])
        np.testing.assert_array_equal(loaded.input_values(9, b)[0], dp4.input_values(9, b)[0])
    system, reward, grid = tv_integrator(0.05)
    tv_new, tv_old = tmp_path / "tv.npz", tmp_path / "tv_old.npz"
    build_value_function(system, reward, 3, grid).save(tv_new)
    _rewrite_header(tv_new, tv_old, start_time=None)
    with pytest.raises(ValueError, match="value_function: value function records no start time"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=tv_old)
    with pytest.raises(ValueError, match="records no start time"):
        DynamicProgrammingController(system, reward, horizon=3, value_function={0: tv_old})


def test_time_variant_corrupt_or_mismatched_value_function_files_are_refused(tmp_path):
    system, reward, grid = tv_integrator(0.05)
    dp = DynamicProgrammingController(system, reward, horizon=3, grid=grid)
    dp.value_function_at(3)
    folder = tmp_path / "vf"
    dp.save_value_functions(folder)
    DynamicProgrammingController(system, reward, horizon=3, value_function=folder)       # as saved: fine

    def variant(name, make_bad):
        bad = tmp_path / name
        bad.mkdir()
        for f in folder.iterdir():
            (bad / f.name).write_bytes(f.read_bytes())
        make_bad(bad)
        return bad

    corrupt = variant("corrupt", lambda d: (d / "value_function_k3.npz").write_bytes(b"not a value function"))
    with pytest.raises(ValueError, match=r"value_function: .*value_function_k3.npz' is not a readable "
                                         r"value-function file"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=corrupt)
    truncated = variant("truncated", lambda d: (d / "value_function_k3.npz").write_bytes(
        (folder / "value_function_k3.npz").read_bytes()[:600]))
    with pytest.raises(ValueError, match="not a readable value-function file"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=truncated)
    with pytest.raises(ValueError, match="not a readable value-function file"):
        DynamicProgrammingController(system, reward, horizon=3,
                                     value_function={3: truncated / "value_function_k3.npz"})
    bad_start = variant("bad_start", lambda d: _rewrite_header(folder / "value_function_k3.npz",
                                                               d / "value_function_k3.npz", start_time=-3))
    with pytest.raises(ValueError, match="not a readable value-function file"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=bad_start)
    twice = variant("twice", lambda d: (d / "copy.npz").write_bytes((folder / "value_function_k3.npz").read_bytes()))
    with pytest.raises(ValueError, match="both hold start time k = 3"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=twice)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no .npz value-function files"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=tmp_path / "empty")
    # systems that agree with this one at k = 0 and differ later, in a_k or in Q_k: the
    # fingerprint probes every time the plan covers, so even the k = 0 value function is refused
    later_gain = System(dynamics=lambda x, u, k: x + (1.0 + 0.5 * ca.sin(0.8 * k)) * u, state_dim=1,
                        inputs=[-0.5, 0.0, 0.5], process_noise=[[0.05 ** 2]], measurement_noise=[[1e-6]],
                        time_variant=True)
    later_noise = tv_noise_integrator(0.05)[0]
    for other in (later_gain, later_noise):
        for given in (folder, {0: folder / "value_function_k0.npz"}):
            with pytest.raises(ValueError, match="value function was built for another system"):
                DynamicProgrammingController(other, reward, horizon=3, value_function=given)
    other_reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[2.5]], gm_covs=[[[0.6 ** 2]]]))
    with pytest.raises(ValueError, match="another reward"):
        DynamicProgrammingController(system, other_reward, horizon=3, value_function=folder)
    with pytest.raises(ValueError, match="another grid"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=folder,
                                     grid=FixedGrid.box([-2.0], [5.0], [50]))
    with pytest.raises(ValueError, match="another horizon"):
        DynamicProgrammingController(system, reward, horizon=2, value_function=folder)
    with pytest.raises(ValueError, match="another horizon"):
        DynamicProgrammingController(system, reward, horizon=4, value_function={3: folder / "value_function_k3.npz"})


def test_time_invariant_value_functions_save_to_a_folder_too(tmp_path, dp4):
    paths = dp4.save_value_functions(tmp_path / "vf")
    assert [p.name for p in paths] == ["value_function.npz"]
    loaded = DynamicProgrammingController(SYSTEM, REWARD, horizon=4, value_function=tmp_path / "vf")
    for b in beliefs():
        np.testing.assert_array_equal(loaded.input_values(0, b)[0], dp4.input_values(0, b)[0])
    (tmp_path / "vf" / "second.npz").write_bytes(paths[0].read_bytes())
    with pytest.raises(ValueError, match="holds 2 value-function files .* a time-invariant system uses one"):
        DynamicProgrammingController(SYSTEM, REWARD, horizon=4, value_function=tmp_path / "vf")


def test_supplied_value_functions_are_kept_when_the_start_time_cap_is_reached():
    system, reward, grid = tv_integrator(0.05)
    vf3 = build_value_function(system, reward, 3, grid, k0=3)
    dp = DynamicProgrammingController(system, reward, horizon=3, value_function={3: vf3})
    dp.MAX_START_TIMES = 3                   # built ones kept besides the supplied ones
    for k in (0, 1, 2, 4, 5, 6):
        dp.value_function_at(k)
        assert dp.value_function_at(3) is vf3 and len(dp._tables) <= 1 + 3
    assert 6 in dp._tables                   # the latest built one is held after the reset


def test_bad_value_function_arguments_are_refused(tmp_path):
    system, reward, grid = tv_integrator(0.05)
    vf3 = build_value_function(system, reward, 3, grid, k0=3)
    path = tmp_path / "vf3.npz"
    vf3.save(path)
    for key in (-1, True, "x", 2.0):
        with pytest.raises(ValueError, match=r"value_function: the mapping's keys must be start times k "
                                             r"\(non-negative integers\), got"):
            DynamicProgrammingController(system, reward, horizon=3, value_function={key: vf3})
    with pytest.raises(ValueError, match=r"value_function: the mapping \{k: ValueFunction or path\} is empty"):
        DynamicProgrammingController(system, reward, horizon=3, value_function={})
    with pytest.raises(TypeError, match=r"value_function\[3\] must be a ValueFunction or the path of a saved "
                                        r".npz file, got int"):
        DynamicProgrammingController(system, reward, horizon=3, value_function={3: 3})
    with pytest.raises(ValueError, match=r"value_function\[3\]: .* is a folder"):
        DynamicProgrammingController(system, reward, horizon=3, value_function={3: tmp_path})
    with pytest.raises(ValueError, match=r"value_function\['3'\]: start time k = 3 is given twice"):
        DynamicProgrammingController(system, reward, horizon=3, value_function={3: vf3, "3": vf3})
    with pytest.raises(TypeError, match="value_function must be a ValueFunction, the path of a saved one, the "
                                        "path of a folder"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=[vf3])
    with pytest.raises(FileNotFoundError, match=r"value_function: no such file or folder .*missing.npz"):
        DynamicProgrammingController(system, reward, horizon=3, value_function=tmp_path / "missing.npz")
    with pytest.raises(FileNotFoundError, match=r"value_function\[4\]: no such file or folder .*missing.npz"):
        DynamicProgrammingController(system, reward, horizon=3, value_function={4: tmp_path / "missing.npz"})
    with pytest.raises(ValueError, match="k0 must be a non-negative integer start time, got -7"):
        ValueFunction.load(path, k0=-7)
    with pytest.raises(TypeError, match="k0 is checked against a system"):
        ValueFunction.load(path, k0=3)
    with pytest.raises(ValueError, match="value_function: a time-invariant system's value function serves "
                                         "every start time; pass one ValueFunction or the path of one, not a mapping"):
        DynamicProgrammingController(SYSTEM, REWARD, horizon=2, value_function={0: tmp_path / "x.npz"})
    with pytest.raises(ValueError, match="k0 must be a non-negative integer start time, got -1"):
        build_value_function(system, reward, 3, grid, k0=-1)
    with pytest.raises(ValueError, match="k0 must be a non-negative integer start time, got 1.5"):
        vf3.check_matches(system, reward, grid, 3, k0=1.5)
    dp = DynamicProgrammingController(system, reward, horizon=3, value_function=vf3)
    with pytest.raises(ValueError, match="k must be a non-negative integer start time, got -2"):
        dp.value_function_at(-2)
    with pytest.raises(TypeError, match="folder must be a path"):
        dp.save_value_functions(3)
    with pytest.raises(ValueError, match="folder: .* exists and is not a folder"):
        dp.save_value_functions(path)
    with pytest.raises(TypeError, match="reward must be given with system"):
        ValueFunction.load(path, system)


def test_a_model_that_is_not_finite_on_the_grid_is_refused_by_the_build():
    # log(x) is NaN for x < 0 and -inf at 0: the grid over [-1, 4] must be refused, naming a point
    system = System(dynamics=lambda x, u: x + 0.1 * ca.log(x) + u, state_dim=1, inputs=[-0.5, 0.0, 0.5],
                    process_noise=[[0.3 ** 2]], measurement_noise=[[0.1 ** 2]], region=([-1.0], [4.0]))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[2.0]], gm_covs=[[[0.5 ** 2]]]))
    with np.errstate(all="ignore"), pytest.raises(ValueError, match=r"grid: .*not finite at the grid point x = \[-1\.0\]"):
        DynamicProgrammingController(system, reward, horizon=3)
    # inside the model's domain the same system builds, and its value function is finite
    ok = DynamicProgrammingController(system, reward, horizon=3, grid=FixedGrid.box([0.5], [4.0], [14]))
    assert np.all(np.isfinite(ok.value_function.J(1).dm_weights))


def _state_noise_system():
    return System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.3 * x[1], 0.8 * x[1] + u), state_dim=2,
                  inputs=[-1.0, -0.5, 0.0, 0.5, 1.0],
                  process_noise=lambda x, u: ca.diag(ca.vertcat(0.02 + 0.05 * x[0] ** 2, 0.02 + 0.1 * u ** 2)),
                  measurement_noise=np.diag([0.1, 0.1]) ** 2, region=([-3.0, -3.0], [3.0, 3.0]))


def test_the_default_grid_is_spaced_for_the_smallest_state_dependent_noise():
    system = _state_noise_system()
    grid = dp_module.default_grid(system)
    smallest = np.sqrt(0.02)                     # at x0 = 0 (axis 0) and u = 0 (axis 1)
    assert np.all(grid.spacing <= 1.8 * smallest + 1e-12)
    # then the predicted densities of beliefs well inside the grid keep their mass on it, and
    # the step does not fall back (spaced at the centre and the first input, u = -1, 16 of
    # these 40 beliefs fell back with a mass of 0.62 .. 0.9 or passed with up to 1.45)
    reward = Reward(MixtureFunction(gm_weights=[2.0, -0.5], gm_means=[[1.5, 0.0], [0.0, 0.0]],
                                    gm_covs=[np.diag([0.4, 1.0]), np.diag([0.3, 0.3])]))
    dp = DynamicProgrammingController(system, reward, horizon=3)
    rng = np.random.default_rng(5)
    for y in rng.uniform([-1.0, -1.0], [2.0, 1.0], size=(40, 2)):
        values, mass = dp.input_values(0, GaussianMixture.gaussian(y, system.measurement_noise))
        assert 0.95 < mass.min() and mass.max() < 1.05, (y, mass)


def _state_noise_a(x, u):
    return np.stack([x[..., 0] + 0.3 * x[..., 1], 0.8 * x[..., 1] + u[0]], axis=-1)


def _state_noise_q(x, u):
    q = np.zeros(x.shape[:-1] + (2, 2))
    q[..., 0, 0], q[..., 1, 1] = 0.02 + 0.05 * x[..., 0] ** 2, 0.02 + 0.1 * u[0] ** 2
    return q


@pytest.mark.parametrize("counts, axis", [([1, 11], 0), ([11, 1], 1)])
def test_a_grid_with_a_single_point_on_an_axis_is_refused(counts, axis):
    """A review's grid=([0], [4], [1]) was accepted, and then every step fell back to the tree
    search ("the DP grid is too coarse here"): nothing is interpolated along a 1-point axis."""
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0, 0.0]], gm_covs=[np.eye(2)]))
    with pytest.raises(ValueError, match=rf"^grid has a single point on axis {axis}; .* at least 2"):
        DynamicProgrammingController(_state_noise_system(), reward, horizon=2,
                                     grid=([-3.0, -3.0], [3.0, 3.0], counts))


def test_a_grid_too_coarse_for_a_belief_falls_back_and_says_so():
    """Each of 40 beliefs N(y, R) falls back exactly when the grid's quadrature mass of one of
    its predictions, sum_j omega f_u(mu_j) (computed here), is below min_grid_mass or above
    2 - min_grid_mass; a step that does not fall back takes the DP's choice (the DP written out
    here), one that does the tree search's over the whole horizon (5^3 sequences <= 20 000), and
    its reason tells the grid's coarseness from leaving the grid as documented."""
    from scipy.stats import norm

    system = _state_noise_system()
    w, m, c = [1.0], [[1.0, 0.0]], [np.eye(2)]
    reward = Reward(MixtureFunction(gm_weights=w, gm_means=m, gm_covs=c))
    lo, hi, h = -3.0, 3.0, 6.0 / 17
    # spacing 0.353: 2.496 std of the narrowest noise (x0 = 0, u = 0), the coarsest accepted
    coarse = FixedGrid.box([lo, lo], [hi, hi], [18, 18])
    assert h / np.sqrt(0.02) == pytest.approx(2.496, abs=1e-3)
    axis = np.linspace(lo, hi, 18)
    by_hand = _dp_by_hand(_state_noise_a, _state_noise_q, system.inputs, [(w, m, c, np.zeros(5))] * 3,
                          (w, m, c), [axis, axis], 3)
    tree = StochasticTreeSearch(system, reward, horizon=3)
    R = system.measurement_noise
    ys = np.random.default_rng(5).uniform([-1.0, -1.0], [2.0, 1.0], size=(40, 2))
    kinds, reasons = set(), set()
    for min_mass in (0.99, 0.6):          # one strict enough for this grid to fail, one loose enough to pass
        dp = DynamicProgrammingController(system, reward, horizon=3, grid=coarse, min_grid_mass=min_mass)
        for y in ys:
            values, masses, (alpha, pm, pc) = by_hand(y, R)
            # no decision rests on the last digits of the quadrature
            assert np.min(np.abs(np.concatenate([masses - min_mass, masses - (2 - min_mass)]))) > 1e-6
            too_low, too_high = masses.min() < min_mass, masses.max() > 2 - min_mass
            kinds.add((min_mass, bool(too_low), bool(too_high)))
            dp.reset(0)
            d = dp.step(0, y)
            np.testing.assert_allclose(d.diagnostics["grid_mass"], masses, rtol=1e-10)
            assert d.fell_back == (too_low or too_high), (min_mass, y, masses, d.fallback_reason)
            if not d.fell_back:
                assert d.input_index == np.argmax(values) and d.fallback_reason is None
                assert d.predicted_value == pytest.approx(values.max(), rel=1e-10)
                continue
            seq = tree.sequence_values(0, GaussianMixture.gaussian(y, R))
            assert d.input_index == np.unravel_index(np.argmax(seq), seq.shape)[0]
            assert d.predicted_value == pytest.approx(seq.max(), rel=1e-12)
            # the input furthest off 1, its prediction's mass in the grid's box (cells included)
            j = int(np.argmax(np.abs(masses - 1.0)))
            sd = np.sqrt(np.diagonal(pc[j], axis1=-2, axis2=-1))
            in_box = alpha @ np.prod(norm.cdf((hi + h / 2 - pm[j]) / sd) - norm.cdf((lo - h / 2 - pm[j]) / sd), axis=-1)
            why = ("the DP grid is too coarse here: " if abs(masses[j] - in_box) > 1 - min_mass
                   else "the prediction leaves the DP grid: ")
            assert d.fallback_reason == (f"{why}predicted mass on the DP grid {masses[j]:.3f}, {in_box:.3f} "
                                         f"of the prediction in its box; used the tree search"), d.fallback_reason
            reasons.add(d.fallback_reason)
    # these beliefs are all inside the grid: the reason is the grid's coarseness, not leaving it
    assert reasons and all("too coarse here" in r for r in reasons), reasons
    assert not any(r.startswith("belief off the DP grid") for r in reasons)
    # the check met both of its sides, and steps that pass it
    assert {(0.99, True, False), (0.99, False, True), (0.99, True, True), (0.6, False, False)} <= kinds, kinds


def test_a_time_invariant_grid_coarser_than_max_spacing_std_is_refused(tmp_path):
    """A review's robot DP spaced 2.6 noise std fell back on 2 of 800 steps, while 25 % of its
    first inputs differed from a grid spaced 0.5 std: the mass check integrates a constant and
    its aliasing averages out over a prediction's components, the value functions' does not.
    The robot's grid spaced 2.5 std per axis of Q (by hand) is made, one point fewer on the
    distance axis (2.6 std there) is refused, as is a saved value function of that grid."""
    system, reward = robot_wall_system(), robot_wall_reward()
    std = np.sqrt(np.diag(system.process_noise))
    lo, hi = (np.asarray(b, float) for b in system.region)
    fine = np.ceil((hi - lo) / (2.5 * std)).astype(int) + 1                  # spaced <= 2.5 std
    assert np.all((hi - lo) / (fine - 1) / std <= 2.5)
    DynamicProgrammingController(system, reward, horizon=2, grid=FixedGrid.box(lo, hi, fine))
    counts = fine - [1, 0]
    ratio = (hi[0] - lo[0]) / (counts[0] - 1) / std[0]
    assert ratio > 2.5
    with pytest.raises(ValueError, match=rf"^grid: the DP grid is too coarse for the process noise: its spacing "
                                         rf"on axis 0 is {ratio:.3g} noise std \(at most MAX_SPACING_STD = 2.5\)"):
        DynamicProgrammingController(system, reward, horizon=2, grid=FixedGrid.box(lo, hi, counts))
    # a value function of a too coarse grid, saved by a version that accepted it
    coarse = build_value_function(system, reward, 2, FixedGrid.box(lo, hi, counts))
    coarse.save(tmp_path / "coarse.npz")
    with pytest.raises(ValueError, match=r"^grid: the DP grid is too coarse for the process noise"):
        DynamicProgrammingController(system, reward, horizon=2, value_function=tmp_path / "coarse.npz")


def test_stage_dependent_rewards_with_state_dependent_noise_match_the_dp_written_out():
    """With noise varying with x and u the online step takes another path than the constant-noise
    one of the robot (the windowed grid kernel, and J_1's GM part g_1^x apart from its grid part):
    with a different reward at every stage it must still use g_0 and g_0^u now, g_1^x in J_1 and
    the later stages in the backups. Against the DP written out here, for round and correlated beliefs."""
    system = _state_noise_system()
    covs = [np.diag([0.5, 0.8]), np.array([[0.4, 0.1], [0.1, 0.3]])]
    stages = [([1.0, -0.4], [[1.0, 0.0], [0.0, 0.5]], covs, [0.1, 0.0, -0.05, 0.02, -0.1]),
              ([0.7, 0.5], [[-0.5, 0.3], [1.5, -0.2]], covs[::-1], [-0.2, 0.05, 0.0, 0.1, 0.03]),
              ([1.3, -0.2], [[0.5, -0.5], [-1.0, 0.0]], covs, [0.0, -0.04, 0.06, 0.0, -0.02])]
    terminal = ([0.9], [[0.8, 0.4]], [np.diag([0.6, 0.4])])
    reward = Reward([StageReward(MixtureFunction(gm_weights=w, gm_means=m, gm_covs=c), input_table=t)
                     for w, m, c, t in stages],
                    terminal=MixtureFunction(gm_weights=terminal[0], gm_means=terminal[1], gm_covs=terminal[2]))
    axis = np.linspace(-3.0, 3.0, 21)
    dp = DynamicProgrammingController(system, reward, horizon=3, grid=FixedGrid.box([-3.0, -3.0], [3.0, 3.0], [21, 21]))
    assert not system.has_constant_noise and system.has_diagonal_noise
    by_hand = _dp_by_hand(_state_noise_a, _state_noise_q, system.inputs,
                          [tuple(np.asarray(v, dtype=float) for v in st) for st in stages],
                          tuple(np.asarray(v, dtype=float) for v in terminal), [axis, axis], 3)
    for mean, cov in (([0.4, 0.2], system.measurement_noise), ([-0.8, 0.6], system.measurement_noise),
                      ([1.2, -0.3], np.array([[0.05, 0.02], [0.02, 0.03]]))):
        want, mass, _ = by_hand(np.array(mean), cov)
        got, got_mass = dp.input_values(0, GaussianMixture.gaussian(mean, cov))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(got_mass, mass, rtol=1e-10)


def test_a_prediction_that_leaves_the_grid_is_told_from_a_coarse_grid(dp4):
    # the belief is inside the robot grid (x <= 10), but heading out: its prediction's mass in
    # the grid's box is itself below 0.9, and the grid's quadrature agrees with it
    dp4.reset(0)
    d = dp4.step(0, np.array([9.9, 0.8]))
    assert d.fell_back and d.fallback_reason.startswith("the prediction leaves the DP grid: "), d.fallback_reason
    grid_mass, in_box = (float(v) for v in re.findall(r"(\d\.\d+)", d.fallback_reason)[:2])
    assert abs(grid_mass - in_box) < 0.05 and grid_mass < 0.9


def _shrinking_noise_system():
    # q_k = 0.1 * 0.5^k: at k = 5 the noise std is 0.056, a third of a grid spaced for k = 0
    return System(dynamics=lambda x, u, k: x + u, state_dim=1, inputs=[-0.5, 0.0, 0.5],
                  process_noise=lambda x, u, k: 0.1 * 0.5 ** k, measurement_noise=[[0.05]],
                  time_variant=True, region=([-4.0], [4.0]))


def _exact_open_loop_best(m, P, k, reward_mean, reward_var, weight, table, horizon=3):
    # linear-Gaussian: x_n ~ N(m + sum u, P + sum q), E{w N(x; c, s)} = w N(mean; c, s + var)
    import itertools
    U = np.array([-0.5, 0.0, 0.5])
    best = -np.inf
    for seq in itertools.product(range(3), repeat=horizon):
        mean, var, total = m, P, 0.0
        for n, i in enumerate(seq):
            total += weight * np.exp(-0.5 * (mean - reward_mean) ** 2 / (reward_var + var)) / np.sqrt(
                2 * np.pi * (reward_var + var)) + table[i]
            mean, var = mean + U[i], var + 0.1 * 0.5 ** (k + n)
        total += weight * np.exp(-0.5 * (mean - reward_mean) ** 2 / (reward_var + var)) / np.sqrt(
            2 * np.pi * (reward_var + var))
        best = max(best, total)
    return best


def test_a_time_variant_grid_too_coarse_for_later_noise_falls_back_or_is_refused(tmp_path):
    system = _shrinking_noise_system()
    table = -0.4 * np.array([-0.5, 0.0, 0.5]) ** 2
    reward = Reward(StageReward(MixtureFunction(gm_weights=[3.0], gm_means=[[1.0]], gm_covs=[[[0.5]]]), table))
    dp = DynamicProgrammingController(system, reward, horizon=3)
    # the default grid is spaced for the narrowest noise the first plan integrates against the
    # grid with (k = 1 for N = 3: the plan's times 0 and 1), not k = 0's
    assert dp.grid.spacing[0] <= 1.2 * np.sqrt(0.1 * 0.5) + 1e-12
    dp.reset(0)
    for k in (0, 2):                       # its noise is resolved: the DP decides
        assert not dp.step(k, np.array([0.35])).fell_back
    # at k = 3 the plan integrates against the grid at k = 4, spaced 3.4 noise std there: before,
    # the DP's values there were 40 % too high (8.17 against a closed-loop reference of 5.84 at
    # k = 4) and it did not fall back; now the tree search answers, whose value is this linear
    # system's exact open-loop optimum up to the 5-point placement's error from its second step on
    d = dp.step(3, np.array([0.35]))
    assert d.fell_back and "too coarse for the process noise at k = 4" in d.fallback_reason
    exact = _exact_open_loop_best(0.35, 0.05, 3, 1.0, 0.5, 3.0, table)
    assert d.predicted_value == pytest.approx(exact, rel=3e-3)
    # a start time whose plans fall back builds no value function (it would be for nothing)
    with pytest.raises(ValueError, match="no value function for start time 3"):
        dp.value_function_at(3)
    assert [p.name for p in dp.save_value_functions(tmp_path / "vf")] == [
        "value_function_k0.npz", "value_function_k2.npz"]
    # a grid too coarse for the first plan is refused when the controller is made
    with pytest.raises(ValueError, match=r"grid: .*too coarse for the process noise at k = 1"):
        DynamicProgrammingController(system, reward, horizon=3, grid=FixedGrid.box([-4.0], [4.0], [12]))


# ------------------------------------------- memory and cost with state-dependent noise (3-D review)
def test_kernels_taken_in_blocks_give_the_same_numbers(monkeypatch):
    """Above BLOCK_ENTRIES the pairwise kernels are summed block by block over the grid or the
    mixture (a 3-D grid had asked numpy for 40 GiB); forced into blocks of a few entries, the
    online step and the build must not change."""
    from nmpc_compare import kernels

    system = _state_noise_system()
    reward = Reward(MixtureFunction(gm_weights=[2.0, -0.5], gm_means=[[1.5, 0.0], [0.0, 0.0]],
                                    gm_covs=[np.diag([0.4, 1.0]), np.diag([0.3, 0.3])]),
                    terminal=MixtureFunction(gm_weights=[1.0], gm_means=[[1.0, 0.0]], gm_covs=[np.eye(2)],
                                             dm_weights=[0.3, -0.2], dm_points=[[0.5, 0.0], [1.5, 0.5]]))
    grid = FixedGrid.box([-3.0, -3.0], [3.0, 3.0], [25, 25])
    tv, tv_reward, tv_grid = tv_noise_integrator(0.3)
    beliefs_2d = [GaussianMixture.gaussian(y, system.measurement_noise) for y in ([0.3, -0.2], [1.2, 0.4])]

    def compute():
        dp = DynamicProgrammingController(system, reward, horizon=3, grid=grid)
        tv_dp = DynamicProgrammingController(tv, tv_reward, horizon=4, grid=tv_grid)   # no transition matrix
        shared = kernels.SharedCovarianceKernel(grid.points, np.ones((grid.n_points, 2)), np.diag([0.1, 0.2]))
        return ([dp.input_values(0, b) for b in beliefs_2d], dp.value_function.J(1).dm_weights,
                tv_dp.value_function_at(2).J(1).dm_weights, tv_dp.input_values(2, GaussianMixture.gaussian([0.4], [[0.1]])),
                shared(np.random.default_rng(0).normal(size=(7, 30, 2))))

    whole = compute()
    calls = []
    original = kernels.blocks
    monkeypatch.setattr(kernels, "BLOCK_ENTRIES", 64)
    monkeypatch.setattr(kernels, "blocks", lambda *a: calls.append(original(*a)) or calls[-1])
    blocked = compute()
    assert max(len(c) for c in calls) > 100            # the blocks were taken
    for a, b in zip(np.concatenate([np.ravel(x) for x in _flat(whole)]),
                    np.concatenate([np.ravel(x) for x in _flat(blocked)])):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-300)


def _flat(value):
    if isinstance(value, (list, tuple)):
        return [y for x in value for y in _flat(x)]
    return [np.asarray(value, dtype=float)]


def _unicycle(region=([-1.0, -1.0, -1.0], [4.0, 3.0, 1.5])):
    return System(dynamics=lambda x, u: ca.vertcat(x[0] + u[0] * ca.cos(x[2]), x[1] + u[0] * ca.sin(x[2]),
                                                   x[2] + u[1]), state_dim=3,
                  inputs=[[0.0, 0.0], [0.5, 0.0], [0.5, 0.4], [0.5, -0.4], [1.0, 0.0]],
                  process_noise=lambda x, u: ca.diag(ca.vertcat(0.002 + 0.02 * u[0] ** 2, 0.002 + 0.02 * u[0] ** 2, 0.001)),
                  measurement_noise=np.eye(3) * 0.04, region=region)


def _correlated(system):
    """The same model with a small correlation in its state-dependent noise: no factorisation."""
    return System(dynamics=system.dynamics, state_dim=3, inputs=system.inputs, measurement_noise=system.measurement_noise,
                  region=system.region,
                  process_noise=lambda x, u: ca.vertcat(ca.horzcat(0.002 + 0.02 * u[0] ** 2, 0.0005, 0),
                                                        ca.horzcat(0.0005, 0.002 + 0.02 * u[0] ** 2, 0),
                                                        ca.horzcat(0, 0, 0.001)))


def test_a_dp_too_costly_for_state_dependent_noise_is_refused_before_it_is_built(monkeypatch):
    system = _correlated(_unicycle())
    assert not system.has_diagonal_noise
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[3.0, 2.0, 0.0]], gm_covs=[np.eye(3)]))
    built = []
    monkeypatch.setattr(dp_module, "build_value_function", lambda *a, **k: built.append(1))
    # the default grid of this region has millions of points: 5 x 125 x G kernels a step
    with pytest.raises(ValueError, match=r"^grid: with process noise that varies .* each DP step evaluates "
                                         r"\|U\| x L x G = 5 x 5\^3 x \d+ = .* Gaussian kernels \(about \d+ s\), more "
                                         r"than MAX_ONLINE_KERNELS = 1e\+08 pairwise kernels' worth; pass a coarser grid="):
        DynamicProgrammingController(system, reward, horizon=2)
    # 60 x 50 x 40 points (spaced 1.8-2.3 noise std): the online step passes (7.5e7), the build
    # does not: 2 x 5 x 120000^2 = 1.4e11
    box = ([-1.0, -1.0, -1.0], [4.0, 3.0, 1.5], [60, 50, 40])
    with pytest.raises(ValueError, match=r"^grid: .* the DP build evaluates \(N - 2\) x \|U\| x G x G = "
                                         r"2 x 5 x 120000 x 120000 = 1.4e\+11 .* MAX_BUILD_KERNELS"):
        DynamicProgrammingController(system, reward, horizon=4, grid=box)
    assert not built
    # what the counts say: fewer points per axis shrink L
    online, build = dp_module.dp_kernel_counts(system, FixedGrid.box([0, 0, 0], [1, 1, 1], [10, 10, 10]), 3, 3)
    assert online == 5 * 27 * 1000 and build == 5 * 1000 ** 2
    assert dp_module.dp_kernel_counts(SYSTEM, default_grid_of(SYSTEM), 4, 5) == (0, 0)    # constant noise
    # diagonal noise: each kernel covers its window W of the grid, each point at WINDOWED_COST
    # of a pairwise kernel; the counts and the message say so
    diagonal = _unicycle()
    online, build = dp_module.dp_kernel_counts(diagonal, FixedGrid.box(*box), 4, 5)
    W = online // (5 * 125)
    assert online == 5 * 125 * W and build == 2 * 5 * 120000 * W and W < 120000 / 4
    monkeypatch.setattr(dp_module, "MAX_BUILD_KERNELS", build * dp_module.WINDOWED_COST / 2)
    with pytest.raises(ValueError, match=rf"\(N - 2\) x \|U\| x G x W = 2 x 5 x 120000 x {W} = .* grid points in "
                                         rf"kernel windows \(W = {W} on average"):
        DynamicProgrammingController(diagonal, reward, horizon=4, grid=box)
    monkeypatch.setattr(dp_module, "MAX_BUILD_KERNELS", build * dp_module.WINDOWED_COST * 2)   # now within it

    class Built(Exception):
        pass

    def reached(*a, **k):
        raise Built
    monkeypatch.setattr(dp_module, "build_value_function", reached)
    with pytest.raises(Built):                      # past the refusal, on to the build
        DynamicProgrammingController(diagonal, reward, horizon=4, grid=box)
    # a grid given by its points and weights only (no lower/upper): the same counts (a review
    # found a TypeError there)
    g = FixedGrid.box(*box)
    bare = FixedGrid(g.points, g.weights)
    assert dp_module.dp_kernel_counts(diagonal, bare, 4, 5) == (online, build)


def test_supplied_time_variant_value_functions_are_not_refused_for_builds_they_spare(tmp_path, monkeypatch):
    """Built offline and supplied, value functions too costly to build in the controller are
    accepted; a start time not supplied is refused when it is reached, saying so."""
    system = System(dynamics=lambda x, u, k: x + u + 0.01 * k, state_dim=1, inputs=[-0.5, 0.0, 0.5],
                    process_noise=lambda x, u, k: 0.04 + 0.01 * x[0] ** 2, measurement_noise=[[0.05]],
                    time_variant=True, region=([-3.0], [3.0]))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.0]], gm_covs=[[[0.3]]]))
    grid = FixedGrid.box([-3.0], [3.0], [61])
    for k in range(3):
        build_value_function(system, reward, 4, grid, k0=k).save(tmp_path / f"value_function_k{k}.npz")
    online, build = dp_module.dp_kernel_counts(system, grid, 4, 5)
    # as for a grid too large to build (its window points cost WINDOWED_COST each)
    monkeypatch.setattr(dp_module, "MAX_BUILD_KERNELS", build * dp_module.WINDOWED_COST / 2)
    with pytest.raises(ValueError, match="MAX_BUILD_KERNELS"):
        DynamicProgrammingController(system, reward, horizon=4, grid=grid)
    dp = DynamicProgrammingController(system, reward, horizon=4, grid=grid, value_function=str(tmp_path))
    dp.reset(0)
    for k in range(3):
        assert not dp.step(k, np.array([0.2])).fell_back
    with pytest.raises(ValueError, match=r"^k: no value function of start time 3 was supplied, and building it "
                                         r"here is refused: grid: .*MAX_BUILD_KERNELS"):
        dp.step(3, np.array([0.2]))


def test_diagonal_varying_noise_takes_the_windowed_grid_kernel_and_agrees_with_the_general_one(monkeypatch):
    """Noise that varies with x and u but is diagonal factorises over a tensor grid: the build's
    backups and the online step sum each kernel over its window only. They must equal the
    general pairwise sums (as they were before) to rounding."""
    system = _state_noise_system()                       # diagonal Q(x, u)
    assert system.has_diagonal_noise and not system.has_constant_noise
    reward = Reward(MixtureFunction(gm_weights=[2.0, -0.5], gm_means=[[1.5, 0.0], [0.0, 0.0]],
                                    gm_covs=[np.diag([0.4, 1.0]), np.diag([0.3, 0.3])]))
    grid = FixedGrid.box([-3.0, -3.0], [3.0, 3.0], [33, 33])     # 5 G^2 > MAX_TRANSITION_ENTRIES: no matrix
    beliefs_2d = [GaussianMixture.gaussian(y, system.measurement_noise) for y in ([0.3, -0.2], [1.2, 0.4], [-1.0, 0.8])]
    two = GaussianMixture([0.4, 0.6], [[0.0, 0.0], [0.8, -0.3]], [system.measurement_noise] * 2)
    calls = []
    original = dp_module._diagonal_grid_kernel
    monkeypatch.setattr(dp_module, "_diagonal_grid_kernel", lambda *a: calls.append(1) or original(*a))
    fast = DynamicProgrammingController(system, reward, horizon=4, grid=grid)
    fast_values = [fast.input_values(0, b) for b in beliefs_2d + [two]]
    assert len(calls) >= 3                                   # two backups and the online step
    X = np.array([[0.3, -0.2], [1.2, 0.4], [-1.0, 0.8], [2.5, -2.5]])
    before = len(calls)
    fast_q = [fast.state_values(X, n) for n in (0, 1, 2)]    # the value-function figure's
    assert len(calls) == before + 3                          # windowed too (a figure took 41 s)
    monkeypatch.setattr(dp_module, "_diagonal_grid_kernel", lambda *a: None)
    general = DynamicProgrammingController(system, reward, horizon=4, grid=grid)
    for n in (1, 2, 3):
        np.testing.assert_allclose(fast.value_function.J(n).dm_weights, general.value_function.J(n).dm_weights,
                                   rtol=1e-10, atol=1e-15)
    for b, (v, mass) in zip(beliefs_2d + [two], fast_values):
        v_gen, mass_gen = general.input_values(0, b)
        np.testing.assert_allclose(v, v_gen, rtol=1e-10)
        np.testing.assert_allclose(mass, mass_gen, rtol=1e-10)
    for n, q in zip((0, 1, 2), fast_q):
        np.testing.assert_allclose(q, general.state_values(X, n), rtol=1e-10, atol=1e-13)
    # correlated noise has no such factorisation: the general sums
    corr = System(dynamics=system.dynamics, state_dim=2, inputs=system.inputs, measurement_noise=system.measurement_noise,
                  process_noise=lambda x, u: ca.vertcat(ca.horzcat(0.05 + 0.01 * x[0] ** 2, 0.01),
                                                        ca.horzcat(0.01, 0.05)))
    assert not corr.has_diagonal_noise
    assert dp_module.dp_kernel_counts(corr, grid, 4, 5)[0] == 5 * 25 * grid.n_points


def test_the_windowed_kernel_makes_the_cost_of_a_3d_varying_noise_dp_acceptable():
    """The review's unicycle case: 35 x 25 x 32 points, horizon 3, state-dependent diagonal noise.
    Pairwise, its build was 5 x 28000^2 kernels (87 GiB asked of numpy, then 6 min in blocks);
    windowed, each kernel sums over its window of the grid."""
    system = _unicycle()
    grid = FixedGrid.box([-0.5, -0.5, -1.0], [3.7, 2.5, 1.2], [35, 25, 32])
    online, build = dp_module.dp_kernel_counts(system, grid, 3, 5)
    assert build < 5 * grid.n_points ** 2 / 5 and online < 5 * 125 * grid.n_points


def test_the_cost_of_a_later_start_time_is_counted_with_its_own_noise():
    """Noise that grows with k: the window of start time 30 is wider than that of start time 0
    (a review found every start time checked with k = 0's noise)."""
    system = System(dynamics=lambda x, u, k: x + u, state_dim=1, inputs=[-0.5, 0.0, 0.5], measurement_noise=[[0.05]],
                    process_noise=lambda x, u, k: 0.01 * (1.0 + 0.3 * k) ** 2, time_variant=True)
    grid = FixedGrid.box([-10.0], [10.0], [2001])
    early = dp_module.dp_kernel_counts(system, grid, 4, 5, k0=0)
    late = dp_module.dp_kernel_counts(system, grid, 4, 5, k0=30)
    # the window grows with the std, 0.1 (1 + 0.3 k) at the plan's costliest time: 10.6 / 1.6
    assert 5 * early[0] < late[0] < 8 * early[0]


def test_the_moment_matched_placement_predicts_a_mixture_belief_as_its_moment_matched_gaussian(dp4):
    """placement="moment-matched" in the DP's online step: for a two-component belief, V(u) is
    E{g_0} under the mixture itself plus the prediction part of its moment-matched Gaussian,
    i.e. the default controller's V(u) for that Gaussian shifted by the difference of E{g_0}
    under the two (computed by hand); the grid masses are that Gaussian's. (A review: the DP
    with the rule had no test.)"""
    from tests.hybrid_reference import reference_expectation, reference_moments
    mm = DynamicProgrammingController(SYSTEM, REWARD, horizon=4, placement="moment-matched",
                                      value_function=dp4.value_function_at(0))
    w, m = [0.4, 0.6], [np.array([2.0, 0.2]), np.array([3.0, -0.1])]
    c = [SYSTEM.measurement_noise, 0.5 * SYSTEM.measurement_noise]
    mixture = GaussianMixture(w, m, c)
    mean, cov = reference_moments((w, m, c))
    terms = list(zip(robot_wall_reward().stage(0).state.gm_weights, robot_wall_reward().stage(0).state.gm_means,
                     robot_wall_reward().stage(0).state.gm_covs))
    shift = reference_expectation((w, m, c), terms) - reference_expectation(([1.0], [mean], [cov]), terms)
    got, got_mass = mm.input_values(0, mixture)
    want, want_mass = dp4.input_values(0, GaussianMixture.gaussian(mean, cov))
    np.testing.assert_allclose(got, want + shift, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got_mass, want_mass, rtol=1e-12)
    default, _ = dp4.input_values(0, mixture)
    assert np.max(np.abs(default - got)) > 1e-6           # the default samples the mixture instead


def test_the_grid_setting_takes_numbers_for_a_scalar_state_and_its_refusals_name_it():
    """A new user wrote grid=(0.0, 6.0, 50) for a scalar state: 'lower must have 1 dimension(s)'."""
    scalar = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-0.5, 0.0, 0.5], process_noise=[[0.05]],
                    measurement_noise=[[0.05]], region=([0.0], [6.0]))
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[3.0]], gm_covs=[[[0.5]]]))
    dp = DynamicProgrammingController(scalar, reward, horizon=2, grid=(0.0, 6.0, 50))
    np.testing.assert_array_equal(dp.grid.points[:, 0], np.linspace(0.0, 6.0, 50))
    robot = robot_wall_system()
    one_count = DynamicProgrammingController(robot, robot_wall_reward(), horizon=2, grid=([0.0, -1.5], [7.0, 1.5], 30))
    assert [a.size for a in one_count.grid.axes] == [30, 30]
    for bad, said in (((6.0, 0.0, 50), "upper must exceed lower"), (([0.0], [6.0], [0]), "counts must be 1 positive")):
        with pytest.raises(ValueError, match=rf"^grid: {said}.* e\.g\. \(0\.0, 6\.0, 50\) for this state of dimension 1"):
            DynamicProgrammingController(scalar, reward, horizon=2, grid=bad)
    with pytest.raises(ValueError, match=r"^grid: lower must have 1 dimension\(s\).*dimension 2; got \(0.0, 7.0, 21\)\)$"):
        DynamicProgrammingController(robot, robot_wall_reward(), horizon=2, grid=(0.0, 7.0, 21))


def test_the_default_grid_is_spaced_for_correlated_noise_across_its_diagonals():
    """A review: spaced by sqrt(diag Q) alone, a grid aliases a correlated kernel across its
    diagonals (correlation 0.9: grid mass 1.04-1.07, inside the 0.9-1.1 window, so no fallback,
    values 7 % too high and some decisions changed). The default grid's values must agree with
    a grid fine enough for the narrowest direction (0.8 of its std, 0.063), the uncorrelated
    robot's grid stay as it was."""
    Q = 0.04 * np.array([[1.0, 0.9], [0.9, 1.0]])
    system = System(dynamics=lambda x, u: ca.vertcat(x[0] + u, x[1]), state_dim=2, inputs=[-0.2, 0.0, 0.2],
                    process_noise=Q, measurement_noise=0.04 * np.eye(2), region=([-2.0, -2.0], [2.0, 2.0]))
    reward = Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.5, 0.5]],
                                                gm_covs=[np.diag([0.1, 0.1])])))
    grid = default_grid_of(system)
    assert grid.aliasing(Q, n_probe=500) < 1e-4          # 0.115 spaced by sqrt(diag Q)
    fine = DynamicProgrammingController(system, reward, horizon=3, grid=FixedGrid.box([-2, -2], [2, 2], [81, 81]))
    dp = DynamicProgrammingController(system, reward, horizon=3)
    rng = np.random.default_rng(2)
    for y in rng.uniform(-0.8, 0.8, size=(6, 2)):
        belief = GaussianMixture.gaussian(y, system.measurement_noise)
        got, mass = dp.input_values(0, belief)
        want, _ = fine.input_values(0, belief)
        assert np.all(np.abs(mass - 1.0) < 1e-3), mass
        np.testing.assert_allclose(got, want, rtol=2e-3)
    # too many points: the refusal says why the grid is that fine
    wide = System(dynamics=lambda x, u: ca.vertcat(x[0] + u, x[1]), state_dim=2, inputs=[-0.2, 0.0, 0.2],
                  process_noise=0.04 * np.array([[1.0, 0.999], [0.999, 1.0]]), measurement_noise=0.04 * np.eye(2),
                  region=([-20.0, -20.0], [20.0, 20.0]))
    with pytest.raises(ValueError, match=r"spaced 1.2 process-noise std per axis \(narrowed for its correlated "
                                         r"noise\), would have \[5272, 5272\]"):
        default_grid_of(wide)
    # uncorrelated noise: 1.2 std per axis as before, by hand (the robot: std 0.5 and 0.05)
    lo, hi = SYSTEM.region
    want = np.ceil((hi - lo) / (1.2 * np.sqrt(np.diag(SYSTEM.process_noise)))).astype(int) + 1
    assert np.allclose(default_grid_of(SYSTEM).spacing, (hi - lo) / (want - 1))
