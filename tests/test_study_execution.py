"""Closed loop, executors (serial, process pool, real Dask cluster), failures, resume, refusal."""

import json
import os
import time

import numpy as np
import pytest
from scipy import stats

from nmpc_compare.examples import robot_wall as rw
from nmpc_compare.interface import _REGISTRY, make_controller
from nmpc_compare.study import ResultStore, StudyError, load_experiment, run_closed_loop, run_noise, run_study

STUDY = load_experiment("robot-wall").replace(runs=4, steps=6, horizon=2,
                                              controllers=["deterministic", ("stochastic-tree", {"points_per_axis": 3})])


def all_records(out, study):
    store = ResultStore(out)
    return {(s.label, r): store.read(s.key, r) for s in study.controllers for r in range(study.runs)}


def reward_numpy(x):
    """The robot-wall GM reward at x (d,), independently of the package's kernels."""
    return sum(w * stats.multivariate_normal(m, c).pdf(x)
               for w, m, c in zip(rw.REWARD_WEIGHTS, rw.REWARD_MEANS, rw.REWARD_COVS))


def test_closed_loop_follows_the_system_and_scores_true_states():
    rec = run_closed_loop(STUDY, "deterministic", 1)
    noise = run_noise(STUDY, 1, 2, 2)
    assert rec.ok and rec.steps_done == 6
    x = rec.states
    assert np.array_equal(x[0], noise.x0)
    sq = np.array([0.5, 0.05])
    for k in range(6):
        u = rec.inputs[k, 0]
        assert u in (-0.2, 0.0, 0.2)
        nxt = np.array([x[k, 0] + np.sin(x[k, 1]), x[k, 1] + u]) + sq * noise.process[k]
        assert np.allclose(x[k + 1], nxt, atol=1e-12)
        assert np.allclose(rec.measurements[k], x[k] + sq * noise.measurement[k], atol=1e-12)
        assert rec.rewards[k] == pytest.approx(reward_numpy(x[k]), rel=1e-9)
    assert rec.average_reward == pytest.approx(np.mean([reward_numpy(s) for s in x[:6]]), rel=1e-9)
    # the decisions are the controller's on those measurements
    ctrl = make_controller("deterministic", *STUDY.problem, horizon=2)
    ctrl.reset(0)
    assert [ctrl.step(k, rec.measurements[k]).input_index for k in range(6)] == rec.input_indices.tolist()
    assert all(d == {"sequence": d["sequence"]} for d in rec.diagnostics)


def test_every_controller_sees_the_same_randomness():
    a = run_closed_loop(STUDY, "deterministic", 2)
    b = run_closed_loop(STUDY, "stochastic-tree", 2)
    assert np.array_equal(a.states[0], b.states[0])
    noise = run_noise(STUDY, 2, 2, 2)
    sq = np.array([0.5, 0.05])
    for rec in (a, b):
        assert np.allclose(rec.measurements - rec.states[:-1], sq * noise.measurement, atol=1e-12)


def test_serial_equals_process_pool_and_resume_skips(tmp_path):
    out1, out2 = tmp_path / "serial", tmp_path / "pool"
    o1 = run_study(STUDY, out1, workers=1)
    o2 = run_study(STUDY, out2, workers=2)
    assert (o1.computed, o2.computed, o1.failed) == (8, 8, 0)
    r1, r2 = all_records(out1, STUDY), all_records(out2, STUDY)
    assert all(r1[k].same_result(r2[k]) for k in r1)
    # same command again: nothing to do; more runs: only the new ones
    assert run_study(STUDY, out1, workers=1).computed == 0
    more = STUDY.replace(runs=6)
    o3 = run_study(more, out1, workers=1)
    assert (o3.computed, o3.skipped) == (4, 8)
    assert all_records(out1, STUDY)[("deterministic", 3)].same_result(r1[("deterministic", 3)])
    assert json.load(open(out1 / "study.json"))["definition"]["runs"] == 6


TRACKING_STUDY = """
import numpy as np
from nmpc_compare import MixtureFunction, StageReward, System, TimeVariantReward
from nmpc_compare.study import Study, UniformBox


def integrator():
    return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=[-1.0, 0.0, 1.0], process_noise=[[0.09]],
                  measurement_noise=[[0.04]], region=([-3.0], [7.0]))


def tracking():      # the reference steps from 0 to 3 at k = 4
    return TimeVariantReward(lambda k: StageReward(
        MixtureFunction(gm_weights=[1.0], gm_means=[[0.0 if k < 4 else 3.0]], gm_covs=[[[1.0]]]),
        input_table=np.array([-0.02, 0.0, -0.03])))


study = Study(experiment="dask-tracking", system=integrator, reward=tracking, initial=UniformBox([-0.5], [0.5]),
              controllers=["deterministic", "stochastic-tree", "stochastic-dp"], baseline="deterministic",
              runs=3, steps=8, seed=4, horizon=3)
"""


def test_a_real_dask_cluster_gives_the_serial_results(tmp_path):
    """The robot study, and a study file with a time-variant reward (the DP builds its value
    functions per start time in the workers' threads)."""
    import distributed

    study = STUDY.replace(runs=3)
    (tmp_path / "tracking.py").write_text(TRACKING_STUDY)
    tracking = load_experiment(str(tmp_path / "tracking.py"))
    run_study(study, tmp_path / "serial", workers=1)
    run_study(tracking, tmp_path / "serial-tv", workers=1)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=2,
                                  dashboard_address=None) as cluster:
        outcome = run_study(study, tmp_path / "dask", scheduler=cluster.scheduler_address)
        # the cluster object itself serves as well: everything is stored, nothing is redone
        again = run_study(study, tmp_path / "dask", scheduler=cluster)
        tv = run_study(tracking, tmp_path / "dask-tv", scheduler=cluster)
    assert outcome.computed == 6 and again.computed == 0 and again.skipped == 6
    r1, r2 = all_records(tmp_path / "serial", study), all_records(tmp_path / "dask", study)
    assert all(r1[k].same_result(r2[k]) for k in r1)
    assert tv.computed == 9 and tv.failed == 0
    t1, t2 = all_records(tmp_path / "serial-tv", tracking), all_records(tmp_path / "dask-tv", tracking)
    assert len(t1) == 9 and all(t1[k].same_result(t2[k]) for k in t1)
    assert all(rec.states[-1, 0] > 1.5 for rec in t1.values())        # they followed the step to 3


def _stored(out) -> int:
    runs = os.path.join(out, "runs")
    return sum(len(os.listdir(os.path.join(runs, k))) for k in os.listdir(runs)) if os.path.isdir(runs) else 0


def dask_scheduler_and_worker():
    """A real Dask scheduler and one worker (one thread) on a free local port, as processes:
    (address, scheduler, worker)."""
    import socket
    import subprocess
    import sys
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                  "--port", str(port), "--dashboard-address", ":0"], **quiet)
    worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1",
                               "--nthreads", "1", "--no-dashboard"], **quiet)
    return address, scheduler, worker


