"""Mistakes a new user makes, each answered by exit status 2 and one line (CLI), or a clear
exception (Python API), never a traceback; and a study file that imports a module next to it."""

import json
import re
import os
import subprocess
import sys

import pytest

from nmpc_compare.cli import main
from nmpc_compare.study import StudyError, load_experiment, run_study

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def one_line_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmpc-compare: error:"), err
    return err[0]


# ------------------------------------------------------------ bad system or reward factories
HEAD = """\
import numpy as np
from nmpc_compare import MixtureFunction, Reward, StageReward
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from nmpc_compare.study import Study, UniformBox
"""
TAIL = """
study = Study(experiment="bad", system={system}, reward={reward}, initial=UniformBox([0, 0], [1, 1]),
              controllers=["deterministic"], runs=2, steps=2)
"""
FACTORIES = {
    "reward_1d": ("""
def reward_1d():
    return Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]])))
""", "robot_wall_system", "reward_1d",
        "the reward (reward_1d()) has state dimension 1 but the system's state (robot_wall_system()) has 2"),
    "dirac": ("""
def dirac():
    g = MixtureFunction(gm_weights=[1.0], gm_means=[[0.0, 0.0]], gm_covs=[np.eye(2)],
                        dm_weights=[0.5], dm_points=[[1.0, 0.0]])
    return Reward(StageReward(g))
""", "robot_wall_system", "dirac", "dirac(), which needs a pointwise value: g_0 must not have a Dirac-mixture part"),
    "three": ("""
def three():
    return 3
""", "three", "robot_wall_reward", "the system factory three() must return a System, got int"),
    "raises": ("""
def broken():
    raise RuntimeError("no such model")
""", "broken", "robot_wall_reward", "the system factory broken() raised RuntimeError: no such model"),
}


def _bad_study_file(tmp_path, case):
    body, system, reward, _ = FACTORIES[case]
    path = tmp_path / f"bad_{case}.py"
    path.write_text(HEAD + body + TAIL.format(system=system, reward=reward))
    return path


@pytest.mark.parametrize("case", sorted(FACTORIES))
def test_a_bad_factory_exits_2_with_one_line_naming_the_file_and_factory(case, tmp_path, capsys):
    path = _bad_study_file(tmp_path, case)
    out = tmp_path / "o"
    assert main(["run", str(path), "--out", str(out), "--no-progress"]) == 2
    line = one_line_error(capsys)
    assert f"the study file {path}: " in line and FACTORIES[case][3] in line, line
    assert not out.exists()                  # refused before anything was stored


def test_the_traceback_behind_a_one_line_error_is_one_variable_away(tmp_path, capsys, monkeypatch):
    """A new user: the one line hid where their own code failed, with no way to see more."""
    path = _bad_study_file(tmp_path, "raises")
    argv = ["run", str(path), "--out", str(tmp_path / "o"), "--no-progress"]
    monkeypatch.delenv("NMPC_COMPARE_TRACEBACK", raising=False)
    assert main(argv) == 2
    assert one_line_error(capsys).endswith("no such model (NMPC_COMPARE_TRACEBACK=1 shows the traceback)")
    monkeypatch.setenv("NMPC_COMPARE_TRACEBACK", "1")
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and f'File "{path}", line ' in err
    assert "RuntimeError: no such model" in err and err.rstrip().splitlines()[-1].endswith("no such model")
    # an error with nothing behind it says nothing of the sort
    monkeypatch.delenv("NMPC_COMPARE_TRACEBACK")
    assert main(["run", "no-such-experiment"]) == 2
    assert "NMPC_COMPARE_TRACEBACK" not in one_line_error(capsys)


@pytest.mark.parametrize("case", sorted(FACTORIES))
def test_a_bad_factory_raises_a_study_error_from_the_python_api(case, tmp_path):
    study = load_experiment(str(_bad_study_file(tmp_path, case)))
    with pytest.raises(StudyError, match=FACTORIES[case][3].replace("(", r"\(").replace(")", r"\)")):
        study.problem
    with pytest.raises(StudyError):
        run_study(study, tmp_path / "o", workers=1)


# ------------------------------------------------------------------ bad options
def test_a_malformed_scheduler_address_exits_2_before_anything_is_stored(tmp_path, capsys):
    out = tmp_path / "o"
    argv = ["run", "robot-wall", "--runs", "1", "--steps", "1", "--controllers", "deterministic",
            "--out", str(out), "--scheduler", "bogus", "--no-progress"]
    assert main(argv) == 2
    line = one_line_error(capsys)
    assert "--scheduler" in line and "'bogus'" in line and "missing port number" in line
    assert not out.exists()


