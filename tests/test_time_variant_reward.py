"""Rewards that depend on the time k (TimeVariantReward): the plans, the controllers that use
them against values written out by hand, and a study that scores with them."""

import itertools

import numpy as np
import pytest

from nmpc_compare import (GaussianMixture, MixtureFunction, Reward, StageReward, System, TimeVariantReward,
                          make_controller)
from nmpc_compare.study import Study, UniformBox, run_study
from nmpc_compare.study.report import load_results
from nmpc_compare.study.figures import reward_figure

Q = 0.3 ** 2                              # process noise variance
S2 = 1.0                                  # the reward peak's variance
TABLE = np.array([-0.02, 0.0, -0.03])     # g^u over U = {-1, 0, 1}
N = 3


def reference(k: int) -> float:
    """The reference the reward peaks at: 0 until k = 5, then 3."""
    return 0.0 if k < 5 else 3.0


def integrator():
    return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-1.0, 0.0, 1.0], process_noise=[[Q]],
                  measurement_noise=[[0.2 ** 2]], name="integrator")


def peak(r: float) -> MixtureFunction:
    return MixtureFunction(gm_weights=[1.0], gm_means=[[r]], gm_covs=[[[S2]]])


def tracking():
    return TimeVariantReward(lambda k: StageReward(peak(reference(k)), input_table=TABLE))


def npdf(x, m, v):
    return np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2.0 * np.pi * v)


def exact_values(k: int, m0: float, p0: float, q: float = Q, horizon: int = N) -> np.ndarray:
    """E{sum_n g_{k+n}^x(x_{k+n}) + g_{k+n}^u(u_n) + g_{k+N}^x(x_{k+N})} for x' = x + u + w from
    N(m0, p0), every sequence of U^N (N = ``horizon``): the Kalman prediction and the Gaussian
    product, by hand."""
    U = (-1.0, 0.0, 1.0)
    out = np.zeros((3,) * horizon)
    for seq in itertools.product(range(3), repeat=horizon):
        m, p = m0, p0
        v = npdf(m, reference(k), p + S2)
        for n, i in enumerate(seq):
            m, p = m + U[i], p + q
            v += TABLE[i] + npdf(m, reference(k + n + 1), p + S2)
        out[seq] = v
    return out


# ------------------------------------------------------------------ the reward itself
def test_the_plan_at_k_has_the_stages_k_to_k_plus_n_and_the_terminal_of_k_plus_n():
    calls = []

    def stage(k):
        calls.append(k)
        return StageReward(peak(float(k)), input_table=TABLE * k)

    r = TimeVariantReward(stage, terminal=lambda k: peak(-float(k)))
    plan = r.at(4, 3)
    assert isinstance(plan, Reward) and plan.is_stage_dependent
    assert [float(plan.stage(n).state.gm_means[0, 0]) for n in range(3)] == [4.0, 5.0, 6.0]
    np.testing.assert_array_equal(plan.stage(2).input_table, TABLE * 6)
    assert float(plan.terminal.gm_means[0, 0]) == -7.0
    # without a terminal function: the state part of stage(k + N)
    plain = TimeVariantReward(stage).at(4, 3)
    assert float(plain.terminal.gm_means[0, 0]) == 7.0
    # each time is evaluated once and kept
    before = len(calls)
    r.at(4, 3), r.at(5, 2), r.stage_at(6)
    assert len(calls) == before
    assert r.at(4, 3) is plan and Reward(peak(0.0)).at(9, 3).stage(2).state.gm_means[0, 0] == 0.0


def test_a_time_that_changes_the_structure_is_refused_naming_it():
    def stage(k):
        w = [1.0] if k < 3 else [1.0, 0.5]
        return MixtureFunction(gm_weights=w, gm_means=[[0.0]] * len(w), gm_covs=[[[1.0]]] * len(w))

    r = TimeVariantReward(stage)
    r.at(0, 2)                                       # times 0 … 2
    with pytest.raises(ValueError, match=r"time k = 3 \(.*2 GM.* structure of time 0 \(.*1 GM.*weight 0"):
        r.at(1, 2)


