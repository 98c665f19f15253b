"""What a reviewer asks of a comparison (a fairness audit found each of these left unsaid or
misleading): where a step's time goes (wall, CPU of its thread, offline work before it, the
controller's construction), which belief each controller plans from, means that a controller
failing on the hard runs would flatter, and a controller generator that leads back to the noise."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from nmpc_compare.examples import robot_wall as rw
from nmpc_compare.interface import _REGISTRY, Choice, Controller, register_controller
from nmpc_compare.study import ResultStore, load_experiment, run_noise, run_study, write_report
from nmpc_compare.study.store import RunRecord

from .records import run_record

SLEEP_S = 0.03


class _Sleepy(Controller):
    """The deterministic baseline's neighbour: waits SLEEP_S in every decision (wall time, no CPU)
    and SLEEP_S of offline work before step 0 only; built in 2 SLEEP_S."""

    name = "test-sleepy"

    def __init__(self, system, reward, *, horizon=4, estimator=None):
        time.sleep(2 * SLEEP_S)
        super().__init__(system, reward, horizon=horizon, estimator=estimator)

    def _prepare(self, k):
        if k == 0:
            time.sleep(SLEEP_S)

    def _decide(self, k, belief):
        time.sleep(SLEEP_S)
        return Choice(input_index=1, predicted_value=0.0)


class _Clock:
    """A stand-in for the time module: the controller's code moves its clocks by known amounts."""

    def __init__(self):
        self.wall, self.cpu = 100.0, 10.0

    def perf_counter(self):
        return self.wall

    def thread_time(self):
        return self.cpu


def test_a_step_records_its_wall_its_threads_cpu_and_the_offline_work_before_it_apart(monkeypatch):
    """On a clock the controller moves: offline work of 5 s in _prepare (step 0 only), then a
    decision of 2 s wall and 0.5 s CPU; the step's wall time is the 2 s, its CPU time the 0.5 s,
    its offline time the 5 s (0 where _prepare did nothing)."""
    import nmpc_compare.interface as interface
    clock = _Clock()

    class Clocked(Controller):
        name = "test-clocked"

        def _prepare(self, k):
            if k == 0:
                clock.wall += 5.0

        def _decide(self, k, belief):
            clock.wall += 2.0
            clock.cpu += 0.5
            return Choice(input_index=1, predicted_value=0.0)

    ctrl = Clocked(rw.robot_wall_system(), rw.robot_wall_reward(), horizon=1)
    ctrl.reset(0)
    monkeypatch.setattr(interface, "time", clock)
    d0, d1 = (ctrl.step(k, np.array([3.0, 0.0])) for k in range(2))
    assert (d0.wall_time_s, d0.cpu_time_s, d0.offline_time_s) == (2.0, 0.5, 5.0)
    assert (d1.wall_time_s, d1.cpu_time_s, d1.offline_time_s) == (2.0, 0.5, 0.0)


def test_a_busy_step_counts_its_cpu():
    """A decision that computes for about 20 ms of CPU records a CPU time of that order
    (thread_time, not the process's), never more than its wall time."""
    class Busy(_Sleepy):
        def __init__(self, system, reward, *, horizon=4, estimator=None):
            Controller.__init__(self, system, reward, horizon=horizon, estimator=estimator)

        def _decide(self, k, belief):
            t0 = time.thread_time()
            while time.thread_time() - t0 < 0.02:
                pass
            return Choice(input_index=1, predicted_value=0.0)

    ctrl = Busy(rw.robot_wall_system(), rw.robot_wall_reward(), horizon=1)
    ctrl.reset(0)
    d = ctrl.step(1, np.array([3.0, 0.0]))
    assert 0.02 <= d.cpu_time_s <= d.wall_time_s + 1e-3