def test_running_out_of_memory_in_the_report_is_one_line_and_keeps_the_runs(tmp_path, capsys, monkeypatch):
    """A controller that held on to memory under --workers 1 left the report a MemoryError from
    deep inside numpy, as a traceback (robustness review B7)."""
    import nmpc_compare.study as study_pkg
    out = str(tmp_path / "o")
    assert main(["run", "robot-wall", "--runs", "2", "--steps", "2", "--controllers", "deterministic",
                 "--workers", "1", "--out", out]) == 0
    capsys.readouterr()

    def exhausted(directory, **options):   # as numpy words an allocation that cannot be met
        raise MemoryError("Unable to allocate 128. TiB for an array with shape (4194304, 4194304)")
    monkeypatch.setattr(study_pkg, "write_report", exhausted)
    assert main(["report", out]) == 1
    line = one_line_error(capsys)
    assert "out of memory (MemoryError: Unable to allocate" in line and "the runs stored before it are kept" in line
    runs = [f for _, _, files in os.walk(os.path.join(out, "runs")) for f in files if f.endswith(".json")]
    assert sorted(runs) == ["r00000.json", "r00001.json"], runs


def test_an_out_that_is_a_file_exits_2(tmp_path, capsys):
    afile = tmp_path / "some_existing_file.py"
    afile.write_text("x = 1\n")
    base = ["run", "robot-wall", "--runs", "1", "--steps", "1", "--controllers", "deterministic",
            "--workers", "1", "--no-progress", "--out"]
    assert main(base + [str(afile)]) == 2
    assert "is a file, not a directory; choose another --out" in one_line_error(capsys)
    assert main(base + [str(afile / "sub")]) == 2
    assert "cannot create the output directory" in one_line_error(capsys)
    assert main(["report", str(afile)]) == 2
    assert "is not a directory" in one_line_error(capsys)
    assert afile.read_text() == "x = 1\n"


@pytest.mark.parametrize("where, message", [
    ("/nonexistent/x.json", "argument --json: cannot write /nonexistent/x.json: no folder /nonexistent"),
    (".", "argument --json: . is a directory"),
])
def test_bench_refuses_an_unwritable_json_path_before_running(where, message, capsys, monkeypatch):
    import nmpc_compare.bench as bench

    def never(**kw):
        raise AssertionError("the bench ran before the --json path was checked")

    monkeypatch.setattr(bench, "run_bench", never)
    assert main(["bench", "--quick", "--json", where]) == 2
    assert message in one_line_error(capsys)
    with pytest.raises(ValueError, match="cannot write|is a directory"):
        bench.main(quick=True, json_path=where)         # the Python entry point checks first too


# ------------------------------------------------------------- another study: what changed
def test_another_study_says_what_changed(tmp_path, capsys):
    out = str(tmp_path / "o")
    argv = ["run", "robot-wall", "--runs", "1", "--steps", "2", "--controllers", "deterministic",
            "--workers", "1", "--no-progress", "--out", out]
    assert main(argv + ["--seed", "1"]) == 0
    capsys.readouterr()
    assert main(argv[:4] + ["--steps", "3"] + argv[6:] + ["--seed", "1"]) == 2
    line = one_line_error(capsys)
    assert "holds the results of another study (robot-wall, stored != now: steps 2 != 3); choose another --out" \
        in line, line
    assert main(argv[:4] + ["--steps", "3"] + argv[6:] + ["--seed", "4"]) == 2
    assert "(robot-wall, stored != now: steps 2 != 3; seed 1 != 4)" in one_line_error(capsys)
    # more runs and other controllers extend the same study
    assert main(argv[:2] + ["--runs", "2"] + argv[4:6] + ["--controllers", "deterministic,stochastic-tree"]
                + argv[8:] + ["--seed", "1"]) == 0


def test_another_study_with_an_edited_reward_says_so(tmp_path):
    from nmpc_compare import MixtureFunction, Reward, StageReward
    from nmpc_compare.examples.robot_wall import robot_wall_reward

    study = load_experiment("robot-wall").replace(runs=1, steps=2, controllers=["deterministic"])
    out = tmp_path / "o"
    run_study(study, out, workers=1)
    stage = robot_wall_reward().stage(0)
    state = stage.state
    other = Reward(StageReward(MixtureFunction(gm_weights=2 * state.gm_weights, gm_means=state.gm_means,
                                               gm_covs=state.gm_covs), input_table=stage.input_values(3)))
    edited = study.replace(reward=lambda: other)
    with pytest.raises(StudyError, match=r"another study \(robot-wall, stored != now: the system or the reward "
                                         r"changed \(their numbers or dynamics\)\)"):
        run_study(edited, out, workers=1)


