"""Bad input to the public API is refused naming the argument (a fuzzing audit of the public
API found each of these accepted silently, or failing deep inside numpy, CasADi or Bonmin)."""

from __future__ import annotations

import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import GaussianMixture, HybridTransition, MixtureFunction, Reward, System, make_controller
from nmpc_compare.estimators import MeasurementBelief
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from nmpc_compare.interface import Choice, Controller
from nmpc_compare.study import ControllerSpec, Study, UniformBox, paired_comparison, run_noise


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "nmpc_compare.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


# ------------------------------------------------------------------------------ study files
@pytest.mark.parametrize("body, said", [
    ('def make_study():\n    raise RuntimeError("boom")\n', "make_study() raised (line 2): RuntimeError: boom"),
    ("import sys\nsys.exit(3)\n", "failed to load (line 2): it called sys.exit(3)"),
])
def test_a_study_file_that_raises_in_make_study_or_exits_gets_one_line_and_status_2(tmp_path, body, said):
    (tmp_path / "s.py").write_text(body)
    for command in (["run", "s.py", "--out", str(tmp_path / "out")], ["accuracy", "s.py"]):
        done = _cli(*command, cwd=tmp_path)
        assert done.returncode == 2, done.stderr
        assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert said in done.stderr


def _study(**changes):
    fields = dict(experiment="x", system=robot_wall_system, reward=robot_wall_reward,
                  initial=UniformBox([0.0, 0.0], [1.0, 1.0]), controllers=["deterministic"])
    return Study(**{**fields, **changes})


def test_controllers_given_as_a_dict_or_set_are_refused_not_stripped_of_their_settings():
    with pytest.raises(TypeError, match=r"list\(controllers.items\(\)\)"):
        _study(controllers={"stochastic-tree": {"points_per_axis": 3}})
    with pytest.raises(TypeError, match="got a set"):
        _study(controllers={"deterministic", "stochastic-tree"})
    assert dict(_study(controllers=list({"stochastic-tree": {"points_per_axis": 3}}.items()))
                .controllers[0].settings) == {"points_per_axis": 3}


@pytest.mark.parametrize("name", ["..", ".", "a\nb", " x", "a\\b"])
def test_an_experiment_name_that_is_no_directory_name_is_refused(name):
    with pytest.raises(ValueError, match="experiment must be"):
        _study(experiment=name)


def test_a_study_source_and_setting_names_of_other_types_are_refused():
    import pathlib
    with pytest.raises(TypeError, match="source must be"):
        _study(source=5)
    assert _study(source=pathlib.Path("/tmp/s.py")).source == "/tmp/s.py"      # a path is a path
    with pytest.raises(TypeError, match="setting names"):
        ControllerSpec("deterministic", {1: 2})


def test_run_noise_and_spec_name_what_is_wrong():
    study = _study()
    for run in (-1, 1.5, "0", True):
        with pytest.raises(ValueError, match="run must be a non-negative integer"):
            run_noise(study, run, 2, 2)
    with pytest.raises(KeyError, match="no controller labelled 'nope'.*deterministic"):
        study.spec("nope")


# ------------------------------------------------------------------------------ controllers
def test_ekf_bonmin_refuses_a_time_limit_that_would_fail_every_solve():
    system, reward = robot_wall_system(), robot_wall_reward()
    for limit in ("5", -1.0, 0.0, float("nan"), True):
        with pytest.raises(ValueError, match="'bonmin.time_limit' must be a positive number"):
            make_controller("ekf-bonmin", system, reward, horizon=2, solver_options={"bonmin.time_limit": limit})
    with pytest.raises(TypeError, match="option names"):
        make_controller("ekf-ipopt", system, reward, horizon=2, solver_options={1: 2})
    ctrl = make_controller("ekf-bonmin", system, reward, horizon=2, solver_options={"bonmin.time_limit": 5})
    ctrl.reset(0)
    assert not ctrl.step(0, np.array([3.0, 0.3])).fell_back          # a valid one still solves


def test_a_negative_seed_is_refused_naming_it():
    ctrl = make_controller("stochastic-tree", robot_wall_system(), robot_wall_reward(), horizon=2)
    with pytest.raises(ValueError, match="rng must be a non-negative int seed"):
        ctrl.reset(-1)


class _Returns(Controller):
    name = "returns"

    def __init__(self, system, reward, value, **kwargs):
        super().__init__(system, reward, **kwargs)
        self.value = value

    def _decide(self, k, belief):
        return self.value


