"""What the report's figures show: the study's own region, names and inputs, and one colour per
controller in every figure (checked on the drawn matplotlib objects, not on the PNG files)."""

import dataclasses
import os

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import MixtureFunction, Reward, System
from nmpc_compare.study import ResultStore, Study, UniformBox, load_experiment, run_study
from nmpc_compare.study.report import load_results

from .records import run_record
from nmpc_compare.study.figures import (differences_figure, reward_figure, step_reward_figure, trajectories_figure,
                                        value_function_figure)


def tank():
    # a 1-D system without a region, far from the robot's [-1, 7]
    return System(dynamics=lambda x, u: 0.9 * x + u, state_dim=1, inputs=[0.0, 5.0],
                  process_noise=[[1.0]], measurement_noise=[[1.0]], name="tank", state_names=("level",))


def tank_reward():
    return Reward(MixtureFunction(gm_weights=[2.0, -1.0], gm_means=[[40.0], [30.0]],
                                  gm_covs=[[[9.0]], [[25.0]]]))


TANK = Study(experiment="tank-figures", system=tank, reward=tank_reward, initial=UniformBox([30.0], [50.0]),
             controllers=["deterministic", "stochastic-tree"], runs=3, steps=4, seed=3, horizon=2)


@pytest.fixture(scope="module")
def robot_out(tmp_path_factory):
    study = load_experiment("robot-wall").replace(runs=3, steps=5, horizon=2,
                                                  controllers=["deterministic", "stochastic-tree", "stochastic-dp"])
    out = str(tmp_path_factory.mktemp("figs") / "rw")
    run_study(study, out, workers=1)
    return study, out


def test_reward_figure_of_a_1d_study_shows_its_own_box_and_names():
    definition = {"initial": {"low": [30.0], "high": [50.0]}}
    fig = reward_figure(TANK, definition)
    ax = fig.axes[0]
    # no region: the initial box [30, 50] widened by a quarter on each side
    assert ax.get_xlabel() == "level"
    line = ax.get_lines()[0]
    x, y = line.get_data()
    assert x[0] == pytest.approx(25.0) and x[-1] == pytest.approx(55.0)
    # the curve is the reward: 2 N(x; 40, 9) - N(x; 30, 25), written out here
    expected = (2.0 * np.exp(-0.5 * (x - 40.0) ** 2 / 9.0) / np.sqrt(2 * np.pi * 9.0)
                - np.exp(-0.5 * (x - 30.0) ** 2 / 25.0) / np.sqrt(2 * np.pi * 25.0))
    np.testing.assert_allclose(y, expected, rtol=1e-10, atol=1e-14)


def test_reward_figure_of_the_robot_shows_the_system_region(robot_out):
    study, out = robot_out
    definition, _, _ = load_results(out)
    ax = reward_figure(study, definition).axes[0]
    lo, hi = study.problem[0].region
    assert ax.get_xlim() == pytest.approx((lo[0], hi[0])) and ax.get_ylim() == pytest.approx((lo[1], hi[1]))
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x", "alpha")


def test_policy_panel_is_categorical_over_the_inputs(robot_out):
    study, out = robot_out
    definition, _, _ = load_results(out)
    fig = value_function_figure(study, definition)
    policy_ax = fig.axes[1]            # axes: J_1, its colour bar, the policy, its colour bar
    for a in fig.axes:
        if a.get_title().startswith("DP input"):
            policy_ax = a
    bar_ax = [a for a in fig.axes if a.get_ylabel() == "u"][0]
    assert [t.get_text() for t in bar_ax.get_yticklabels()] == ["-0.2", "0", "0.2"]
    mesh = policy_ax.collections[0]
    choice = np.asarray(mesh.get_array()).reshape(160, 160)
    assert set(np.unique(choice)) <= {0, 1, 2}
    # known answers: far out and heading away (x = 9, alpha = 1) turn towards the wall (-0.2);
    # at the wall heading into it (x = 0.5, alpha = -1) turn away (+0.2)
    lo, hi = study.problem[0].region
    xs, ys = np.linspace(lo[0], hi[0], 160), np.linspace(lo[1], hi[1], 160)
    at = lambda x, a: choice[np.argmin(abs(ys - a)), np.argmin(abs(xs - x))]   # noqa: E731
    assert at(9.0, 1.0) == 0 and at(0.5, -1.0) == 2


def test_every_record_figure_gives_a_controller_the_same_colour(robot_out):
    from matplotlib.colors import to_rgba
    _, out = robot_out
    definition, records, stats = load_results(out)
    traj = trajectories_figure(records, 0, ["x", "alpha"])
    steps = step_reward_figure(records, 0)
    diffs = differences_figure(records, definition["baseline"], stats)
    colour = {}
    for fig in (traj, steps):
        for ax in fig.axes:
            for line in ax.get_lines():
                label = line.get_label()
                c = to_rgba(line.get_color())
                assert colour.setdefault(label or "?", c) == c, label
    assert set(colour) == {"deterministic", "stochastic-tree", "stochastic-dp"}
    assert len(set(colour.values())) == 3
    ax = diffs.axes[0]
    points = [col for col in ax.collections if col.get_offsets().shape[0] == 3]
    ticks = [t.get_text() for t in ax.get_yticklabels()]
    assert ticks == ["stochastic-tree\nn = 3", "stochastic-dp\nn = 3"]       # each with its paired runs
    labels = [t.split("\n")[0] for t in ticks]
    for col, label in zip(points, labels):
        assert tuple(col.get_facecolor()[0][:3]) == pytest.approx(colour[label][:3])
    # coinciding trajectories stay visible: each drawn line is narrower than the one before
    widths = [line.get_linewidth() for line in traj.axes[0].get_lines()]
    assert widths == sorted(widths, reverse=True) and len(set(widths)) == 3
    # the legend is the figure's, beside the panels, not over a panel's curves (a review found
    # it hiding where one run departed from the others)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    FigureCanvasAgg(traj).draw()
    (legend,) = traj.legends
    assert [t.get_text().split(" (same as ")[0] for t in legend.get_texts()] == \
        ["deterministic", "stochastic-tree", "stochastic-dp"]
    box = legend.get_window_extent()
    assert all(ax.get_legend() is None and not box.overlaps(ax.get_window_extent()) for ax in traj.axes)
    # below the two states, the applied input of each controller, held over its step
    assert len(traj.axes) == 3 and traj.axes[2].get_ylabel() == "input u"
    for line in traj.axes[2].get_lines():
        applied = records[line.get_label()][0].inputs[:, 0]
        np.testing.assert_array_equal(line.get_ydata()[:-1], applied)
        assert set(np.round(applied, 12)) <= {-0.2, 0.0, 0.2}