# ------------------------------------------------------------------ Python API arguments
def test_run_study_names_a_wrong_study_or_output_argument(tmp_path):
    with pytest.raises(TypeError, match=r"study must be a Study, got str \(load it with load_experiment\('file.py'\)\)"):
        run_study("file.py", tmp_path / "o")
    study = load_experiment("robot-wall").replace(runs=1, steps=1, controllers=["deterministic"])
    with pytest.raises(TypeError, match="out must be the path of the output directory .* got None"):
        run_study(study, None)
    with pytest.raises(TypeError, match="scheduler must be a Dask scheduler address"):
        run_study(study, tmp_path / "o", scheduler=8786)
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------- a study file importing its neighbour
SIBLING = """\
from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system


def pendulum():
    return robot_wall_system()


def lazy_reward():
    return robot_wall_reward()
"""
PEND_STUDY = """\
from mysys import pendulum
from nmpc_compare.study import Study, UniformBox


def reward():
    import mysys            # imported when the workers build the reward, after the file loaded
    return mysys.lazy_reward()


study = Study(experiment="pend", system=pendulum, reward=reward, initial=UniformBox([1, 0], [5, 0.5]),
              controllers=["deterministic"], runs=4, steps=10, seed=3, horizon=2)
"""


def test_a_study_file_imports_a_module_next_to_it_here_and_in_the_workers(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "mysys.py").write_text(SIBLING)
    (folder / "pend_study.py").write_text(PEND_STUDY)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = dict(os.environ, PYTHONPATH=ROOT)          # the package only: not the study's folder
    res = subprocess.run([sys.executable, "-m", "nmpc_compare.cli", "run", str(folder / "pend_study.py"),
                          "--runs", "2", "--steps", "3", "--workers", "2", "--out", "o", "--no-progress"],
                         cwd=elsewhere, env=env, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    assert "pend: 2 (controller, run) pairs computed, 0 already stored, 0 failed now" in res.stderr
    summary = json.load(open(elsewhere / "o" / "summary.json"))
    assert summary["runs"] == 2 and summary["controllers"]["deterministic"]["failed_runs"] == 0


# --------------------------------------------------------- run_study in a script without a guard
UNGUARDED = """\
from nmpc_compare.study import load_experiment, run_study
study = load_experiment("robot-wall").replace(runs=2, steps=2, horizon=1, controllers=["deterministic"])
run_study(study, "out/unguarded", workers=2)
print("finished")
"""


def test_run_study_in_a_script_without_the_main_guard_says_to_add_it(tmp_path):
    (tmp_path / "py_study.py").write_text(UNGUARDED)
    env = dict(os.environ, PYTHONPATH=ROOT)
    res = subprocess.run([sys.executable, "py_study.py"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=180)
    assert res.returncode != 0 and "finished" not in res.stdout
    guard = 'put the code that calls run_study or write_report under `if __name__ == "__main__":`'
    # the worker says why it stopped, and the error of the script itself says it too
    assert f"RuntimeError: run_study was called while a worker process was starting: {guard}" in res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("concurrent.futures.process.BrokenProcessPool: a worker process of the study died")
    assert guard in last


def test_write_report_in_a_starting_worker_says_to_add_the_guard(tmp_path, monkeypatch):
    import multiprocessing

    from nmpc_compare.study import write_report
    monkeypatch.setattr(multiprocessing.current_process(), "_inheriting", True, raising=False)
    with pytest.raises(RuntimeError, match='write_report was called while a worker process was starting: put the '
                                           'code that calls run_study or write_report under `if __name__ == "__main__":`'):
        write_report(tmp_path, workers=2)


@pytest.mark.parametrize("main_file, spec_name, hint", [
    ("/home/u/py_study.py", None, True),                 # a user's script: workers re-import it
    ("/usr/local/bin/nmpc-compare", None, False),        # the console script calls the CLI only
    ("/x/nmpc_compare/cli.py", "nmpc_compare.cli", False),
])
def test_the_guard_hint_is_given_for_user_scripts_only(monkeypatch, main_file, spec_name, hint):
    import types

    from nmpc_compare.study import execution
    fake = types.ModuleType("__main__")
    fake.__file__ = main_file
    fake.__spec__ = None if spec_name is None else types.SimpleNamespace(name=spec_name)
    monkeypatch.setitem(sys.modules, "__main__", fake)
    assert execution._main_is_reimported() is hint


def test_a_study_folder_module_that_collides_with_an_imported_one_is_refused(tmp_path):
    from nmpc_compare.study import load_experiment as load
    body = ("from model import make_system\nfrom nmpc_compare.study import Study, UniformBox\n"
            "from nmpc_compare.examples.robot_wall import robot_wall_reward\n"
            "study = Study(experiment='{name}', system=make_system, reward=robot_wall_reward,\n"
            "              initial=UniformBox([0.0, 0.0], [1.0, 0.1]), controllers=['deterministic'])\n")
    model = ("from nmpc_compare.examples.robot_wall import robot_wall_system\n"
             "def make_system():\n    return robot_wall_system()\n")
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "study.py").write_text(body.format(name=name))
        (tmp_path / name / "model.py").write_text(model)
    try:
        load(str(tmp_path / "a" / "study.py"))
        load(str(tmp_path / "a" / "study.py"))              # the same folder again: fine
        with pytest.raises(StudyError, match=r"the module 'model' next to it has the name of a module already "
                                             r"imported from .*/a/model.py"):
            load(str(tmp_path / "b" / "study.py"))
        (tmp_path / "c").mkdir()
        (tmp_path / "c" / "study.py").write_text(body.format(name="c").replace("from model", "from json"))
        (tmp_path / "c" / "json.py").write_text("")
        with pytest.raises(StudyError, match=r"the module 'json' next to it"):
            load(str(tmp_path / "c" / "study.py"))
    finally:
        sys.modules.pop("model", None)


def test_an_output_directory_that_cannot_be_written_is_one_line(tmp_path, capsys):
    import os
    import stat
    from nmpc_compare.cli import main
    if os.geteuid() == 0:        # root writes anywhere: use a path under a file instead of a mode
        (tmp_path / "file").write_text("x")
        out = tmp_path / "file" / "out"
    else:
        locked = tmp_path / "locked"
        locked.mkdir()
        os.chmod(locked, stat.S_IRUSR | stat.S_IXUSR)
        out = locked / "out"
    argv = ["run", "robot-wall", "--runs", "1", "--steps", "2", "--controllers", "deterministic",
            "--workers", "1", "--no-progress", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("nmpc-compare: error:"), err


def test_a_full_disk_while_storing_runs_is_one_line(tmp_path, capsys, monkeypatch):
    import errno
    from nmpc_compare.cli import main
    from nmpc_compare.study import store

    def full(self, record):
        raise OSError(errno.ENOSPC, "No space left on device", self.path(record.key, record.run))

    monkeypatch.setattr(store.ResultStore, "write", full)
    argv = ["run", "robot-wall", "--runs", "1", "--steps", "2", "--controllers", "deterministic",
            "--workers", "1", "--no-progress", "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and "r00000.json" in err[0], err


def _heater(hot_gain, cold_gain=0.0):
    """The docs' heater, with a term that acts only above 12 degrees (where its states are), and
    one that acts only below 3 degrees (where they are not)."""
    import casadi
    from nmpc_compare import System
    return System(dynamics=lambda x, u: x + 0.1 * (10.0 - x) + u + hot_gain * casadi.fmax(x - 12.0, 0.0)
                  + cold_gain * casadi.fmin(x - 3.0, 0.0),
                  state_dim=1, inputs=[0.0, 1.0, 2.0], process_noise=[[0.3 ** 2]],
                  measurement_noise=[[0.5 ** 2]], name="heater")


def _heater_study(hot_gain, cold_gain=0.0):
    from nmpc_compare import MixtureFunction, Reward, StageReward
    from nmpc_compare.study import Study, UniformBox
    g = MixtureFunction(gm_weights=[1.0, -0.6], gm_means=[[21.0], [16.0]], gm_covs=[[[1.0]], [[4.0]]])
    return Study(experiment="heater", system=lambda: _heater(hot_gain, cold_gain), reward=lambda: Reward(StageReward(g)),
                 initial=UniformBox(low=[15.0], high=[24.0]), controllers=["deterministic"],
                 baseline="deterministic", runs=2, steps=3, seed=1, horizon=2)


def test_an_edit_of_the_system_that_acts_only_where_the_states_are_is_another_study(tmp_path):
    """A review: the identity evaluated the system at 16 points near 0 only; an edit acting only
    above 12 degrees (the heater's states are in [15, 24]) was taken for the same study, and
    runs of the old and the new model ended up in one report."""
    out = tmp_path / "o"
    run_study(_heater_study(0.01), out, workers=1)
    edited = _heater_study(0.02)
    assert edited.legacy_identity() == _heater_study(0.01).legacy_identity()    # the old check missed it
    with pytest.raises(StudyError, match=r"another study \(heater, stored != now: the system or the reward"):
        run_study(edited, out, workers=1)


def test_the_box_points_add_to_the_identity_and_replace_nothing():
    """A second mutation audit: the box's points replacing the points near 0 (instead of joining
    them) had survived. An edit acting only below 3 degrees, far from the states in [15, 24], is
    still another model, as it was before the box points."""
    base, edited = _heater_study(0.01), _heater_study(0.01, cold_gain=0.05)
    assert edited.legacy_identity() != base.legacy_identity()
    assert edited.identity != base.identity


def test_a_manifest_of_the_identity_before_the_box_points_is_recognised_and_upgraded(tmp_path):
    import json
    study = _heater_study(0.01)
    out = tmp_path / "o"
    run_study(study, out, workers=1)
    manifest = json.loads((out / "study.json").read_text())
    manifest["identity"] = study.legacy_identity()              # as the earlier code stored it
    (out / "study.json").write_text(json.dumps(manifest))
    outcome = run_study(study.replace(runs=3), out, workers=1)
    assert outcome.computed == 1                                 # the two stored runs are kept
    assert json.loads((out / "study.json").read_text())["identity"] == study.identity


def _stage_study(std):
    """A stage positioned in metres, its process-noise std ``std`` (variance ~1e-13)."""
    from nmpc_compare import MixtureFunction, Reward, StageReward, System
    from nmpc_compare.study import Study, UniformBox
    system = lambda: System(dynamics=lambda x, u: 0.9 * x + u, state_dim=1, inputs=[-1e-6, 0.0, 1e-6],  # noqa: E731
                            process_noise=[[std ** 2]], measurement_noise=[[(5e-7) ** 2]])
    reward = lambda: Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[5e-6]],  # noqa: E731
                                                        gm_covs=[[[(2e-6) ** 2]]])))
    return Study(experiment="stage", system=system, reward=reward, initial=UniformBox(low=[0.0], high=[1e-5]),
                 controllers=["deterministic"], runs=2, steps=4, seed=1, horizon=2)