def kill_scheduler_once_stored(scheduler, out, n: int = 4) -> list:
    """Kill the scheduler (SIGKILL) from a thread once ``n`` runs are stored in ``out``; the
    returned list receives the number stored at that moment."""
    import threading
    killed = []

    def watch():
        while scheduler.poll() is None:
            if _stored(out) >= n:
                scheduler.kill()
                killed.append(_stored(out))
            time.sleep(0.1)
    threading.Thread(target=watch, daemon=True).start()
    return killed


def test_a_dask_scheduler_that_dies_mid_study_gives_one_line_and_keeps_the_runs(tmp_path):
    """A review: a scheduler killed during a study gave a FutureCancelledError traceback (exit 1)."""
    address, scheduler, worker = dask_scheduler_and_worker()
    out = str(tmp_path / "o")
    try:
        killed = kill_scheduler_once_stored(scheduler, out)
        study = STUDY.replace(runs=300, steps=40)
        with pytest.raises(StudyError) as err:
            run_study(study, out, scheduler=address)
    finally:
        for proc in (scheduler, worker):
            proc.kill()
            proc.wait(30)
    message = str(err.value)
    assert message.startswith("lost the connection to the Dask scheduler") and "\n" not in message
    assert "the runs stored so far are kept" in message
    assert killed and _stored(out) >= killed[0]
    # what is stored equals the serial computation
    for spec in study.controllers:
        for r in range(300):
            got = ResultStore(out).read(spec.key, r)
            if got is not None:
                assert got.same_result(run_closed_loop(study, spec.label, r))
                break


def test_a_scheduler_address_where_no_dask_answers_is_refused_not_waited_for(tmp_path, monkeypatch):
    """A review: --scheduler at the dashboard's port (or any HTTP server) hung for good."""
    import subprocess
    import socket
    import sys
    from nmpc_compare.study import execution

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with socket.socket() as probe:
                if probe.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        monkeypatch.setattr(execution, "CONNECT_TIMEOUT_S", 2)
        with pytest.raises(StudyError, match=r"no Dask scheduler answered at 'tcp://127.0.0.1:\d+' \(--scheduler\) "
                                             r"within 3 s: .*the dashboard's port"):
            run_study(STUDY.replace(runs=1), tmp_path / "o", scheduler=f"tcp://127.0.0.1:{port}")
    finally:
        server.kill()
        server.wait(30)


def test_a_scheduler_address_where_a_server_answers_in_another_protocol_is_refused(tmp_path):
    """A review: an HTTP server that answers a Dask handshake with "400 Bad Request" (a proxy,
    nginx before the dashboard) was reported as running out of memory: Dask read the reply as a
    frame length of 3 EiB."""
    import socket
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(5)
    port = server.getsockname()[1]

    def answer():
        while True:
            try:
                conn, _ = server.accept()
            except OSError:                       # closed: the test is over
                return
            with conn:
                conn.recv(4096)
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nconnection: close\r\ncontent-length: 0\r\n\r\n")
    threading.Thread(target=answer, daemon=True).start()
    try:
        with pytest.raises(StudyError, match=r"^no Dask scheduler at 'tcp://127.0.0.1:\d+' \(--scheduler\): something "
                                             r"answered there, but not in Dask's protocol \("):
            run_study(STUDY.replace(runs=1), tmp_path / "o", scheduler=f"tcp://127.0.0.1:{port}")
    finally:
        server.close()
    assert not (tmp_path / "o" / "runs").exists()


def test_another_study_is_refused(tmp_path):
    run_study(STUDY.replace(runs=1), tmp_path, workers=1)
    with pytest.raises(StudyError, match="another study"):
        run_study(STUDY.replace(runs=1, seed=99), tmp_path, workers=1)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(StudyError, match="not empty"):
        run_study(STUDY, tmp_path / "other", workers=1)


def test_unknown_controller_is_refused(tmp_path):
    with pytest.raises(StudyError, match="unknown controller"):
        run_study(STUDY.replace(controllers=["deterministic", "no-such-ctrl"]), tmp_path, workers=1)


class _Raises:
    """Fails at step 2 in runs whose first measured distance exceeds 3."""

    def __init__(self, system, reward, horizon=4):
        self.inner = make_controller("deterministic", system, reward, horizon=horizon)

    def reset(self, rng):
        self.inner.reset(rng)
        self.far = None

    def step(self, k, y):
        if k == 0:
            self.far = y[0] > 3.0
        if k == 2 and self.far:
            raise RuntimeError("deliberate failure far from the wall")
        return self.inner.step(k, y)


@pytest.fixture
def raising_controller():
    _REGISTRY["test-raises"] = _Raises
    yield "test-raises"
    _REGISTRY.pop("test-raises", None)


def test_a_failing_run_is_recorded_and_the_study_goes_on(tmp_path, raising_controller):
    study = STUDY.replace(runs=8, controllers=["deterministic", raising_controller])
    outcome = run_study(study, tmp_path, workers=1)
    recs = all_records(tmp_path, study)
    far = [r for r in range(8) if recs[("deterministic", r)].measurements[0, 0] > 3.0]
    assert 0 < len(far) < 8
    assert outcome.failed == len(far) and outcome.computed == 16
    for r in range(8):
        rec, det = recs[(raising_controller, r)], recs[("deterministic", r)]
        if r in far:
            assert rec.status == "failed" and "deliberate failure" in rec.error and rec.steps_done == 2
            assert np.array_equal(rec.states[:3], det.states[:3]) and np.all(np.isnan(rec.states[3:]))
        else:
            assert rec.same_result(det.__class__(**{**det.__dict__, "label": rec.label, "key": rec.key,
                                                    "name": rec.name}))
    from nmpc_compare.study import study_statistics
    s = study_statistics(ResultStore(tmp_path).records(), "deterministic")
    assert s.controller(raising_controller).n_failed == len(far)
    assert s.comparison(raising_controller).n_pairs == 8 - len(far)
    # the report names the first failure, so that nobody has to open the run files to see why
    assert s.controller(raising_controller).first_error.startswith(f"run {far[0]}: ")
    from nmpc_compare.study import write_report
    write_report(tmp_path)
    report = (tmp_path / "report.md").read_text()
    assert f"- `{raising_controller}`: {len(far)} failed; run {far[0]}: " in report and "deliberate failure" in report
    # strict JSON, readable outside Python: NaN (the steps after the failure) is stored as null
    def no_constants(token):
        raise AssertionError(f"{token} in a stored JSON file")
    raw = json.loads((tmp_path / "runs" / study.spec(raising_controller).key / f"r{far[0]:05d}.json").read_text(),
                     parse_constant=no_constants)
    assert raw["states"][-1] == [None, None] and raw["states"][0] == recs[("deterministic", far[0])].states[0].tolist()
    json.loads((tmp_path / "summary.json").read_text(), parse_constant=no_constants)


