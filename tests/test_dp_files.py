"""Saved DP value functions are refused when they do not hold what the controller would build:
a model changed only between the fingerprint's probe points, numbers edited after the save,
stages beyond the horizon; and a study in the same process reads a file saved again since."""

import json
import re

import casadi as ca
import numpy as np
import pytest

from nmpc_compare import FixedGrid, GaussianMixture, System
from nmpc_compare.controllers import DynamicProgrammingController, ValueFunction
from nmpc_compare.controllers import dp as dp_module
from nmpc_compare.examples import robot_wall as rw
from nmpc_compare.interface import make_controller
from nmpc_compare.study import ResultStore, load_experiment, run_study
from nmpc_compare.study import closed_loop

SYSTEM, REWARD = rw.robot_wall_system(), rw.robot_wall_reward()
STRIP = (2.6, 3.8)     # grid columns x = 2.8 and 3.4; none of the fingerprint's 16 probe points


def _slippery_robot() -> System:
    """The robot, but it moves half as far along x while in the strip STRIP of its floor."""
    def dynamics(x, u):
        inside = ca.logic_and(x[0] > STRIP[0], x[0] < STRIP[1])
        step = rw.VT * ca.sin(x[1]) * ca.if_else(inside, 0.5, 1.0)
        return ca.vertcat(x[0] + step, x[1] + u)
    return System(dynamics=dynamics, state_dim=2, inputs=rw.INPUTS, process_noise=SYSTEM.process_noise,
                  measurement_noise=SYSTEM.measurement_noise, region=SYSTEM.region)


def test_a_model_changed_only_between_the_probe_points_is_refused(tmp_path):
    slippery = _slippery_robot()
    dp = DynamicProgrammingController(SYSTEM, REWARD, horizon=3)
    # the strip is where the probes of version 3 do not look: that check took the file
    v3 = [dp_module._fingerprint(s, REWARD, dp.grid, 3, version=3)["system"] for s in (SYSTEM, slippery)]
    assert v3[0] == v3[1]
    # and it matters: decisions there differ from a build for the slippery floor
    fresh = DynamicProgrammingController(slippery, REWARD, horizon=3)
    beliefs = [GaussianMixture.gaussian([x, a], SYSTEM.measurement_noise)
               for x in np.linspace(2.0, 4.0, 9) for a in np.linspace(-0.6, 0.6, 7)]
    differ = sum(np.argmax(dp.input_values(0, b)[0]) != np.argmax(fresh.input_values(0, b)[0]) for b in beliefs)
    assert differ >= 3
    path = tmp_path / "vf.npz"
    dp.value_function.save(path)
    with pytest.raises(ValueError, match="another system"):
        DynamicProgrammingController(slippery, REWARD, horizon=3, value_function=str(path))
    # the robot's own file is still taken
    DynamicProgrammingController(SYSTEM, REWARD, horizon=3, value_function=str(path))


def _arrays(path):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    return arrays, json.loads(bytes(arrays["header"]).decode())


def _write(path, arrays, header):
    arrays = dict(arrays, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8))
    np.savez(path, **arrays)


def test_edited_numbers_and_stages_beyond_the_horizon_are_refused(tmp_path):
    dp = DynamicProgrammingController(SYSTEM, REWARD, horizon=2)
    path = tmp_path / "vf.npz"
    dp.value_function.save(path)
    arrays, header = _arrays(path)
    edited = dict(arrays, J1_gm_weights=arrays["J1_gm_weights"] * 1.01)
    _write(tmp_path / "edited.npz", edited, header)
    with pytest.raises(ValueError, match="not those it was saved with"):
        ValueFunction.load(tmp_path / "edited.npz")
    # a file saved before the checksum (no "values" in its header) is read as it is
    old = {k: v for k, v in header.items() if k != "values"}
    _write(tmp_path / "old.npz", edited, old)
    loaded = ValueFunction.load(tmp_path / "old.npz", SYSTEM, REWARD)
    np.testing.assert_allclose(loaded.J(1).gm_weights, 1.01 * dp.value_function.J(1).gm_weights)
    # but not with stages J3 beyond its horizon 2, whatever its header
    beyond = dict(arrays, **{k.replace("J2_", "J3_"): v for k, v in arrays.items() if k.startswith("J2_")})
    _write(tmp_path / "beyond.npz", beyond, old)
    with pytest.raises(ValueError, match="beyond its horizon 2"):
        ValueFunction.load(tmp_path / "beyond.npz")


