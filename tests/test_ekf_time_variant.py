"""EKF-linearised NMPC with a TimeVariantReward: the plan's numbers are solver parameters, filled
from plan_reward(k) at each step. On a 1-D linear-Gaussian system the EKF prediction is the
Kalman prediction, so the objective is written out by hand here; choices are checked against
the exhaustive argmax of the plan's values, and against what the time-0 plan would choose."""

import itertools

import numpy as np
import pytest

from nmpc_compare import GaussianMixture, MixtureFunction, Reward, StageReward, System, TimeVariantReward
from baselines.ekf_nmpc import EKFBonminNMPC, EKFIpoptNMPC, ekf_objective, ekf_sequence_values

U = (-1.0, 0.0, 1.0)
Q = 0.3 ** 2                              # process noise variance
S2 = 1.0                                  # the stage reward peak's variance
T2 = 0.5                                  # the terminal reward peak's variance
TERMINAL_WEIGHT = 2.0
TABLE = np.array([-0.02, 0.0, -0.03])     # g^u over U (not affine: ekf-bonmin goes one-hot)
N = 3
CONTROLLERS = {"ekf-ipopt": EKFIpoptNMPC, "ekf-bonmin": EKFBonminNMPC}


def reference(k: int) -> float:
    """The reference the reward peaks at: 0 until k = 5, then 3."""
    return 0.0 if k < 5 else 3.0


def integrator(q: float = Q):
    return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=list(U), process_noise=[[q]],
                  measurement_noise=[[0.2 ** 2]], name="integrator")


def peak(r: float, weight: float = 1.0, var: float = S2) -> MixtureFunction:
    return MixtureFunction(gm_weights=[weight], gm_means=[[r]], gm_covs=[[[var]]])


def tracking(table=TABLE):
    """Stage reward peak(r_k) + table; terminal 2 N(x; r_k, 0.5) (differs from the stage's)."""
    return TimeVariantReward(lambda k: StageReward(peak(reference(k)), input_table=table),
                             terminal=lambda k: peak(reference(k), TERMINAL_WEIGHT, T2))


def npdf(x, m, v):
    return np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2.0 * np.pi * v)


def kalman_value(k: int, m0: float, p0: float, seq, tables=None) -> float:
    """sum_n (E g_{k+n}^x(x_n) + g_{k+n}^u(u_n)) + E g_{k+N}(x_N) for x' = x + u + w, x_0 ~ N(m0, p0):
    m_{n+1} = m_n + u_n, p_{n+1} = p_n + q, and E N(x; r, s) = N(m; r, p + s) under N(m, p).
    ``tables(k)``: g^u of time k (TABLE by default)."""
    tables = tables or (lambda k: TABLE)
    m, p = m0, p0
    v = npdf(m, reference(k), p + S2)
    for n, i in enumerate(seq):
        m, p = m + U[i], p + Q
        v += tables(k + n)[i]
        v += npdf(m, reference(k + n + 1), p + S2) if n + 1 < len(seq) else \
            TERMINAL_WEIGHT * npdf(m, reference(k + n + 1), p + T2)
    return v


def best_first_input(values: np.ndarray) -> int:
    return int(np.unravel_index(np.argmax(values), values.shape)[0])


def first_input_margin(values: np.ndarray) -> float:
    """How much the best first input's best sequence beats every other first input's."""
    per_first = np.sort(values.reshape(values.shape[0], -1).max(axis=1))
    return float(per_first[-1] - per_first[-2])


# ------------------------------------------------------------------ (1) the objective
@pytest.mark.parametrize("k", [0, 3, 4, 5, 8])
def test_the_objective_at_time_k_is_the_kalman_value_of_the_plan_at_k(k):
    sysm, rew = integrator(), tracking()
    m0, p0 = 0.4, 0.05
    values = ekf_sequence_values(sysm, rew, [m0], [[p0]], k, N)
    ctrls = [EKFIpoptNMPC(sysm, rew, horizon=N), EKFBonminNMPC(sysm, rew, horizon=N)]
    assert ctrls[1].formulation == "one-hot"
    for seq in itertools.product(range(3), repeat=N):
        want = kalman_value(k, m0, p0, seq)
        got = ekf_objective(sysm, rew, [m0], [[p0]], k, np.array(seq))
        assert got == pytest.approx(want, rel=1e-12, abs=1e-14)
        assert got == ekf_objective(sysm, rew.at(k, N), [m0], [[p0]], k, np.array(seq))
        assert values[seq] == pytest.approx(want, rel=1e-12, abs=1e-14)
        for c in ctrls:                 # the CasADi objective with theta of plan_reward(k)
            assert c.objective(k, [m0], [[p0]], seq) == pytest.approx(want, rel=1e-10, abs=1e-12), type(c).__name__
    # the plan at k is not the one at 0 (else the comparison would prove nothing)
    if k >= 3:
        assert np.max(np.abs(values - ekf_sequence_values(sysm, rew, [m0], [[p0]], 0, N))) > 0.05