@pytest.mark.parametrize("value, said", [
    (Choice(input_index=0, predicted_value=np.array([1.0])), "predicted_value must be a real number"),
    (Choice(input_index=0, predicted_value=None), "predicted_value must be a real number"),
    (Choice(input_index=0, predicted_value="1"), "predicted_value must be a real number"),
    (1, "_decide must return a Choice, got int"),
])
def test_the_choice_of_a_users_controller_is_checked(value, said):
    ctrl = _Returns(robot_wall_system(), robot_wall_reward(), value, horizon=2)
    ctrl.reset(0)
    with pytest.raises(TypeError, match=said):
        ctrl.step(0, np.array([3.0, 0.3]))
    ok = _Returns(robot_wall_system(), robot_wall_reward(), Choice(input_index=1, predicted_value=np.array(2.0)),
                  horizon=2)
    ok.reset(0)
    assert ok.step(0, np.array([3.0, 0.3])).predicted_value == 2.0        # a 0-d array of a number


class _Measurement:
    sequential = False

    def reset(self, rng):
        pass

    def update(self, k, y):
        return np.asarray(y)            # the measurement itself, not a belief

    def applied(self, k, u):
        pass


def test_the_deterministic_controller_checks_its_estimators_belief():
    ctrl = make_controller("deterministic", robot_wall_system(), robot_wall_reward(), horizon=2,
                           estimator=_Measurement())
    ctrl.reset(0)
    with pytest.raises(TypeError, match=r"belief of its estimator \(_Measurement\) must be a GaussianMixture"):
        ctrl.step(0, np.array([3.0, 0.3]))


def test_the_measurement_belief_checks_its_measurement_and_keeps_its_own_copy():
    belief = MeasurementBelief(robot_wall_system())
    with pytest.raises(ValueError, match=r"y must have shape \(2,\)"):
        belief.update(0, [1.0])
    with pytest.raises(ValueError, match="y must be finite"):
        belief.update(0, [np.nan, 0.0])
    y = np.array([3.0, 0.3])
    b = belief.update(0, y)
    y[0] = 99.0                         # the caller's array, changed afterwards
    np.testing.assert_array_equal(b.means, [[3.0, 0.3]])


# ------------------------------------------------------------------------------ models
def _sqrt_system():
    return System(dynamics=lambda x, u: ca.vertcat(ca.sqrt(x[0]), x[1] + u), state_dim=2,
                  inputs=[-0.2, 0.0, 0.2], process_noise=0.01 * np.eye(2), measurement_noise=np.eye(2))


def test_a_prediction_through_a_model_undefined_at_its_dirac_points_is_refused_naming_one():
    with np.errstate(invalid="ignore"):
        with pytest.raises(FloatingPointError, match=r"a\(x, u\) is \[nan, .*\] at the Dirac point x = \[-"):
            HybridTransition(_sqrt_system()).predict(GaussianMixture.gaussian([0.1, 0.0], np.eye(2)), [0.2])
    far = HybridTransition(_sqrt_system()).predict(GaussianMixture.gaussian([4.0, 0.0], 0.01 * np.eye(2)), [0.2])
    assert far.density.mean()[0] == pytest.approx(2.0, abs=0.01)     # where it is defined: sqrt(4)


@pytest.mark.parametrize("call", [
    lambda: GaussianMixture.gaussian([0, 0], np.eye(2)).pdf(["0", "0"]),
    lambda: System(dynamics=lambda x, u: x + u, state_dim=1, inputs=["0.1", "0.2"], process_noise=[[1.0]],
                   measurement_noise=[[1.0]]),
    lambda: robot_wall_system().input_index("0.2"),
    lambda: GaussianMixture.gaussian([0, 0], np.eye(2)).pdf("ab"),
])
def test_numbers_given_as_text_are_refused_naming_the_argument(call):
    with pytest.raises(TypeError, match="must be an array of numbers"):
        call()