@pytest.mark.parametrize("bad, message", [
    (StageReward(peak(0.0)), "stage must be a function k -> StageReward"),
    (3.0, "stage must be a function"),
])
def test_a_stage_that_is_not_a_function_is_refused(bad, message):
    with pytest.raises(TypeError, match=message):
        TimeVariantReward(bad)


def test_a_stage_function_that_raises_or_returns_something_else_is_named():
    def stage(k):
        if k == 2:
            raise KeyError("no schedule")
        return peak(0.0) if k != 3 else "peak"

    r = TimeVariantReward(stage)
    with pytest.raises(ValueError, match=r"stage: .*stage\(2\) raised KeyError"):
        r.at(1, 2)
    with pytest.raises(TypeError, match=r"stage\(3\) must return a StageReward or MixtureFunction, got str"):
        r.stage_at(3)
    with pytest.raises(ValueError, match="k must be a non-negative integer"):
        r.at(-1, 2)
    with pytest.raises(ValueError, match="terminal: .* has state dimension 2"):
        TimeVariantReward(lambda k: peak(0.0), terminal=lambda k: MixtureFunction(
            gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)]))


def test_a_controller_refuses_a_time_variant_reward_that_does_not_fit_the_system():
    wrong = TimeVariantReward(lambda k: StageReward(peak(0.0), input_table=[0.0, 1.0]))
    with pytest.raises(ValueError, match=r"input_table of stage 0 must have one entry per input \(3\)"):
        make_controller("stochastic-tree", integrator(), wrong, horizon=2)


# ------------------------------------------------------------------ controllers
@pytest.mark.parametrize("k", [0, 2, 3, 4, 6])
def test_tree_search_values_at_time_k_are_the_kalman_values_with_the_rewards_of_k(k):
    # moment-matched placement predicts a linear system exactly (the Kalman prediction); the
    # remaining 5e-7 is the first step's Gauss-Hermite placement of the belief. A plan that
    # read the rewards of another time would be off by 1e-2 or more.
    tree = make_controller("stochastic-tree", integrator(), tracking(), horizon=N, placement="moment-matched")
    values = tree.sequence_values(k, GaussianMixture([1.0], [[0.5]], [[[0.04]]]))
    np.testing.assert_allclose(values, exact_values(k, 0.5, 0.04), atol=2e-6)


@pytest.mark.parametrize("k", [1, 3, 5])
def test_deterministic_values_at_time_k_are_the_noise_free_sums_with_the_rewards_of_k(k):
    det = make_controller("deterministic", integrator(), tracking(), horizon=N)
    values = det.sequence_values(k, np.array([0.7]))
    U = (-1.0, 0.0, 1.0)
    for seq in itertools.product(range(3), repeat=N):
        x, v = 0.7, 0.0
        for n, i in enumerate(seq):
            v += npdf(x, reference(k + n), S2) + TABLE[i]
            x += U[i]
        v += npdf(x, reference(k + N), S2)
        assert values[seq] == pytest.approx(v, rel=1e-12)


def test_particle_values_at_time_k_agree_with_the_exact_values_within_their_sampling_error():
    part = make_controller("particle", integrator(), tracking(), horizon=N, n_particles=20_000)
    part.reset(np.random.default_rng(7))
    belief = GaussianMixture([1.0], [[2.0]], [[[0.25]]])
    returns = part.particle_returns(3, belief)
    se = returns.std(axis=-1, ddof=1) / np.sqrt(returns.shape[-1])
    err = returns.mean(axis=-1) - exact_values(3, 2.0, 0.25)
    assert np.max(np.abs(err) / se) < 4.5          # 27 sequences at 4.5 standard errors