def test_a_study_stores_cpu_offline_and_construction_times_and_the_report_shows_them(tmp_path):
    # a class of its own each time: the process's controller cache holds another call's instance
    register_controller("test-sleepy", type("Sleepy", (_Sleepy,), {}))
    try:
        study = load_experiment("robot-wall").replace(runs=3, steps=2, horizon=1,
                                                      controllers=["deterministic", "test-sleepy"])
        run_study(study, tmp_path, workers=1, progress=False)
        write_report(tmp_path, study=study)
        store = ResultStore(tmp_path)
        recs = [store.read(study.spec("test-sleepy").key, r) for r in range(3)]
        # one construction served the three runs (one process, one thread): its time is the
        # first run's, at least the 2 SLEEP_S of the constructor
        builds = [r.build_time_s for r in recs]
        assert sum(b is not None for b in builds) == 1 and builds[0] >= 2 * SLEEP_S
        for r in recs:
            assert np.all(r.step_times >= SLEEP_S) and np.all(r.step_cpu_times < 0.5 * SLEEP_S)
            assert r.offline_times[0] >= SLEEP_S and np.all(r.offline_times >= 0.0)
        report = (tmp_path / "report.md").read_text()
        assert "**Compute time**" in report
        row = next(line for line in report.splitlines() if line.startswith("| `test-sleepy` |")
                   and line.count("|") == 6)
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[3].endswith("(1)") and _seconds(cells[3]) >= 2 * SLEEP_S          # 1 build
        assert _seconds(cells[4]) >= 3 * SLEEP_S                 # the 3 runs' offline work before step 0
        assert _seconds(cells[1]) >= SLEEP_S > 2 * _seconds(cells[2])           # wall, CPU
    finally:
        _REGISTRY.pop("test-sleepy", None)


def _seconds(cell: str) -> float:
    value, unit = cell.split()[:2]
    return float(value) * {"ms": 1e-3, "s": 1.0}[unit]


def test_runs_stored_before_these_timings_were_recorded_read_and_report_as_not_recorded(tmp_path):
    study = load_experiment("robot-wall").replace(runs=2, steps=2, horizon=1, controllers=["deterministic"])
    run_study(study, tmp_path, workers=1, progress=False)
    store = ResultStore(tmp_path)
    key = study.spec("deterministic").key
    for r in range(2):
        path = tmp_path / "runs" / key / f"r{r:05d}.json"
        data = json.loads(path.read_text())
        for name in ("step_cpu_times", "offline_times", "build_time_s"):
            data.pop(name)
        path.write_text(json.dumps(data))
        old = store.read(key, r)
        assert old.ok and old.step_cpu_times is None and old.build_time_s is None
    stats = write_report(tmp_path)
    c = stats.controller("deterministic")
    assert np.isnan(c.step_cpu_time_median_s) and c.n_builds == 0 and np.isfinite(c.step_time_median_s)
    assert "runs stored before CPU times, constructions and offline work were recorded have none" in \
        (tmp_path / "report.md").read_text()
    # one run made since: the CPU column says what it covers
    run_study(study.replace(runs=3), tmp_path, workers=1, progress=False)
    stats = write_report(tmp_path)
    c = stats.controller("deterministic")
    assert (c.n_timed_runs, c.n_stored_runs) == (1, 3) and np.isfinite(c.step_cpu_time_median_s)
    row = next(line for line in (tmp_path / "report.md").read_text().splitlines()
               if line.startswith("| `deterministic` |") and line.count("|") == 6)
    assert "(1 of 3 runs)" in row