def test_a_study_in_the_same_process_reads_a_value_function_saved_again_since(tmp_path):
    """The controllers are cached per process (a serial study, a Dask worker that outlives the
    command); the cache held the value function read from a path that was saved again since."""
    path = str(tmp_path / "vf.npz")
    make_controller("stochastic-dp", SYSTEM, REWARD, horizon=2).value_function.save(path)
    study = load_experiment("robot-wall").replace(runs=3, steps=8, horizon=2,
                                                  controllers=["deterministic", ("stochastic-dp", {"value_function": path})])
    run_study(study, tmp_path / "fine", workers=1)
    coarse = FixedGrid.box(SYSTEM.region[0], SYSTEM.region[1], [11, 22])   # 2.5 std: the coarsest accepted
    make_controller("stochastic-dp", SYSTEM, REWARD, horizon=2, grid=coarse).value_function.save(path)
    run_study(study, tmp_path / "again", workers=1)
    closed_loop._CONTROLLERS.clear()                  # as a new process would start
    run_study(study, tmp_path / "fresh", workers=1)

    def inputs(out):
        store, key = ResultStore(out), study.spec("stochastic-dp").key
        return [store.read(key, r).inputs.tolist() for r in range(study.runs)]
    assert inputs(tmp_path / "fine") != inputs(tmp_path / "fresh")    # the two files decide differently
    assert inputs(tmp_path / "again") == inputs(tmp_path / "fresh")


def test_a_value_function_saved_again_while_the_study_runs_stops_it_before_mixed_runs_are_stored(
        tmp_path, monkeypatch):
    """A worker reads a file saved again since it last did; the manifest records the content
    at the start. A run computed with other values is not stored, whenever they were saved: after
    an earlier run, during the run and saved back before its record arrived, or just after the
    manifest was written; nor is the failure of a controller refusing a file of another system
    saved there (a failed run is final); the same values saved again do not matter. Run again
    after the file is restored, the study ends with what an uninterrupted one stores."""
    from nmpc_compare.study import StudyError, execution
    path = str(tmp_path / "vf.npz")
    fine = make_controller("stochastic-dp", SYSTEM, REWARD, horizon=2)
    fine.value_function.save(path)
    coarse = FixedGrid.box(SYSTEM.region[0], SYSTEM.region[1], [11, 22])   # 2.5 std: the coarsest accepted
    other = make_controller("stochastic-dp", SYSTEM, REWARD, horizon=2, grid=coarse).value_function
    study = load_experiment("robot-wall").replace(runs=3, steps=8, horizon=2,
                                                  controllers=["deterministic", ("stochastic-dp", {"value_function": path})])
    key = study.spec("stochastic-dp").key
    closed_loop._CONTROLLERS.clear()
    run_study(study, tmp_path / "whole", workers=1)

    def inputs(out):
        return [ResultStore(out).read(key, r).inputs.tolist() for r in range(study.runs)]
    real_write, real_task, real_open = ResultStore.write, execution._task, ResultStore.open

    def save_after_run_0(which):
        def write(self, record):
            real_write(self, record)
            if record.label == "stochastic-dp" and record.run == 0:
                which.save(path)
        return write

    def during_run_1(study, label, run, *args):          # other values, saved back before the record arrives
        if label == "stochastic-dp" and run == 1:
            other.save(path)
            try:
                return real_task(study, label, run, *args)
            finally:
                fine.value_function.save(path)
        return real_task(study, label, run, *args)

    def open_then_save(self, *args, **kwargs):          # saved just after the manifest recorded the file
        real_open(self, *args, **kwargs)
        other.save(path)

    monkeypatch.setattr(ResultStore, "write", save_after_run_0(fine.value_function))    # the same values
    assert run_study(study, tmp_path / "same", workers=1).computed == 6
    foreign = DynamicProgrammingController(_slippery_robot(), REWARD, horizon=2).value_function
    cases = {"after": (ResultStore, "write", save_after_run_0(other), 1),
             "refused": (ResultStore, "write", save_after_run_0(foreign), 1),    # the build fails on it
             "during": (execution, "_task", during_run_1, 1),
             "open": (ResultStore, "open", open_then_save, 0)}
    for name, (where, attr, patched, first_refused) in cases.items():
        monkeypatch.setattr(where, attr, patched)
        with pytest.raises(StudyError, match=rf"run {first_refused} of controller 'stochastic-dp' was computed "
                                             rf"with files its settings name \(value_function = {re.escape(repr(path))}; read "
                                             r"as \w+\) whose values are not those the study recorded"):
            run_study(study, tmp_path / name, workers=1)
        monkeypatch.setattr(where, attr, {"write": real_write, "_task": real_task, "open": real_open}[attr])
        store = ResultStore(tmp_path / name)
        assert [store.has(key, r) for r in range(3)] == [r < first_refused for r in range(3)]
        fine.value_function.save(path)                    # restored: the study goes on where it stopped
        run_study(study, tmp_path / name, workers=1)
        assert inputs(tmp_path / name) == inputs(tmp_path / "whole") == inputs(tmp_path / "same")