def test_summary_json_is_strict_json_when_a_statistic_is_undefined(tmp_path):
    from nmpc_compare.study import ControllerSpec, write_report
    twin = STUDY.replace(runs=3, controllers=["deterministic", ControllerSpec("deterministic", {}, "twin")])
    run_study(twin, tmp_path, workers=1)
    write_report(tmp_path)
    text = (tmp_path / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    tests = {c["test"]: c for c in json.loads(text)["comparisons"]}
    # the twin equals the baseline in every run: no t or Wilcoxon statistic (null), p = 1
    assert tests["ttest_rel"]["statistic"] is None and tests["wilcoxon"]["statistic"] is None
    assert tests["ttest_rel"]["pvalue"] == 1.0 and tests["sign"]["statistic"] == 0.0


def test_fail_fast_stops_at_the_first_failure(tmp_path, raising_controller):
    study = STUDY.replace(runs=8, controllers=[raising_controller], baseline=raising_controller)
    outcome = run_study(study, tmp_path, workers=1, fail_fast=True)
    assert outcome.stopped_early and outcome.failed == 1 and outcome.computed < 8
    assert len(os.listdir(tmp_path / "runs" / study.controllers[0].key)) == outcome.computed


def test_results_do_not_depend_on_the_blas_thread_count(tmp_path):
    # Dask workers set OPENBLAS_NUM_THREADS=1; a multi-threaded BLAS sums the DP's offline
    # products in another order, which changed a predicted value in its last bit (8 runs x 15)
    import subprocess
    import sys
    script = tmp_path / "blas.py"
    script.write_text(
        "import sys, json\n"
        "from nmpc_compare.study import load_experiment, run_closed_loop\n"
        "study = load_experiment('robot-wall').replace(runs=8, steps=15, controllers=['deterministic', 'stochastic-dp'])\n"
        "out = [run_closed_loop(study, 'stochastic-dp', r).predicted_values.tolist() for r in range(8)]\n"
        "json.dump(out, open(sys.argv[1], 'w'))\n")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    found = []
    for threads in ("1", "2"):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads,
               "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
        target = tmp_path / f"t{threads}.json"
        res = subprocess.run([sys.executable, str(script), str(target)], env=env, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        found.append(json.loads(target.read_text()))
    assert found[0] == found[1]


def test_a_first_execution_killed_before_its_manifest_can_be_resumed(tmp_path):
    # ResultStore.open makes runs/<key>/ before it writes study.json: a kill in between left a
    # directory that was refused for good as "not empty and holds no study"
    study = STUDY.replace(runs=2)
    out = tmp_path / "s"
    for spec in study.controllers:
        (out / "runs" / spec.key).mkdir(parents=True)
    (out / "runs" / study.controllers[0].key / ".tmp-abc.part").write_text("{")
    run_study(study, out, workers=1)
    assert len(ResultStore(out).records()[study.labels[0]]) == 2
    # a directory with any other file is still someone else's
    other = tmp_path / "other"
    (other / "runs").mkdir(parents=True)
    (other / "runs" / "notes.txt").write_text("mine")
    with pytest.raises(StudyError, match="not empty and holds no study"):
        run_study(study, other, workers=1)
    assert not (other / ".lock").exists()


def test_a_second_execution_into_the_same_directory_is_refused_while_the_first_runs(tmp_path):
    study = STUDY.replace(runs=1)
    store = ResultStore(tmp_path / "s")
    with store.lock():              # as a first execution holds it
        with pytest.raises(StudyError, match="being written by another run of a study right now"):
            run_study(study, tmp_path / "s", workers=1)
    outcome = run_study(study, tmp_path / "s", workers=1)       # released: it runs
    assert outcome.computed == len(study.labels)


def test_a_damaged_run_file_is_named_with_its_repair(tmp_path):
    from nmpc_compare.study import write_report
    study = STUDY.replace(runs=2)
    run_study(study, tmp_path, workers=1)
    key = study.spec(study.labels[1]).key
    path = ResultStore(tmp_path).path(key, 1)
    good, before = open(path).read(), ResultStore(tmp_path).read(key, 1)
    with open(path, "w") as fh:
        fh.write(good[:500])                          # truncated from outside
    with pytest.raises(StudyError, match=r"1 run file\(s\) .*r00001\.json is damaged \(JSONDecodeError: .*; delete them"):
        write_report(tmp_path)
    # retrying the failed runs reads every stored one: the damaged file is named, not skipped
    with pytest.raises(StudyError, match=r"the run file .*r00001\.json is damaged \(JSONDecodeError: .*delete it"):
        run_study(study, tmp_path, workers=1, retry_failed=True)
    os.remove(path)
    run_study(study, tmp_path, workers=1)             # the repair the message gives
    assert ResultStore(tmp_path).read(key, 1).same_result(before)


def _set(field, value):
    return lambda d: d.__setitem__(field, value)


@pytest.mark.parametrize("damage, why", [
    (lambda d: [], r"damaged \(TypeError: a run file holds a JSON object, this one list\)"),
    (_set("steps_done", "5"), r"damaged \(TypeError: steps_done is '5'\)"),
    (_set("status", "banana"), r"damaged \(ValueError: status is 'banana', not 'ok' or 'failed'\)"),
    (_set("status", float("nan")), r"damaged \(ValueError: status is nan, not 'ok' or 'failed'\)"),
    (_set("steps_done", 50), r"damaged \(steps_done is 50 in a completed run of the study's 6 steps\)"),
    (lambda d: d["input_indices"].__setitem__(0, 99) or d,
     r"damaged \(input_indices\[0\] is 99, not one of the system's 3 inputs \(a completed step's\)\); delete it"),
], ids=["a-list", "steps-done-text", "status-banana", "status-nan", "steps-done-50", "index-99"])
def test_a_run_file_of_the_wrong_kinds_is_named_as_damaged(tmp_path, damage, why):
    """A store review: valid JSON of the wrong shape gave a raw AttributeError or TypeError, any
    status counted as a failure ("first failure: run 1: None"), and a step count or an input
    index that no closed loop stores was blamed on an edited model ("choose another --out")."""
    study = STUDY.replace(runs=2)
    run_study(study, tmp_path, workers=1, progress=False)
    key = study.spec(study.labels[1]).key
    path = ResultStore(tmp_path).path(key, 1)
    with open(path) as fh:
        data = json.load(fh)
    edited = damage(data)
    with open(path, "w") as fh:
        json.dump(data if edited is None else edited, fh)
    from nmpc_compare.study import write_report
    with pytest.raises(StudyError, match=r"run file.* .*r00001\.json is " + why):
        run_study(study.replace(runs=3), tmp_path, workers=1, progress=False)      # as `nmpc-compare run` does
        write_report(tmp_path)


@pytest.mark.parametrize("damage, why", [
    (lambda raw: bytes(range(128, 256)), r"UnicodeDecodeError"),
    (lambda raw: json.dumps({**json.loads(raw), "history": 5}).encode(), r"a study's has an identity"),
    (lambda raw: json.dumps({**json.loads(raw), "defaults": [1]}).encode(), r"a study's has an identity"),
    (lambda raw: json.dumps({**json.loads(raw), "identity": 7}).encode(), r"a study's has an identity"),
], ids=["bytes", "history-5", "defaults-list", "identity-int"])
def test_a_manifest_of_the_wrong_kinds_is_refused_as_not_a_manifest(tmp_path, damage, why):
    from nmpc_compare.study import write_report
    run_study(STUDY.replace(runs=1), tmp_path, workers=1, progress=False)
    manifest = tmp_path / "study.json"
    manifest.write_bytes(damage(manifest.read_bytes()))
    for attempt in (lambda: write_report(tmp_path), lambda: run_study(STUDY.replace(runs=1), tmp_path, workers=1)):
        with pytest.raises(StudyError, match=r"study\.json is not a valid manifest \(.*" + why):
            attempt()


def test_stored_files_are_as_readable_as_plainly_written_ones(tmp_path):
    # mkstemp makes files 0600: summary.json, study.json and the run files were private to
    # their owner while the figures were not
    import stat
    from nmpc_compare.study import write_report
    run_study(STUDY.replace(runs=1), tmp_path / "s", workers=1)
    write_report(tmp_path / "s")
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    want = stat.S_IMODE(os.stat(plain).st_mode)
    key = STUDY.spec(STUDY.labels[0]).key
    for name in ("summary.json", "study.json", "report.md", os.path.join("runs", key, "r00000.json")):
        assert stat.S_IMODE(os.stat(tmp_path / "s" / name).st_mode) == want, name
    dp = make_controller("stochastic-dp", rw.robot_wall_system(), rw.robot_wall_reward(), horizon=2)
    dp.value_function.save(str(tmp_path / "vf.npz"))
    assert stat.S_IMODE(os.stat(tmp_path / "vf.npz").st_mode) == want
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".tmp-")]


