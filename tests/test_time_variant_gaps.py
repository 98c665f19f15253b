"""Time-variant rewards: the cases a mutation audit of the feature found untested (the last
time the identity covers, a terminal function, a table that appears later, the EKF parameter
layout in two dimensions and with a terminal of its own, the report's boxes, the DP's index
of shared plans after the start-time cap). Each fails on the mutant it was written for."""
import itertools
import numpy as np
import pytest

from nmpc_compare import MixtureFunction, StageReward, System, TimeVariantReward
from tests.test_time_variant_reward import TABLE, peak, reference, tv_study


def step_at_10():   # differs from tracking only at k = 10 = T + N - 1 (the last plan's terminal)
    return TimeVariantReward(lambda k: StageReward(peak(reference(k) if k < 10 else 3.5), input_table=TABLE))


def step_at_11():   # differs only at k = 11 = T + N_c - 1 of a controller with its own horizon 4
    return TimeVariantReward(lambda k: StageReward(peak(reference(k) if k < 11 else 3.5), input_table=TABLE))


def with_terminal(late=0.0):
    return lambda: TimeVariantReward(lambda k: StageReward(peak(reference(k)), input_table=TABLE),
                                     terminal=lambda k: peak(late if k >= 6 else 0.0))


def test_the_identity_covers_the_last_plans_terminal_time():
    assert tv_study(reward=step_at_10).identity != tv_study().identity


def test_the_reach_record_covers_the_last_time_of_a_controllers_own_horizon():
    ctl = ["deterministic", ("stochastic-tree", {"horizon": 4}, "long")]
    a, b = tv_study(controllers=ctl), tv_study(controllers=ctl, reward=step_at_11)
    assert a.identity == b.identity
    assert a.reach_fingerprint(a.spec("long")) != b.reach_fingerprint(b.spec("long"))


def test_the_identity_covers_a_terminal_function():
    assert tv_study(reward=with_terminal(0.0)).identity != tv_study(reward=with_terminal(2.0)).identity
    r = with_terminal(2.0)()
    assert r.terminal_at(7).gm_means[0, 0] == 2.0 and r.terminal_at(7) is r.at(4, 3).terminal


def test_an_input_table_appearing_later_is_refused():
    r = TimeVariantReward(lambda k: StageReward(peak(0.0), input_table=None if k == 0 else TABLE))
    with pytest.raises(ValueError, match=r"k = 1"):
        r.at(0, 2)