def test_saving_into_a_folder_that_holds_another_problems_value_functions_is_refused(tmp_path):
    """Every .npz of a folder is read back: a save into one that holds another problem's files
    made a folder no controller can read (refused at the load, long after)."""
    from tests.test_dp_time_variant import GRID, N, integrator, tracking
    system = integrator()
    dp = DynamicProgrammingController(system, tracking(), horizon=N, grid=GRID)
    for k in range(4):
        dp.value_function_at(k)
    assert len(dp.save_value_functions(tmp_path / "vf")) == 4
    assert len(dp.save_value_functions(tmp_path / "vf")) == 4          # the same files saved again
    fewer = DynamicProgrammingController(system, tracking(), horizon=N, grid=GRID)
    fewer.value_function_at(1)
    fewer.save_value_functions(tmp_path / "vf")                        # the same problem's: kept
    DynamicProgrammingController(system, tracking(), horizon=N, value_function=tmp_path / "vf")
    other = DynamicProgrammingController(system, tracking(jump=2), horizon=N, grid=GRID)   # another reward
    other.value_function_at(3)
    before = sorted(p.name for p in (tmp_path / "vf").iterdir())
    with pytest.raises(ValueError, match=r"holds value_function_k\d\.npz, which is not one of this controller's"):
        other.save_value_functions(tmp_path / "vf")
    assert sorted(p.name for p in (tmp_path / "vf").iterdir()) == before    # nothing written
    # a copy of a start time's file under another name would hold it twice
    (tmp_path / "vf" / "backup_k2.npz").write_bytes((tmp_path / "vf" / "value_function_k2.npz").read_bytes())
    with pytest.raises(ValueError, match=r"holds backup_k2.npz, the value function of start time k = 2"):
        dp.save_value_functions(tmp_path / "vf")
    (tmp_path / "vf" / "backup_k2.npz").unlink()
    (tmp_path / "vf" / "value_function_k1.npz").unlink()
    (tmp_path / "vf" / "value_function_k1.npz").mkdir()
    with pytest.raises(ValueError, match=r"holds folders named as the files to be written \(value_function_k1.npz\)"):
        dp.save_value_functions(tmp_path / "vf")
    assert (tmp_path / "vf" / "value_function_k0.npz").is_file() and (tmp_path / "vf" / "value_function_k1.npz").is_dir()
    (tmp_path / "vf" / "value_function_k1.npz").rmdir()
    # a time-invariant one is read back from a folder that holds it alone
    robot = DynamicProgrammingController(SYSTEM, REWARD, horizon=2)
    with pytest.raises(ValueError, match="holds other .npz files"):
        robot.save_value_functions(tmp_path / "vf")
    robot.save_value_functions(tmp_path / "own")
    robot.save_value_functions(tmp_path / "own")
    (tmp_path / "own" / "old.npz").mkdir()                # a sub-folder is not a value function
    robot.save_value_functions(tmp_path / "own")
    DynamicProgrammingController(SYSTEM, REWARD, horizon=2, value_function=tmp_path / "own")