CRASHING_STUDY = '''
import os
import numpy as np
from nmpc_compare.interface import Choice, Controller, register_controller
from experiments.robot_wall import make_study


@register_controller("crashes-in-run-1")
class CrashesInRun1(Controller):
    """Input 0, but its process dies (as in a segfault of native code) in the run whose x_0 is given."""
    name = "crashes-in-run-1"

    def __init__(self, system, reward, *, horizon=4, estimator=None, crash_x0=None):
        super().__init__(system, reward, horizon=horizon, estimator=estimator)
        self.crash_x0, self.first = crash_x0, None

    def _reset(self):
        self.first = None

    def _decide(self, k, belief):
        if k == 0:
            self.first = float(belief.mean()[0])
        if k == 1 and self.crash_x0 is not None and abs(self.first - self.crash_x0) < 1e-9:
            os._exit(3)
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="crash", runs=4, steps=3, horizon=1,
                             controllers=["deterministic", ("crashes-in-run-1", {"crash_x0": CRASH_X0})])
'''


def test_a_pair_whose_worker_dies_is_recorded_as_failed_and_the_study_goes_on(tmp_path):
    # before, every execution stopped with BrokenProcessPool at the same pair, for good
    study = load_experiment(str(_crash_study(tmp_path)))
    outcome = run_study(study, tmp_path / "out", workers=2)
    assert outcome.computed == 8 and outcome.failed == 1
    records = ResultStore(tmp_path / "out").records()
    crashed = records["crashes-in-run-1"][1]
    assert crashed.status == "failed" and "worker process died computing this pair" in crashed.error
    assert all(r.ok for label, recs in records.items() for r in recs if r is not crashed)
    assert run_study(study, tmp_path / "out", workers=2).computed == 0          # nothing left to do


def _crash_study(tmp_path):
    from nmpc_compare.study import load_experiment
    probe = load_experiment("robot-wall").replace(runs=4, steps=3)
    noise = run_noise(probe, 1, 2, 2)
    y1 = probe.problem[0].simulate_measurement(noise.x0, 0, noise.measurement[0])
    path = tmp_path / "crash_study.py"
    path.write_text(CRASHING_STUDY.replace("CRASH_X0", repr(float(y1[0]))))
    return path