def test_a_model_in_si_units_with_another_noise_is_another_study(tmp_path):
    """A review: the fingerprint rounded to 12 decimals, so variances of 9e-14 and 3.6e-13 were
    both 0 and a second command reported the first model's runs as "already stored"."""
    base, noisier = _stage_study(3e-7), _stage_study(6e-7)
    assert base.legacy_identity(2) == noisier.legacy_identity(2)          # the old fingerprint missed it
    assert base.identity != noisier.identity
    out = tmp_path / "o"
    run_study(base, out, workers=1)
    with pytest.raises(StudyError, match=r"holds the results of another study"):
        run_study(noisier, out, workers=1)


def test_an_edit_acting_only_where_the_plans_look_ahead_is_another_study():
    """A review: an edit of the heater acting only above 24.5 degrees kept the identity (the box
    [15, 24] and the points near 0 never go there), though the plans, and so 9 of 20 runs, did."""
    import casadi
    from nmpc_compare import System
    study = _heater_study(0.0)
    edited = study.replace(system=lambda: System(
        dynamics=lambda x, u: x + 0.1 * (10.0 - x) + u - casadi.if_else(x > 24.5, 1.5, 0.0), state_dim=1,
        inputs=[0.0, 1.0, 2.0], process_noise=[[0.3 ** 2]], measurement_noise=[[0.5 ** 2]], name="heater"))
    assert edited.legacy_identity(2) == study.legacy_identity(2)
    assert edited.identity != study.identity