def test_the_differences_figure_plots_each_run_as_controller_minus_baseline():
    """A mutation audit: the figure's sign flipped (baseline minus controller) had survived."""
    from nmpc_compare.study.statistics import study_statistics
    records = {"base": [run_record("base", r, [0.5, 0.5, 0.5]) for r in range(3)],
               "a": [run_record("a", r, [0.5 + 0.1 * (r + 1)] * 3) for r in range(3)]}
    stats = study_statistics(records, "base")
    ax = differences_figure(records, "base", stats).axes[0]
    points = [col for col in ax.collections if col.get_offsets().shape[0] == 3][0]
    np.testing.assert_allclose(np.sort(points.get_offsets()[:, 0]), [0.1, 0.2, 0.3], rtol=1e-12)
    # the mean, what the t-test and the intervals are about, next to the box's median
    (mean,) = [col for col in ax.collections if col.get_label() == "mean"]
    np.testing.assert_allclose(mean.get_offsets()[0], [0.2, 0.0], rtol=1e-12, atol=1e-12)


# ------------------------------------------------- report.md: what its columns and notes say
_DEFINITION = {"experiment": "x", "steps": 3, "seed": 0, "baseline": "base", "horizon": 2,
               "initial": {"type": "uniform", "low": [0.0], "high": [1.0]}}


def _column(text, header_start, column, row_start):
    """The cell of ``column`` in the row starting with ``row_start`` of the table whose header
    starts with ``header_start``."""
    lines = text.splitlines()
    h = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    names = [c.strip() for c in lines[h].strip("|").split("|")]
    row = next(line for line in lines[h + 2:] if line.startswith(row_start))
    return [c.strip() for c in row.strip("|").split("|")][names.index(column)]


def _t_interval(d):
    from scipy import stats
    half = stats.t.ppf(0.975, d.size - 1) * np.std(d, ddof=1) / np.sqrt(d.size)
    return np.mean(d) - half, np.mean(d) + half


def test_each_interval_column_says_on_which_scale_it_is():
    """M1: against the baseline the interval is normalised (100 % = equal); between the other
    controllers it is the difference a - b in reward units. Checked against t-intervals by hand."""
    from nmpc_compare.study import study_statistics
    from nmpc_compare.study.report import _markdown
    rng = np.random.default_rng(5)
    base = rng.uniform(0.4, 0.6, 7)
    a, b = base + 0.03 + rng.normal(0, 0.02, 7), base + 0.01 + rng.normal(0, 0.02, 7)
    records = {label: [run_record(label, r, [v[r]] * 3) for r in range(7)] for label, v in
               (("base", base), ("a", a), ("b", b))}
    text = _markdown({**_DEFINITION, "runs": 7}, study_statistics(records, "base"), [], None)
    assert "paired 95 % CI" not in text                  # the header that meant two things
    lo, hi = _t_interval(a - base)
    assert _column(text, "| controller |", "normalised 95 % CI (100 % = equal)", "| `a` |") == \
        f"[{100 * (1 + lo / base.mean()):.1f}, {100 * (1 + hi / base.mean()):.1f}] %"
    lo, hi = _t_interval(a - b)
    assert _column(text, "| a | b |", "95 % CI of a - b", "| `a` | `b` |") == f"[{lo:+.4f}, {hi:+.4f}]"
    # the ratio's own interval (a reviewer: the docs call it the one to quote, and the report
    # left it out): the delta method, R ± t * sd(a - R base) / (sqrt(n) mean(base))
    from scipy import stats
    R = a.mean() / base.mean()
    half = stats.t.ppf(0.975, 6) * np.std(a - R * base, ddof=1) / (np.sqrt(7) * base.mean())
    assert _column(text, "| controller |", "ratio 95 % CI (delta method)", "| `a` |") == \
        f"[{100 * (R - half):.1f}, {100 * (R + half):.1f}] %"
    assert _column(text, "| controller |", "ratio 95 % CI (delta method)", "| `base` (baseline) |") == "–"


def test_own_study_doc_describes_the_interval_columns_as_the_report_names_them():
    import os
    text = open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs",
                             "own_study.md")).read()
    flat = " ".join(text.split())
    assert "normalised 95 % CI (100 % = equal)" in flat and "95 % CI of a - b" in flat
    assert "interval of the difference, in % of the baseline's mean" not in flat     # the old, wrong wording


def _report_line(text, start, section=None):
    """The first line of report.md starting with ``start``, after the heading ``section`` if given."""
    lines = text.splitlines()
    first = 0 if section is None else lines.index(section)
    return next(line for line in lines[first:] if line.startswith(start))


def test_the_report_names_stored_controllers_the_last_command_left_out(tmp_path, capsys):
    """M3: after a run with --controllers, report.md lists the other stored controllers with
    their run counts and a command that includes them; that command computes nothing."""
    import os
    import shlex
    from nmpc_compare.cli import main
    out = str(tmp_path / "rw")
    common = ["run", "robot-wall", "--steps", "3", "--workers", "1", "--out", out, "--no-progress"]
    assert main(common + ["--runs", "3", "--controllers", "stochastic-tree"]) == 0
    assert main(common + ["--runs", "2", "--controllers", "deterministic"]) == 0
    os.makedirs(os.path.join(out, "runs", "particle-0123456789"))    # a killed execution's empty folder
    capsys.readouterr()
    assert main(["report", out]) == 0
    text = open(os.path.join(out, "report.md")).read()
    note = _report_line(text, "**Stored but not in this report:**")
    assert "`stochastic-tree` (3 runs stored)" in note and "particle" not in note
    assert "| `stochastic-tree` |" not in text           # the report itself still follows the last command
    lines = text.splitlines()
    again = lines[lines.index(note) + 2].strip()          # the command under the note
    argv = shlex.split(again)
    assert argv.count("--controllers") == 1 and argv[argv.index("--controllers") + 1] == \
        "deterministic,stochastic-tree"
    assert argv[argv.index("--runs") + 1] == "2" and argv[argv.index("--out") + 1] == out
    assert main(argv[1:]) == 0
    assert "0 (controller, run) pairs computed, 4 already stored" in capsys.readouterr().err
    text = open(os.path.join(out, "report.md")).read()
    assert "Stored but not in this report" not in text and "| `stochastic-tree` | 2 | 0 |" in text


def test_a_stored_label_with_other_settings_is_listed_with_them(tmp_path):
    from nmpc_compare.study.report import stored_elsewhere
    study = load_experiment("robot-wall").replace(runs=1, steps=2, horizon=2)
    out = str(tmp_path / "s")
    run_study(study.replace(controllers=["deterministic", ("stochastic-tree", {"points_per_axis": 3})]), out,
              workers=1, progress=False)
    run_study(study.replace(controllers=["deterministic", "stochastic-tree"]), out, workers=1, progress=False)
    definition, _, _ = load_results(out)
    (found,) = stored_elsewhere(out, definition)
    assert (found.label, found.settings, found.runs) == ("stochastic-tree", {"points_per_axis": 3}, 1)