# ---------------------------------------------------------------------------------- beliefs
def test_list_and_report_name_the_belief_each_controller_plans_from(tmp_path, capsys):
    from nmpc_compare.cli import main
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    line = {ln.split(":")[0].strip(): ln for ln in out.splitlines() if ln.startswith("  ") and "horizon=" in ln}
    assert "estimator=None (an EKF over every measurement so far)" in line["ekf-ipopt"]
    assert "estimator=None (N(y_k, R), the current measurement alone)" in line["stochastic-tree"]

    study = load_experiment("robot-wall").replace(runs=2, steps=2, horizon=1,
                                                  controllers=["deterministic", "ekf-ipopt",
                                                               ("ekf-ipopt", {"estimator": "measurement"},
                                                                "ekf-ipopt-meas")])
    run_study(study, tmp_path / "mixed", workers=1, progress=False)
    write_report(tmp_path / "mixed")
    report = (tmp_path / "mixed" / "report.md").read_text()
    assert "- `ekf-ipopt`: `ekf-ipopt`, defaults; plans from an EKF over every measurement so far" in report
    assert ("- `ekf-ipopt-meas`: `ekf-ipopt`, {\"estimator\": \"measurement\"}; plans from N(y_k, R), the "
            "current measurement alone") in report
    assert "**Different beliefs:** `deterministic`, `ekf-ipopt-meas` plan from N(y_k, R)" in report
    # the same belief for all: no such note
    same = study.replace(controllers=["deterministic", ("ekf-ipopt", {"estimator": "measurement"}, "ekf-m")])
    run_study(same, tmp_path / "same", workers=1, progress=False)
    write_report(tmp_path / "same")
    assert "Different beliefs" not in (tmp_path / "same" / "report.md").read_text()


def test_the_ekf_baselines_default_belief_is_an_ekf_and_the_others_the_measurement():
    from nmpc_compare import make_controller
    from nmpc_compare.estimators import MeasurementBelief
    from nmpc_compare.kalman import EKFEstimator
    system, reward = rw.robot_wall_system(), rw.robot_wall_reward()
    assert type(make_controller("ekf-ipopt", system, reward, horizon=1).estimator) is EKFEstimator
    assert type(make_controller("particle", system, reward, horizon=1).estimator) is MeasurementBelief


# ------------------------------------------------------------------------- survivorship
def test_the_mean_reward_per_step_figure_is_over_the_runs_every_controller_completed():
    """The quitter fails on the hard run (rewards 0.1): averaged over its own completed runs it
    was drawn above the baseline from step 0, where both have the same states."""
    from nmpc_compare.study.figures import step_reward_figure
    base = [run_record("base", 0, [0.5, 0.6]), run_record("base", 1, [0.1, 0.1]), run_record("base", 2, [0.7, 0.8])]
    quitter = [run_record("quit", 0, [0.5, 0.6]), run_record("quit", 1, [0.1, 0.1], status="failed"),
               run_record("quit", 2, [0.7, 0.8])]
    fig = step_reward_figure({"base": base, "quit": quitter}, 0)
    panel = fig.axes[1]
    lines = {ln.get_label(): ln.get_ydata() for ln in panel.get_lines()}
    assert np.allclose(lines["base"], [0.6, 0.7]) and np.allclose(lines["quit"], [0.6, 0.7])   # runs 0 and 2
    assert panel.get_title() == "mean reward per step over the 2 runs every controller completed"
    fig2 = step_reward_figure({"base": base, "other": [run_record("other", r, [0.3, 0.3]) for r in range(3)]}, 0)
    assert fig2.axes[1].get_title() == "mean reward per step over the runs"
    assert np.allclose(fig2.axes[1].get_lines()[0].get_ydata(), [1.3 / 3, 1.5 / 3])


# ------------------------------------------------------------------ the controller's generator
def test_the_controllers_generator_does_not_lead_back_to_the_runs_noise():
    """Through default_rng(child 3).bit_generator.seed_seq a controller could read the study's
    seed and the run (spawn_key (r, 3)) and rebuild x_0 and every noise draw of the run; the
    generator it gets has the same stream and a seed sequence that names neither."""
    study = load_experiment("robot-wall")
    noise = run_noise(study, 7, 2, 2)
    g = noise.controller_generator()
    ref = np.random.default_rng(np.random.SeedSequence(study.seed, spawn_key=(7, 3)))
    assert np.array_equal(g.standard_normal(500), ref.standard_normal(500))
    ss = g.bit_generator.seed_seq
    assert ss.spawn_key == () and study.seed not in np.atleast_1d(ss.entropy).tolist()
    # its children differ between runs (a controller may spawn its own streams)
    other = run_noise(study, 8, 2, 2).controller_generator()
    assert g.spawn(1)[0].random() != other.spawn(1)[0].random()