def test_a_manifest_of_the_fingerprint_before_significant_rounding_is_upgraded_with_its_runs(tmp_path):
    """Runs stored under the identity of fingerprint version 2 (in the manifest and in every run
    file) are this study's after the upgrade: extended, not computed again, and reported."""
    import glob
    from nmpc_compare.study import write_report
    study = _heater_study(0.01)
    out = tmp_path / "o"
    run_study(study, out, workers=1)
    old = study.legacy_identity(2)
    assert old != study.identity
    manifest = json.loads((out / "study.json").read_text())
    manifest["identity"] = old
    (out / "study.json").write_text(json.dumps(manifest))
    for path in glob.glob(str(out / "runs" / "*" / "*.json")):
        data = json.loads(open(path).read())
        data["study"] = old
        open(path, "w").write(json.dumps(data))
    assert run_study(study.replace(runs=3), out, workers=1).computed == 1
    manifest = json.loads((out / "study.json").read_text())
    assert manifest["identity"] == study.identity and manifest["earlier_identities"] == [old]
    write_report(out)                                             # the old run files are read
    assert run_study(study.replace(runs=3), out, workers=1).computed == 0   # and stay accepted


def test_stored_runs_that_the_model_does_not_replay_are_refused(tmp_path):
    """The identity samples the model at fixed points; where the runs went, the store replays
    them: each stored x_{k+1}, y_k and stage reward against the model with the run's own noise.
    Checked on edits the replay must see (and the unedited study, which it must pass)."""
    import dataclasses
    import casadi
    from nmpc_compare import MixtureFunction, Reward, StageReward, System
    from nmpc_compare.study.closed_loop import _check_stored_runs_replay, replay_mismatch
    from nmpc_compare.study import ResultStore
    study = _heater_study(0.01)
    out = tmp_path / "o"
    run_study(study, out, workers=1)
    store = ResultStore(out)
    records = [store.read(study.controllers[0].key, r) for r in range(study.runs)]
    assert replay_mismatch(study, records) is None
    _check_stored_runs_replay(study, store)
    def heater(shift=0.0, r=0.5):
        return lambda: System(dynamics=lambda x, u: x + 0.1 * (10.0 - x) + u + 0.01 * casadi.fmax(x - 12.0, 0.0)
                              + shift, state_dim=1, inputs=[0.0, 1.0, 2.0], process_noise=[[0.3 ** 2]],
                              measurement_noise=[[r ** 2]], name="heater")
    for edit, what in ((dict(system=heater(shift=1e-6)), r"x_\{k\+1\} = [\d.]+ at step k = 0, where"),
                       (dict(system=heater(r=0.51)), r"y_k = [\d.]+ at step k = 0"),
                       (dict(reward=lambda: Reward(StageReward(MixtureFunction(
                           gm_weights=[1.001, -0.6], gm_means=[[21.0], [16.0]], gm_covs=[[[1.0]], [[4.0]]])))),
                        r"the stage reward = [\d.]+ at step k = 0")):
        edited = study.replace(**edit)
        assert re.search(r"^run 0 of `deterministic` has " + what, replay_mismatch(edited, records)), edit
        with pytest.raises(StudyError, match=r"holds runs that are not this study's: run 0 of `deterministic` has "):
            _check_stored_runs_replay(edited, store)
        # and run_study checks it, for an edit the identity would not see (given the same one here)
        edited.__dict__["identity"] = study.identity
        with pytest.raises(StudyError, match=r"holds runs that are not this study's"):
            run_study(edited, out, workers=1)
    # a stored run that the model cannot give at all: its input changed under it
    other = dataclasses.replace(records[1], input_indices=(records[1].input_indices + 1) % 3)
    assert replay_mismatch(study, [records[0], other]).startswith("run 1 of `deterministic` has x_{k+1} = ")