def receding_horizon_optimum(x0: float, steps: int) -> list:
    """The deterministic receding-horizon inputs on the noise-free integrator, by plain search."""
    U, x, out = (-1.0, 0.0, 1.0), x0, []
    for k in range(steps):
        best, arg = -np.inf, None
        for seq in itertools.product(range(3), repeat=N):
            xx, v = x, 0.0
            for n, i in enumerate(seq):
                v += npdf(xx, reference(k + n), S2) + TABLE[i]
                xx += U[i]
            v += npdf(xx, reference(k + N), S2)
            if v > best + 1e-12:
                best, arg = v, seq[0]
        out.append(arg)
        x += U[arg]
    return out


def test_the_deterministic_closed_loop_follows_the_reference_as_a_plain_search_does():
    system = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-1.0, 0.0, 1.0], process_noise=[[1e-12]],
                    measurement_noise=[[1e-12]])
    det = make_controller("deterministic", system, tracking(), horizon=N)
    det.reset(0)
    x, chosen = 0.0, []
    for k in range(10):
        i = det.step(k, [x]).input_index
        chosen.append(i)
        x += system.inputs[i, 0]
    want = receding_horizon_optimum(0.0, 10)
    assert chosen == want
    # and it is the behaviour asked for: hold at 0 until the plan sees the step, then climb to 3
    assert want[:2] == [1, 1] and 2 in want[2:5] and x == 3.0


@pytest.mark.parametrize("k", [0, 3, 4])
def test_tree_search_closed_loop_decision_is_the_exact_optimum_at_time_k(k):
    tree = make_controller("stochastic-tree", integrator(), tracking(), horizon=N, placement="moment-matched",
                           estimator={"name": "ekf", "initial_mean": [0.5], "initial_cov": [[0.04]]})
    tree.reset(1)
    for j in range(k):                # the filter must reach k in order
        tree.step(j, [0.5])
    belief = tree.estimator.update(k, np.array([0.5]))
    want = np.unravel_index(np.argmax(exact_values(k, float(belief.means[0, 0]), float(belief.covs[0, 0, 0]))),
                            (3,) * N)[0]
    values = tree.sequence_values(k, belief)
    assert np.unravel_index(np.argmax(values), values.shape)[0] == want


# ------------------------------------------------------------------ studies
def tv_study(**changes):
    base = dict(experiment="tv-integrator", system=integrator, reward=tracking, initial=UniformBox([-0.5], [0.5]),
                controllers=["deterministic", ("stochastic-tree", {"points_per_axis": 3})],
                baseline="deterministic", runs=3, steps=8, seed=5, horizon=N)
    base.update(changes)
    return Study(**base)


def test_a_study_scores_the_true_state_at_time_k_with_the_reward_of_time_k(tmp_path):
    out = tmp_path / "tv"
    run_study(tv_study(), out, workers=1)
    _, records, _ = load_results(out)
    for label, runs in records.items():
        for rec in runs:
            assert rec.status == "ok"
            x = rec.states[:-1, 0]
            want = [npdf(x[k], reference(k), S2) + TABLE[rec.input_indices[k]] for k in range(8)]
            np.testing.assert_allclose(rec.rewards, want, rtol=1e-12, err_msg=label)


def later_step():
    # the tracking reward but for the reference after the step: 3.5 from k = 9 on
    return TimeVariantReward(lambda k: StageReward(peak(reference(k) if k < 9 else 3.5), input_table=TABLE))


def much_later_step():
    return TimeVariantReward(lambda k: StageReward(peak(reference(k) if k < 11 else 3.5), input_table=TABLE))


def test_a_study_is_another_one_when_the_reward_changes_at_a_time_its_plans_reach():
    # steps 8, N = 3: the last plan starts at 7 and ends with the terminal reward of time 10
    base = tv_study().identity
    assert tv_study(reward=later_step).identity != base
    assert tv_study(reward=much_later_step).identity == base