def test_a_stored_controller_the_study_file_no_longer_has_gets_no_command_that_recomputes_it(tmp_path, capsys):
    """A label that --controllers would resolve to other settings (here the registered name's
    defaults) must not be offered: that command would compute every run anew and still leave
    the stored ones out. The report says to add the stored settings to the study instead."""
    import os
    from nmpc_compare.cli import main
    path = tmp_path / "few.py"
    text = ("from experiments.robot_wall import make_study\n"
            "study = make_study().replace(experiment='few', runs=2, steps=3, horizon=2, "
            "controllers=['deterministic', {extra}])\n")
    path.write_text(text.format(extra="('particle', {'n_particles': 5})"))
    out = str(tmp_path / "out")
    argv = ["run", str(path), "--workers", "1", "--no-progress", "--out", out]
    assert main(argv) == 0
    path.write_text(text.format(extra="'stochastic-tree'"))        # particle dropped from the file
    assert main(argv) == 0
    capsys.readouterr()
    report = open(os.path.join(out, "report.md")).read()
    note = _report_line(report, "**Stored but not in this report:**")
    assert '`particle` (`particle` with settings {"n_particles": 5}; 2 runs stored)' in note
    assert "--controllers naming them" not in note and "`--controllers`" not in note
    assert "add `(name, settings, label)` with those settings" in report


def test_after_a_run_naming_a_few_controllers_the_files_others_get_the_command_back(tmp_path, capsys):
    import os
    import shlex
    from nmpc_compare.cli import main
    path = tmp_path / "abl.py"
    path.write_text("from experiments.robot_wall import make_study\n"
                    "study = make_study().replace(experiment='abl', runs=2, steps=3, horizon=2, controllers=["
                    "'deterministic', ('stochastic-tree', {'points_per_axis': 3}), "
                    "('stochastic-tree', {'points_per_axis': 5}, 'tree-5')])\n")
    out = str(tmp_path / "out")
    argv = ["run", str(path), "--workers", "1", "--no-progress", "--out", out]
    assert main(argv) == 0
    assert main(argv + ["--controllers", "tree-5"]) == 0
    capsys.readouterr()
    text = open(os.path.join(out, "report.md")).read()
    note = _report_line(text, "**Stored but not in this report:**")
    assert "`stochastic-tree` (2 runs stored)" in note and "add `(name, settings, label)`" not in text
    lines = text.splitlines()
    again = shlex.split(lines[lines.index(note) + 2].strip())
    assert again[again.index("--controllers") + 1] == "deterministic,tree-5,stochastic-tree"
    assert main(again[1:]) == 0 and "0 (controller, run) pairs computed" in capsys.readouterr().err


def test_without_its_study_the_report_keeps_the_reward_figure_drawn_for_these_runs(tmp_path):
    import os
    import shutil
    from nmpc_compare.study import write_report
    path = tmp_path / "few.py"
    path.write_text("from experiments.robot_wall import make_study\n"
                    "study = make_study().replace(experiment='few', runs=2, steps=3, horizon=2, "
                    "controllers=['deterministic', 'stochastic-dp'])\n")
    out = tmp_path / "out"
    run_study(load_experiment(str(path)), out, workers=1)
    write_report(out)
    assert (out / "reward.png").exists() and (out / "value_function.png").exists()
    drawn = (out / "reward.png").read_bytes()
    shutil.move(path, tmp_path / "away.py")                        # results copied without the file, say
    write_report(out)
    assert (out / "reward.png").read_bytes() == drawn and (out / "value_function.png").exists()
    report = (out / "report.md").read_text()
    assert "**Reward and value-function figures not redrawn:**" in report and "could not be loaded" in report
    assert "![reward.png](reward.png)" in report
    # written elsewhere (`report DIR --to OUT`), the kept figures go with the report
    write_report(out, to=tmp_path / "copy")
    for name in ("reward.png", "value_function.png"):
        assert (tmp_path / "copy" / name).read_bytes() == (out / name).read_bytes(), name
    assert (tmp_path / "copy" / "report.md").read_text() == report
    # a figure that no longer applies (no DP controller any more) is removed
    shutil.move(tmp_path / "away.py", path)
    path.write_text(path.read_text().replace(", 'stochastic-dp'", ""))
    run_study(load_experiment(str(path)), out, workers=1)
    write_report(out)
    assert (out / "reward.png").exists() and not os.path.exists(out / "value_function.png")


def test_lost_mass_is_summarised_per_controller_and_warned_above_the_threshold():
    """M4, by hand: the median and max of |max_abs_lost_mass| over every stored step that records
    it; controllers without the key (the DP's diagnostics) are left out."""
    from nmpc_compare.study import study_statistics
    from nmpc_compare.study.report import LOST_MASS_WARNING, _markdown, lost_mass_summary
    lost = {"tree": [[-0.5, 0.1, 0.2], [0.05, -0.9, None]],          # a failed run: no 3rd step
            "fine": [[0.01, 0.02, 0.03], [0.04, 0.05, 0.06]]}
    records = {"base": [run_record("base", r, [0.5] * 3) for r in range(2)],
               "dp": [run_record("dp", r, [0.5] * 3, diagnostics=[{"grid_mass": [1.0]}] * 3) for r in range(2)]}
    for label, runs in lost.items():
        records[label] = [run_record(label, r, [0.6] * 3, status="ok" if None not in v else "failed",
                                  diagnostics=[None if x is None else {"sequence": [0], "max_abs_lost_mass": x}
                                               for x in v]) for r, v in enumerate(runs)]
    summary = {s.label: s for s in lost_mass_summary(records)}
    assert set(summary) == {"tree", "fine"}
    assert (summary["tree"].steps, summary["tree"].median, summary["tree"].max) == (5, 0.2, 0.9)
    assert summary["tree"].above == 2 and summary["fine"].above == 0 and LOST_MASS_WARNING == 0.3
    text = _markdown({**_DEFINITION, "runs": 2}, study_statistics(records, "base"), [], None,
                     approximation=tuple(summary.values()))
    assert "## Approximation diagnostics" in text
    section = "## Approximation diagnostics"
    assert _report_line(text, "| `tree` |", section) == "| `tree` | 5 | 0.2 | 0.9 | 2 |"
    assert _report_line(text, "| `fine` |", section) == "| `fine` | 6 | 0.035 | 0.06 | 0 |"
    assert "| `dp` |" not in text[text.index(section):] and "| `base` |" not in text[text.index(section):]
    warnings = [line for line in text.splitlines() if line.startswith("**Warning:")]
    assert len(warnings) == 1 and "`tree`" in warnings[0] and "2 of its 5 steps" in warnings[0]
    # more points do not help where the process noise is much narrower than the belief (a
    # review's cart: 0.78 at 5 points, 0.81 at 9): the warning names the other remedies
    assert '`placement="moment-matched"` or the DP controller' in warnings[0]
    # in 3-D (a new-user review: every step above 0.3 where `accuracy` found the choices right)
    # no warning of an unreliable prediction, but the count and the check to make
    for recs in records.values():
        for i, r in enumerate(recs):
            recs[i] = dataclasses.replace(r, states=np.zeros((r.states.shape[0], 3)))
    three = tuple(lost_mass_summary(records))
    assert {c.state_dim for c in three} == {3}
    text = _markdown({**_DEFINITION, "runs": 2}, study_statistics(records, "base"), [], None, approximation=three)
    assert not any(line.startswith("**Warning:") for line in text.splitlines())
    assert ("**`tree`'s lost mass is above 0.3** in 2 of its 5 steps (max |lost mass| 0.9). With 3 state "
            "dimensions that is common where the prediction is accurate") in text
    assert _report_line(text, "| `tree` |", section) == "| `tree` | 5 | 0.2 | 0.9 | 2 |"