def _kelvin_study(q):
    """The heater in kelvin: states near 300, a process-noise variance ``q`` far below them."""
    from nmpc_compare import MixtureFunction, Reward, StageReward, System
    from nmpc_compare.study import Study, UniformBox
    system = lambda: System(dynamics=lambda x, u: x + 0.1 * (283.15 - x) + u, state_dim=1,  # noqa: E731
                            inputs=[0.0, 1.0, 2.0], process_noise=[[q]], measurement_noise=[[0.25]])
    reward = lambda: Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[294.15]],  # noqa: E731
                                                        gm_covs=[[[1.0]]])))
    return Study(experiment="kelvin", system=system, reward=reward, initial=UniformBox([288.0], [297.0]),
                 controllers=["deterministic"], runs=3, steps=4, seed=1, horizon=2)


def test_the_replay_sees_a_noise_far_below_the_states_scale(tmp_path):
    """A review: runs of Q = 1e-14 passed the replay under Q = 4e-14 (x_{k+1} moved by 8.5e-8,
    the tolerance on the state's scale was 3e-7): the tolerance is on the noise's own scale."""
    from nmpc_compare.study import ResultStore
    from nmpc_compare.study.closed_loop import replay_mismatch
    out = tmp_path / "o"
    run_study(_kelvin_study(1e-14), out, workers=1)
    records = ResultStore(out).records()["deterministic"]
    assert replay_mismatch(_kelvin_study(1e-14), records) is None
    assert replay_mismatch(_kelvin_study(4e-14), records).startswith("run 0 of `deterministic` has x_{k+1} = ")
    assert replay_mismatch(_kelvin_study(1.1e-14), records) is not None      # the noise 5 % wider


def test_a_refused_command_leaves_the_manifest_as_it_was(tmp_path):
    """A review: the store wrote the refused command's runs, command and history into
    study.json before the replay refused it; the report then offered that command again."""
    study = _heater_study(0.01)
    out = tmp_path / "o"
    run_study(study, out, workers=1)
    before = (out / "study.json").read_text()
    edited = study.replace(runs=4, system=lambda: _heater(0.011))
    edited.__dict__["identity"] = study.identity          # an edit the identity would not see
    with pytest.raises(StudyError, match=r"holds runs that are not this study's"):
        run_study(edited, out, workers=1)
    assert (out / "study.json").read_text() == before


def test_a_run_file_of_another_shape_is_refused_naming_it(tmp_path):
    """A review: a run file whose states had an extra column gave numpy's 'all input arrays must
    have the same shape' from the replay."""
    study = _heater_study(0.01)
    out = tmp_path / "o"
    run_study(study, out, workers=1)
    path = out / "runs" / study.controllers[0].key / "r00001.json"
    data = json.loads(path.read_text())
    data["states"] = [row + [0.0] for row in data["states"]]
    path.write_text(json.dumps(data))
    with pytest.raises(StudyError, match=r"^the run file .*r00001.json is damaged \(states has shape \(4, 2\) "
                                         r"where the study gives \(4, 1\)\); delete it"):
        run_study(study, out, workers=1)