def test_a_serial_execution_that_a_crash_ended_records_the_pair_as_failed_when_run_again(tmp_path):
    # --workers 1 computes in the CLI's own process, which the crash ends; before, every later
    # execution ended at the same pair
    import subprocess
    import sys
    path, out = _crash_study(tmp_path), tmp_path / "out"
    argv = [sys.executable, "-m", "nmpc_compare.cli", "run", str(path), "--out", str(out), "--no-progress"]
    first = subprocess.run(argv + ["--workers", "1"], capture_output=True, text=True, timeout=300)
    assert first.returncode == 3, first.stderr                   # the controller's os._exit(3)
    store = ResultStore(out)
    study = load_experiment(str(path))
    crash_key = study.spec("crashes-in-run-1").key
    assert not store.has(crash_key, 1) and store.has(crash_key, 0)
    again = subprocess.run(argv + ["--workers", "1"], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "pairs computed, 3 already stored, 1 failed now" in again.stderr
    records = store.records()
    crashed = records["crashes-in-run-1"][1]
    assert not crashed.ok and "worker process died computing this pair" in crashed.error
    assert all(r.ok for recs in records.values() for r in recs if r is not crashed)
    # retried, alone: in a child process with --workers 1 and with more workers alike
    for workers in ("1", "2"):
        retry = subprocess.run(argv + ["--workers", workers, "--retry-failed"], capture_output=True, text=True,
                               timeout=300)
        assert retry.returncode == 0, retry.stderr
        assert "1 (controller, run) pairs computed (1 of them stored as failed before), 7 already stored, " \
               "1 failed now" in retry.stderr
    assert not store.read(crash_key, 1).ok


def _kill_marker(out, study, label, run):
    """What a kill -9 of a serial execution in the middle of (label, run) leaves: its marker, no run file."""
    store = ResultStore(out)
    os.unlink(store.path(study.spec(label).key, run))
    os.makedirs(os.path.join(out, ".running"), exist_ok=True)
    open(os.path.join(out, ".running", f"{study.spec(label).key}.r{run}"), "w").close()


def test_a_suspect_no_child_can_compute_is_computed_here_not_stored_as_failed(tmp_path):
    # the child of a script without the main guard dies starting; a study of lambdas does not
    # pickle: in both the suspect was innocent (killed), and it was stored as "died computing"
    import subprocess
    import sys
    script = tmp_path / "noguard.py"
    script.write_text("from nmpc_compare.study import load_experiment, run_study\n"
                      "study = load_experiment('robot-wall').replace(runs=2, steps=3, horizon=2, "
                      "controllers=['deterministic'])\n"
                      f"print(run_study(study, {str(tmp_path / 'out')!r}, workers=1).failed)\n")
    first = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0 and first.stdout.split()[-1] == "0", first.stderr
    study = load_experiment("robot-wall").replace(runs=2, steps=3, horizon=2, controllers=["deterministic"])
    before = ResultStore(tmp_path / "out").read(study.spec("deterministic").key, 1)
    _kill_marker(tmp_path / "out", study, "deterministic", 1)
    again = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.split()[-1] == "0", again.stderr
    assert ResultStore(tmp_path / "out").read(study.spec("deterministic").key, 1).same_result(before)

    lambdas = study.replace(system=lambda: rw.robot_wall_system(), reward=lambda: rw.robot_wall_reward())
    out = tmp_path / "lambdas"
    run_study(lambdas, out, workers=1)
    key = lambdas.spec("deterministic").key
    before = ResultStore(out).read(key, 0)
    _kill_marker(out, lambdas, "deterministic", 0)
    outcome = run_study(lambdas, out, workers=1)
    assert (outcome.computed, outcome.failed) == (1, 0) and ResultStore(out).read(key, 0).same_result(before)


def test_computing_one_suspect_alone_keeps_the_other_suspects_markers(tmp_path):
    from nmpc_compare.study import execution
    study = STUDY.replace(runs=2, controllers=["deterministic"])
    run_study(study, tmp_path, workers=1)
    for r in (0, 1):
        _kill_marker(tmp_path, study, "deterministic", r)
    running = str(tmp_path / ".running")
    record = execution._alone(study, ("deterministic", 0), running)
    assert record.ok and execution._in_flight(study, running) == [("deterministic", 1)]


def test_a_malformed_manifest_is_a_named_error(tmp_path):
    from nmpc_compare.study import write_report
    run_study(STUDY.replace(runs=1), tmp_path, workers=1)
    path = tmp_path / "study.json"
    for text in ("[]", '{"identity": "x"}', '{"identity": "x", "definition": {"runs": 1}}'):
        path.write_text(text)
        with pytest.raises(StudyError, match=r"study\.json is not a valid manifest"):
            write_report(tmp_path)


def test_the_report_does_not_draw_an_edited_study_files_reward_next_to_the_stored_runs(tmp_path):
    import subprocess
    import sys
    source = tmp_path / "mine.py"
    text = ("from experiments.robot_wall import make_study\n"
            "study = make_study().replace(experiment='mine', runs=1, steps=2, horizon=1, "
            "controllers=['deterministic'])\n")
    source.write_text(text)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = tmp_path / "out"

    def cli(*args):      # a new process, as a user's next command: the file is read afresh
        res = subprocess.run([sys.executable, "-m", "nmpc_compare.cli", *args], capture_output=True, text=True,
                             env=env, timeout=300)
        assert res.returncode == 0, res.stderr

    cli("run", str(source), "--out", str(out), "--workers", "1", "--no-progress")
    assert (out / "reward.png").exists()
    os.remove(out / "reward.png")
    source.write_text(text + "from nmpc_compare import Reward\n"                # its reward edited
                             "from nmpc_compare.examples.robot_wall import robot_wall_reward\n"
                             "def doubled():\n    return Reward(robot_wall_reward().terminal.scaled(2.0))\n"
                             "study = study.replace(reward=doubled)\n")
    cli("report", str(out))
    assert not (out / "reward.png").exists()
    report = open(out / "report.md").read()
    assert "![reward.png]" not in report and "figures left out" in report


def test_a_saved_value_function_rebuilt_under_the_same_path_is_another_result(tmp_path):
    # the setting is only a path: before, runs with a 945-point and a coarser grid were mixed
    from nmpc_compare import FixedGrid
    system, reward = rw.robot_wall_system(), rw.robot_wall_reward()
    path = str(tmp_path / "vf.npz")
    make_controller("stochastic-dp", system, reward, horizon=2).value_function.save(path)
    study = STUDY.replace(runs=1, horizon=2, controllers=["deterministic", ("stochastic-dp", {"value_function": path})])
    run_study(study, tmp_path / "out", workers=1)
    coarse = FixedGrid.box(system.region[0], system.region[1], [11, 22])   # 2.5 std: the coarsest accepted
    make_controller("stochastic-dp", system, reward, horizon=2, grid=coarse).value_function.save(path)
    with pytest.raises(StudyError, match=r"content of setting 'value_function'"):
        run_study(study.replace(runs=2), tmp_path / "out", workers=1)


def test_a_value_function_saved_again_with_the_same_values_keeps_its_study(tmp_path):
    """A saved DP value function's file holds its build time and time-stamped zip entries: the
    same values saved again changed the file's hash, and the study was refused, blaming the
    package's constants or code. Its values decide; a manifest that recorded the file's bytes
    (before) still holds while the file is the one it recorded."""
    from nmpc_compare.study.definition import _content_hash
    system, reward = rw.robot_wall_system(), rw.robot_wall_reward()
    path = str(tmp_path / "vf.npz")
    make_controller("stochastic-dp", system, reward, horizon=2).value_function.save(path)
    first = open(path, "rb").read()
    study = STUDY.replace(runs=1, horizon=2, controllers=["deterministic", ("stochastic-dp", {"value_function": path})])
    run_study(study, tmp_path / "out", workers=1)
    make_controller("stochastic-dp", system, reward, horizon=2).value_function.save(path)
    assert open(path, "rb").read() != first          # other bytes (its build time), the same values
    assert run_study(study.replace(runs=2), tmp_path / "out", workers=1).computed == 2
    # an earlier manifest recorded the bytes' hash: the same file still passes
    manifest_path = tmp_path / "out" / "study.json"
    manifest = json.loads(manifest_path.read_text())
    key = study.spec("stochastic-dp").key
    manifest["constants"][key]["content of setting 'value_function'"] = _content_hash(path)
    manifest_path.write_text(json.dumps(manifest))
    assert run_study(study.replace(runs=3), tmp_path / "out", workers=1).computed == 2
    # other values: refused, naming the file's values, not the package
    from nmpc_compare import FixedGrid
    coarse = FixedGrid.box(system.region[0], system.region[1], [11, 22])   # 2.5 std: the coarsest accepted
    make_controller("stochastic-dp", system, reward, horizon=2, grid=coarse).value_function.save(path)
    with pytest.raises(StudyError, match=r"the values in the file\(s\) that settings of controller "
                                         r"'stochastic-dp' name changed since its runs were stored"):
        run_study(study.replace(runs=4), tmp_path / "out", workers=1)


def test_the_report_draws_the_figures_of_a_study_derived_with_another_name_and_box(tmp_path):
    # the edited-file check compared whole identities: a study made with .replace(experiment=...,
    # initial=...) from a registered one lost its reward and value-function figures
    from nmpc_compare.study import UniformBox, write_report
    study = load_experiment("robot-wall").replace(experiment="rw-narrow", runs=1, steps=2, horizon=2,
                                                  initial=UniformBox([1.0, -0.2], [2.0, 0.2]),
                                                  controllers=["deterministic", "stochastic-dp"])
    run_study(study, tmp_path, workers=1)
    write_report(tmp_path)
    assert (tmp_path / "reward.png").exists() and (tmp_path / "value_function.png").exists()
    assert "figures left out" not in open(tmp_path / "report.md").read()


def test_the_content_record_covers_mapped_files_and_only_a_folders_value_functions(tmp_path):
    from nmpc_compare.study import ControllerSpec
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    a.write_bytes(b"one")
    b.write_bytes(b"two")
    mapped = ControllerSpec("stochastic-dp", {"value_function": {"0": str(a), "1": str(b)}})
    before = mapped.constants()["content of setting 'value_function'"]
    b.write_bytes(b"three")                                  # rebuilt under the same name
    assert mapped.constants()["content of setting 'value_function'"] != before
    folder = ControllerSpec("stochastic-dp", {"value_function": str(tmp_path)})
    before = folder.constants()["content of setting 'value_function'"]
    (tmp_path / "README.txt").write_text("notes")            # not read by the controller
    assert folder.constants()["content of setting 'value_function'"] == before


def test_a_pair_that_kills_its_dask_workers_is_recorded_as_failed(tmp_path):
    # a real local Dask cluster: the scheduler retries the pair on a new worker, then gives up
    # with KilledWorker, which stopped the study at that pair for good
    import distributed
    study = load_experiment(str(_crash_study(tmp_path)))
    import dask
    # one worker, which is sent every task at once: its death is also counted against the
    # innocent pairs queued on it, and with no allowed failures they all fail with KilledWorker
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": "inf"}), \
            distributed.LocalCluster(n_workers=1, processes=True, threads_per_worker=1,
                                     dashboard_address=":0") as cluster:
        outcome = run_study(study, tmp_path / "out", scheduler=cluster.scheduler_address)
    records = ResultStore(tmp_path / "out").records()
    failures = [(label, r.run, r.error) for label, recs in records.items() for r in recs if not r.ok]
    # the suspects are computed again one at a time: only the culprit fails
    assert outcome.computed == 8 and outcome.failed == 1, failures
    crashed = records["crashes-in-run-1"][1]
    assert crashed.status == "failed" and "Dask workers died computing this pair" in crashed.error
    serial = run_study(study.replace(controllers=["deterministic"]), tmp_path / "serial", workers=1)
    assert serial.computed == 4
    for r in range(4):
        assert records["deterministic"][r].same_result(ResultStore(tmp_path / "serial").read(
            study.spec("deterministic").key, r))