def test_the_lost_mass_threshold_passes_the_robot_default_and_warns_for_the_rejected_spread(tmp_path):
    """The robot-wall study's own tree search (5 x 5 Gauss-Hermite, N = 4), the paper's grid at
    c = 2.5 and the grid at c = 3.0 that docs/hybrid_densities.md rejects. Every stored step's
    lost mass is recomputed from its measurement by the plain-loop reference of METHOD.md; the
    report's table is built by hand from the run files, and the warning names exactly the
    controllers with a step above LOST_MASS_WARNING: of these, the rejected spread alone."""
    import glob
    import json
    from nmpc_compare.study import ControllerSpec, write_report
    from nmpc_compare.study.report import LOST_MASS_WARNING
    from tests.hybrid_reference import reference_robot_lost_mass
    study = load_experiment("robot-wall").replace(runs=2, steps=3, controllers=[
        "deterministic", "stochastic-tree",
        ControllerSpec("stochastic-tree", {"placement": "grid", "spread": 2.5}, "grid-2.5"),
        ControllerSpec("stochastic-tree", {"placement": "grid", "spread": 3.0}, "grid-3.0")])
    out = str(tmp_path / "rw")
    run_study(study, out, workers=1, progress=False)
    write_report(out, study=study)
    text = open(out + "/report.md").read()
    section = "## Approximation diagnostics"
    lost = {}
    for path in sorted(glob.glob(out + "/runs/*/r*.json")):
        data = json.load(open(path))
        if data["name"] != "stochastic-tree":
            assert all(d is None or "max_abs_lost_mass" not in d for d in data["diagnostics"])
            continue
        placement = {"rule": data["settings"].get("placement", "gauss-hermite"),
                     "spread": data["settings"].get("spread", 2.5)}
        for y, d in zip(data["measurements"], data["diagnostics"]):
            assert d["max_abs_lost_mass"] == pytest.approx(reference_robot_lost_mass(y, study.horizon, **placement),
                                                           rel=1e-9, abs=1e-12)
            lost.setdefault(data["label"], []).append(abs(d["max_abs_lost_mass"]))
    assert sorted(lost) == ["grid-2.5", "grid-3.0", "stochastic-tree"]
    for label, values in lost.items():
        above = sum(v > LOST_MASS_WARNING for v in values)
        assert _report_line(text, f"| `{label}` |", section) == \
            f"| `{label}` | {len(values)} | {np.median(values):.3g} | {max(values):.3g} | {above} |"
    warned = {label for label, values in lost.items() if max(values) > LOST_MASS_WARNING}
    warnings = [line for line in text.splitlines() if line.startswith("**Warning:")]
    assert {label for label in lost if any(f"`{label}`" in w for w in warnings)} == warned
    assert len(warnings) == len(warned)
    # the threshold separates the rejected spread from the default and the paper's grid
    assert warned == {"grid-3.0"}
    assert "| `deterministic` |" not in text[text.index(section):]     # no lost mass recorded


# ------------------------------------------------------------------ value-function figure
def tank_with_region():
    return System(dynamics=lambda x, u: 0.9 * x + u, state_dim=1, inputs=[0.0, 2.0, 5.0],
                  process_noise=[[1.0]], measurement_noise=[[1.0]], region=([20.0], [60.0]), name="tank",
                  state_names=("level",), input_names=("inflow",))


TANK_DP = Study(experiment="tank-dp", system=tank_with_region, reward=tank_reward,
                initial=UniformBox([30.0], [50.0]), controllers=["deterministic", "stochastic-dp"],
                runs=2, steps=3, seed=3, horizon=2)


def _normal(x, m, v):
    return np.exp(-0.5 * (x - m) ** 2 / v) / np.sqrt(2 * np.pi * v)


def _tank_oracle_J1(x):
    """J_1(x) = g(x) + max_u E[g(x')], x' ~ N(0.9 x + u, 1), in closed form for the GM g."""
    m = 0.9 * np.asarray(x)[:, None] + np.array([0.0, 2.0, 5.0])[None]
    expected = 2.0 * _normal(m, 40.0, 10.0) - _normal(m, 30.0, 26.0)
    return 2.0 * _normal(x, 40.0, 9.0) - _normal(x, 30.0, 25.0) + expected.max(axis=1)


def test_value_function_of_a_1d_system_is_a_curve_over_the_state_with_a_policy_strip():
    """L1a: drawn for d = 1; J_1 and the stage-0 input against closed-form and quadrature oracles."""
    fig = value_function_figure(TANK_DP, TANK_DP.describe())
    assert fig is not None
    curve_ax = next(a for a in fig.axes if a.get_title().startswith("DP value function"))
    assert "Q" not in curve_ax.get_title()                   # Q is the process noise elsewhere
    x, y = next(line for line in curve_ax.get_lines() if line.get_label() == "J_1").get_data()
    assert (x[0], x[-1]) == pytest.approx((20.0, 60.0))          # the system's region
    inner = (x > 27.0) & (x < 56.0)        # every predicted mean at least 4 std inside the grid
    np.testing.assert_allclose(y[inner], _tank_oracle_J1(x[inner]), atol=2e-4)
    strip_ax = next(a for a in fig.axes if a.get_title().startswith("DP input inflow at stage 0"))
    assert strip_ax.get_xlabel() == "level"
    choice = np.asarray(strip_ax.collections[0].get_array()).reshape(-1)
    assert choice.size == x.size
    # the stage-0 input by quadrature of the oracle J_1: argmax_u E[J_1(x')], x' ~ N(0.9 x + u, 1)
    z, w = np.polynomial.hermite_e.hermegauss(60)
    means = 0.9 * x[:, None] + np.array([0.0, 2.0, 5.0])[None]
    q0 = np.stack([_tank_oracle_J1((means[:, j, None] + z[None]).ravel()).reshape(x.size, -1) @ (w / w.sum())
                   for j in range(3)], axis=1)
    clear = (np.sort(q0, axis=1)[:, -1] - np.sort(q0, axis=1)[:, -2] > 1e-3) & (x > 30.0) & (x < 56.0)
    assert clear.sum() > 100 and len(set(choice[clear])) >= 2
    np.testing.assert_array_equal(choice[clear], np.argmax(q0[clear], axis=1))
    bar_ax = next(a for a in fig.axes if a.get_xlabel() == "inflow")      # the system's input name
    assert [t.get_text() for t in bar_ax.get_xticklabels()] == ["0", "2", "5"]