def test_an_old_manifests_command_begins_the_history(tmp_path):
    """A review: after the upgrade the report's provenance named only the new command, though
    the old one had computed the stored runs."""
    study = _heater_study(0.01)
    out = tmp_path / "o"
    run_study(study, out, workers=1, command="nmpc-compare run heater.py --runs 2")
    manifest = json.loads((out / "study.json").read_text())
    del manifest["history"]                                # as the code before it wrote it
    (out / "study.json").write_text(json.dumps(manifest))
    run_study(study.replace(runs=3), out, workers=1, command="nmpc-compare run heater.py --runs 3")
    history = json.loads((out / "study.json").read_text())["history"]
    assert [h["command"] for h in history] == ["nmpc-compare run heater.py --runs 2",
                                              "nmpc-compare run heater.py --runs 3"]
    assert history[0]["before_history"] and history[0]["at"] is None and history[1]["at"]


def test_report_waits_for_no_study_and_an_empty_out_is_refused(tmp_path, capsys):
    """A review: `report DIR` while a study wrote runs took no lock (summary.json from a partial
    snapshot next to a complete report.md); `--out ""` silently wrote to out/<experiment>."""
    from nmpc_compare.study import ResultStore
    out = str(tmp_path / "o")
    argv = ["run", "robot-wall", "--runs", "1", "--steps", "2", "--controllers", "deterministic",
            "--workers", "1", "--no-progress"]
    assert main(argv + ["--out", out]) == 0
    capsys.readouterr()
    with ResultStore(out).lock():                     # as a running study holds it
        assert main(["report", out]) == 2
        assert "is being written by another run of a study right now" in one_line_error(capsys)
    assert main(["report", out]) == 0
    capsys.readouterr()
    for where in ("", "  "):
        assert main(argv + ["--out", where]) == 2
        assert f"expected the path of a directory, got {where!r}" in one_line_error(capsys)
    assert main(["report", str(tmp_path / "none")]) == 2          # refused, and not created
    assert "holds no study" in one_line_error(capsys) and not (tmp_path / "none").exists()


def test_a_scheduler_lost_mid_study_is_the_one_line_on_stderr(tmp_path, capfd):
    """Closing the client of a dead scheduler logged Dask's cancelled reconnection with its
    traceback (35 lines at ERROR) above the command's own one-line error; the error is last on
    stderr and no traceback reaches the client logger's handlers."""
    import logging

    from tests.test_study_execution import dask_scheduler_and_worker, kill_scheduler_once_stored

    class Kept(logging.Handler):          # what reaches the handlers of Dask's client logger
        records = []

        def emit(self, record):
            self.records.append(record)
    kept = Kept(level=logging.ERROR)
    logging.getLogger("distributed.client").addHandler(kept)
    address, scheduler, worker = dask_scheduler_and_worker()
    out = str(tmp_path / "o")
    try:
        kill_scheduler_once_stored(scheduler, out)
        rc = main(["run", "robot-wall", "--runs", "300", "--steps", "6", "--controllers",
                   "deterministic,stochastic-tree", "--scheduler", address, "--no-progress", "--out", out])
    finally:
        logging.getLogger("distributed.client").removeHandler(kept)
        for proc in (scheduler, worker):
            proc.kill()
            proc.wait(30)
    assert rc == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("nmpc-compare: error: lost the connection to the Dask scheduler"), err
    tracebacks = [r for r in kept.records if r.exc_info]
    assert not tracebacks, [logging.Formatter().format(r)[-500:] for r in tracebacks]