def test_the_report_draws_a_1d_time_variant_reward_over_the_steps():
    fig = reward_figure(tv_study(), {"initial": {"low": [-0.5], "high": [0.5]}})
    ax = fig.axes[0]
    assert ax.get_xlabel() == "step k"
    ks, peaks = ax.get_lines()[0].get_data()
    np.testing.assert_array_equal(ks, np.arange(8))
    # the largest reward at each k sits on the reference (to the plotting grid's spacing)
    lo, hi = ax.get_ylim()
    spacing = (hi - lo) / 160
    assert np.max(np.abs(peaks - [reference(k) if lo <= reference(k) <= hi else np.clip(reference(k), lo, hi)
                                  for k in ks])) <= spacing


def test_the_reward_figure_shows_what_a_tracking_study_tracks(tmp_path):
    """A tracking user's trial: the 1-D map over (k, x) did not show the runs' x_k, and the 2-D
    map (g_0 only) not where the reward's peak goes over the steps."""
    out = tmp_path / "tv"
    run_study(tv_study(), out, workers=1)
    definition, records, _ = load_results(out)
    ax = reward_figure(tv_study(), definition, records, 0).axes[0]
    for label, runs in records.items():
        (line,) = [ln for ln in ax.get_lines() if ln.get_label() == f"{label}, run 0"]
        np.testing.assert_array_equal(line.get_ydata(), runs[0].states[:8, 0])
    from nmpc_compare.examples.robot_wall import robot_wall_system
    centre = lambda k: 1.0 + 0.5 * k                                      # noqa: E731  the peak moves in x
    moving = lambda: TimeVariantReward(lambda k: MixtureFunction(        # noqa: E731
        gm_weights=[1.0], gm_means=[[centre(k), 0.0]], gm_covs=[np.diag([0.5, 0.1])]))
    plane = Study(experiment="tv-plane", system=robot_wall_system, reward=moving, initial=UniformBox([0.0, -0.1], [6.0, 0.1]),
                  controllers=["deterministic"], runs=1, steps=6, seed=0, horizon=2)
    ax = reward_figure(plane, plane.describe()).axes[0]
    (track,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("largest g_k^x")]
    xs, ys = track.get_data()
    lo, hi = plane.problem[0].region
    spacing = (np.asarray(hi) - np.asarray(lo)) / 80                      # the peaks' search grid
    assert np.all(np.abs(xs - [centre(k) for k in range(6)]) <= spacing[0]) and np.all(np.abs(ys) <= spacing[1])
    # points, not a line: a reference that jumps is not a path between its peaks (a user read it so)
    assert track.get_linestyle() == "None" and track.get_marker() == "."


def ends_at_10():
    # defined for k <= 10 only: enough for 8 steps at N = 3 (the last terminal at 10), not more
    return TimeVariantReward(lambda k: StageReward(peak(([0.0] * 5 + [3.0] * 6)[k]), input_table=TABLE))


