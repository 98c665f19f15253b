"""Gaps found by the fifth mutation-testing campaign (the sixteenth session's, over cli.py,
study/loading.py and study/figures.py): each test checks one property against an independent
reference (values counted by hand from the records it builds, the documented exit status and
message, matplotlib artists' data compared with the records read directly) and fails on the
mutant it was written for (56 mutants, 25 killed before, these 28 tests for 29 of the other 31,
0 equivalent; left: the value-function figure's 1-D grid ticks beyond the plotted region, and
the first of two DP controllers)."""

import dataclasses
import os
import sys
import types

import numpy as np
import pytest

from nmpc_compare import MixtureFunction, Reward, TimeVariantReward
from nmpc_compare.cli import main
from nmpc_compare.study import StudyError, load_experiment
from nmpc_compare.study.figures import (differences_figure, reward_figure, reward_peaks, reward_plane_figure,
                                        step_reward_figure, trajectories_figure)

from .records import run_record


@pytest.fixture(autouse=True)
def _own_import_path(monkeypatch, tmp_path):
    """A study file loaded here puts its folder first on sys.path, which every process spawned
    later in this pytest worker inherits: its json.py then shadowed the standard library's in a
    Dask nanny of another test (CI: "partially initialized module 'json'"). Restored after each
    test, with the modules imported from the test's folder."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    yield
    for name, module in list(sys.modules.items()):
        if str(getattr(module, "__file__", None) or "").startswith(str(tmp_path)):
            del sys.modules[name]


# ------------------------------------------------------------------ cli.py
class _Stop(Exception):
    pass


def _captured_run(monkeypatch, argv):
    """main(argv) up to run_study, which records what it was given and stops (a StudyError:
    exit 2): the study and options the command line made, without running anything."""
    import nmpc_compare.study as study_package
    seen = {}

    def fake_run_study(study, out, **kwargs):
        seen.update(study=study, out=out, **kwargs)
        raise StudyError("stopped by the test")
    monkeypatch.setattr(study_package, "run_study", fake_run_study)
    assert main(argv) == 2
    return seen


def test_seed_zero_on_the_command_line_is_the_studys_seed(monkeypatch, tmp_path, capsys):
    """--seed 0 is a seed like any other (robot-wall's own is 2024); so are the runs and steps."""
    seen = _captured_run(monkeypatch, ["run", "robot-wall", "--seed", "0", "--runs", "1", "--steps", "1",
                                       "--out", str(tmp_path / "o")])
    assert (seen["study"].seed, seen["study"].runs, seen["study"].steps) == (0, 1, 1)
    assert "stopped by the test" in capsys.readouterr().err


def test_controllers_are_taken_once_each_in_order_with_the_baseline_first(monkeypatch, tmp_path):
    seen = _captured_run(monkeypatch, ["run", "robot-wall", "--controllers",
                                       " stochastic-dp,,stochastic-tree, stochastic-dp ,",
                                       "--out", str(tmp_path / "o")])
    assert [c.label for c in seen["study"].controllers] == ["deterministic", "stochastic-dp", "stochastic-tree"]


def test_the_run_options_reach_the_study_run(monkeypatch, tmp_path):
    out = str(tmp_path / "o")
    seen = _captured_run(monkeypatch, ["run", "robot-wall", "--workers", "1", "--fail-fast", "--retry-failed",
                                       "--no-progress", "--run-timeout", "2.5", "--out", out])
    assert (seen["out"], seen["workers"], seen["fail_fast"], seen["retry_failed"], seen["progress"],
            seen["run_timeout_s"]) == (out, 1, True, True, False, 2.5)
    seen = _captured_run(monkeypatch, ["run", "robot-wall", "--out", out])
    assert (seen["workers"], seen["fail_fast"], seen["retry_failed"], seen["progress"], seen["run_timeout_s"]) == \
        (None, False, False, True, None)


@pytest.mark.parametrize("argv, message", [
    (["run", "robot-wall", "--controllers", " , ,"], "--controllers names no controller"),
    (["run", "robot-wall", "--run-timeout", "inf"], "expected a positive number of seconds, got inf"),
    (["run", "robot-wall", "--run-timeout", "nan"], "expected a positive number of seconds, got nan"),
    (["run", "robot-wall", "--out", "   "], "expected the path of a directory, got '   '"),
    (["report", " "], "expected the path of a directory, got ' '"),
])
def test_more_bad_arguments_exit_2_with_their_one_line(argv, message, tmp_path, capsys):
    assert main(argv + (["--out", str(tmp_path / "o")] if "--out" not in argv and argv[0] == "run" else [])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmpc-compare: error:") and message in err[0], err


def test_seed_zero_is_accepted_and_a_negative_seed_is_not(monkeypatch, tmp_path, capsys):
    assert _captured_run(monkeypatch, ["run", "robot-wall", "--seed", "0", "--out", str(tmp_path)])["study"].seed == 0
    capsys.readouterr()
    assert main(["run", "robot-wall", "--seed", "-1", "--out", str(tmp_path)]) == 2
    assert "expected a non-negative integer, got -1" in capsys.readouterr().err


# ------------------------------------------------------------------ figures.py
def _rec(label, run, rewards, status="ok", states=None, inputs=None):
    rec = run_record(label, run, rewards, status)
    changes = {}
    if states is not None:
        changes["states"] = np.asarray(states, float)
    if inputs is not None:
        changes["inputs"] = np.asarray(inputs, float)
    return dataclasses.replace(rec, **changes) if changes else rec


def test_the_input_panel_holds_each_applied_input_over_its_step_the_last_one_included():
    inputs = [[0.3], [-0.1], [0.7]]
    records = {"base": [_rec("base", 0, [0.1, 0.2, 0.3], inputs=inputs)]}
    fig = trajectories_figure(records, 0, ["x", "v"])
    (line,) = [ln for ln in fig.axes[2].get_lines() if ln.get_label() == "base"]
    np.testing.assert_array_equal(line.get_xdata(), [0, 1, 2, 3])          # u_k from step k to k + 1
    np.testing.assert_array_equal(line.get_ydata(), [0.3, -0.1, 0.7, 0.7])  # u_2 held to step 3
    assert line.get_drawstyle() == "steps-post"


def test_the_mean_reward_panel_averages_over_the_runs_every_controller_completed():
    records = {"base": [_rec("base", 0, [1.0, 2.0]), _rec("base", 1, [3.0, 4.0]), _rec("base", 2, [5.0, 6.0])],
               "a": [_rec("a", 0, [0.0, 0.0]), _rec("a", 1, [10.0, 10.0], status="failed"),
                     _rec("a", 2, [2.0, 2.0])]}
    ax = step_reward_figure(records, 0).axes[1]
    lines = {ln.get_label(): ln.get_ydata() for ln in ax.get_lines()}
    np.testing.assert_allclose(lines["base"], [(1 + 5) / 2, (2 + 6) / 2])    # runs 0 and 2, by hand
    np.testing.assert_allclose(lines["a"], [(0 + 2) / 2, (0 + 2) / 2])
    assert ax.get_title() == "mean reward per step over the 2 runs every controller completed"
    one = {"base": records["base"][:2], "a": records["a"][:2]}
    assert step_reward_figure(one, 0).axes[1].get_title() == \
        "mean reward per step over the 1 run every controller completed"
    every = {"base": records["base"], "a": [records["a"][0], _rec("a", 1, [1.0, 1.0]), records["a"][2]]}
    assert step_reward_figure(every, 0).axes[1].get_title() == "mean reward per step over the runs"


def test_the_differences_figure_pairs_only_runs_both_completed_and_marks_the_mean_not_the_median():
    from nmpc_compare.study.statistics import study_statistics
    base = [_rec("base", r, [0.5, 0.5]) for r in range(3)] + [_rec("base", 3, [0.5, 0.5], status="failed")]
    a = [_rec("a", r, [0.5 + d] * 2) for r, d in enumerate([0.1, 0.2, 0.6])] + [_rec("a", 3, [9.0, 9.0])]
    records = {"base": base, "a": a}
    ax = differences_figure(records, "base", study_statistics(records, "base")).axes[0]
    (points,) = [c for c in ax.collections if c.get_label() != "mean" and c.get_offsets().shape[0] >= 3]
    np.testing.assert_allclose(np.sort(points.get_offsets()[:, 0]), [0.1, 0.2, 0.6], rtol=1e-12)
    assert [t.get_text() for t in ax.get_yticklabels()] == ["a\nn = 3"]
    (mean,) = [c for c in ax.collections if c.get_label() == "mean"]
    np.testing.assert_allclose(mean.get_offsets()[0], [0.3, 0.0], atol=1e-12)   # (0.1 + 0.2 + 0.6) / 3


def test_runs_with_the_same_states_but_other_inputs_are_not_said_to_be_the_same():
    states = np.zeros((3, 2))
    records = {"base": [_rec("base", 0, [0.1, 0.1], states=states, inputs=[[0.0], [0.0]])],
               "a": [_rec("a", 0, [0.1, 0.1], states=states, inputs=[[0.2], [0.0]])],
               "b": [_rec("b", 0, [0.1, 0.1], states=states, inputs=[[0.0], [0.0]])]}
    (legend,) = trajectories_figure(records, 0, ["x", "v"]).legends
    assert [t.get_text() for t in legend.get_texts()] == ["base", "a", "b (same as base)"]


def _moving_peak():
    """g_k^x = N(x; k, 1): the state of largest reward at step k is x = k."""
    return TimeVariantReward(lambda k: MixtureFunction(gm_weights=[1.0], gm_means=[[float(k)]], gm_covs=[[[1.0]]]))


def test_the_reference_of_a_time_variant_reward_is_each_steps_own_peak():
    peaks = reward_peaks(_moving_peak(), 4, [-1.0], [5.0])
    np.testing.assert_allclose(peaks, [[0.0], [1.0], [2.0], [3.0]], atol=1e-4)


def test_a_one_dimensional_time_variant_reward_figure_marks_each_steps_peak_and_the_runs_first_t_states():
    system = types.SimpleNamespace(region=None, state_names=("level",), state_dim=1)
    study = types.SimpleNamespace(problem=(system, _moving_peak()), steps=4)
    definition = {"initial": {"low": [0.0], "high": [4.0]}}            # plotted: [-1, 5]
    states = np.array([[0.5], [1.5], [2.5], [3.5], [9.0]])               # x_0 .. x_4 (T = 4)
    records = {"base": [_rec("base", 0, [0.1] * 4, states=states)]}
    ax = reward_figure(study, definition, records, 0).axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    peak = lines["largest g_k^x at each k"]
    np.testing.assert_array_equal(peak.get_xdata(), [0, 1, 2, 3])
    np.testing.assert_allclose(peak.get_ydata(), [0.0, 1.0, 2.0, 3.0], atol=6.0 / 160 / 2 + 1e-12)   # x grid spacing
    path = lines["base, run 0"]
    np.testing.assert_array_equal(path.get_xdata(), [0, 1, 2, 3])        # the x_k of the steps k drawn
    np.testing.assert_array_equal(path.get_ydata(), [0.5, 1.5, 2.5, 3.5])


def test_the_plane_of_a_3d_reward_widens_to_where_positive_components_pull_and_not_to_obstacles():
    system = types.SimpleNamespace(region=None, state_names=None, state_dim=3)
    definition = {"initial": {"low": [0.0, 0.0, 0.0], "high": [1.0, 1.0, 1.0]}}     # plotted: [-0.25, 1.25]
    cov = [np.eye(3) * 0.1] * 2
    obstacle = Reward(MixtureFunction(gm_weights=[1.0, -1.0], gm_means=[[0.5, 0.5, 0.5], [10.0, 10.0, 10.0]],
                                      gm_covs=cov))
    ax = reward_plane_figure(types.SimpleNamespace(problem=(system, obstacle)), definition).axes[0]
    assert ax.get_xlim() == pytest.approx((-0.25, 1.25)) and ax.get_ylim() == pytest.approx((-0.25, 1.25))
    goal = Reward(MixtureFunction(gm_weights=[1.0, -1.0], gm_means=[[3.0, 0.5, 0.5], [10.0, 10.0, 10.0]],
                                  gm_covs=cov))
    ax = reward_plane_figure(types.SimpleNamespace(problem=(system, goal)), definition).axes[0]
    # the span grew to [-0.25, 3] along x0: a twentieth of it added on the side that grew
    assert ax.get_xlim() == pytest.approx((-0.25, 3.0 + 0.05 * 3.25)) and ax.get_ylim() == pytest.approx((-0.25, 1.25))


def test_the_step_reward_axes_say_g_k_for_a_time_variant_reward_and_g_0_otherwise():
    records = {"base": [_rec("base", 0, [0.1, 0.2])]}
    assert {a.get_ylabel() for a in step_reward_figure(records, 0, time_variant=True).axes} == {"g_k(x_k, u_k)"}
    assert {a.get_ylabel() for a in step_reward_figure(records, 0).axes} == {"g_0(x_k, u_k)"}


# ------------------------------------------------------------------ study/loading.py
_SMALL_STUDY = """\
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from nmpc_compare.study import Study, UniformBox
study = Study(experiment="small", system=robot_wall_system, reward=robot_wall_reward,
              initial=UniformBox([1, 0], [2, 0.1]), controllers=["deterministic"], runs=2, steps=3)
"""


def test_a_study_file_given_by_a_relative_path_remembers_its_absolute_path(tmp_path, monkeypatch):
    """Worker processes re-load the study from its source, whatever their working directory."""
    (tmp_path / "rel_study_s16.py").write_text(_SMALL_STUDY)
    monkeypatch.chdir(tmp_path)
    assert load_experiment("rel_study_s16.py").source == str(tmp_path / "rel_study_s16.py")


def test_a_path_without_py_is_a_missing_file_not_an_unknown_experiment(tmp_path):
    with pytest.raises(StudyError, match="^no study file "):
        load_experiment(os.path.join(str(tmp_path), "no_such_folder", "study"))


def test_a_make_study_that_exits_is_a_one_line_error_naming_the_innermost_line_of_the_file(tmp_path):
    exits = tmp_path / "exits_s16.py"
    exits.write_text("def make_study():\n    raise SystemExit(3)\n")
    with pytest.raises(StudyError, match=r"make_study\(\) raised \(line 2\)"):
        load_experiment(str(exits))
    deep = tmp_path / "deep_s16.py"
    deep.write_text("def helper():\n    raise ValueError('deep')\n\n\ndef make_study():\n    return helper()\n")
    with pytest.raises(StudyError, match=r"make_study\(\) raised \(line 2\): .*deep"):
        load_experiment(str(deep))


def test_a_study_file_named_like_an_imported_module_loads(tmp_path):
    """Only the modules next to the file are checked against the imported ones, not the file."""
    import json  # noqa: F401  (imported: the name is taken)
    folder = tmp_path / "named"
    folder.mkdir()
    (folder / "json.py").write_text(_SMALL_STUDY)
    assert load_experiment(str(folder / "json.py")).experiment == "small"


def test_a_package_next_to_the_study_file_is_its_own_on_the_second_load(tmp_path):
    pkg = tmp_path / "s16_helpers_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("RUNS = 4\n")
    path = tmp_path / "uses_pkg_s16.py"
    path.write_text("import s16_helpers_pkg\n" + _SMALL_STUDY.replace("runs=2", "runs=s16_helpers_pkg.RUNS"))
    try:
        assert load_experiment(str(path)).runs == 4
        assert load_experiment(str(path)).runs == 4      # the package, imported from next to it: no refusal
    finally:
        sys.modules.pop("s16_helpers_pkg", None)


class _FailsAtStepOne:
    """The deterministic controller, failing at step 1 of every run."""

    def __init__(self, system, reward, horizon=4):
        from nmpc_compare import make_controller
        self.inner = make_controller("deterministic", system, reward, horizon=horizon)

    def reset(self, rng):
        self.inner.reset(rng)

    def step(self, k, y):
        if k == 1:
            raise RuntimeError("deliberate failure at step 1")
        return self.inner.step(k, y)


def test_fail_fast_exits_1_and_counts_the_pairs_it_left_uncomputed(tmp_path, capsys):
    """The closing line counts the (controller, run) pairs of this command that are neither
    stored before nor computed now: here 2 x 4 pairs, less the 2 stored before and those on disk."""
    from nmpc_compare.interface import _REGISTRY
    out = str(tmp_path / "o")
    common = ["run", "robot-wall", "--steps", "2", "--workers", "1", "--no-progress", "--out", out]
    assert main(common + ["--runs", "2", "--controllers", "deterministic"]) == 0
    _REGISTRY["s16-fails"] = _FailsAtStepOne
    try:
        capsys.readouterr()
        assert main(common + ["--runs", "4", "--controllers", "s16-fails", "--fail-fast"]) == 1
    finally:
        _REGISTRY.pop("s16-fails", None)
    err = capsys.readouterr().err.strip().splitlines()
    stored = sum(len(files) for _, _, files in os.walk(os.path.join(out, "runs")))
    assert 2 < stored < 8
    assert err[-1] == (f"nmpc-compare: stopped at the first failed run (--fail-fast); {8 - stored} "
                       f"(controller, run) pairs not computed")
    # each controller's closing line: its failures and its runs not stored, counted in its folder
    for label, failed in (("deterministic", 0), ("s16-fails", 1)):
        (folder,) = [d for d in os.listdir(os.path.join(out, "runs")) if d.startswith(label + "-")]
        missing = 4 - len(os.listdir(os.path.join(out, "runs", folder)))
        (line,) = [ln for ln in err if ln.startswith(f"  {label:<20} mean ")]
        assert line.endswith(f"failed {failed}/4, {missing} not computed"), line


def test_the_retry_failed_hint_is_given_only_to_a_command_without_it(tmp_path, capsys):
    """A failed run kept: the closing lines say --retry-failed computes it again; a command that
    already says --retry-failed (and failed again) is not told to add it."""
    from nmpc_compare.interface import _REGISTRY
    argv = ["run", "robot-wall", "--runs", "1", "--steps", "2", "--workers", "1", "--no-progress",
            "--controllers", "s16-fails", "--out", str(tmp_path / "o")]
    hint = "  failed runs are kept as they are; --retry-failed computes them again"
    _REGISTRY["s16-fails"] = _FailsAtStepOne
    try:
        assert main(argv) == 0
        assert hint in capsys.readouterr().err.splitlines()
        assert main(argv + ["--retry-failed"]) == 0
        err = capsys.readouterr().err
        assert "1 (controller, run) pairs computed (1 of them stored as failed before)" in err
        assert "failed 1/1" in err and hint not in err.splitlines()
    finally:
        _REGISTRY.pop("s16-fails", None)


def test_an_error_raised_while_handling_another_offers_that_ones_traceback(monkeypatch, tmp_path, capsys):
    """The exception behind a one-line error is its __cause__, or else the one it was raised
    while handling (unless raised "from None"): the hint names the variable that shows it."""
    import nmpc_compare.study as study_package

    def fake_run_study(study, out, **kwargs):
        try:
            raise KeyError("the inner one")
        except KeyError:
            raise StudyError("the outer one")
    monkeypatch.setattr(study_package, "run_study", fake_run_study)
    argv = ["run", "robot-wall", "--out", str(tmp_path / "o")]
    monkeypatch.delenv("NMPC_COMPARE_TRACEBACK", raising=False)
    assert main(argv) == 2
    assert capsys.readouterr().err.strip().splitlines() == \
        ["nmpc-compare: error: the outer one (NMPC_COMPARE_TRACEBACK=1 shows the traceback)"]
    monkeypatch.setenv("NMPC_COMPARE_TRACEBACK", "1")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "KeyError: 'the inner one'" in err and err.strip().splitlines()[-1] == "nmpc-compare: error: the outer one"


def test_a_full_disk_while_writing_the_report_is_one_line_saying_the_runs_are_kept(monkeypatch, tmp_path, capsys):
    import errno
    import nmpc_compare.study as study_package

    def full(out, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", os.path.join(out, "report.md"))
    monkeypatch.setattr(study_package, "write_report", full)
    assert main(["report", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"nmpc-compare: error: No space left on device ({tmp_path / 'report.md'}); the runs stored before it are kept"]


def test_the_2d_value_function_map_is_j_1_in_closed_form_at_horizon_two(monkeypatch):
    """At N = 2, J_1(x) = g(x) + max_u E[g(x')], x' ~ N(a(x, u), Q): for the robot's GM reward a
    sum of Gaussians in a(x, u), written out here with scipy. The map is drawn from that function
    (the campaign's survivor: the map read at stage 0, J_0, under the title J_1)."""
    from scipy.stats import multivariate_normal as mvn

    from nmpc_compare.examples import robot_wall as rw
    from nmpc_compare.study import figures
    study = load_experiment("robot-wall").replace(runs=1, steps=2, horizon=2,
                                                  controllers=["deterministic", "stochastic-dp"])
    drawn = {}
    real = figures._contour

    def capture(ax, fn, *args, **kwargs):
        drawn.setdefault("J", fn)
        return real(ax, fn, *args, **kwargs)
    monkeypatch.setattr(figures, "_contour", capture)
    assert figures.value_function_figure(study, study.describe()) is not None
    rng = np.random.default_rng(5)
    x = np.column_stack([rng.uniform(0.5, 5.5, 40), rng.uniform(-0.6, 0.6, 40)])
    Q = np.asarray(rw.robot_wall_system().process_noise)

    def g(points, extra):
        return sum(w * mvn(m, c + extra).pdf(points)
                   for w, m, c in zip(rw.REWARD_WEIGHTS, rw.REWARD_MEANS, rw.REWARD_COVS))
    nxt = [np.column_stack([x[:, 0] + rw.VT * np.sin(x[:, 1]), x[:, 1] + u]) for u in rw.INPUTS]
    want = g(x, 0.0) + np.max([g(a, Q) for a in nxt], axis=0)
    np.testing.assert_allclose(drawn["J"](x), want, rtol=1e-9, atol=1e-12)


def _tank_stages_reward():
    """A stage reward peaking at level 40, a terminal one at 30."""
    from nmpc_compare import StageReward
    return Reward(StageReward(MixtureFunction(gm_weights=[2.0], gm_means=[[40.0]], gm_covs=[[[9.0]]])),
                  terminal=MixtureFunction(gm_weights=[1.0], gm_means=[[30.0]], gm_covs=[[[4.0]]]))


def test_the_1d_policy_strip_is_the_stage_0_input_where_stage_1_would_choose_otherwise():
    """A terminal reward that peaks at 30 beside a stage reward at 40: at N = 2 the last stage
    steers to 30 and the first, with one stage still to come, elsewhere. The strip's input is
    the stage-0 argmax of E[J_1(x')] with J_1 in closed form, by Gauss-Hermite quadrature, at
    the levels where it is clear (the campaign's survivor: the strip read at stage 1)."""
    from scipy.stats import norm

    from nmpc_compare.study import Study, UniformBox
    from nmpc_compare.study.figures import value_function_figure

    from .test_report_figures import tank_with_region
    study = Study(experiment="tank-stages", system=tank_with_region, reward=_tank_stages_reward,
                  initial=UniformBox([30.0], [50.0]), controllers=["deterministic", "stochastic-dp"],
                  runs=1, steps=2, seed=3, horizon=2)
    fig = value_function_figure(study, study.describe())
    curve_ax = next(a for a in fig.axes if a.get_title().startswith("DP value function"))
    x, _ = next(line for line in curve_ax.get_lines() if line.get_label() == "J_1").get_data()
    strip_ax = next(a for a in fig.axes if a.get_title().startswith("DP input inflow at stage 0"))
    choice = np.asarray(strip_ax.collections[0].get_array()).reshape(-1)
    inputs = np.array([0.0, 2.0, 5.0])

    def last_stage(v):                       # E[g_N(x')] per input, x' ~ N(0.9 v + u, 1)
        return norm.pdf(0.9 * np.asarray(v)[:, None] + inputs[None], 30.0, np.sqrt(4.0 + 1.0))

    def J1(v):
        return 2.0 * norm.pdf(v, 40.0, 3.0) + last_stage(v).max(axis=1)
    z, w = np.polynomial.hermite_e.hermegauss(60)
    means = 0.9 * x[:, None] + inputs[None]
    q0 = np.stack([J1((means[:, j, None] + z[None]).ravel()).reshape(x.size, -1) @ (w / w.sum())
                   for j in range(3)], axis=1)
    ranked = np.sort(q0, axis=1)
    clear = (ranked[:, -1] - ranked[:, -2] > 1e-3) & (x > 25.0) & (x < 56.0)
    otherwise = clear & (np.argmax(q0, axis=1) != np.argmax(last_stage(x), axis=1))
    assert otherwise.sum() > 50
    np.testing.assert_array_equal(choice[clear], np.argmax(q0[clear], axis=1))