def test_a_time_step_that_is_not_a_non_negative_integer_is_refused_by_the_models_methods():
    tv = System(dynamics=lambda x, u, k: x + u * k, state_dim=1, inputs=[-1.0, 1.0], process_noise=[[0.1]],
                measurement_noise=[[0.1]], time_variant=True)
    for k in (float("nan"), 1.5, -1, True, None, "a"):
        for call in (lambda: tv.mean_next([1.0], [1.0], k), lambda: tv.process_cov([1.0], [1.0], k),
                     lambda: tv.jacobian_x([1.0], [1.0], k), lambda: tv.measure_mean([1.0], k)):
            with pytest.raises(ValueError, match="k must be a non-negative integer time step"):
                call()
    assert tv.mean_next([1.0], [1.0], np.int64(2)) == pytest.approx([3.0])
    assert tv.mean_next([1.0], [1.0], np.array(2)) == pytest.approx([3.0])          # a 0-d integer array
    from nmpc_compare import Reward
    g = robot_wall_reward().stage(0).state
    stages = Reward([g, g.scaled(2.0)])
    assert stages.stage(np.array(1)).state.gm_weights.tolist() == (2.0 * g.gm_weights).tolist()


# ------------------------------------------------------------------------------ statistics and tools
def test_paired_comparison_names_a_failed_runs_nan():
    with pytest.raises(ValueError, match="xa must be finite; entry 1 is nan.*failed run"):
        paired_comparison("a", "b", [1.0, np.nan, 2.0], [1.0, 1.5, 1.0])
    with pytest.raises(ValueError, match="xb must be finite; entry 2 is inf"):
        paired_comparison("a", "b", [1.0, 2.0, 2.0], [1.0, 1.5, np.inf])


@pytest.mark.parametrize("kwargs, error, said", [
    ({"steps": 0}, ValueError, "steps must be an integer >= 1"),
    ({"steps": 1.5}, TypeError, "steps must be an integer"),
    ({"seeds": (1,)}, ValueError, "seeds must be two different"),
    ({"seeds": (3, 3)}, ValueError, "seeds must be two different"),
    ({"seeds": 5}, ValueError, "seeds must be two different"),
    ({"settings": [1]}, TypeError, "settings must be a mapping"),
    ({"initial": "box"}, TypeError, "initial must be a UniformBox"),
])
def test_check_controller_refuses_bad_arguments_naming_them(kwargs, error, said):
    from nmpc_compare.checker import check_controller
    with pytest.raises(error, match=said):
        check_controller("deterministic", **kwargs)


@pytest.mark.parametrize("kwargs, error, said", [
    ({"resolution": 1}, ValueError, "resolution must be an integer >= 2"),
    ({"levels": -1}, ValueError, "levels must be"),
    ({"ax": 5}, TypeError, "ax must be a matplotlib Axes"),
    ({"x_range": 5}, ValueError, r"x_range must be \(low, high\)"),
    ({"x_range": (1, 2, 3)}, ValueError, r"x_range must be \(low, high\)"),
    ({"wall": "x"}, TypeError, "wall must be a real number"),
    ({"wall": float("nan")}, ValueError, "wall must be a finite number"),
])
def test_plot_reward_refuses_bad_arguments_naming_them(kwargs, error, said):
    from nmpc_compare.plotting import plot_reward
    with pytest.raises(error, match=said):
        plot_reward(robot_wall_reward().stage(0).state, **kwargs)


def test_plot_reward_needs_a_3d_axes_for_a_surface():
    import matplotlib.pyplot as plt
    from nmpc_compare.plotting import plot_reward
    fig, ax = plt.subplots()
    try:
        with pytest.raises(ValueError, match="3-D Axes"):
            plot_reward(robot_wall_reward().stage(0).state, ax=ax, kind="surface")
    finally:
        plt.close(fig)


def test_write_report_refuses_a_study_of_another_problem_and_bad_workers(tmp_path):
    from nmpc_compare.study import run_study, write_report
    study = _study(runs=2, steps=2, seed=1)
    run_study(study, tmp_path / "s", workers=1)
    other = study.replace(reward=_other_reward)
    with pytest.raises(Exception, match="another system or reward"):
        write_report(tmp_path / "s", study=other)
    with pytest.raises(TypeError, match="study must be a Study or None, got str"):
        write_report(tmp_path / "s", study="robot-wall")
    for workers in (0, "a"):
        with pytest.raises((TypeError, ValueError), match="workers must be an integer"):
            write_report(tmp_path / "s", workers=workers)
    write_report(tmp_path / "s", study=study)                        # its own study draws its figures
    assert os.path.exists(tmp_path / "s" / "reward.png")
    # the same problem with other steps, horizon or initial states (a study file's defaults,
    # say, after `run --steps 2`) is the runs' problem (a review: it was refused as "another")
    for same in (study.replace(steps=5), study.replace(horizon=3), study.replace(initial=UniformBox([0.0, 0.0], [2.0, 1.0]))):
        write_report(tmp_path / "s", study=same)