def test_the_dp_grid_is_marked_faintly_or_only_by_its_box_when_large(robot_out, monkeypatch):
    """L1b: 945 points of the robot's default grid as small faint dots; above GRID_DOTS_MAX the box."""
    from matplotlib.patches import Rectangle
    from nmpc_compare.study import figures
    study, out = robot_out
    definition, _, _ = load_results(out)
    ax = value_function_figure(study, definition).axes[0]
    assert "Q" not in ax.get_title() and ax.get_title().startswith("DP value function J_1(x) = max_u")
    (dots,) = [c for c in ax.collections if c.get_offsets().shape[0] == 945]
    assert np.all(dots.get_sizes() <= 2.0) and dots.get_alpha() <= 0.5
    monkeypatch.setattr(figures, "GRID_DOTS_MAX", 900)
    ax = value_function_figure(study, definition).axes[0]
    assert not [c for c in ax.collections if c.get_offsets().shape[0] == 945]
    # the default grid covers the whole map: its outline would be the axes' frame (a review
    # found it invisible there), so the legend says so instead
    assert not [p for p in ax.patches if isinstance(p, Rectangle)]
    assert "DP grid: 945 points over the whole map" in [t.get_text() for t in ax.get_legend().get_texts()]
    # a grid inside the map: its box, dashed
    lo, hi = np.array([0.0, -1.0]), np.array([8.0, 1.0])
    inner = {**definition, "controllers": [
        {**c, "settings": {"grid": (lo.tolist(), hi.tolist(), [31, 41])}} if c["name"] == "stochastic-dp" else c
        for c in definition["controllers"]]}
    ax = value_function_figure(study, inner).axes[0]
    (box,) = [p for p in ax.patches if isinstance(p, Rectangle)]
    assert (box.get_x(), box.get_y()) == pytest.approx(tuple(lo)) and \
        (box.get_x() + box.get_width(), box.get_y() + box.get_height()) == pytest.approx(tuple(hi))
    assert "1271 points" in box.get_label() and box.get_linestyle() == "--"


def _rw_with_dp(tmp_path, **changes):
    study = load_experiment("robot-wall").replace(runs=1, steps=2, controllers=["deterministic", "stochastic-dp"],
                                                  **changes)
    out = str(tmp_path / "s")
    run_study(study, out, workers=1, progress=False)
    return study, out


def test_report_says_why_the_value_function_figure_is_missing(tmp_path, monkeypatch):
    """L1d: the figure stays optional, but report.md says in one line why it is left out; a
    model's error is named, an unexpected one (a bug) also warns with its traceback."""
    import os
    from nmpc_compare.study import figures, write_report
    study, out = _rw_with_dp(tmp_path, horizon=1)
    write_report(out, study=study)
    text = open(os.path.join(out, "report.md")).read()
    assert "value_function.png" not in text.replace("**value_function.png left out:**", "")
    assert "**value_function.png left out:** J_1 needs a horizon of at least 2, and this study's is 1." in text

    def raises(exc):
        def draw(*args):
            raise exc
        return draw
    study, out = _rw_with_dp(tmp_path / "h2", horizon=2)
    write_report(out, study=study)
    assert os.path.exists(os.path.join(out, "value_function.png"))     # drawn; stale once left out:
    monkeypatch.setattr(figures, "_value_function_2d", raises(ValueError("the grid\n is too large")))
    write_report(out, study=study)
    line = _report_line(open(os.path.join(out, "report.md")).read(), "**value_function.png left out:**")
    assert "ValueError: the grid is too large" in line and "bug" not in line
    assert not os.path.exists(os.path.join(out, "value_function.png"))
    monkeypatch.setattr(figures, "_value_function_2d", raises(TypeError("unsupported operand")))
    with pytest.warns(RuntimeWarning, match="Traceback"):
        write_report(out, study=study)
    line = _report_line(open(os.path.join(out, "report.md")).read(), "**value_function.png left out:**")
    assert "TypeError: unsupported operand" in line and "bug" in line
    assert not os.path.exists(os.path.join(out, "value_function.png"))


def plane():
    return System(dynamics=lambda x, u: x + u, state_dim=2, inputs=[[0.0, 0.0], [0.1, 0.0]],
                  process_noise=np.eye(2), measurement_noise=np.eye(2), region=([-3.0, -3.0], [3.0, 3.0]))


def signed_reward():
    return Reward(MixtureFunction(gm_weights=[1.0, -0.5], gm_means=[[0.0, 0.0], [1.5, 0.0]],
                                  gm_covs=[np.eye(2) * 0.5, np.eye(2) * 0.3]))


def positive_reward():
    return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2) * 0.5]))


@pytest.mark.parametrize("reward, zero_entry", [(signed_reward, True), (positive_reward, False)])
def test_the_zero_level_of_a_signed_reward_has_a_legend_entry(reward, zero_entry):
    from matplotlib.colors import to_rgba
    study = Study(experiment="plane", system=plane, reward=reward, initial=UniformBox([-1.0, -1.0], [1.0, 1.0]),
                  controllers=["deterministic"], runs=1, steps=1)
    ax = reward_figure(study, study.describe()).axes[0]
    legend = ax.get_legend()
    texts = [t.get_text() for t in legend.get_texts()]
    assert ("g_0^x = 0" in texts) == zero_entry
    if zero_entry:
        handle = legend.legend_handles[texts.index("g_0^x = 0")]
        assert to_rgba(handle.get_color()) == to_rgba("w") and handle.get_linestyle() == "--"


def _line3():
    return System(dynamics=lambda x, u: x + ca.vertcat(u, 0, 0), state_dim=3, inputs=[-1.0, 1.0],
                  process_noise=np.eye(3) * 0.1, measurement_noise=np.eye(3) * 0.1)


def _bowl3():
    return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0, 0.0]], gm_covs=[np.eye(3)]))


def test_a_slice_of_a_mixture_function_is_its_values_with_the_other_coordinates_held():
    """reward_slice's closed-form conditional against the 3-D and 4-D functions evaluated at the
    same points directly, for correlated components of signed weights."""
    from nmpc_compare.study.figures import reward_slice
    rng = np.random.default_rng(3)
    for d in (3, 4):
        covs = []
        for _ in range(3):
            a = rng.normal(size=(d, d))
            covs.append(a @ a.T / d + 0.2 * np.eye(d))
        fn = MixtureFunction(gm_weights=[1.0, -0.4, 0.7], gm_means=rng.normal(size=(3, d)), gm_covs=covs,
                             dm_weights=[0.5], dm_points=[np.arange(d, dtype=float)])
        fixed = rng.normal(size=d - 2)
        plane = reward_slice(fn, fixed)
        pts = rng.normal(size=(50, 2)) * 1.5
        full = np.concatenate([pts, np.tile(fixed, (50, 1))], axis=1)
        np.testing.assert_allclose(plane.evaluate_gm(pts), fn.evaluate_gm(full), rtol=1e-10, atol=1e-14)
        np.testing.assert_array_equal(plane.dm_points, [[0.0, 1.0]])
        np.testing.assert_array_equal(plane.dm_weights, [0.5])