# ------------------------------------------------------------------ (2) the choices
# ref jumps at k = 5: the plans at 3 and 4 see it inside the horizon, the one at 6 lies after it
CHOICE_CASES = [(0, 0.0), (3, 0.0), (4, 0.5), (6, 0.0), (6, 1.5), (7, 4.0)]


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_choices_at_time_k_are_the_exhaustive_argmax_of_the_plan_at_k(name):
    sysm, rew = integrator(), tracking()
    ctrl = CONTROLLERS[name](sysm, rew, horizon=N)
    P = [[0.04]]
    differs = 0
    for k, m in CHOICE_CASES:
        values = ekf_sequence_values(sysm, ctrl.plan_reward(k), [m], P, k, N)
        assert first_input_margin(values) > 1e-3, (k, m)       # a clear optimum to find
        ctrl.reset(0)                   # each case from the cold start (the cases are not a run)
        choice = ctrl._decide(k, GaussianMixture.gaussian([m], P))
        assert not choice.fell_back, choice.fallback_reason
        assert choice.input_index == best_first_input(values), (k, m)
        assert choice.predicted_value == pytest.approx(values.max(), rel=1e-9)
        differs += best_first_input(ekf_sequence_values(sysm, rew, [m], P, 0, N)) != choice.input_index
    assert differs >= 2                 # the time-0 plan would have chosen otherwise


@pytest.mark.parametrize("name, options", [("ekf-ipopt", {"ipopt.max_iter": 1}),
                                           ("ekf-bonmin", {"bonmin.node_limit": 0})])
def test_a_failed_solve_falls_back_to_the_exhaustive_search_of_the_plan_at_k(name, options):
    sysm, rew = integrator(), tracking()
    ctrl = CONTROLLERS[name](sysm, rew, horizon=N, solver_options=options)
    P = [[0.04]]
    for k in (3, 6):
        values = ekf_sequence_values(sysm, ctrl.plan_reward(k), [0.0], P, k, N)
        choice = ctrl._decide(k, GaussianMixture.gaussian([0.0], P))
        assert choice.fell_back and "exhaustive" in choice.fallback_reason
        assert choice.input_index == best_first_input(values) == 2           # toward the new reference
        assert choice.predicted_value == pytest.approx(values.max(), rel=1e-12)
        assert best_first_input(ekf_sequence_values(sysm, rew, [0.0], P, 0, N)) == 1   # time 0's: stay


# ------------------------------------------------------------------ (3) built once
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_the_solver_is_built_once_and_each_step_plans_with_the_reward_of_its_time(name):
    sysm, rew = integrator(), tracking()
    cls = CONTROLLERS[name]
    before = cls.total_solver_constructions
    # the objective is not concave: the warm start alone stays at (0, 0, 0) at k = 2, where the
    # plan sees the new reference at its terminal; the extra starts (constant sequences) find it
    ctrl = cls(sysm, rew, horizon=N, starts=4)
    beliefs = {}
    update = ctrl.estimator.update

    def recording(k, y):
        beliefs[k] = update(k, y)
        return beliefs[k]

    ctrl.estimator.update = recording
    ctrl.reset(0)
    x, chosen = 0.0, []
    for k in range(9):
        d = ctrl.step(k, [x])
        assert d.diagnostics["solver_constructions"] == 1 and not d.fell_back, (k, d.fallback_reason)
        m, P = beliefs[k].mean(), beliefs[k].cov()
        values = ekf_sequence_values(sysm, ctrl.plan_reward(k), m, P, k, N)
        assert d.predicted_value == pytest.approx(values[tuple(d.diagnostics["sequence"])], rel=1e-9), k
        assert d.input_index == best_first_input(values), k
        assert d.predicted_value == pytest.approx(values.max(), rel=1e-9)
        chosen.append(d.input_index)
        x += U[d.input_index]
    assert ctrl.solver_constructions == 1 and cls.total_solver_constructions == before + 1
    assert chosen[:2] == [1, 1] and 2 in chosen[2:5] and x == 3.0   # holds, then climbs to the new reference