FLAGGED_STUDY = """
import os
from experiments.robot_wall import make_study
from nmpc_compare.interface import make_controller, register_controller


@register_controller("test-transient")
class FailsWhileFlagged:
    # the deterministic controller, which raises at step 1 while the environment variable `flag` is set
    def __init__(self, system, reward, horizon=4, flag=""):
        self.inner, self.flag = make_controller("deterministic", system, reward, horizon=horizon), flag

    def reset(self, rng):
        self.inner.reset(rng)

    def step(self, k, y):
        if k == 1 and os.environ.get(self.flag):
            raise MemoryError("transient: the flag is set")
        return self.inner.step(k, y)


study = make_study().replace(experiment="flagged", runs=3, steps=4, horizon=2,
                             controllers=["deterministic", ("test-transient", {"flag": "NMPC_TEST_FLAG"})])
"""


def test_retry_failed_computes_the_failed_runs_again_and_only_those(tmp_path, capsys, monkeypatch):
    from nmpc_compare.cli import main
    monkeypatch.setenv("NMPC_TEST_FLAG", "1")
    path = tmp_path / "flagged.py"
    path.write_text(FLAGGED_STUDY)
    out = tmp_path / "out"
    argv = ["run", str(path), "--workers", "1", "--no-progress", "--out", str(out)]
    try:
        assert main(argv) == 0
        err = capsys.readouterr().err
        assert "6 (controller, run) pairs computed, 0 already stored, 3 failed now" in err
        assert "--retry-failed computes them again" in err
        study = load_experiment(str(path))
        det, flagged = (s.key for s in study.controllers)
        store = ResultStore(out)
        stamps = [os.stat(store.path(det, r)).st_mtime_ns for r in range(3)]
        assert all(not store.read(flagged, r).ok for r in range(3))
        monkeypatch.delenv("NMPC_TEST_FLAG")            # the cause is gone
        plain = run_study(study, out, workers=1)        # a failed run is final unless asked
        assert (plain.computed, plain.skipped) == (0, 6) and not store.read(flagged, 0).ok
        assert main(argv + ["--retry-failed"]) == 0
        err = capsys.readouterr().err
        assert "3 (controller, run) pairs computed (3 of them stored as failed before), 3 already stored" in err
        assert "--retry-failed computes" not in err
        # the baseline's runs were not touched; the retried ones are what a run without the flag gives
        assert [os.stat(store.path(det, r)).st_mtime_ns for r in range(3)] == stamps
        for r in range(3):
            rec, base = store.read(flagged, r), store.read(det, r)
            assert rec.ok and np.array_equal(rec.states, base.states) and np.array_equal(rec.inputs, base.inputs)
        assert run_study(study, out, workers=1, retry_failed=True).computed == 0   # nothing left to retry
    finally:
        _REGISTRY.pop("test-transient", None)


PICKING_STUDY = """
from experiments.robot_wall import make_study
from nmpc_compare.interface import Choice, Controller, register_controller


@register_controller("test-fixed-pick")
class FixedPick(Controller):
    def _decide(self, k, belief):
        return Choice(input_index=PICK, predicted_value=0.0)


study = make_study().replace(experiment="pick", runs=1, steps=3, horizon=2, controllers=["test-fixed-pick"],
                             baseline="test-fixed-pick")
"""


def test_a_controller_edited_in_a_study_file_loaded_anew_is_the_one_that_runs(tmp_path):
    path = tmp_path / "pick.py"
    try:
        for pick in (0, 2):
            path.write_text(PICKING_STUDY.replace("PICK", str(pick)))
            study = load_experiment(str(path))
            run_study(study, tmp_path / f"out{pick}", workers=1)
            rec = ResultStore(tmp_path / f"out{pick}").read(study.spec("test-fixed-pick").key, 0)
            assert rec.input_indices.tolist() == [pick] * 3
        # the edited controller's runs are not stored next to the first version's
        with pytest.raises(StudyError, match=r"code that shape the results of controller 'test-fixed-pick' "
                                             r"changed since its runs were stored \(source code: "):
            run_study(study.replace(runs=2), tmp_path / "out0", workers=1)
    finally:
        _REGISTRY.pop("test-fixed-pick", None)