def test_a_three_dimensional_study_draws_its_reward_over_the_first_two_coordinates_with_the_paths(tmp_path):
    """From 3-D on, reward.png is g_0^x over (x0, x1) with x2 held where g_0^x is largest (the
    bowl's centre, 0.6, to the grid's spacing), and run 0's paths of every controller in that
    plane are the stored states' first two coordinates."""
    from nmpc_compare.study import write_report
    from nmpc_compare.study.figures import reward_plane_figure

    def bowl():
        return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0, 0.6]], gm_covs=[np.eye(3)]))
    study = Study(experiment="three", system=_line3, reward=bowl, initial=UniformBox([0.0] * 3, [1.0] * 3),
                  controllers=["deterministic", "stochastic-tree"], runs=2, steps=3, seed=0, horizon=1)
    out = str(tmp_path / "three")
    run_study(study, out, workers=1, progress=False)
    write_report(out, study=study)
    text = open(os.path.join(out, "report.md")).read()
    assert "reward.png left out" not in text and os.path.getsize(os.path.join(out, "reward.png")) > 10_000
    records = ResultStore(out).records()
    ax = reward_plane_figure(study, study.describe(), records, 0).axes[0]
    title = ax.get_title()
    held = float(title.split("x2 = ")[1].split()[0])
    assert abs(held - 0.6) <= 1.5 / (int(200_000 ** (1 / 3)) - 1) / 2 + 1e-3, title     # the box, padded, is 1.5 wide
    assert "(where it is largest)" in title
    lines = {line.get_label(): line for line in ax.get_lines()}
    for label in ("deterministic", "stochastic-tree"):
        line = lines[f"{label}, run 0"]
        np.testing.assert_array_equal(np.column_stack(line.get_data()), records[label][0].states[:, :2])


def test_the_baseline_table_shows_ties_and_says_how_its_p_values_were_computed():
    """A statistics review: a win rate of 17 % was 2 wins, 8 ties and 2 losses, and nothing
    showed the ties; the Wilcoxon p-value's method was unstated."""
    from nmpc_compare.study import study_statistics
    from nmpc_compare.study.report import _markdown
    base = [0.5, 0.6, 0.4, 0.55, 0.45, 0.5]
    other = [0.6, 0.6, 0.4, 0.5, 0.45, 0.5]           # 1 win, 4 ties, 1 loss
    records = {"base": [run_record("base", r, [v] * 3) for r, v in enumerate(base)],
               "a": [run_record("a", r, [v] * 3) for r, v in enumerate(other)]}
    text = _markdown({**_DEFINITION, "runs": 6}, study_statistics(records, "base"), [], None)
    assert _column(text, "| controller |", "win rate (wins / ties / losses)", "| `a` |") == "17 % (1 / 4 / 1)"
    assert "its p-value exact (at most 50 nonzero differences; tied magnitudes share their mean rank)" in text
    assert "raw, with the Holm-adjusted value per test across the controllers in brackets" in text
    assert "Normalised values unstable" not in text
    # a baseline whose mean is barely positive: the ratio is flagged as unstable
    tiny = [0.02, -0.015, 0.01, -0.012, 0.004, -0.006]
    records["base"] = [run_record("base", r, [v] * 3) for r, v in enumerate(tiny)]
    text = _markdown({**_DEFINITION, "runs": 6}, study_statistics(records, "base"), [], None)
    from scipy import stats as sps
    ci = sps.ttest_1samp(tiny, 0.0).confidence_interval(0.95)
    assert ("**Normalised values unstable:** the baseline's mean reward on the runs it shares with `a` "
            f"([{ci.low:.4g}, {ci.high:.4g}] on 6) is positive but its 95 % interval there contains 0") in text


def test_the_unstable_ratio_is_judged_on_the_runs_each_controller_shares_with_the_baseline():
    """A review: the warning looked at the baseline's interval over all its runs, so a controller
    that completed only the runs where the baseline's reward is near 0 had its ratio (875 %,
    with a narrow-looking normalised interval) shown without it. Identical controllers, whose
    ratio is 1 whatever the baseline's mean, are not flagged."""
    from scipy import stats as sps
    from nmpc_compare.study import study_statistics
    from nmpc_compare.study.report import _markdown
    base = [0.02, -0.01, 0.015, -0.012, 0.004, 0.01, 1.2, 1.1, 1.3, 0.9, 1.0, 1.25]
    records = {"base": [run_record("base", r, [v] * 2) for r, v in enumerate(base)],
               "few": [run_record("few", r, [v + 0.05] * 2, status="ok" if r < 6 else "failed")
                       for r, v in enumerate(base)],
               "same": [run_record("same", r, [v] * 2) for r, v in enumerate(base)]}
    low = sps.ttest_1samp(base, 0.0).confidence_interval(0.95).low
    assert low > 0                              # over all its runs the baseline's mean is clearly positive
    paired = sps.ttest_1samp(base[:6], 0.0).confidence_interval(0.95)
    assert paired.low < 0 < paired.high         # but not on the six runs `few` completed
    text = _markdown({**_DEFINITION, "runs": 12}, study_statistics(records, "base"), [], None)
    note = next(line for line in text.splitlines() if line.startswith("**Normalised values unstable:**"))
    assert f"`few` ([{paired.low:.4g}, {paired.high:.4g}] on 6)" in note and "`same`" not in note
    # every difference a tie: the footnote gives the p-value the table shows, 1
    text = _markdown({**_DEFINITION, "runs": 12}, study_statistics({k: records[k] for k in ("base", "same")}, "base"),
                     [], None)
    assert "Normalised values unstable" not in text
    assert _column(text, "| controller |", "p Wilcoxon (Holm)", "| `same` |") == "1 (1)"
    assert "its p-value 1 where every paired difference is a tie (none to rank)" in text


def test_the_report_reloads_a_study_with_the_initial_box_its_runs_were_drawn_from(tmp_path):
    """A study of a registered experiment with its own initial box, reported from the directory
    alone: the identity covers the box, so the re-loaded study must take the stored box to be
    recognised (a second mutation audit: not applying it had survived; the report then left out
    the reward and value-function figures as if the experiment had been edited)."""
    from nmpc_compare.study import write_report
    study = load_experiment("robot-wall").replace(runs=1, steps=2, controllers=["deterministic", "stochastic-dp"],
                                                  initial=UniformBox([1.0, -0.2], [3.0, 0.2]))
    out = tmp_path / "o"
    run_study(study, out, workers=1)
    write_report(out)
    text = (out / "report.md").read_text()
    assert "defines another study now" not in text
    assert (out / "reward.png").is_file() and (out / "value_function.png").is_file()
    # a directory stored before the identity had box points (no run since upgraded its manifest),
    # whose run files do not name their study
    import json
    manifest = json.loads((out / "study.json").read_text())
    manifest["identity"] = study.legacy_identity()
    (out / "study.json").write_text(json.dumps(manifest))
    for path in (out / "runs").glob("*/r*.json"):
        record = json.loads(path.read_text())
        record.pop("study")
        path.write_text(json.dumps(record))
    os.unlink(out / "reward.png")
    write_report(out)
    assert "defines another study now" not in (out / "report.md").read_text() and (out / "reward.png").is_file()