def _other_reward():
    from nmpc_compare import Reward
    return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[3.0, 0.0]], gm_covs=[np.eye(2)]))


# ------------------------------------------------------------------------------ grids, indices, registry
def test_grid_sizes_are_counted_without_int64_overflow():
    from nmpc_compare.controllers.dp import default_grid
    from nmpc_compare.transition import FixedGrid
    for counts in ([65536] * 4, [2 ** 21] * 3):           # np.prod wrapped these to 0 and -2^63
        with pytest.raises(ValueError, match="more than MAX_GRID_POINTS"):
            FixedGrid.box([0.0] * len(counts), [1.0] * len(counts), counts)
    with pytest.raises(ValueError, match="more than MAX_GRID_POINTS"):
        default_grid(robot_wall_system(), 1e-9)             # it asked numpy for 179 GiB


def test_a_grids_box_and_its_aliasing_probe_are_checked():
    from nmpc_compare.transition import FixedGrid
    pts, w = np.array([[0.0], [1.0]]), np.array([0.5, 0.5])
    with pytest.raises(ValueError, match="lower and upper .* together"):
        FixedGrid(pts, w, lower=[0.0])
    with pytest.raises(TypeError, match="lower must be an array of numbers"):
        FixedGrid(pts, w, lower="abc", upper=[1.0])
    with pytest.raises(ValueError, match=r"upper must have shape \(1,\)"):
        FixedGrid(pts, w, lower=[0.0], upper=[1.0, 2.0])
    grid = FixedGrid.box([0.0], [10.0], [41])
    for kwargs, error, said in (({"n_probe": 0}, ValueError, "n_probe must be"),
                                ({"margin": float("nan")}, ValueError, "margin must be"),
                                ({"margin": -5.0}, ValueError, "margin must be"), ({"rng": 0}, TypeError, "rng must be")):
        with pytest.raises(error, match=said):
            grid.aliasing([[0.25]], **kwargs)


def test_too_many_online_points_per_axis_are_refused_before_their_weights_underflow():
    from nmpc_compare.transition import OnlinePlacement
    for rule in ("gauss-hermite", "moment-matched"):
        with pytest.raises(ValueError, match="points_per_axis = 400 is too many for the"):
            OnlinePlacement(points_per_axis=400, rule=rule)
    for n, rule in ((300, "gauss-hermite"), (400, "grid")):    # legal: the rules integrate N(0, 1)
        z, log_w = OnlinePlacement(points_per_axis=n, rule=rule).unit_rule(1)
        mass = np.exp(log_w) @ np.exp(-0.5 * z[:, 0] ** 2) / np.sqrt(2 * np.pi)
        assert np.all(np.isfinite(log_w)) and mass == pytest.approx(1.0, rel=2e-2 if rule == "grid" else 1e-9)


def test_stage_indices_must_be_integers():
    reward = robot_wall_reward()
    for n in (1.5, "a", True, -1):
        with pytest.raises(ValueError, match="n must be a stage index"):
            reward.stage(n)
    dp = make_controller("stochastic-dp", robot_wall_system(), reward, horizon=2)
    with pytest.raises(ValueError, match="n must be a stage"):
        dp.state_values([[3.0, 0.0]], n=1.5)
    with pytest.raises(ValueError, match=r"n must be a stage 1..2 \(value functions exist for those\), got 1.5"):
        dp.value_function_at(0).J(1.5)
    with pytest.raises(ValueError, match="got 3"):
        dp.value_function_at(0).J(3)
    with pytest.raises(ValueError, match="k must be a non-negative integer time step"):
        dp.state_values([[3.0, 0.0]], n=1, k=-1)
    # a 0-d integer array is a stage index, as for Reward.stage, and so is an int subclass
    import enum
    vf = dp.value_function_at(0)
    assert vf.J(np.array(2)) is vf.J(2) is vf.J(enum.IntEnum("Stage", "ONE TWO").TWO)
    assert np.array_equal(dp.state_values([[3.0, 0.0]], n=np.array(1)), dp.state_values([[3.0, 0.0]], n=1))
    for lower, upper, said in (([np.nan, 0.0], [1.0, 1.0], "lower must be finite"),
                               ([1.0, 1.0], [0.0, 0.0], "upper must not be below lower"),
                               ([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], r"lower must have shape \(2,\)")):
        with pytest.raises(ValueError, match=said):
            dp.check_initial_states(lower, upper)