class _LastBits:
    """A system whose a and Q come out a few ulps off, as another machine's libm or SIMD path
    gives them (``scale``: one number of a moved by that much more, a real change)."""

    def __init__(self, system, seed, change=0.0):
        self._system, self._rng, self._change = system, np.random.default_rng(seed), change

    def __getattr__(self, name):
        return getattr(self._system, name)

    def _jitter(self, a):
        return a * (1.0 + np.finfo(float).eps * self._rng.integers(-2, 3, size=np.shape(a)))

    def mean_next(self, x, u, k=0):
        a = self._jitter(self._system.mean_next(x, u, k))
        if self._change and a.shape[0] > 16:           # one grid point's x', not a probe's
            a[a.shape[0] // 2, 0, 0] += self._change
        return a

    def process_cov(self, x, u, k=0):
        return self._jitter(self._system.process_cov(x, u, k))


def test_the_fingerprint_holds_across_last_bit_differences_and_tells_real_changes_apart():
    """Version 4 hashed every grid point's a and Q rounded to 40 significant bits: a file built
    on another machine (its sin a last bit off) was almost surely "another system". Quantised
    to 2^-20 of each component's scale, a few ulps do not change it, a change of 1e-3 of the
    scale at one grid point does, and so does a variance of 4e-12 beside one of 1 (not 1e-12)."""
    grid = DynamicProgrammingController(SYSTEM, REWARD, horizon=2).grid
    want = dp_module._fingerprint(SYSTEM, REWARD, grid, 2)
    for seed in range(10):
        got = dp_module._fingerprint(_LastBits(SYSTEM, seed), REWARD, grid, 2)
        assert (got["system"], got["system_on_grid"]) == (want["system"], want["system_on_grid"])
    scale = np.abs(grid.points[:, 0]).max() + rw.VT
    moved = dp_module._fingerprint(_LastBits(SYSTEM, 0, change=1e-3 * scale), REWARD, grid, 2)
    assert moved["system"] == want["system"] and moved["system_on_grid"] != want["system_on_grid"]

    def mixed(small):
        return System(dynamics=lambda x, u: ca.vertcat(x[0] + u, x[1]), state_dim=2, inputs=[-1.0, 0.0, 1.0],
                      process_noise=np.diag([1.0, small]), measurement_noise=np.eye(2))
    box = FixedGrid.box([-2.0, -2.0], [2.0, 2.0], [5, 5])
    assert (dp_module._fingerprint(mixed(1e-12), REWARD, box, 2)["system"]
            != dp_module._fingerprint(mixed(4e-12), REWARD, box, 2)["system"])


def test_a_file_saved_before_the_checksum_and_saved_again_keeps_its_studys_content_hash(tmp_path):
    """The study records a value function's values, its header without its build time: the
    checksum and the on-grid digest, added to the header since, made a file of an earlier
    version, read and saved again with the same values, another file to a study that used it."""
    from nmpc_compare.study.definition import _content_hash
    path = tmp_path / "vf.npz"
    DynamicProgrammingController(SYSTEM, REWARD, horizon=2).value_function.save(path)
    arrays, header = _arrays(path)
    for key in ("values", "system_on_grid"):
        header.pop(key)
    old = dict(header, **dp_module._fingerprint(SYSTEM, REWARD, ValueFunction.load(path).grid, 2, version=3))
    _write(path, arrays, old)                                  # as the previous version wrote it
    before = _content_hash(str(path), values=True)
    ValueFunction.load(path, SYSTEM, REWARD).save(path)
    assert "values" in _arrays(path)[1]
    assert _content_hash(str(path), values=True) == before


@pytest.mark.parametrize("time_variant", [False, True])
def test_reading_a_folder_of_value_functions_evaluates_the_model_over_the_grid_once_per_time(
        tmp_path, monkeypatch, time_variant):
    """Each file's check evaluated the model at every grid point for each time it covers: 40
    files of a time-invariant system 40 times (a 3-D DP: seconds each), of a time-variant one
    N times per file. Now once per time the files cover, however many there are."""
    from tests.test_dp_time_variant import GRID, N, Q, R, U, integrator, tracking
    system = (System(dynamics=lambda x, u, k: x + u * (1.0 + 0.01 * k), state_dim=1, inputs=list(U),
                     process_noise=[[Q]], measurement_noise=[[R]], time_variant=True)
              if time_variant else integrator())
    dp = DynamicProgrammingController(system, tracking(), horizon=N, grid=GRID)
    starts = 8
    for k in range(starts):
        dp.value_function_at(k)
    dp.save_value_functions(tmp_path / "vf")
    times, real = [], System.mean_next

    def counting(self, x, u, k=0):
        if np.shape(x)[0] == GRID.n_points:
            times.append(k)
        return real(self, x, u, k)
    monkeypatch.setattr(System, "mean_next", counting)
    again = DynamicProgrammingController(system, tracking(), horizon=N, value_function=tmp_path / "vf")
    assert sorted(times) == (list(range(starts + N - 1)) if time_variant else [0])
    assert sorted(again._kept) == list(range(starts))


def test_a_file_saved_again_replaces_the_controller_this_process_holds(tmp_path):
    """A controller was cached per state of its files: a notebook or a Dask worker that ran a
    study after each save held one DP controller (and its value function) per save."""
    path = str(tmp_path / "vf.npz")
    vf = make_controller("stochastic-dp", SYSTEM, REWARD, horizon=2).value_function
    study = load_experiment("robot-wall").replace(runs=1, steps=2, horizon=2,
                                                  controllers=["deterministic", ("stochastic-dp", {"value_function": path})])
    closed_loop._CONTROLLERS.clear()
    for n in range(3):
        vf.save(path)                                   # the same values, a new file each time
        run_study(study, tmp_path / f"out{n}", workers=1)
    held = [c for _, c in closed_loop._CONTROLLERS.values() if isinstance(c, DynamicProgrammingController)]
    assert len(held) == 1