def test_the_time_spent_building_the_controllers_first_is_reported(tmp_path, capsys):
    """A DP's offline build happens in the preflight: the summary line had said '2 pairs
    computed in 0.2 s' after 87 s."""
    import time

    from nmpc_compare.cli import main
    from nmpc_compare.interface import register_controller

    def slow(system, reward, *, horizon=4):
        time.sleep(1.2)
        return make_controller("deterministic", system, reward, horizon=horizon)

    register_controller("slow-to-build", slow)
    try:
        study = load_experiment("robot-wall").replace(runs=1, steps=2, horizon=1,
                                                      controllers=["deterministic", "slow-to-build"])
        outcome = run_study(study, str(tmp_path / "a"), workers=1, progress=False)
        assert outcome.preflight_s >= 1.2 and outcome.computed == 2
    finally:
        _REGISTRY.pop("slow-to-build")
    # and the command line says it (a study file registers its controller in every process)
    path = tmp_path / "slow_study.py"
    path.write_text(
        "import time\n"
        "from nmpc_compare.interface import make_controller, register_controller\n"
        "from experiments.robot_wall import make_study as _rw\n"
        "def slow(system, reward, *, horizon=4):\n"
        "    time.sleep(1.2)\n"
        "    return make_controller('deterministic', system, reward, horizon=horizon)\n"
        "register_controller('slow-file-controller', slow)\n"
        "def make_study():\n"
        "    return _rw().replace(runs=1, steps=2, horizon=1, controllers=['deterministic', 'slow-file-controller'])\n")
    try:
        assert main(["run", str(path), "--workers", "1", "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    finally:
        _REGISTRY.pop("slow-file-controller", None)
    line = [ln for ln in capsys.readouterr().err.splitlines() if "pairs computed" in ln][0]
    assert "s building and checking the controllers)" in line, line


HELPER_STUDY = """
from experiments.robot_wall import make_study
from nmpc_compare.interface import Choice, Controller, register_controller

OFFSET = 0
CFG = {"shift": 0, "order": [0, 1, 2]}


def pick(k):
    return CFG["order"][(k + OFFSET + CFG["shift"]) % 3]


class Base(Controller):
    def _decide(self, k, belief):
        return Choice(input_index=pick(k), predicted_value=0.0)


@register_controller("test-helper-pick")
class HelperPick(Base):
    pass


study = make_study().replace(experiment="helper", runs=1, steps=3, horizon=2, controllers=["test-helper-pick"],
                             baseline="test-helper-pick")
"""


@pytest.mark.parametrize("edit", [("(k + OFFSET + CFG", "(k + 1 + OFFSET + CFG"),             # a helper
                                  ("OFFSET = 0", "OFFSET = 1"),                                   # a constant
                                  ('"shift": 0', '"shift": 1'),                                   # a dict's value
                                  ("[0, 1, 2]", "[2, 1, 0]"),                                     # a list in it
                                  ("input_index=pick(k)", "input_index=pick(k + 1)")])            # a base class
def test_an_edit_to_what_a_study_files_controller_uses_is_an_edit_to_the_controller(tmp_path, edit):
    """Only the registered class's own source had been hashed: an edited helper function,
    module constant or base class in the study file stored changed runs next to the old ones
    (and later, a review: an edited dict or list of settings did)."""
    path = tmp_path / "helper.py"
    try:
        path.write_text(HELPER_STUDY)
        run_study(load_experiment(str(path)), tmp_path / "out", workers=1)
        path.write_text(HELPER_STUDY + "\n# an unrelated comment\n")       # not code the controller uses
        assert run_study(load_experiment(str(path)).replace(runs=2), tmp_path / "out", workers=1).computed == 1
        path.write_text(HELPER_STUDY.replace(*edit))
        with pytest.raises(StudyError, match=r"code that shape the results of controller 'test-helper-pick' "
                                             r"changed since its runs were stored \(source code: "):
            run_study(load_experiment(str(path)).replace(runs=3), tmp_path / "out", workers=1)
    finally:
        _REGISTRY.pop("test-helper-pick", None)


# ------------------------------------------- decisions a study must not store, exits, builds
def test_an_unprintable_error_and_a_generator_exit_are_failed_runs_a_ctrl_c_stops(tmp_path):
    """A review: an exception whose __str__ raises, or a GeneratorExit (a BaseException), ended
    the whole study with a traceback at that pair, on every re-run. A KeyboardInterrupt (Ctrl-C,
    SIGTERM) still stops the study."""
    from nmpc_compare.interface import Choice, Controller, register_controller

    class Unprintable(Exception):
        def __str__(self):
            raise ValueError("no text")

    def raiser(exc_type):
        class Raises(Controller):
            name = f"test-raises-{exc_type.__name__.lower()}"

            def _decide(self, k, belief):
                if k == 1:
                    raise exc_type()
                return Choice(input_index=0, predicted_value=0.0)
        return Raises

    kinds = (Unprintable, GeneratorExit, KeyboardInterrupt)
    names = [f"test-raises-{t.__name__.lower()}" for t in kinds]
    for name, kind in zip(names, kinds):
        register_controller(name, raiser(kind))
    try:
        study = load_experiment("robot-wall").replace(runs=2, steps=3, horizon=1,
                                                      controllers=["deterministic", *names[:2]])
        outcome = run_study(study, tmp_path / "o", workers=1, progress=False)
        assert outcome.failed == 4 and outcome.computed == 6
        records = ResultStore(tmp_path / "o").records()
        for name, want in zip(names[:2], ("Unprintable: (its message could not be read: str() raised ValueError)",
                                          "GeneratorExit: ")):
            for r in records[name]:
                assert r.status == "failed" and r.steps_done == 1 and r.error == want, r.error
        assert all(r.ok and r.steps_done == 3 for r in records["deterministic"])
        with pytest.raises(KeyboardInterrupt):
            run_study(study.replace(controllers=["deterministic", names[2]]), tmp_path / "o2", workers=1,
                      progress=False)
    finally:
        for name in names:
            _REGISTRY.pop(name, None)


def test_an_index_outside_u_a_system_exit_and_a_failing_build_are_named(tmp_path):
    """A review: the index -1 wrapped to U's last member and the run was stored as ok (with -1,
    the value of a step not computed); a controller's SystemExit ended the study silently with
    its exit code; an ImportError of a controller's build gave a traceback."""
    from nmpc_compare.interface import Choice, Controller, register_controller

    class IndexMinusOne(Controller):
        """Returns the index -1 (which numpy would wrap to U's last member) from step 1 on."""
        name = "test-index-minus-one"

        def _decide(self, k, belief):
            return Choice(input_index=0 if k == 0 else -1, predicted_value=0.0)

    class IndexPastU(Controller):
        """Returns the index |U| = 3 from step 2 on (numpy's IndexError before)."""
        name = "test-index-past-u"

        def _decide(self, k, belief):
            return Choice(input_index=1 if k < 2 else 3, predicted_value=0.0)

    class Exits(Controller):
        """Calls sys.exit in its second step (a library's "fatal error" path, say)."""
        name = "test-exits"

        def _decide(self, k, belief):
            if k == 1:
                raise SystemExit(4)
            return Choice(input_index=0, predicted_value=0.0)

    def missing_dependency(system, reward, *, horizon=4):
        raise ImportError("No module named 'some_solver'")

    def solver_refuses(system, reward, *, horizon=4):
        raise RuntimeError("the solver's licence has expired")

    names = ("test-index-minus-one", "test-exits", "test-index-past-u", "test-missing-dependency",
             "test-solver-refuses")
    for name, factory in zip(names, (IndexMinusOne, Exits, IndexPastU, missing_dependency, solver_refuses)):
        register_controller(name, factory)
    try:
        study = load_experiment("robot-wall").replace(runs=2, steps=3, horizon=1,
                                                      controllers=["deterministic", *names[:3]])
        outcome = run_study(study, tmp_path / "o", workers=1)
        assert outcome.failed == 6 and outcome.computed == 8
        records = ResultStore(tmp_path / "o").records()
        wrapped = records["test-index-minus-one"][0]
        assert wrapped.status == "failed" and wrapped.steps_done == 1
        assert "input_index must be an integer in [0, 3), got -1 at step 1" in wrapped.error
        past = records["test-index-past-u"][1]
        assert past.status == "failed" and past.steps_done == 2
        assert "input_index must be an integer in [0, 3), got 3 at step 2" in past.error
        exited = records["test-exits"][1]
        assert exited.status == "failed" and exited.steps_done == 1 and exited.error == "SystemExit: 4"
        broken = study.replace(controllers=["deterministic", names[3]])
        with pytest.raises(StudyError, match=r"controller 'test-missing-dependency' could not be built "
                                             r"\(ImportError: No module named 'some_solver'\)"):
            run_study(broken, tmp_path / "o2", workers=1)
        with pytest.raises(StudyError, match=r"controller 'test-solver-refuses' could not be built "
                                             r"\(RuntimeError: the solver's licence has expired\)"):
            run_study(study.replace(controllers=["deterministic", names[4]]), tmp_path / "o3", workers=1)
    finally:
        for name in names:
            _REGISTRY.pop(name, None)


def test_run_files_from_another_study_or_of_the_wrong_length_are_refused_all_at_once(tmp_path):
    """A review: run files copied in from a study with another seed were taken as this study's,
    and a file with a shortened rewards array went into summary.json (then the figures raised);
    damaged files were refused one per command."""
    import shutil
    from nmpc_compare.study import write_report
    study = STUDY.replace(runs=3)
    a, b = tmp_path / "a", tmp_path / "b"
    run_study(study.replace(runs=2), a, workers=1)
    run_study(study.replace(seed=7), b, workers=1)
    for spec in study.controllers:                           # run 2 of seed 7 copied into a
        shutil.copy(b / "runs" / spec.key / "r00002.json", a / "runs" / spec.key / "r00002.json")
    assert run_study(study, a, workers=1).computed == 0            # taken as done: the report reads them
    with pytest.raises(StudyError, match=r"2 run file\(s\) in .* cannot be used: .*r00002.json was computed for "
                                         r"another study .*; delete them and run the study's command again"):
        write_report(a)
    for spec in study.controllers:
        os.unlink(a / "runs" / spec.key / "r00002.json")
    run_study(study, a, workers=1)
    key = study.controllers[0].key
    path = a / "runs" / key / "r00001.json"
    data = json.loads(path.read_text())
    data["rewards"] = data["rewards"][:-2]
    path.write_text(json.dumps(data))
    with pytest.raises(StudyError, match=r"1 run file\(s\) .*r00001.json is damaged \(rewards has 4 entries where "
                                         r"the study's 6 steps give 6\)"):
        write_report(a)
    # a file written before the study was recorded in it (no "study" field) is this study's
    reference = ResultStore(a).read(study.controllers[1].key, 1)
    old = reference.to_json()
    old.pop("study")
    (a / "runs" / study.controllers[1].key / "r00001.json").write_text(json.dumps(old))
    path.write_text(json.dumps(ResultStore(a).read(study.controllers[1].key, 0).to_json() | {"key": key}))
    with pytest.raises(StudyError, match=r"1 run file\(s\) .*r00001.json holds run 0 of"):
        write_report(a)
    # the same run of another controller of this study, moved into this one's folder
    other = study.controllers[1].key
    path.write_text(json.dumps(ResultStore(a).read(other, 1).to_json()))
    with pytest.raises(StudyError, match=rf"1 run file\(s\) .*r00001.json holds run 1 of '{other}'"):
        write_report(a)
    # one step too many is damage too
    data = ResultStore(a).read(other, 1).to_json() | {"key": key}
    data["rewards"] = data["rewards"] + [0.5]
    path.write_text(json.dumps(data))
    with pytest.raises(StudyError, match=r"r00001.json is damaged \(rewards has 7 entries where the study's 6 steps "
                                         r"give 6\)"):
        write_report(a)


def test_temporary_files_a_kill_left_in_the_top_folder_are_removed_on_the_next_run(tmp_path):
    run_study(STUDY.replace(runs=1), tmp_path, workers=1)
    (tmp_path / ".tmp-x1y2.part").write_text('{"half": ')          # a summary write cut short
    run_study(STUDY.replace(runs=1), tmp_path, workers=1)
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".tmp-")]