def test_holm_and_register_controller_refuse_what_they_cannot_use():
    from nmpc_compare import register_controller
    from nmpc_compare.study import holm
    with pytest.raises(ValueError, match=r"pvalues must lie in \[0, 1\]"):
        holm([-0.5, 0.5])
    with pytest.raises(ValueError, match="pvalues must have 1 dimension"):
        holm([[0.1, 0.2], [0.3, 0.4]])
    np.testing.assert_allclose(holm([0.01, np.nan, 0.04]), [0.03, np.nan, 0.08])     # Holm by hand (m = 3)
    with pytest.raises(TypeError, match="factory must be callable"):
        register_controller("x", 5)


def test_a_completed_run_file_whose_rewards_are_null_is_refused_as_damaged(tmp_path):
    import json
    from nmpc_compare.study import ResultStore, run_study
    study = _study(runs=2, steps=2, seed=1)
    run_study(study, tmp_path / "s", workers=1)
    store = ResultStore(tmp_path / "s")
    path = store.path(study.spec("deterministic").key, 1)
    data = json.load(open(path))
    data["rewards"] = [None] * len(data["rewards"])
    json.dump(data, open(path, "w"))
    with pytest.raises(Exception, match="a completed run whose rewards are not all numbers"):
        store.records()


def test_an_online_placement_that_misses_a_far_apart_mixture_says_so_not_off_the_grid():
    from nmpc_compare.transition import OnlinePlacement
    system = System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-0.1, 0.1], process_noise=[[0.01]],
                    measurement_noise=[[0.01]])
    bimodal = GaussianMixture([0.5, 0.5], [[-1.0], [1.0]], [[[0.01]], [[0.01]]])
    with pytest.raises(ValueError, match="no mass on its own Dirac points.*moment-matched"):
        HybridTransition(system, OnlinePlacement(points_per_axis=1)).predict_all(bimodal)


def test_the_ekf_baselines_public_objectives_and_the_kalman_filters_check_their_arguments():
    from nmpc_compare.kalman import EKFEstimator
    system, reward = robot_wall_system(), robot_wall_reward()
    ipopt = make_controller("ekf-ipopt", system, reward, horizon=2)
    m, P = [3.0, 0.1], np.diag([0.25, 0.01])
    for args, said in (((0, m, -np.eye(2), [0, 1]), "P must be positive definite"),
                       ((0, [np.nan, 0.0], P, [0, 1]), "m must be finite"),
                       ((0, [3.0], P, [0, 1]), r"m must have shape \(2,\)"),
                       ((-1, m, P, [0, 1]), "k must be a non-negative integer")):
        with pytest.raises(ValueError, match=said):
            ipopt.objective(*args)
    with pytest.raises(ValueError, match="values must be finite"):
        ipopt.relaxed_objective(0, m, P, [np.nan, 0.0])
    with pytest.raises(ValueError, match="values must be 2 inputs"):
        ipopt.relaxed_objective(0, m, P, [0.0, 0.1, 0.2])
    # at members of U the relaxed objective is the objective (its kinks are rounded between them)
    assert ipopt.relaxed_objective(0, m, P, system.inputs[[0, 2], 0]) == pytest.approx(
        ipopt.objective(0, m, P, [0, 2]), rel=1e-6)
    ekf = EKFEstimator(system)
    ekf.reset()
    for k in (-1, "a", 1.5):
        with pytest.raises(ValueError, match="k must be a non-negative integer time step"):
            ekf.update(k, [3.0, 0.1])


def test_scaling_a_reward_until_its_weights_overflow_is_refused():
    g = MixtureFunction(gm_weights=[2.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])
    with pytest.raises(ValueError, match="overflow"):
        g.scaled(1e308)
    assert g.scaled(-3.0).gm_weights.tolist() == [-6.0]