def test_a_reward_that_fails_at_a_time_the_study_reaches_is_a_study_error_saying_why(tmp_path, capsys):
    from nmpc_compare.cli import main
    from nmpc_compare.study import StudyError
    assert tv_study(reward=ends_at_10).identity          # times 0 … 10: fine
    with pytest.raises(StudyError, match=r"every time 0 … 11 \(steps 9 \+ horizon 3 - 1: the last plan's "
                                         r"terminal reward\): stage: <lambda>\(11\) raised IndexError"):
        tv_study(reward=ends_at_10, steps=9).identity
    # a controller's own longer horizon reaches further: refused before any run, naming it
    own = tv_study(reward=ends_at_10, controllers=["deterministic", ("stochastic-tree", {"horizon": 4}, "long")])
    with pytest.raises(StudyError, match=r"every time 0 … 11 \(steps 8 \+ the horizon of controller 'long' 4 - 1"):
        run_study(own, tmp_path / "own", workers=1)
    assert not (tmp_path / "own" / "runs").exists()
    # from the command line: one line, no traceback
    study_file = tmp_path / "short.py"
    study_file.write_text("from tests.test_time_variant_reward import ends_at_10, tv_study\n"
                          "study = tv_study(reward=ends_at_10, steps=9)\n")
    assert main(["run", str(study_file), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmpc-compare: error:") and "stage: <lambda>(11)" in err[0], err


def test_a_change_of_the_terminal_structure_alone_is_named_as_the_terminal():
    r = TimeVariantReward(lambda k: peak(0.0), terminal=lambda k: peak(0.0) if k < 2 else peak(0.0) + peak(1.0))
    with pytest.raises(ValueError, match=r"^terminal: the reward at time k = 2"):
        r.at(0, 2)


def test_a_stage_function_may_refill_one_table_buffer_for_every_time():
    """StageReward keeps a frozen copy of the input table, not the caller's array."""
    buffer = np.zeros(3)

    def priced(k):
        buffer[:] = [-0.01 * k, 0.0, -0.02 * k]
        return StageReward(peak(0.0), input_table=buffer)

    r = TimeVariantReward(priced)
    np.testing.assert_array_equal(r.at(0, 3).stage(2).input_table, [-0.02, 0.0, -0.04])
    np.testing.assert_array_equal(r.at(1, 3).stage(2).input_table, [-0.03, 0.0, -0.06])
    assert buffer.flags.writeable


def shifting_stage(k):
    return StageReward(peak(0.1 * k), input_table=TABLE)


def test_a_pickled_time_variant_reward_leaves_its_cache_behind_and_gives_the_same_plans():
    import pickle
    r = TimeVariantReward(shifting_stage)
    fresh = len(pickle.dumps(r))
    for k in range(2000):
        r.at(k, 3)
    blob = pickle.dumps(r)
    assert len(blob) <= fresh + 16 < 2000           # not the 2000 plans
    back = pickle.loads(blob)
    for k in (0, 7, 1999):
        a, b = r.at(k, 3), back.at(k, 3)
        for n in range(3):
            np.testing.assert_array_equal(a.stage(n).state.gm_means, b.stage(n).state.gm_means)
        np.testing.assert_array_equal(a.terminal.gm_means, b.terminal.gm_means)


def test_a_study_given_the_reward_instead_of_its_factory_says_so():
    with pytest.raises(TypeError, match=r"reward must be a zero-argument callable returning the reward, got a "
                                        r"TimeVariantReward: pass the function that builds it \(reward=make_reward, "
                                        r"not make_reward\(\)\)"):
        tv_study(reward=tracking())


def step_at(jump):
    def make():
        return TimeVariantReward(lambda k: StageReward(peak(0.0 if k < jump else 3.0), input_table=TABLE))
    make.__qualname__ = make.__name__ = f"step_at_{jump}"
    return make


def test_runs_of_a_controller_whose_own_horizon_reaches_further_are_not_mixed_with_another_reward(tmp_path):
    """Steps 8 at the study's N = 3 reach times 0 … 10 (the identity's); a controller with its own
    N = 5 reaches 12. A reward changed at 11 is the same study, but that controller's stored
    runs are refused; one changed at 13 reaches no plan and is accepted."""
    from nmpc_compare.study import StudyError
    ctrls = ["deterministic", ("deterministic", {"horizon": 5}, "long")]
    first = tv_study(reward=step_at(20), controllers=ctrls, runs=2)
    run_study(first, tmp_path / "s", workers=1, progress=False)
    changed = tv_study(reward=step_at(11), controllers=ctrls, runs=3)
    assert changed.identity == first.identity
    with pytest.raises(StudyError, match=r"changed at times that only the own horizon of controller 'long' reaches "
                                         r"\(beyond those the study's identity covers: the system at 0 … 9, "
                                         r"the reward at 0 … 10\)"):
        run_study(changed, tmp_path / "s", workers=1, progress=False)
    run_study(tv_study(reward=step_at(13), controllers=ctrls, runs=3), tmp_path / "s", workers=1, progress=False)
    # without that controller the change at 11 is no change
    run_study(tv_study(reward=step_at(11), runs=3, controllers=["deterministic"]), tmp_path / "s", workers=1,
              progress=False)


def test_the_accuracy_check_scores_the_plans_of_the_time_it_is_given():
    """The plans of k = 0 hold (the reference is 0 throughout them) and those of k = 4, from the
    beliefs the closed loops hold at 4 (still near 0), climb (the step to 3 at k = 5): Monte
    Carlo's best first input and the closed form's say so, at the time given."""
    from nmpc_compare.accuracy import check_accuracy
    study = tv_study(runs=4)
    at0 = check_accuracy(study, beliefs=4, samples=4000, time=0)
    at4 = check_accuracy(study, beliefs=4, samples=4000, time=4)
    assert [(b.first_input_closed_form, b.first_input_monte_carlo) for b in at0.beliefs] == [(1, 1)] * 4
    assert [(b.first_input_closed_form, b.first_input_monte_carlo) for b in at4.beliefs] == [(2, 2)] * 4
    assert at4.time == 4 and at4.to_json()["time"] == 4 and "plans from time k = 4" in at4.table()
    with pytest.raises(ValueError, match="time"):
        check_accuracy(study, beliefs=1, samples=100, time=-1)


def test_the_trajectory_figure_of_a_time_variant_reward_draws_the_state_it_rewards_most(tmp_path, monkeypatch):
    """The report's trajectories.png of a tracking study has the reference as a dashed line
    (where it is, not to a grid's spacing: a user trial saw it move in steps of 0.1); a study
    with a plain reward has none."""
    from nmpc_compare.study import figures, write_report
    from nmpc_compare.study.figures import reward_peaks, trajectories_figure
    peaks = reward_peaks(tracking(), 8, [-1.0], [4.0])
    np.testing.assert_allclose(peaks[:, 0], [reference(k) for k in range(8)], atol=1e-5)
    # a 2-D reference between the grid's points (spacing 0.0625 and 0.025): found where it is
    moving = TimeVariantReward(lambda k: StageReward(MixtureFunction(
        gm_weights=[1.0], gm_means=[[0.53 * k + 0.011, 0.2 - 0.013 * k]], gm_covs=[[[0.3, 0.05], [0.05, 0.1]]])))
    want = [[0.53 * k + 0.011, 0.2 - 0.013 * k] for k in range(6)]
    np.testing.assert_allclose(reward_peaks(moving, 6, [-1.0, -1.0], [4.0, 1.0]), want, atol=1e-4)
    assert reward_peaks(Reward(peak(0.0)), 8, [-1.0], [4.0]) is None
    out = tmp_path / "tv"
    run_study(tv_study(), out, workers=1, progress=False)
    given = []
    monkeypatch.setattr(figures, "trajectories_figure", lambda *a: given.append(a[3]) or trajectories_figure(*a))
    write_report(out, study=tv_study(), workers=1)          # the report's own figure gets the peaks
    _, records, _ = load_results(out)
    x = np.concatenate([recs[0].states[:, 0] for recs in records.values()])      # the box: the run's states too
    assert len(given) == 1 and x.max() > 2.0
    np.testing.assert_allclose(given[0][:, 0], [np.clip(reference(k), -0.75, x.max()) for k in range(8)],
                               atol=(x.max() + 0.75) / 160)
    fig = trajectories_figure(records, 0, ["x"], reward_peaks(tracking(), 8, [-1.0], [4.0]))
    dashed = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "largest g_k^x"]
    assert len(dashed) == 1 and np.allclose(dashed[0].get_ydata(), peaks[:, 0])
    plain = trajectories_figure(records, 0, ["x"])
    assert not [ln for ln in plain.axes[0].get_lines() if ln.get_label() == "largest g_k^x"]


def plain_peak():
    return Reward(StageReward(peak(1.0), input_table=TABLE))


@pytest.mark.parametrize("reward", [tracking, plain_peak])
def test_the_report_of_a_study_with_gaussian_initial_states_and_no_region_draws_every_figure(tmp_path, reward):
    """The plotted box of a system without a region comes from the initial states: a Gaussian's
    mean ± 3 std (a review found the report ending in KeyError 'low' there)."""
    from nmpc_compare.study import GaussianInitial, write_report
    study = tv_study(reward=reward, initial=GaussianInitial([0.0], [[0.1]]), runs=2, steps=4)
    run_study(study, tmp_path / "g", workers=1, progress=False)
    write_report(tmp_path / "g", study=study, workers=1)
    for name in ("report.md", "trajectories.png", "step_reward.png", "differences.png", "reward.png"):
        assert (tmp_path / "g" / name).exists(), name


def fails_at_1():
    return TimeVariantReward(lambda k: StageReward(peak([0.0][k]), input_table=TABLE))


def test_a_reward_that_fails_at_time_1_is_a_study_error_too():
    from nmpc_compare.study import StudyError
    with pytest.raises(StudyError, match=r"every time 0 … 10 .*stage: <lambda>\(1\) raised IndexError"):
        tv_study(reward=fails_at_1).identity



def test_mistakes_of_a_tracking_user_get_hints():
    """A time-variant user's trial: k is a CasADi symbol too (a table SPEEDS[k] or a Python if on
    k blamed x and u); a list given to TimeVariantReward; a controller written for a plain Reward
    reading reward.stage(n); a non-identity measurement in a study without an EKF prior."""
    import casadi as ca
    from nmpc_compare import MixtureFunction, System, TimeVariantReward
    from nmpc_compare.estimators import MeasurementBelief
    speeds = [1.0, 0.5, 2.0]
    kw = dict(state_dim=1, inputs=[-1.0, 0.0, 1.0], process_noise=[[0.1]], measurement_noise=[[0.1]],
              time_variant=True)
    with pytest.raises(ValueError, match=r"indices must be integers.*SX.*\(x, u and k are CasADi symbols: a table "
                                         r"over k is casadi\.pw_const"):
        System(dynamics=lambda x, u, k: x + speeds[k] * u, **kw)
    with pytest.raises(ValueError, match=r"truth value.*\(x, u and k are CasADi symbols: use casadi\.if_else"):
        System(dynamics=lambda x, u, k: x + u if k < 1 else x - u, **kw)
    # the documented ways work: pw_const equals the table at every k
    table = System(dynamics=lambda x, u, k: x + ca.pw_const(k, ca.DM([0.5, 1.5]), ca.DM(speeds)) * u, **kw)
    assert [float(table.mean_next(np.zeros(1), np.ones(1), k)[0]) for k in range(3)] == speeds
    g = MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])
    with pytest.raises(TypeError, match=r"got a list: for a table over time give lambda k: table\[k\]"):
        TimeVariantReward([g, g])
    reward = TimeVariantReward(lambda k: g)
    with pytest.raises(AttributeError, match=r"has no stage: .* self\.plan_reward\(k\)\.stage\), and time k's own "
                                             r"is \.stage_at\(k\)"):
        reward.stage(0)
    assert not hasattr(reward, "terminal") and reward.at(0, 2).stage(1) is reward.stage_at(1)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        reward.nope
    ten = TimeVariantReward(lambda k: ([g] * 10)[k])          # a table of times 0 … 9
    with pytest.raises(ValueError, match=r"raised IndexError: list index out of range \(the plan that starts at time "
                                         r"k = 8 with horizon 3 needs the stages of times 8 … 10 and the terminal "
                                         r"reward of time 11\)$"):
        ten.at(8, 3)
    sensed = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-1.0, 1.0], process_noise=[[0.1]],
                    measurement_noise=[[0.1]], measurement=lambda x: ca.atan(x))
    with pytest.raises(ValueError, match=r"estimator=\{'name': 'ekf', 'initial_mean'"):
        MeasurementBelief(sensed)