# ------------------------------------------------------------------- a review of the above
def test_a_constant_stored_as_null_that_changes_is_still_refused(tmp_path):
    """The check that lets a file recorded by its bytes pass took every null as still holding:
    a constant None (or inf, stored as null) -> 3.0 mixed runs of two behaviours in one key."""
    from nmpc_compare.study import StudyError

    class Capped(_Sleepy):
        CAP = None

        def __init__(self, system, reward, *, horizon=4, estimator=None):
            Controller.__init__(self, system, reward, horizon=horizon, estimator=estimator)

        def _decide(self, k, belief):
            return Choice(input_index=1, predicted_value=0.0)

        @classmethod
        def result_constants(cls):
            return {"CAP": cls.CAP}

    register_controller("test-capped", Capped)
    try:
        study = load_experiment("robot-wall").replace(runs=1, steps=2, horizon=1,
                                                      controllers=["deterministic", "test-capped"])
        run_study(study, tmp_path, workers=1, progress=False)
        Capped.CAP = 3.0
        with pytest.raises(StudyError, match=r"package constants or code that shape the results of controller "
                                             r"'test-capped' changed since its runs were stored \(CAP: None -> 3.0\)"):
            run_study(study.replace(runs=2), tmp_path, workers=1, progress=False)
    finally:
        _REGISTRY.pop("test-capped", None)


def test_a_prepare_given_to_the_instance_is_called():
    """Delegation (self._prepare = inner._prepare) was skipped: only a class's own was called."""
    calls = []

    class Plain(Controller):
        def _decide(self, k, belief):
            return Choice(input_index=0, predicted_value=0.0)

    ctrl = Plain(rw.robot_wall_system(), rw.robot_wall_reward(), horizon=1)
    ctrl._prepare = calls.append
    ctrl.reset(0)
    ctrl.step(0, np.array([3.0, 0.0]))
    ctrl.step(1, np.array([3.0, 0.0]))
    assert calls == [0, 1]


def test_the_belief_of_a_users_controller_is_claimed_only_where_it_can_be_told():
    """A signature default estimator="ekf" and an EKF built in __init__ were both reported as
    "plans from N(y_k, R)"."""
    from nmpc_compare.interface import estimator_of

    class SignatureEKF(Controller):
        def __init__(self, system, reward, *, horizon=4, estimator="ekf"):
            super().__init__(system, reward, horizon=horizon, estimator=estimator)

    class BuildsItsOwn(Controller):
        def __init__(self, system, reward, *, horizon=4, estimator=None):
            from nmpc_compare.kalman import EKFEstimator
            super().__init__(system, reward, horizon=horizon, estimator=estimator or EKFEstimator(system))

    class Declares(BuildsItsOwn):
        default_estimator = "ekf"

    class Inherits(Controller):       # Controller's own __init__: its default holds
        pass

    for name, factory, want in [("test-sig", SignatureEKF, "ekf"), ("test-own", BuildsItsOwn, None),
                                ("test-declares", Declares, "ekf"), ("test-inherits", Inherits, "measurement")]:
        _REGISTRY[name] = factory
        try:
            assert estimator_of(name, {}) == want, name
            assert estimator_of(name, {"estimator": {"name": "ukf"}}) == "ukf"
        finally:
            _REGISTRY.pop(name)
    for name, want in [("ekf-ipopt", "ekf"), ("ekf-bonmin", "ekf"), ("stochastic-dp", "measurement"),
                       ("stochastic-tree", "measurement"), ("deterministic", "measurement"), ("particle", "measurement")]:
        assert estimator_of(name, {}) == want