def test_a_three_dimensional_study_leaves_out_the_value_function_without_building_the_dp(monkeypatch):
    """A new-user review: the report built a 3-D DP's value functions (42 of its 45 s), only to
    leave the figure out for the dimension."""
    from nmpc_compare.study import closed_loop
    from nmpc_compare.study.figures import _value_function_dp

    def refuse(*args, **kwargs):
        raise AssertionError("the DP was built")
    monkeypatch.setattr(closed_loop, "_controller", refuse)
    study = Study(experiment="three", system=_line3, reward=_bowl3, initial=UniformBox([0.0] * 3, [1.0] * 3),
                  controllers=["deterministic", "stochastic-dp"], runs=1, steps=2, seed=0, horizon=2)
    assert _value_function_dp(study, study.describe()) == (None, "the state has 3 dimensions; the figure shows 1 or 2")


def test_the_report_says_what_each_label_is_and_with_which_settings():
    """A new-user review: report.md gave labels only, so two studies of one system with other
    estimators or grids read alike."""
    from nmpc_compare.study import study_statistics
    from nmpc_compare.study.report import _markdown
    records = {"base": [run_record("base", r, [0.5] * 3) for r in range(2)],
               "coarse": [run_record("coarse", r, [0.6] * 3) for r in range(2)]}
    definition = {**_DEFINITION, "runs": 2, "controllers": [
        {"label": "base", "name": "deterministic", "settings": {}},
        {"label": "coarse", "name": "stochastic-tree", "settings": {"points_per_axis": 3, "estimator": "ekf"}}]}
    text = _markdown(definition, study_statistics(records, "base"), [], None)
    assert "- `base`: `deterministic`, defaults" in text
    assert '- `coarse`: `stochastic-tree`, {"estimator": "ekf", "points_per_axis": 3}' in text
    assert "the horizon is the study's N = 2 unless a setting says otherwise" in text


def test_a_three_dimensional_reward_of_obstacles_only_is_drawn_where_it_is_largest_in_size():
    """A review: with only negative weights the plane was held where g is largest, its ~0 at the
    region's edge, and the obstacles were not in the figure; it is held where |g| is largest.
    Also in 10-D, without a grid of 5^10 points."""
    from nmpc_compare.study.figures import _largest_at
    pit = MixtureFunction(gm_weights=[-1.0, -0.5], gm_means=[[0.2, 0.1, 0.7], [0.9, 0.9, 0.1]],
                          gm_covs=[np.eye(3) * 0.05, np.eye(3) * 0.05])
    point, by_size = _largest_at(pit, np.zeros(3), np.ones(3))
    np.testing.assert_allclose(point, [0.2, 0.1, 0.7], atol=1.0 / (int(200_000 ** (1 / 3)) - 1) / 2 + 1e-12)
    assert by_size
    goal = MixtureFunction(gm_weights=[1.0, -3.0], gm_means=[[0.8, 0.8, 0.3], [0.2, 0.2, 0.6]],
                           gm_covs=[np.eye(3) * 0.05, np.eye(3) * 0.01])
    point, by_size = _largest_at(goal, np.zeros(3), np.ones(3))       # a goal: its peak, not the pit
    assert not by_size and np.linalg.norm(point - [0.8, 0.8, 0.3]) < 0.05
    d = 10
    wide = MixtureFunction(gm_weights=[1.0], gm_means=[np.full(d, 0.3)], gm_covs=[np.eye(d)])
    point, _ = _largest_at(wide, np.zeros(d), np.ones(d))
    np.testing.assert_allclose(point, np.full(d, 0.3))


def test_a_time_variant_reference_is_drawn_held_over_each_step():
    """The state of largest g_k^x is the reward's schedule, constant over a step: drawn with
    slopes, a review read ramps between the steps where it switches."""
    records = {"base": [run_record("base", 0, [0.5] * 3)]}
    best = np.array([[0.0, 2.0], [0.0, 2.0], [1.0, 2.0], [1.0, 3.0]])
    fig = trajectories_figure(records, 0, ["x", "v"], best_states=best)
    for i in range(2):
        (ref,) = [line for line in fig.axes[i].get_lines() if line.get_label() == "largest g_k^x"]
        assert ref.get_drawstyle() == "steps-post"
        np.testing.assert_array_equal(ref.get_ydata(), best[:, i])


def _g(mean):
    return MixtureFunction(gm_weights=[1.0], gm_means=[[mean]], gm_covs=[[[1.0]]])


@pytest.mark.parametrize("reward, note", [
    (Reward(_g(0.0)), None),
    (Reward(_g(0.0), terminal=_g(0.0)), None),                          # equal values, another object
    (Reward(_g(0.0), terminal=_g(3.0)), "the terminal reward g_N (n = N = 3) differ from it"),
    (Reward([_g(0.0), _g(1.0), _g(0.0)]), "the state reward of plan stage n = 1 differ"),
    (Reward([_g(0.0), _g(1.0), _g(2.0)]),
     "the state reward of plan stages n = 1, 2 and the terminal reward g_N (n = N = 3) differ from it"),
])
def test_the_report_says_when_the_controllers_plan_with_rewards_that_reward_png_does_not_draw(reward, note):
    """A review's cart planned towards Dirac stage and terminal rewards that the report never
    showed: reward.png draws g_0^x only."""
    import types
    from nmpc_compare.study import study_statistics
    from nmpc_compare.study.report import _markdown
    records = {"base": [run_record("base", r, [0.5] * 3) for r in range(2)]}
    definition = {**_DEFINITION, "runs": 2, "horizon": 3}
    study = types.SimpleNamespace(problem=(None, reward))
    stats = study_statistics(records, "base")
    text = _markdown(definition, stats, ["reward.png"], None, study=study)
    assert ("**reward.png draws g_0^x**" in text) == (note is not None)
    if note:
        assert note in text
    assert "reward.png draws" not in _markdown(definition, stats, [], None, study=study)


def test_the_inputs_are_labelled_with_the_systems_input_names(tmp_path):
    """A review: the input panels said only "input u"; a system names its input components
    as it names its states."""
    from nmpc_compare.study import write_report
    run_study(TANK_DP, str(tmp_path), workers=1, progress=False)
    definition, records, _ = load_results(str(tmp_path))
    fig = trajectories_figure(records, 0, ["level"], input_names=list(tank_with_region().input_names))
    assert [a.get_ylabel() for a in fig.axes] == ["level", "input inflow"]
    write_report(str(tmp_path), study=TANK_DP)      # the report passes the system's names
    two = System(dynamics=lambda x, u: x + u[0] * ca.cos(u[1]), state_dim=1, inputs=[[1.0, 0.0], [1.0, 1.0]],
                 process_noise=[[0.1]], measurement_noise=[[0.1]])
    assert two.input_names == ("u[0]", "u[1]") and tank().input_names == ("u",)
    with pytest.raises(ValueError, match=r"^input_names must name the 2 component\(s\) of an input, got 1"):
        dataclasses.replace(two, input_names=("speed",))
    with pytest.raises(TypeError, match=r"^input_names must be a sequence \(tuple or list\) of names"):
        dataclasses.replace(two, input_names="speed")