# ------------------------------------------------------------------ states sent to infinity
@pytest.mark.parametrize("name", ["deterministic", "particle"])
def test_a_model_that_sends_a_state_to_infinity_is_named_not_scored_as_reward_0(name):
    """a(x, u) = x + u + inf: the reward of a state at infinity is 0, and these two controllers
    scored it so (a finite value, an arbitrary input); the tree search and the EKF raised."""
    system = System(dynamics=lambda x, u, k: x + u + np.inf, state_dim=1, process_noise=[[0.1]],
                    measurement_noise=[[0.1]], inputs=[[-1.0], [1.0]])
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]]))
    ctrl = make_controller(name, system, reward, horizon=2)
    ctrl.reset(np.random.default_rng(0))
    with pytest.raises(FloatingPointError, match=r"a\(x, u\) is \[inf\] at x = \[0.0\]"):
        ctrl.step(0, np.array([0.0]))


@pytest.mark.parametrize("name", ["deterministic", "particle", "stochastic-tree"])
def test_a_model_that_overflows_on_one_branch_of_the_horizon_is_refused(name):
    """exp(40 x) overflows only two steps on, and only on the branches through u = +1: the
    reward 0 there made u = -1 look best without a word (the tree search chose u = +1, whose
    overflowing branches scored the penalty's 0, until a review)."""
    system = System(dynamics=lambda x, u, k: ca.exp(40 * x) - 1 + u, state_dim=1, process_noise=[[1e-4]],
                    measurement_noise=[[1e-4]], inputs=[[-1.0], [1.0]])
    reward = Reward(MixtureFunction(gm_weights=[-1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]]))   # a penalty
    ctrl = make_controller(name, system, reward, horizon=3)
    ctrl.reset(np.random.default_rng(0))
    with pytest.warns(RuntimeWarning), pytest.raises(FloatingPointError, match="further along the horizon"):
        ctrl.step(0, np.array([0.0]))


@pytest.mark.parametrize("where", ["process_noise", "inputs"])
def test_booleans_where_numbers_belong_are_refused(where):
    """numpy reads True as 1.0: a mask passed for Q or U was taken as numbers."""
    args = dict(dynamics=lambda x, u, k: x + u, state_dim=1, process_noise=[[0.1]], measurement_noise=[[0.1]],
                inputs=[[-1.0], [1.0]])
    args[where] = np.array([[True]]) if where == "process_noise" else [[False], [True]]
    with pytest.raises(TypeError, match=f"{where} must be an array of numbers, got booleans"):
        System(**args)