def test_a_sampling_controller_gives_the_same_run_twice_from_the_runs_own_generator():
    """A mutation audit: resetting the controller with fresh entropy instead of the run's own
    generator had survived (the studies compared were of deterministic controllers)."""
    study = STUDY.replace(runs=2, steps=4, controllers=["deterministic", ("particle", {"n_particles": 20})])
    first = run_closed_loop(study, "particle", 1)
    assert first.ok and first.same_result(run_closed_loop(study, "particle", 1))


def test_same_result_ignores_what_no_two_executions_share_and_the_refusal_counts_the_rest(tmp_path):
    """(Mutation audit survivors R7, R5.) same_result compares everything but the wall times, the
    traceback and the study identity (None in a file from before it was recorded), and nothing
    else; a refusal of more than three unusable run files names three and counts the others."""
    import dataclasses

    from nmpc_compare.study import ResultStore
    study = STUDY.replace(runs=4)
    run_study(study, tmp_path / "a", workers=1)
    rec = ResultStore(tmp_path / "a").records()[study.labels[0]][0]
    assert rec.same_result(dataclasses.replace(rec, study=None, step_times=rec.step_times * 2, traceback="x"))
    rewards = rec.rewards.copy()
    rewards[-1] += 1e-12
    assert not rec.same_result(dataclasses.replace(rec, rewards=rewards))
    assert not rec.same_result(dataclasses.replace(rec, input_indices=rec.input_indices + 1))
    for r in range(4):
        path = tmp_path / "a" / "runs" / study.controllers[0].key / f"r{r:05d}.json"
        path.write_text("{not json")
    with pytest.raises(StudyError, match=r"^4 run file\(s\) in .* cannot be used: .*r00000.json is damaged .*"
                                         r"r00002.json is damaged \([^;]*\) and 1 more; delete them"):
        ResultStore(tmp_path / "a").records()


def test_a_script_study_with_a_lambda_factory_is_refused_before_its_pool_starts(tmp_path):
    """A lambda cannot be pickled to the worker processes: a StudyError saying what to give
    instead, not the pool's PicklingError; with one worker (no pickling) it runs."""
    from nmpc_compare.study import Study, UniformBox
    study = Study(experiment="lambda-factory", system=rw.robot_wall_system, reward=lambda: rw.robot_wall_reward(),
                  initial=UniformBox([1.0, -0.2], [5.0, 0.2]), controllers=["deterministic"],
                  baseline="deterministic", runs=2, steps=2, seed=1, horizon=2)
    with pytest.raises(StudyError, match=r"cannot be sent to the worker processes \(\w+: .*lambda.*\): "
                                         r"give its system and reward as module-level functions"):
        run_study(study, tmp_path / "pool", workers=2, progress=False)
    assert not list((tmp_path / "pool").glob("runs/*/r*.json"))
    run_study(study, tmp_path / "here", workers=1, progress=False)
    assert len(list((tmp_path / "here").glob("runs/*/r*.json"))) == 2
