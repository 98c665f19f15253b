"""The nmpc-compare command: list, run (registered and file experiments), report, bad arguments."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from nmpc_compare.cli import main
from nmpc_compare.study import StudyError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def one_line_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmpc-compare: error:"), err
    return err[0]


def test_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "robot-wall" in out and "deterministic" in out
    # each controller with its settings and their defaults
    assert ("  stochastic-tree: horizon=4, estimator=None (N(y_k, R), the current measurement alone), "
            "points_per_axis=5, placement='gauss-hermite'") in out
    # each with the first line of its docstring, under it (experiments: on the same line)
    from nmpc_compare.controllers import StochasticTreeSearch
    lines = out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("  stochastic-tree:"))
    assert lines[at + 1] == "      " + StochasticTreeSearch.__doc__.strip().splitlines()[0]
    import experiments.robot_wall
    assert "  robot-wall: " + experiments.robot_wall.__doc__.strip().splitlines()[0] in lines


@pytest.mark.parametrize("argv, message", [
    (["run", "no-such-experiment"], "unknown experiment"),
    (["run", "robot-wall", "--runs", "0"], "positive integer"),
    (["run", "robot-wall", "--runs", "-3"], "positive integer"),
    (["run", "robot-wall", "--steps", "x"], "positive integer"),
    (["run", "robot-wall", "--controllers", "deterministic,nope"],
     "unknown controller 'nope': neither a label of the study's controllers (deterministic, stochastic-tree, "
     "stochastic-dp, ekf-ipopt, ekf-bonmin, particle) nor a registered name ("),     # (others' tests register more)
    (["frobnicate"], "invalid choice"),
    (["run"], "required"),
])
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "o")] if argv[:1] == ["run"] and len(argv) > 1 else argv) == 2
    assert message in one_line_error(capsys)


def test_report_of_a_directory_without_a_study(capsys, tmp_path):
    assert main(["report", str(tmp_path)]) == 2
    assert "holds no study" in one_line_error(capsys)


def test_run_then_report_and_refuse_another_study(capsys, tmp_path):
    out = str(tmp_path / "rw")
    argv = ["run", "robot-wall", "--runs", "3", "--steps", "4", "--workers", "1", "--controllers",
            "stochastic-tree", "--out", out, "--no-progress"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "6 (controller, run) pairs computed" in err   # the baseline is always included
    # the report's own time is said where it is a second or more (a new user's took 41 s, silently)
    assert re.search(r"; report(, written in \d+\.\d s)?: " + re.escape(os.path.join(out, "report.md")), err), err
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert set(summary) == {"experiment", "runs", "steps", "seed", "baseline", "controllers", "comparisons"}
    assert (summary["experiment"], summary["runs"], summary["steps"], summary["baseline"]) == \
        ("robot-wall", 3, 4, "deterministic")
    assert set(summary["controllers"]) == {"deterministic", "stochastic-tree"}
    for c in summary["controllers"].values():
        assert set(c) == {"mean_reward", "normalized", "ci95", "win_rate", "failed_runs", "step_time_median_s"}
        assert len(c["ci95"]) == 2 and isinstance(c["failed_runs"], int)
    assert summary["controllers"]["deterministic"]["normalized"] == 1.0
    assert [(c["a"], c["b"], c["test"]) for c in summary["comparisons"]] == \
        [("stochastic-tree", "deterministic", t) for t in ("ttest_rel", "wilcoxon", "sign")]
    for c in summary["comparisons"]:
        assert set(c) == {"a", "b", "test", "statistic", "pvalue", "pvalue_holm"}
    for fig in ("trajectories.png", "step_reward.png", "differences.png", "reward.png"):
        with open(os.path.join(out, fig), "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    report = open(os.path.join(out, "report.md")).read()
    assert "| `stochastic-tree` | 3 | 0 |" in report and "nmpc-compare run robot-wall" in report
    # rebuild the report from the stored runs alone
    os.remove(os.path.join(out, "summary.json"))
    assert main(["report", out]) == 0
    assert json.load(open(os.path.join(out, "summary.json"))) == summary
    capsys.readouterr()
    # the same output directory with another seed is another study
    assert main(argv[:-1] + ["--seed", "9", "--no-progress"]) == 2
    assert "another study" in one_line_error(capsys)


def test_the_console_script_runs_the_documented_example(tmp_path):
    """docs/own_study.md: the example file, run with the documented command."""
    text = open(os.path.join(ROOT, "docs", "own_study.md")).read()
    code = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    assert len(code.strip().splitlines()) < 40
    (tmp_path / "heater.py").write_text(code)
    command = re.search(r"^    (nmpc-compare run heater\.py.*)$", text, re.M).group(1).split()
    exe = os.path.join(os.path.dirname(sys.executable), "nmpc-compare")
    exe = exe if os.path.exists(exe) else "nmpc-compare"
    # fewer runs than the file's, to stay fast; the file's own values are tested in-process below
    res = subprocess.run([exe, *command[1:], "--runs", "4", "--steps", "5"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    assert "8/8" in res.stderr and "run" in res.stderr          # the progress bar: runs done, rate
    summary = json.load(open(tmp_path / "out" / "heater" / "summary.json"))
    assert summary["experiment"] == "heater" and summary["runs"] == 4
    assert set(summary["controllers"]) == {"deterministic", "stochastic-tree"}
    assert all(c["failed_runs"] == 0 for c in summary["controllers"].values())
    # the Python snippet of the page, saved as a script and run with python (its worker
    # processes re-import it): on the same directory everything is already stored ...
    snippet = re.findall(r"```python\n(.*?)```", text, re.S)[1]
    assert 'if __name__ == "__main__":' in snippet
    small = snippet.replace("run_study(study,", "run_study(study.replace(runs=4, steps=5),")
    assert small != snippet
    env = dict(os.environ, PYTHONPATH=ROOT)
    (tmp_path / "py_study.py").write_text(small + "    print(stats.to_frame().shape)\n")
    res = subprocess.run([sys.executable, "py_study.py"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=180, env=env)
    assert res.returncode == 0, res.stderr
    assert "(2," in res.stdout
    # ... and in a new directory its two workers compute the same results as the command did
    (tmp_path / "py_study2.py").write_text(small.replace('"out/heater"', '"out/heater2"'))
    res = subprocess.run([sys.executable, "py_study2.py"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=180, env=env)
    assert res.returncode == 0, res.stderr
    again = json.load(open(tmp_path / "out" / "heater2" / "summary.json"))
    for name, c in summary["controllers"].items():
        assert again["controllers"][name]["mean_reward"] == c["mean_reward"], name


def test_figures_drawn_in_worker_processes_equal_those_drawn_here(tmp_path):
    from nmpc_compare.study import load_experiment, run_study, write_report

    study = load_experiment("robot-wall").replace(runs=3, steps=4, horizon=2,
                                                  controllers=["deterministic", "stochastic-dp"])
    out = str(tmp_path / "s")
    run_study(study, out, workers=2)
    pngs = ("trajectories.png", "step_reward.png", "differences.png", "reward.png", "value_function.png")
    write_report(out, study=study, workers=1)
    here = {f: open(os.path.join(out, f), "rb").read() for f in pngs}
    report = open(os.path.join(out, "report.md")).read()
    for f in pngs:
        os.remove(os.path.join(out, f))
    write_report(out, study=study, workers=2)
    assert open(os.path.join(out, "report.md")).read() == report
    for f in pngs:          # same figure, drawn by another process (Agg is deterministic)
        assert open(os.path.join(out, f), "rb").read() == here[f], f


def test_a_missing_saved_value_function_exits_2_with_one_line(capsys, tmp_path):
    study = tmp_path / "missing_vf.py"
    study.write_text(
        "from experiments.robot_wall import make_study\n"
        "study = make_study().replace(runs=2, steps=2, controllers=[\n"
        "    ('deterministic', {}), ('stochastic-dp', {'value_function': 'no/such/vf.npz'})])\n")
    assert main(["run", str(study), "--out", str(tmp_path / "o"), "--workers", "1", "--no-progress"]) == 2
    line = one_line_error(capsys)
    assert "stochastic-dp" in line and "value_function: no such file or folder 'no/such/vf.npz'" in line


def test_a_study_file_building_on_a_registered_experiment_runs_its_own_study(tmp_path):
    from nmpc_compare.study import load_experiment
    own = tmp_path / "own.py"
    own.write_text("from experiments.robot_wall import make_study\n"
                   "study = make_study().replace(runs=3, steps=5)\n")
    s = load_experiment(str(own))
    assert (s.runs, s.steps) == (3, 5)          # the file's study, not the imported make_study()
    both = tmp_path / "both.py"
    both.write_text("from experiments.robot_wall import make_study as _m\n"
                    "study = _m()\n"
                    "def make_study():\n    return _m()\n")
    with pytest.raises(StudyError, match="defines both a module-level 'study' and a 'make_study\\(\\)'"):
        load_experiment(str(both))


def test_a_study_file_that_fails_to_load_exits_2_with_one_line(capsys, tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import numpy as np\n\nfrom .robot_wall import CONTROLLERS\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    line = one_line_error(capsys)
    assert "failed to load (line 3): ImportError: attempted relative import" in line


def test_more_workers_than_cpus_is_allowed_with_a_note(tmp_path, capsys, monkeypatch):
    """A robustness review: 16 workers on 2 CPUs took 7.1 s for a study that took 0.2 s with
    one, without a word. The results are the same; the command says why it is slower."""
    import nmpc_compare.cli as cli
    from nmpc_compare.study import ResultStore
    monkeypatch.setattr(cli.os, "cpu_count", lambda: 1)
    argv = ["run", "robot-wall", "--runs", "1", "--steps", "2", "--controllers", "deterministic", "--no-progress"]
    assert main(argv + ["--workers", "2", "--out", str(tmp_path / "two")]) == 0
    err = capsys.readouterr().err
    assert ("nmpc-compare: note: --workers 2 is more than this machine's 1 CPU; the pairs run no faster "
            "than with 1") in err
    assert main(argv + ["--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert "note:" not in capsys.readouterr().err
    key = next(iter(ResultStore(tmp_path / "one").records()))
    (a,), (b,) = ResultStore(tmp_path / "one").records()[key], ResultStore(tmp_path / "two").records()[key]
    assert a.same_result(b)


def _files(directory):
    """{relative path: bytes} of every file under ``directory``, hidden ones included."""
    found = {}
    for where, _, names in os.walk(directory):
        for name in names:
            path = os.path.join(where, name)
            with open(path, "rb") as fh:
                found[os.path.relpath(path, directory)] = fh.read()
    return found


def test_report_to_another_directory_leaves_the_stored_study_as_it_is(capsys, tmp_path):
    """`report DIR --to OUT`: the report of DIR's runs in OUT, DIR unchanged to the byte (also
    a copy without its lock file, which is not created); a stale figure of an earlier report in
    OUT goes, a figure-named file in a folder without a report stays; OUT may not hold a study,
    be a file, or lie inside DIR."""
    import shutil
    out, dest = str(tmp_path / "rw"), str(tmp_path / "elsewhere" / "report")
    assert main(["run", "robot-wall", "--runs", "3", "--steps", "4", "--workers", "1", "--controllers",
                 "stochastic-tree", "--out", out, "--no-progress"]) == 0
    copy = str(tmp_path / "copy")
    shutil.copytree(out, copy)
    os.remove(os.path.join(copy, ".lock"))
    copied = _files(copy)
    mine = str(tmp_path / "mine")
    os.makedirs(mine)
    with open(os.path.join(mine, "value_function.png"), "wb") as fh:     # a user's own file
        fh.write(b"my figure")
    assert main(["report", copy, "--to", mine]) == 0
    assert _files(copy) == copied                                        # no lock file made
    assert open(os.path.join(mine, "value_function.png"), "rb").read() == b"my figure"
    before = _files(out)
    os.makedirs(dest)
    with open(os.path.join(dest, "report.md"), "w") as fh:               # an earlier report ...
        fh.write("another study's report")
    with open(os.path.join(dest, "value_function.png"), "wb") as fh:     # ... and its figure (no DP here)
        fh.write(b"another study's figure")
    capsys.readouterr()
    assert main(["report", out, "--to", dest]) == 0
    assert capsys.readouterr().out.strip() == os.path.join(dest, "report.md")
    assert _files(out) == before
    made = _files(dest)
    assert sorted(made) == sorted(n for n in before if "/" not in n and n[0] != "." and n != "study.json")
    for name in ("report.md", "summary.json"):              # the same report as in DIR itself
        assert made[name] == before[name], name
    assert all(made[n].startswith(b"\x89PNG\r\n\x1a\n") for n in made if n.endswith(".png"))
    assert main(["report", out, "--to", out]) == 0          # DIR itself: the report in place
    capsys.readouterr()
    assert main(["report", dest, "--to", out]) == 2          # dest holds no study
    assert "holds no study" in one_line_error(capsys)
    other = str(tmp_path / "other")
    assert main(["run", "robot-wall", "--runs", "1", "--steps", "2", "--workers", "1", "--controllers",
                 "deterministic", "--out", other, "--no-progress"]) == 0
    capsys.readouterr()
    other_files = _files(other)
    assert main(["report", out, "--to", other]) == 2
    assert f"the report's directory {other} holds a study's results" in one_line_error(capsys)
    assert _files(other) == other_files
    assert main(["report", out, "--to", os.path.join(dest, "report.md")]) == 2
    assert "is a file, not a directory; choose another --to" in one_line_error(capsys)
    for inside in ("sub", "runs"):
        assert main(["report", out, "--to", os.path.join(out, inside)]) == 2
        assert f"is inside the study's {out}" in one_line_error(capsys)
    assert _files(out) == before
    from nmpc_compare.study import ResultStore
    with ResultStore(out).lock(reading=True):          # another report reading it: no conflict
        assert main(["report", out, "--to", dest]) == 0
    capsys.readouterr()
    with ResultStore(out).lock():                      # a study writing it: refused
        assert main(["report", out, "--to", dest]) == 2
        assert one_line_error(capsys).endswith("is being written by another run of a study right now; "
                                               "wait for it to finish")
    from nmpc_compare.study import write_report
    with pytest.raises(TypeError, match="to must be the path of a directory"):
        write_report(out, to=3)
    # a write that fails in OUT is OUT's error, not DIR's (the copy without a lock file is read
    # unlocked, outside the lock's own error handling)
    import errno

    from nmpc_compare.study import report as report_module
    real = report_module.atomic_write_text

    def full(path, text):
        if path.startswith(dest):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        return real(path, text)
    report_module.atomic_write_text = full
    try:
        with pytest.raises(OSError, match="No space left on device") as err:
            write_report(copy, to=dest)
        assert not isinstance(err.value, StudyError)
    finally:
        report_module.atomic_write_text = real


def test_report_of_read_only_results_goes_elsewhere_and_is_refused_while_a_study_writes(capsys, tmp_path,
                                                                                          monkeypatch):
    """C1: a finished study on read-only storage could not be re-reported (its lock file cannot
    be opened for writing). In place it is refused naming `--to`; with `--to` the lock file is
    taken opened for reading, so a study writing there is still noticed (and refused)."""
    import builtins
    import errno

    from nmpc_compare.study import store as store_module
    out, dest = str(tmp_path / "rw"), str(tmp_path / "copy")
    assert main(["run", "robot-wall", "--runs", "2", "--steps", "3", "--workers", "1", "--controllers",
                 "deterministic", "--out", out, "--no-progress"]) == 0
    capsys.readouterr()
    real_open = builtins.open

    import tempfile
    real_mkstemp, real_replace, real_unlink = tempfile.mkstemp, os.replace, os.unlink

    def refused(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), path)

    def under(path):
        return os.path.abspath(os.fspath(path)).startswith(out + os.sep) or os.path.abspath(os.fspath(path)) == out

    def read_only_open(path, mode="r", *args, **kwargs):
        if isinstance(path, (str, os.PathLike)) and under(path) and any(c in mode for c in "wax+"):
            refused(path)
        return real_open(path, mode, *args, **kwargs)

    def read_only_mkstemp(*args, dir=None, **kwargs):
        if dir is not None and under(dir):
            refused(dir)
        return real_mkstemp(*args, dir=dir, **kwargs)
    # every way this package writes a file: open, the atomic write's temporary file and rename, unlink
    monkeypatch.setattr(builtins, "open", read_only_open)
    monkeypatch.setattr(tempfile, "mkstemp", read_only_mkstemp)
    monkeypatch.setattr(os, "replace", lambda a, b, **k: refused(b) if under(b) else real_replace(a, b, **k))
    monkeypatch.setattr(os, "unlink", lambda p, **k: refused(p) if under(p) else real_unlink(p, **k))
    assert main(["report", out]) == 2
    message = one_line_error(capsys)
    assert f"cannot write to the output directory {out} (Read-only file system)" in message
    assert f"nmpc-compare report {out} --to DIR" in message
    import fcntl
    with real_open(os.path.join(out, store_module.LOCK), "a+") as held:   # as a running study holds it
        fcntl.flock(held, fcntl.LOCK_EX)
        assert main(["report", out, "--to", dest]) == 2
        assert "is being written by another run of a study right now" in one_line_error(capsys)
    assert not os.path.exists(os.path.join(dest, "report.md"))
    assert main(["report", out, "--to", dest]) == 0
    capsys.readouterr()
    with real_open(os.path.join(dest, "summary.json")) as a, real_open(os.path.join(out, "summary.json")) as b:
        assert json.load(a) == json.load(b)


def test_the_report_says_when_runs_are_missing_or_stored_beyond_its_runs(capsys, tmp_path):
    """New-user review M4/M6: an interrupted study's report gave p-values under "N runs" with no
    word of the pairs not computed; a later `--runs` below the stored ones shrank the report
    silently. Both are said, each with the command that completes the report."""
    import shlex
    out = str(tmp_path / "rw")
    base = ["run", "robot-wall", "--steps", "3", "--workers", "1", "--controllers", "stochastic-tree",
            "--out", out, "--no-progress"]
    assert main(base + ["--runs", "4"]) == 0
    det = next(k for k in os.listdir(os.path.join(out, "runs")) if k.startswith("deterministic-"))
    os.remove(os.path.join(out, "runs", det, "r00002.json"))        # a gap in one controller's runs
    assert main(base + ["--runs", "2"]) == 0 and "0 (controller, run) pairs computed" in capsys.readouterr().err
    text = open(os.path.join(out, "report.md")).read()
    assert ("**More runs stored than this report covers:** `deterministic` run 3; `stochastic-tree` runs 2-3, "
            "from an earlier command") in text
    assert "Incomplete" not in text
    lines = text.splitlines()
    again = shlex.split(lines[next(i for i, l in enumerate(lines) if "More runs stored" in l) + 2].strip())
    assert again[again.index("--runs") + 1] == "4" and again.count("--runs") == 1
    assert main(again[1:]) == 0 and "1 (controller, run) pairs computed, 7 already stored" in capsys.readouterr().err
    text = open(os.path.join(out, "report.md")).read()
    assert "| `stochastic-tree` | 4 | 0 |" in text and "More runs stored" not in text
    # a pair not computed (as an interrupted study leaves it)
    key = next(k for k in os.listdir(os.path.join(out, "runs")) if k.startswith("stochastic-tree-"))
    os.remove(os.path.join(out, "runs", key, "r00002.json"))
    assert main(["report", out]) == 0
    text = open(os.path.join(out, "report.md")).read()
    assert "**Incomplete: 1 of 8 (controller, run) pairs are not computed**" in text
    assert "| `stochastic-tree` | 3 | 0 |" in text
    assert main(again[1:]) == 0 and "1 (controller, run) pairs computed, 7 already stored" in capsys.readouterr().err
    assert "Incomplete" not in open(os.path.join(out, "report.md")).read()


def test_the_documented_night_setback_study_heats_by_day_and_lets_the_room_cool_at_night(tmp_path):
    """docs/own_study.md, "A reward that changes with time": heater_night.py next to heater.py,
    run with the documented command (fewer runs and steps). Every controller follows the
    schedule: warmer from 7:00 to 22:00 than at night, by most of the 4 °C asked for."""
    from nmpc_compare.study import ResultStore
    text = open(os.path.join(ROOT, "docs", "own_study.md")).read()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    night = next(b for b in blocks if "TimeVariantReward" in b)
    assert len(night.strip().splitlines()) < 40
    (tmp_path / "heater.py").write_text(blocks[0])
    (tmp_path / "heater_night.py").write_text(night)
    command = re.search(r"^    (nmpc-compare run heater_night\.py.*)$", text, re.M).group(1).split()
    exe = os.path.join(os.path.dirname(sys.executable), "nmpc-compare")
    exe = exe if os.path.exists(exe) else "nmpc-compare"
    res = subprocess.run([exe, *command[1:], "--runs", "2", "--steps", "30", "--no-progress"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.load(open(tmp_path / "out" / "heater-night" / "summary.json"))
    assert set(summary["controllers"]) == {"deterministic", "stochastic-tree", "stochastic-dp"}
    assert all(c["failed_runs"] == 0 for c in summary["controllers"].values())
    stored = ResultStore(tmp_path / "out" / "heater-night").records()
    records = [rec for runs in stored.values() for rec in runs]
    assert len(records) == 6 and all(rec.status == "ok" for rec in records)
    day, nights = np.arange(10, 22), np.r_[3:7, 25:30]      # hours well inside each period
    for rec in records:
        x = rec.states[:, 0]
        assert x[day].mean() - x[nights].mean() > 2.5, (rec.label, rec.run, x.round(1).tolist())


HEATER_STUDY = '''
from nmpc_compare import MixtureFunction, Reward, StageReward, System
from nmpc_compare.study import Study, UniformBox


def heater():
    return System(dynamics=lambda x, u: x + 0.1 * (10.0 - x) + u, state_dim=1, inputs=[0.0, 1.0, 2.0],
                  process_noise=[[0.09]], measurement_noise=[[0.25]])


def comfort():
    return Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[21.0]], gm_covs=[[[1.0]]])))


study = Study(experiment="heater", system=heater, reward=comfort, initial=UniformBox([15.0], [24.0]),
              controllers=["deterministic"], runs=2, steps=3, seed=1, horizon=2)
'''


def test_the_report_says_which_commands_and_software_made_its_runs(tmp_path, capsys):
    """A reviewer: nothing in report.md, summary.json or study.json said which version of the
    package, of its libraries or of the study file made the numbers, nor that a study was
    computed by more than one command."""
    import hashlib
    from importlib import metadata
    path = tmp_path / "heater.py"
    path.write_text(HEATER_STUDY)
    out = str(tmp_path / "o")
    for runs in ("2", "3"):
        assert main(["run", str(path), "--runs", runs, "--workers", "1", "--out", out, "--no-progress"]) == 0
    history = json.load(open(os.path.join(out, "study.json")))["history"]
    assert len(history) == 2 and "--runs 2" in history[0]["command"] and "--runs 3" in history[1]["command"]
    # the package's own code, which its version (the same for every commit) does not tell apart
    import importlib
    import pathlib
    code = hashlib.sha256()
    for package in ("nmpc_compare", "baselines", "experiments"):
        root = pathlib.Path(importlib.import_module(package).__file__).parent
        for f in sorted(root.rglob("*.py")):
            code.update(f"{package}/{f.relative_to(root).as_posix()}\0".encode() + f.read_bytes() + b"\0")
    own_code = code.hexdigest()[:12]
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    for h in history:
        assert h["source_sha256"] == digest and h["source_file"] == str(path)
        assert h["software"]["numpy"] == np.__version__ and h["software"]["casadi"] == metadata.version("casadi")
        assert h["software"]["python"] == ".".join(map(str, sys.version_info[:3]))
        assert h["software"]["nmpc-compare source"] == own_code
    text = open(os.path.join(out, "report.md")).read()
    section = text[text.index("## Provenance"):]
    rows = [ln for ln in section.splitlines() if ln.startswith("| 20")]
    assert len(rows) == 2 and all(f"| {np.__version__} |" in r and f"| {digest[:12]} |" in r
                                  and f"| {own_code} |" in r for r in rows)
    assert "has changed since the last command" not in section
    path.write_text(HEATER_STUDY + "\n# an edit\n")            # the report says the file changed
    assert main(["report", out]) == 0
    capsys.readouterr()
    assert "has changed since the last command" in open(os.path.join(out, "report.md")).read()
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"nmpc-compare {metadata.version('nmpc-compare')}"


def test_the_documented_heater_has_a_region_for_the_dp_controllers_default_grid():
    """docs/own_study.md says the DP's default grid covers the system's region: the heater of
    its example must have one (a docs audit: adding "stochastic-dp" to it failed with "the
    system has no region")."""
    from nmpc_compare import make_controller
    text = open(os.path.join(ROOT, "docs", "own_study.md")).read()
    namespace: dict = {}
    exec(compile(re.findall(r"```python\n(.*?)```", text, re.S)[0], "heater.py", "exec"), namespace)
    system, reward = namespace["heater"](), namespace["comfort"]()
    assert system.input_names == ("power",)
    dp = make_controller("stochastic-dp", system, reward, horizon=3)
    dp.reset(0)
    decision = dp.step(0, [19.0])
    assert not decision.fell_back and decision.input_index in (0, 1, 2)


def test_the_documented_pendulum_with_its_dirac_penalties_and_terminal_reward_runs_as_said(capsys):
    """docs/own_study.md, "More of the model and the reward": the block runs and prints the
    input it says; the controllers the page says refuse its Dirac parts in g_0 do."""
    from nmpc_compare import make_controller
    text = open(os.path.join(ROOT, "docs", "own_study.md")).read()
    block = re.findall(r"```python\n(.*?)```", text, re.S)[-1]
    namespace: dict = {}
    exec(compile(block, "pendulum.py", "exec"), namespace)
    assert capsys.readouterr().out.strip() == "[-1.]"
    system, reward = namespace["pendulum"](), namespace["upright"]()
    assert system.time_variant and system.region is not None and reward.terminal.n_dm == 0
    assert not np.allclose(system.process_cov([0.0, 0.0], [1.0], 0), system.process_cov([0.0, 0.0], [0.0], 0))
    for name in ("deterministic", "particle"):
        with pytest.raises(ValueError, match="Dirac"):
            make_controller(name, system, reward, horizon=3, estimator=namespace["ekf"])


def test_the_source_hash_changes_with_the_code_and_not_with_the_working_directory(tmp_path):
    """The provenance's "nmpc-compare source": the same for a copy of the same code, whatever a
    folder with its own ``experiments`` package beside the command holds, and another after an
    edit (a review: it hashed the first ``experiments`` on sys.path)."""
    import shutil
    from nmpc_compare._provenance import source_digest
    copy = tmp_path / "copy"
    for package in ("nmpc_compare", "baselines", "experiments"):
        shutil.copytree(os.path.join(ROOT, package), copy / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    shadow = tmp_path / "shadow"
    (shadow / "experiments").mkdir(parents=True)
    (shadow / "experiments" / "__init__.py").write_text("EXPERIMENTS = {}\n")
    code = "from nmpc_compare._provenance import source_digest; print(source_digest())"

    def digest():
        res = subprocess.run([sys.executable, "-c", code], cwd=shadow, capture_output=True, text=True,
                             timeout=120, env=dict(os.environ, PYTHONPATH=f"{shadow}{os.pathsep}{copy}"))
        assert res.returncode == 0, res.stderr
        return res.stdout.strip()
    assert digest() == source_digest()
    (copy / "baselines" / "particle.py").write_text((copy / "baselines" / "particle.py").read_text() + "\n# an edit\n")
    assert digest() != source_digest()