def test_the_ekf_parameter_layout_in_two_dimensions_gives_the_numpy_objective():
    from baselines.ekf_nmpc import EKFBonminNMPC, ekf_objective
    sysm = System(dynamics=lambda x, u: x + u, state_dim=2, inputs=[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
                  process_noise=np.eye(2) * 0.05, measurement_noise=np.eye(2) * 0.04)
    C = np.array([[1.0, 0.3], [0.3, 0.5]])
    rew = TimeVariantReward(lambda k: StageReward(MixtureFunction(gm_weights=[1.0, 0.5], gm_means=[[0.1 * k, 0.0], [0.0, 1.0]],
                                                                  gm_covs=[C, np.eye(2) * (1 + 0.1 * k)])))
    c = EKFBonminNMPC(sysm, rew, horizon=2)
    m0, P0 = [0.2, -0.1], np.eye(2) * 0.1
    for k in (0, 3):
        for seq in itertools.product(range(3), repeat=2):
            assert c.objective(k, m0, P0, seq) == pytest.approx(ekf_objective(sysm, rew, m0, P0, k, np.array(seq)), rel=1e-9)


def test_an_ekf_terminal_with_other_component_counts_gives_the_numpy_objective():
    from baselines.ekf_nmpc import EKFBonminNMPC, ekf_objective
    from tests.test_ekf_time_variant import integrator
    rew = TimeVariantReward(lambda k: StageReward(peak(reference(k))),
                            terminal=lambda k: MixtureFunction(gm_weights=[1.0, 0.5], gm_means=[[reference(k)], [1.0]],
                                                               gm_covs=[[[0.5]], [[0.3]]]))
    c = EKFBonminNMPC(integrator(), rew, horizon=2)
    for seq in itertools.product(range(3), repeat=2):
        assert c.objective(4, [0.3], [[0.05]], seq) == pytest.approx(
            ekf_objective(integrator(), rew, [0.3], [[0.05]], 4, np.array(seq)), rel=1e-9)


def test_the_plotted_box_of_a_gaussian_is_its_mean_plus_minus_3_std():
    from nmpc_compare.study.figures import _initial_box
    from nmpc_compare.study import GaussianInitial
    g = GaussianInitial([1.0], [[0.04]])
    lo, hi = _initial_box(g.describe())
    np.testing.assert_allclose([lo[0], hi[0]], [0.4, 1.6])


def test_the_trajectory_box_widens_to_the_states_below_and_above():
    from types import SimpleNamespace
    from nmpc_compare.study.figures import _trajectory_box
    sysm = SimpleNamespace(region=(np.array([0.0]), np.array([1.0])))
    recs = {"a": [SimpleNamespace(states=np.array([[-2.0], [3.0]]))]}
    lo, hi = _trajectory_box(sysm, {}, recs, 0)
    assert lo[0] == -2.0 and hi[0] == 3.0


def test_after_the_start_time_cap_a_dropped_plan_is_built_again(monkeypatch):
    from nmpc_compare.controllers import dp as dp_module
    from nmpc_compare.controllers.dp import DynamicProgrammingController
    from tests.test_dp_time_variant import GRID, N, integrator, tracking
    system, reward = integrator(), tracking()
    builds, real = [], dp_module.build_value_function
    monkeypatch.setattr(dp_module, "build_value_function",
                        lambda *a, **kw: (a[1] is reward and builds.append(kw.get("k0", 0))) or real(*a, **kw))
    dp = DynamicProgrammingController(system, reward, horizon=N, grid=GRID)
    dp.MAX_START_TIMES = 2
    for k in (2, 3, 4, 2):
        dp.value_function_at(k)
    assert builds == [0, 2, 3, 4, 2]        # the index of shared plans is dropped with the tables


def test_the_report_of_a_2d_time_variant_reward_draws_the_tracked_state(tmp_path, monkeypatch):
    from nmpc_compare.examples.robot_wall import robot_wall_system
    from nmpc_compare.study import Study, UniformBox, run_study, write_report
    from nmpc_compare.study import figures
    study = Study(experiment="tv-2d", system=robot_wall_system, reward=turning, initial=UniformBox([2.5, -0.1], [3.5, 0.1]),
                  controllers=["deterministic"], baseline="deterministic", runs=1, steps=4, seed=1, horizon=2)
    run_study(study, tmp_path / "s", workers=1, progress=False)
    given = []
    real = figures.trajectories_figure
    monkeypatch.setattr(figures, "trajectories_figure", lambda *a: given.append(a[3]) or real(*a))
    write_report(tmp_path / "s", study=study, workers=1)
    assert len(given) == 1 and given[0].shape == (4, 2)
    np.testing.assert_allclose(given[0][:, 1], [0.0, 0.0, 0.4, 0.4], atol=0.05)      # the orientation reference


def turning():
    return TimeVariantReward(lambda k: MixtureFunction(gm_weights=[1.0], gm_means=[[3.0, 0.0 if k < 2 else 0.4]],
                                                       gm_covs=[np.diag([1.0, 0.05])]))


def test_a_costly_dp_build_for_a_time_variant_reward_says_it_is_repeated_per_start_time(monkeypatch):
    from nmpc_compare import Reward
    from nmpc_compare.controllers import dp as dp_module
    from nmpc_compare.controllers.dp import DynamicProgrammingController
    from tests.test_dp import _correlated, _unicycle
    system = _correlated(_unicycle())
    plain = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[3.0, 2.0, 0.0]], gm_covs=[np.eye(3)]))
    monkeypatch.setattr(dp_module, "build_value_function", lambda *a, **k: pytest.fail("built"))
    box = ([-1.0, -1.0, -1.0], [4.0, 3.0, 1.5], [60, 50, 40])   # the build: 2 x 5 x 120000^2 kernels
    with pytest.raises(ValueError, match=r"MAX_BUILD_KERNELS") as refused:
        DynamicProgrammingController(system, plain, horizon=4, grid=box)
    assert "every start time" not in str(refused.value)
    with pytest.raises(ValueError, match=r"\(and again for every start time of a time-variant reward\)"):
        DynamicProgrammingController(system, TimeVariantReward(lambda k: plain.stage(0)), horizon=4, grid=box)


def test_the_step_reward_figure_of_a_time_variant_study_labels_its_axis_g_k(tmp_path, monkeypatch):
    from nmpc_compare.study import figures, run_study, write_report
    from tests.test_time_variant_reward import plain_peak
    seen = []
    real = figures.step_reward_figure
    monkeypatch.setattr(figures, "step_reward_figure",
                        lambda *a: seen.append(real(*a).axes[0].get_ylabel()) or real(*a))
    for reward in (None, plain_peak):
        study = tv_study(runs=1, steps=3) if reward is None else tv_study(reward=reward, runs=1, steps=3)
        out = tmp_path / ("tv" if reward is None else "plain")
        run_study(study, out, workers=1, progress=False)
        write_report(out, study=study, workers=1)
    assert seen == ["g_k(x_k, u_k)", "g_0(x_k, u_k)"]