@pytest.mark.parametrize("package, code, expected", [
    ("baselines", "from nmpc_compare import make_controller; make_controller('particle', None, None)",
     "ShadowedPackageError: unknown controller 'particle': the module 'baselines' imported from {where}"),
    ("experiments", "from nmpc_compare.study import load_experiment; load_experiment('robot-wall')",
     "StudyError: the module 'experiments' imported from {where}"),
    ("baselines", "from nmpc_compare.study import load_experiment; load_experiment('robot-wall')",
     "StudyError: experiment 'robot-wall' needs the built-in controllers: the module 'baselines' imported from "
     "{where}"),
])
def test_a_folder_shadowing_a_built_in_package_is_named_not_silently_used(tmp_path, package, code, expected):
    """New-user review M5: a folder `baselines/` in the working directory hid four of the six
    controllers ("unknown controller 'particle'"; the ImportError was swallowed), and one named
    `experiments/` every registered experiment ("registered: none"). What does not need the
    shadowed package still works (a review: a user's own `experiments` package had blocked
    their own study file, and a `baselines` one every controller)."""
    (tmp_path / package).mkdir()
    (tmp_path / package / "__init__.py").write_text("")
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    where = os.path.join(str(tmp_path), package, "__init__.py")
    assert expected.format(where=where) in res.stderr.strip().splitlines()[-1], res.stderr[-600:]
    assert "rename it, or run from another directory" in res.stderr
    (tmp_path / "mine.py").write_text(
        "import numpy as np\nfrom nmpc_compare import MixtureFunction, Reward, System\n"
        "from nmpc_compare.study import Study, UniformBox\n"
        "def system():\n    return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-1.0, 0.0, 1.0], "
        "process_noise=[[0.1]], measurement_noise=[[0.2]], region=([-5.0], [5.0]))\n"
        "def reward():\n    return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]]))\n"
        "study = Study(experiment='mine', system=system, reward=reward, initial=UniformBox([-1.0], [1.0]), "
        "controllers=['stochastic-tree', 'stochastic-dp'], runs=2, steps=2, horizon=2)\n")
    works = ("from nmpc_compare.study import load_experiment, run_study\n"
             "s = load_experiment('mine.py')\n"
             "print(run_study(s, 'out', workers=1).computed)\n")
    res = subprocess.run([sys.executable, "-c", works], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "4", res.stderr[-600:]


def test_output_into_a_pipe_whose_reader_left_ends_quietly():
    """`nmpc-compare accuracy ... | head`: the reader leaves, and the command said "Broken pipe;
    the runs stored before it are kept" (it stores nothing) instead of ending quietly."""
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-m", "nmpc_compare.cli", "list"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()                 # before it writes anything
    err = proc.stderr.read().decode()
    proc.wait(60)
    assert proc.returncode == 141 and err == "", (proc.returncode, err)


def test_a_usage_error_is_answered_before_numpy_casadi_and_the_statistics_are_imported():
    # their imports were the whole of a usage error's 3.1 s on a 2-core machine (0.12 s
    # without them); a study's workers need neither the statistics nor the figures
    code = ("import sys\nfrom nmpc_compare.cli import main\n"
            "status = main(['run', 'robot-wall', '--runs', '0'])\n"
            "heavy = ('numpy', 'casadi', 'numba', 'scipy', 'matplotlib', 'pandas')\n"
            "print(status, sorted({m.split('.')[0] for m in sys.modules if m.split('.')[0] in heavy}))\n"
            "import nmpc_compare.study.execution, nmpc_compare.study as study\n"
            "print(sorted(m for m in ('scipy.stats', 'matplotlib', 'pandas', "
            "'nmpc_compare.study.statistics', 'nmpc_compare.study.report') if m in sys.modules))\n"
            "import nmpc_compare\n"
            "print(study.holm([0.01, 0.04]).tolist(), study.write_report.__module__, "
            "nmpc_compare.GaussianMixture.__module__, nmpc_compare.kernels.__name__)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    first, second, third = done.stdout.splitlines()
    assert first == "2 []", done.stdout
    assert done.stderr == "nmpc-compare: error: argument --runs: expected a positive integer, got 0\n", done.stderr
    assert second == "[]", done.stdout          # a study's modules without the statistics and report
    # and the lazily imported names are the modules' own: Holm's adjusted p-values of 0.01, 0.04
    assert third == ("[0.02, 0.04] nmpc_compare.study.report nmpc_compare.mixtures nmpc_compare.kernels"), third


@pytest.mark.parametrize("option, value, constant", [("--runs", "100000000", "MAX_RUNS"),
                                                     ("--steps", "99999999999999999999", "MAX_STEPS")])
def test_runs_or_steps_past_their_maximum_exit_2_before_anything_is_stored(tmp_path, capsys, option, value, constant):
    """A store review: --steps 1e20 gave a numpy traceback ('loop of ufunc does not support
    argument 0 of type int'), --runs 1e8 listed its pairs for minutes with no output."""
    from nmpc_compare.study import definition
    assert main(["run", "robot-wall", option, value, "--out", str(tmp_path / "o")]) == 2
    most = getattr(definition, constant)
    assert one_line_error(capsys) == (f"nmpc-compare: error: argument {option}: expected at most {most:.0e} "
                                      f"({constant}), got {value}")
    assert not (tmp_path / "o").exists()
    study = load_experiment("robot-wall")
    name = option[2:]
    study.replace(**{name: most})                           # the maximum itself is a study
    with pytest.raises(ValueError, match=rf"^{name} must be at most 1e\+06 \({constant}\), got {most + 1}$"):
        study.replace(**{name: most + 1})