# ------------------------------------------------------------------ (4) a constant one
@pytest.mark.parametrize("table", [TABLE, None], ids=["table", "no-table"])
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_a_time_variant_reward_that_does_not_vary_decides_as_the_plain_reward(name, table):
    sysm = integrator()
    stage = StageReward(peak(0.5), input_table=table)
    plain = CONTROLLERS[name](sysm, Reward(stage), horizon=N)
    tv = CONTROLLERS[name](sysm, TimeVariantReward(lambda k: stage), horizon=N)
    if name == "ekf-bonmin":            # no table: the index formulation in both; a table: one-hot
        assert plain.formulation == tv.formulation == ("one-hot" if table is not None else "index")
    rng = np.random.default_rng(4)
    for k in (0, 2, 6):
        m, P = [rng.uniform(-2.0, 2.0)], [[rng.uniform(0.01, 0.3)]]
        a = plain._decide(k, GaussianMixture.gaussian(m, P))
        b = tv._decide(k, GaussianMixture.gaussian(m, P))
        assert a.input_index == b.input_index and not a.fell_back and not b.fell_back
        assert b.predicted_value == pytest.approx(a.predicted_value, abs=1e-6)
        for seq in [(0, 1, 2), (2, 2, 0)]:
            assert tv.objective(k, m, P, seq) == pytest.approx(plain.objective(k, m, P, seq), abs=1e-12)
        if name == "ekf-ipopt":         # the interpolant of symbolic tables is the numeric one
            for _ in range(5):
                u = rng.uniform(-1.0, 1.0, size=N)
                assert tv.relaxed_objective(k, m, P, u) == pytest.approx(plain.relaxed_objective(k, m, P, u),
                                                                         abs=1e-12)


# ------------------------------------------------------------------ (5) tables over k
WIDE = 25.0                               # a wide state peak: the tables decide


def varying_table(k: int) -> np.ndarray:
    """Affine until k = 5, favouring u = -1; then not affine, favouring u = +1."""
    return np.array([0.1, 0.0, -0.1]) if k < 5 else np.array([-0.1, -0.2, 0.1])


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_an_input_table_that_varies_with_k_is_honoured(name):
    sysm = integrator()
    rew = TimeVariantReward(lambda k: StageReward(peak(0.0, var=WIDE), input_table=varying_table(k)),
                            terminal=lambda k: peak(0.0, TERMINAL_WEIGHT, WIDE))
    ctrl = CONTROLLERS[name](sysm, rew, horizon=N)
    if name == "ekf-bonmin":    # time 0's table is affine, but later ones need not be: one-hot
        assert ctrl.formulation == "one-hot"
    P = [[0.04]]
    chosen = []
    for k, m in [(0, 0.0), (3, 0.5), (4, -0.5), (5, 0.0), (6, 1.0)]:
        values = ekf_sequence_values(sysm, ctrl.plan_reward(k), [m], P, k, N)
        for seq in [(1, 1, 1), (2, 1, 0), (0, 2, 2)]:     # the tables of k … k + N - 1, by hand
            x = m + np.cumsum([0.0] + [U[i] for i in seq])
            want = sum(npdf(x[n], 0.0, 0.04 + n * Q + WIDE) for n in range(N)) + \
                sum(varying_table(k + n)[i] for n, i in enumerate(seq)) + \
                TERMINAL_WEIGHT * npdf(x[N], 0.0, 0.04 + N * Q + WIDE)
            assert values[seq] == pytest.approx(want, rel=1e-12)
            assert ctrl.objective(k, [m], P, seq) == pytest.approx(want, rel=1e-10)
        assert first_input_margin(values) > 1e-3, k
        ctrl.reset(0)      # no warm start: g^u is not concave, and the last plan's corner is a local optimum
        choice = ctrl._decide(k, GaussianMixture.gaussian([m], P))
        assert not choice.fell_back and choice.input_index == best_first_input(values), k
        assert choice.predicted_value == pytest.approx(values.max(), rel=1e-9)
        chosen.append(choice.input_index)
    assert chosen == [0, 0, 0, 2, 2]     # the table of time k, not time 0's (which favours -1)


def test_ekf_ipopt_refuses_a_vector_input_with_a_time_variant_input_table():
    sysm = System(dynamics=lambda x, u: x + u, state_dim=2, inputs=[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
                  process_noise=np.eye(2) * Q, measurement_noise=np.eye(2) * 0.04)
    g = MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)])
    rew = TimeVariantReward(lambda k: StageReward(g, input_table=np.zeros(3)))
    with pytest.raises(ValueError, match="reward: ekf-ipopt interpolates"):
        EKFIpoptNMPC(sysm, rew, horizon=2)
    EKFBonminNMPC(sysm, rew, horizon=2)      # one-hot takes it


# ------------------------------------------------------------------ (6) structure
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_a_time_with_another_structure_is_refused_when_a_plan_reaches_it(name):
    def stage(k):
        w = [1.0] if k < 4 else [1.0, 0.5]
        return StageReward(MixtureFunction(gm_weights=w, gm_means=[[0.0]] * len(w), gm_covs=[[[1.0]]] * len(w)),
                           input_table=TABLE)

    ctrl = CONTROLLERS[name](integrator(), TimeVariantReward(stage), horizon=N)   # times 0 … 3
    ctrl.reset(0)
    ctrl.step(0, [0.0])
    with pytest.raises(ValueError, match=r"time k = 4 \(.*2 GM.*structure of time 0"):
        ctrl.step(1, [0.0])                                                     # times 1 … 4