def test_odd_labels_keep_the_tables_and_figures_whole(tmp_path):
    """A review: a | in a label split its table cells, a newline split the rows and the closing
    lines, and a 155-character label collapsed the figures' panels (with warnings on stderr)."""
    import re
    import warnings
    from nmpc_compare.study import ControllerSpec, write_report
    from nmpc_compare.cli import summary_lines
    with pytest.raises(ValueError, match=r"must not hold control characters"):
        ControllerSpec("deterministic", {}, "tree\nseven")
    with pytest.raises(ValueError, match=r"begin or end with a space"):
        ControllerSpec("deterministic", {}, " padded")
    long = "a-very-long-label-" * 6
    study = TANK.replace(controllers=[ControllerSpec("deterministic", {}, "base | 1"),
                                      ControllerSpec("stochastic-tree", {}, long)], baseline="base | 1", runs=2)
    out = str(tmp_path / "o")
    run_study(study, out, workers=1, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no matplotlib warning about the layout
        write_report(out, study=study)
    text = open(os.path.join(out, "report.md")).read()
    for table in re.findall(r"(?m)((?:^\|.*\|\n)+)", text):
        rows = table.strip().splitlines()
        widths = {len(re.split(r"(?<!\\)\|", row)) for row in rows}
        assert len(widths) == 1, rows                   # every row has the header's cells
    assert "`base \\| 1` (baseline)" in text and f"`{long}`" in text     # whole in the text
    definition, records, stats = load_results(out)
    fig = trajectories_figure(records, 0, ["level"])
    labels = [t.get_text().split(" (same as ")[0] for t in fig.legends[0].get_texts()]
    assert labels == ["base | 1", long[:39] + "…"]
    # a controller whose runs all failed has no mean: "–" in the closing lines, as in the report
    failed = {"base": [run_record("base", r, [0.5] * 3) for r in range(2)],
              "broken": [run_record("broken", r, [0.0] * 3, status="failed") for r in range(2)]}
    (line,) = [ln for ln in summary_lines(study_statistics_of(failed), 2) if ln.lstrip().startswith("broken")]
    assert "mean –" in line and "nan" not in line


def study_statistics_of(records):
    """Statistics of records whose baseline is "base"."""
    from nmpc_compare.study import study_statistics
    return study_statistics(records, "base")


def test_a_two_dimensional_reward_figure_shows_the_example_runs_paths(robot_out):
    """A reviewer: for a navigation task the paths over the reward are the key figure, and the
    2-D reward figure drew none (the 3-D one did)."""
    from nmpc_compare.study.figures import reward_figure
    study, out = robot_out
    definition, records, _ = load_results(out)
    ax = reward_figure(study, definition, records, 0).axes[0]
    for label, recs in records.items():
        (path,) = [line for line in ax.get_lines() if line.get_label() == f"{label}, run 0"]
        np.testing.assert_array_equal(np.column_stack(path.get_data()), recs[0].states[:, :2])
    assert not [line for line in reward_figure(study, definition).axes[0].get_lines() if "run 0" in line.get_label()]


def test_controllers_with_the_same_run_say_so_in_the_legend(robot_out):
    """A new user could not see stochastic-tree in run 0's figures: its path was the DP's, and the
    nested widths differ by a fraction of a pixel at the figure's scale."""
    _, out = robot_out
    _, records, _ = load_results(out)
    records = dict(records)
    records["twin"] = records["deterministic"]           # the same run, by construction
    traj = trajectories_figure(records, 0, ["x", "alpha"])
    (legend,) = traj.legends
    names = [t.get_text() for t in legend.get_texts()]
    assert names[0] == "deterministic" and names[-1] == "twin (same as deterministic)"
    order = list(records)
    for i, (label, name) in enumerate(zip(order, names)):     # each names the first earlier one of its run
        earlier = [o for o in order[:i] if np.array_equal(records[o][0].states, records[label][0].states)
                   and np.array_equal(records[o][0].inputs, records[label][0].inputs)]
        assert name == (f"{label} (same as {earlier[0]})" if earlier else label)
    assert [line.get_label() for line in traj.axes[0].get_lines()] == list(records)     # the lines keep theirs
    # a label that begins with "_" (which matplotlib leaves out of a legend it builds) keeps its entry
    under = {"_first": records["deterministic"], **records}
    (legend,) = trajectories_figure(under, 0, ["x", "alpha"]).legends
    names = [t.get_text() for t in legend.get_texts()]
    assert names[:2] == ["_first", "deterministic (same as _first)"] and len(names) == len(under)
    steps = step_reward_figure(records, 0)
    assert [t.get_text() for t in steps.axes[0].get_legend().get_texts()][-1] == "twin (run 0 same as deterministic)"


def test_the_policy_panels_title_wraps_instead_of_running_into_the_value_panels(robot_out):
    """A new user's input names ("speed [m/step]", "heading [rad]") ran the two titles together."""
    import dataclasses
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from nmpc_compare import make_controller
    from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
    from nmpc_compare.study.figures import _value_function_drawing
    _, out = robot_out
    definition, _, _ = load_results(out)
    plain = robot_wall_system()
    named = dataclasses.replace(plain, input_names=("steering rate of the robot [rad/step]",))
    from nmpc_compare import TimeVariantReward
    stage = robot_wall_reward().stage(0)
    timed = TimeVariantReward(lambda k: stage)            # titles say "(plan starting at k = 0)"
    for system, reward, wrapped in ((plain, robot_wall_reward(), False), (named, robot_wall_reward(), True),
                                    (plain, timed, True)):
        fig = _value_function_drawing(make_controller("stochastic-dp", system, reward, horizon=2), definition)
        FigureCanvasAgg(fig).draw()
        value_ax, policy_ax = [a for a in fig.axes if a.get_title()]
        assert ("\n" in policy_ax.get_title()) == wrapped
        assert value_ax.get_title().endswith("\n(plan starting at k = 0)") == (reward is timed)
        renderer = fig.canvas.get_renderer()
        title = value_ax.title.get_window_extent(renderer)
        assert not title.overlaps(policy_ax.title.get_window_extent(renderer))
        assert title.x0 >= 0 and title.x1 <= fig.bbox.x1         # inside the canvas (it ran out on the left)


def test_the_report_says_why_it_has_no_trajectories_when_no_run_was_completed_by_every_controller(tmp_path):
    """A review: with no run that every controller completed, trajectories.png and
    step_reward.png were left out without a word."""
    import dataclasses
    from nmpc_compare.study import write_report
    study = TANK.replace(experiment="tank-no-common", runs=2, steps=2)
    out = str(tmp_path / "o")
    run_study(study, out, workers=1, progress=False)
    store = ResultStore(out)
    records = store.records()
    for label, run in (("deterministic", 0), ("stochastic-tree", 1)):     # each fails on the other's run
        store.write(dataclasses.replace(records[label][run], status="failed", error="RuntimeError: boom"))
    write_report(out, study=study)
    text = open(os.path.join(out, "report.md")).read()
    assert not os.path.exists(os.path.join(out, "trajectories.png"))
    assert ("**trajectories.png and step_reward.png left out:** no run was completed by every controller"
            in text)
    store.write(records["deterministic"][0])            # run 0 completed by both again: drawn, no note
    write_report(out, study=study)
    text = open(os.path.join(out, "report.md")).read()
    assert os.path.exists(os.path.join(out, "trajectories.png")) and "left out:**" not in text