# ------------------------------------------------------------------- a user trial's refusals
def test_a_usage_error_offers_no_traceback_it_does_not_have(capsys):
    """argparse raises its error while handling its own: the hint "NMPC_COMPARE_TRACEBACK=1
    shows the traceback" was added to every bad argument, where no code of the user's ran."""
    from nmpc_compare.cli import main
    assert main(["run", "robot-wall", "--workers", "two"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["nmpc-compare: error: argument --workers: expected a positive integer, got 'two'"]


@pytest.mark.parametrize("name", ["stochastic-tree", "stochastic-dp"])
def test_a_placement_typo_names_the_setting_placement(name):
    with pytest.raises(ValueError, match=r"^placement must be one of 'gauss-hermite', 'grid', 'moment-matched', "
                                         r"got 'gauss-hermit'$"):
        make_controller(name, robot_wall_system(), robot_wall_reward(), horizon=1, placement="gauss-hermit")


def test_an_estimator_class_instead_of_an_instance_is_refused_at_construction():
    """The class has reset, update and applied (unbound): it was accepted, and reset(0) failed
    with "'Generator' object has no attribute '_next_k'"."""
    from nmpc_compare.kalman import EKFEstimator
    with pytest.raises(TypeError, match=r"estimator must be an estimator object or a name, got the class "
                                        r"EKFEstimator: give EKFEstimator\(system\) or the name 'ekf'"):
        make_controller("stochastic-tree", robot_wall_system(), robot_wall_reward(), horizon=1, estimator=EKFEstimator)

    class OwnFilter:            # a user's class that shares the name: no hint of the built-in's name
        def reset(self, rng): ...
        def update(self, k, y): ...
        def applied(self, k, u): ...
    OwnFilter.__name__ = "EKFEstimator"
    with pytest.raises(TypeError, match=r"got the class EKFEstimator: give EKFEstimator\(system\)$"):
        make_controller("stochastic-tree", robot_wall_system(), robot_wall_reward(), horizon=1, estimator=OwnFilter)


def test_an_unknown_setting_in_a_study_names_its_controller_once(tmp_path):
    (tmp_path / "s.py").write_text(
        "from experiments.robot_wall import make_study\n"
        "study = make_study().replace(runs=1, steps=2, controllers=['deterministic', "
        "('stochastic-tree', {'point_per_axis': 3})])\n")
    done = _cli("run", "s.py", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.strip() == ("nmpc-compare: error: controller 'stochastic-tree': has no setting "
                                   "'point_per_axis'; its settings: horizon, estimator, points_per_axis, "
                                   "placement, spread")


def test_the_traceback_of_a_time_variant_rewards_failing_stage_can_be_shown(tmp_path):
    """The refusal wrapped the user's IndexError but dropped it: NMPC_COMPARE_TRACEBACK=1 showed
    nothing, and the line offered no traceback."""
    (tmp_path / "s.py").write_text(
        "import numpy as np\n"
        "from experiments.robot_wall import make_study\n"
        "from nmpc_compare import MixtureFunction, TimeVariantReward\n"
        "TABLE = [0.0] * 10\n"
        "def reward():\n"
        "    return TimeVariantReward(lambda k: MixtureFunction(gm_weights=[1.0], gm_means=[[3.0, TABLE[k]]],\n"
        "                                                       gm_covs=[np.diag([1.0, 0.05])]))\n"
        "study = make_study().replace(experiment='tvt', runs=1, steps=10, controllers=['deterministic'], reward=reward)\n")
    plain = _cli("run", "s.py", "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert plain.returncode == 2 and len(plain.stderr.strip().splitlines()) == 1
    assert "raised IndexError: list index out of range (NMPC_COMPARE_TRACEBACK=1 shows the traceback)" in plain.stderr
    env = dict(os.environ, NMPC_COMPARE_TRACEBACK="1")
    shown = subprocess.run([sys.executable, "-m", "nmpc_compare.cli", "run", "s.py", "--out", str(tmp_path / "out")],
                           capture_output=True, text=True, cwd=tmp_path, timeout=300, env=env)
    assert shown.returncode == 2 and "Traceback" in shown.stderr and "TABLE[k]" in shown.stderr


def test_complex_numbers_are_refused_where_real_ones_belong():
    """A review: numpy casts a complex array to float with a warning and drops the imaginary
    part, so a complex measurement was filtered as its real part."""
    ctrl = make_controller("deterministic", robot_wall_system(), robot_wall_reward(), horizon=2)
    ctrl.reset(0)
    with pytest.raises(TypeError, match=r"^measurement must be an array of real numbers, got complex ones"):
        ctrl.step(0, np.array([2.0 + 1.0j, 0.1]))
    with pytest.raises(TypeError, match=r"^cov must be an array of real numbers, got complex ones"):
        GaussianMixture.gaussian([0.0], np.array([[1.0 + 0j]]))
    assert ctrl.step(0, np.array([2.0, 0.1])).input_index in range(3)        # the real one is fine


@pytest.mark.filterwarnings("ignore:invalid value encountered in sqrt:RuntimeWarning")
@pytest.mark.parametrize("estimator, retried", [("ekf", RuntimeError), ("measurement", FloatingPointError)])
def test_a_step_that_raised_after_the_filters_update_says_the_run_cannot_go_on(estimator, retried):
    """A review: after a step raised inside its search, the EKF held y_0 and waited for u_0; the
    next step(0) or step(1) said "update(0) out of order ... (expected k = 0)". A memoryless
    belief can be asked again (and fails again, for the same reason)."""
    system = System(dynamics=lambda x, u: ca.sqrt(x) + u, state_dim=1, inputs=[-1.0, 0.0, 1.0],
                    process_noise=[[0.01]], measurement_noise=[[0.01]])
    reward = Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.2]], gm_covs=[[[0.3]]]))
    ctrl = make_controller("deterministic", system, reward, horizon=2, estimator=estimator)
    ctrl.reset(0)
    with pytest.raises(FloatingPointError, match="not finite"):          # sqrt(0.5) - 1 < 0 on a branch
        ctrl.step(0, np.array([0.5]))
    for k in (0, 1):
        with pytest.raises(retried) as info:
            ctrl.step(k, np.array([0.5]))
        if retried is RuntimeError:
            assert str(info.value) == ("deterministic: step(0) raised after its estimator (EKFEstimator) had "
                                       "filtered y_0, so the run cannot go on from it; call reset(rng) to start "
                                       "a new run")
    ctrl.reset(0)
    assert ctrl.step(0, np.array([3.0])).input_index in range(3)