def test_a_run_file_with_fields_of_a_later_version_still_reads():
    """An older reader called every file of a newer version damaged (an unexpected keyword)."""
    rec = run_record("c", 0, [0.5, 0.6])
    data = rec.to_json()
    data["a_field_of_a_later_version"] = [1, 2]
    back = RunRecord.from_json(data)
    assert back.same_result(rec)


def test_an_npy_under_an_npz_name_is_recorded_by_its_bytes(tmp_path):
    """np.load returns an ndarray for it, whose `with` raised TypeError from deep inside."""
    from nmpc_compare.study import ControllerSpec
    path = tmp_path / "vf.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.arange(3.0))
    spec = ControllerSpec("stochastic-dp", {"value_function": str(path)})
    before = spec.constants()["content of setting 'value_function'"]
    with open(path, "wb") as fh:
        np.save(fh, np.arange(4.0))
    assert spec.constants()["content of setting 'value_function'"] != before


def test_the_report_names_the_belief_the_study_built_and_the_latest_build_replaces_it(tmp_path):
    """A user's controller that builds an EKF in its __init__ (as ekf-ipopt did before it declared
    default_estimator): the study records the estimator each controller built, and the report
    names that, not a guess; built again with another, the record is the latest build's (it kept
    the stale "EKF"); a malformed record is ignored (it crashed the report)."""
    import json as _json

    from nmpc_compare.kalman import EKFEstimator

    class Switch(Controller):
        WITH_EKF = True

        def __init__(self, system, reward, *, horizon=4, estimator=None):
            super().__init__(system, reward, horizon=horizon,
                             estimator=EKFEstimator(system) if Switch.WITH_EKF else estimator)

        def _decide(self, k, belief):
            return Choice(input_index=1, predicted_value=0.0)

    register_controller("test-switch", Switch)
    try:
        study = load_experiment("robot-wall").replace(runs=1, steps=2, horizon=1,
                                                      controllers=["deterministic", "test-switch"])
        run_study(study, tmp_path, workers=1, progress=False)
        write_report(tmp_path)
        report = (tmp_path / "report.md").read_text()
        assert "- `test-switch`: `test-switch`, defaults; plans from an EKF over every measurement so far" in report
        assert "**Different beliefs:** `deterministic` plans from N(y_k, R)" in report
        manifest = _json.loads((tmp_path / "study.json").read_text())
        key = study.spec("test-switch").key
        assert manifest["beliefs"][key] == "ekf"
        # built again (its runs deleted, as a refusal would advise) with the measurement's belief
        import shutil
        shutil.rmtree(tmp_path / "runs" / key)
        Switch.WITH_EKF = False
        from nmpc_compare.study.closed_loop import _CONTROLLERS
        for k in [k for k, (_, c) in _CONTROLLERS.items() if isinstance(c, Switch)]:
            del _CONTROLLERS[k]
        run_study(study, tmp_path, workers=1, progress=False)
        assert _json.loads((tmp_path / "study.json").read_text())["beliefs"][key] == "measurement"
        # a malformed record: no belief from it, and no crash
        manifest = _json.loads((tmp_path / "study.json").read_text())
        manifest["beliefs"] = {key: {"not": "a name"}}
        (tmp_path / "study.json").write_text(_json.dumps(manifest))
        write_report(tmp_path)
    finally:
        _REGISTRY.pop("test-switch", None)
        Switch.WITH_EKF = True


def test_an_estimator_attribute_that_is_no_estimator_is_not_recorded():
    from nmpc_compare.interface import estimator_name
    from nmpc_compare.study.execution import _belief_of

    class Duck:
        estimator = "ekf"

    class Raises:
        @property
        def estimator(self):
            raise RuntimeError("not built yet")

    assert _belief_of(Duck(), estimator_name) is None and _belief_of(Raises(), estimator_name) is None
