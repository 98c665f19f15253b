"""A study killed with SIGKILL mid-way and re-run ends with exactly the uninterrupted results."""

import contextlib
import os
import signal
import subprocess
import sys
import time

import pytest

from nmpc_compare.study import ResultStore, StudyError, load_experiment, run_study

ARGS = ["--runs", "16", "--steps", "10", "--seed", "5", "--controllers", "deterministic,stochastic-tree",
        "--workers", "2", "--no-progress"]


def count_runs(out):
    runs = os.path.join(out, "runs")
    if not os.path.isdir(runs):
        return 0
    return sum(1 for d in os.listdir(runs) for f in os.listdir(os.path.join(runs, d)) if f.endswith(".json"))


def test_sigkill_and_rerun_equals_an_uninterrupted_run(tmp_path):
    out = str(tmp_path / "killed")
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", "robot-wall", *ARGS, "--out", out]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while count_runs(out) < 6 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, proc.stderr.read().decode()
        os.killpg(proc.pid, signal.SIGKILL)          # the CLI and its worker processes
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    done = count_runs(out)
    assert 6 <= done < 32, done
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{32 - done} (controller, run) pairs computed, {done} already stored" in rerun.stderr
    # the uninterrupted study, in this process
    study = load_experiment("robot-wall").replace(runs=16, steps=10, seed=5,
                                                  controllers=["deterministic", "stochastic-tree"])
    ref = str(tmp_path / "reference")
    run_study(study, ref, workers=1)
    a, b = ResultStore(out), ResultStore(ref)
    for spec in study.controllers:
        files = sorted(os.listdir(os.path.join(out, "runs", spec.key)))
        assert files == [f"r{r:05d}.json" for r in range(16)]          # no duplicates, no leftovers
        for r in range(16):
            assert a.read(spec.key, r).same_result(b.read(spec.key, r)), (spec.label, r)
    assert os.path.exists(os.path.join(out, "report.md"))


def _processes_with(marker: str) -> list:
    """Pids of the processes whose environment holds ``marker`` (the study's, its fork server
    and pool workers inherit it)."""
    found = []
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/environ", "rb") as fh:
                    if marker.encode() in fh.read():
                        found.append(int(pid))
            except OSError:
                pass
    return found


def _start(tmp_path, name):
    out = str(tmp_path / name)
    marker = f"NMPC_COMPARE_TEST_MARKER={name}-{os.getpid()}"
    env = {**os.environ, marker.split("=")[0]: marker.split("=")[1]}
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", "robot-wall", *ARGS, "--out", out]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    deadline = time.monotonic() + 120
    while count_runs(out) < 4 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read().decode()
    return proc, out, marker


def _gone_within(marker, seconds) -> list:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        left = _processes_with(marker)
        if not left:
            return []
        time.sleep(0.2)
    return _processes_with(marker)


def test_sigkill_of_the_main_process_alone_leaves_no_workers_behind(tmp_path):
    # before, the fork server and the pool workers waited for work forever, holding the
    # caller's stdout and stderr (so that `| tee` or capture_output never ended)
    proc, out, marker = _start(tmp_path, "alone")
    os.kill(proc.pid, signal.SIGKILL)              # the main process only, not its group
    # not reaped yet (a zombie), as while communicate() or capture_output still read its pipes
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and [p for p in _processes_with(marker) if p != proc.pid]:
        time.sleep(0.2)
    left = [p for p in _processes_with(marker) if p != proc.pid]
    proc.wait(30)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"


def test_sigterm_ends_the_study_cleanly_and_it_resumes(tmp_path):
    proc, out, marker = _start(tmp_path, "term")
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)
    assert proc.returncode == 143
    assert "terminated; re-run the same command to continue" in proc.stderr.read().decode()
    assert not _gone_within(marker, 20)
    done = count_runs(out)
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", "robot-wall", *ARGS, "--out", out]
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{32 - done} (controller, run) pairs computed, {done} already stored" in rerun.stderr


HANGING_STUDY = '''
import time
from nmpc_compare.interface import Choice, Controller, register_controller
from experiments.robot_wall import make_study


@register_controller("hangs-in-run-1")
class HangsInRun1(Controller):
    """Input 0, but hangs (as in a solver that never returns) in the second run it is reset for."""
    name = "hangs-in-run-1"
    resets = 0

    def _reset(self):
        type(self).resets += 1

    def _decide(self, k, belief):
        if type(self).resets == 2:
            time.sleep(3600)
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="hang", runs=4, steps=3, horizon=1,
                             controllers=["deterministic", "hangs-in-run-1"])
'''


def test_sigterm_with_a_hung_controller_in_a_pool_ends_the_study(tmp_path):
    """A review: SIGTERM reaches the study's process only (Ctrl-C reaches the workers too), and
    leaving the pool waited for the pairs in flight: forever for a hung controller."""
    path = tmp_path / "hang_study.py"
    path.write_text(HANGING_STUDY)
    out = str(tmp_path / "o")
    marker = f"NMPC_COMPARE_TEST_MARKER=hang-{os.getpid()}"
    env = {**os.environ, marker.split("=")[0]: marker.split("=")[1]}
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", str(path), "--workers", "2", "--no-progress",
           "--out", out]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        deadline = time.monotonic() + 120
        while count_runs(out) < 5 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)       # the deterministic runs and one of the other's are stored
        assert proc.poll() is None, proc.stderr.read().decode()
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            for pid in _processes_with(marker):
                os.kill(pid, signal.SIGKILL)
            proc.wait(30)
    assert proc.returncode == 143, proc.stderr.read().decode()
    assert count_runs(out) >= 5                      # what was finished is kept
    assert not _gone_within(marker, 20)


def test_sigkill_while_the_report_draws_in_a_pool_leaves_no_workers_behind(tmp_path):
    """A review: the figures' pool had no watch of its parent, so a SIGKILL while they were
    drawn left its workers (and with them the fork server) running for good."""
    marker = f"NMPC_COMPARE_TEST_MARKER=draw-{os.getpid()}"
    env = {**os.environ, marker.split("=")[0]: marker.split("=")[1]}
    code = ("import time\nfrom nmpc_compare.study.figures import _draw\n"
            "_draw([(time.sleep, (120,)), (time.sleep, (120,))], 2)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while len(_processes_with(marker)) < 4 and time.monotonic() < deadline:   # it, fork server, 2 workers
            time.sleep(0.1)
        assert len(_processes_with(marker)) >= 4
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
        left = _gone_within(marker, 20)
    finally:
        for pid in _processes_with(marker):
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"


GIL_HANG_ALWAYS_STUDY = """
import os
import re
from nmpc_compare.interface import Choice, Controller, register_controller
from experiments.robot_wall import make_study


@register_controller("hangs-holding-the-gil")
class HangsHoldingTheGil(Controller):
    \"\"\"Notes that it starts, then hangs in native code that holds the GIL (a catastrophic regex).\"\"\"
    name = "hangs-holding-the-gil"

    def _decide(self, k, belief):
        with open(os.path.join(os.path.dirname(__file__), "hung.log"), "a") as fh:
            fh.write("hung\\n")
        re.match(r"(a+)+$", "a" * 64 + "b")
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="gil-kill", runs=2, steps=2, horizon=1,
                             controllers=["deterministic", "hangs-holding-the-gil"])
"""


def test_sigkill_of_the_main_process_while_its_workers_hang_holding_the_gil_leaves_none_behind(tmp_path):
    """A review: the workers' watch of the study's process is a Python thread, which never runs
    while a closed loop hangs holding the GIL: after a SIGKILL of the study's process its
    workers computed for good (at 100 % CPU), and with them the fork server stayed. They end
    with it now (on Linux, by the kernel)."""
    path, out, marker, env, root = _study_file(tmp_path, "gilkill", GIL_HANG_ALWAYS_STUDY)
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", str(path), "--workers", "2", "--no-progress",
           "--out", out]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, cwd=root)
    log = tmp_path / "hung.log"
    try:
        deadline = time.monotonic() + 60
        while (not log.exists() or len(log.read_text().splitlines()) < 2) and proc.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.05)                    # both workers hang
        assert proc.poll() is None and log.exists() and len(log.read_text().splitlines()) == 2, \
            proc.stderr.read().decode() if proc.poll() is not None else "the workers did not start to hang"
        time.sleep(0.5)
        os.kill(proc.pid, signal.SIGKILL)       # the main process only, not its group
        proc.wait(30)
        left = _gone_within(marker, 5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        for pid in _processes_with(marker):
            os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"


def test_ctrl_c_to_the_process_group_ends_the_study_in_one_line_and_it_resumes(tmp_path):
    """Ctrl-C in a terminal sends SIGINT to the whole foreground group: the study's process and
    its workers. A new-user review saw, in about half the tries, a thread's traceback
    (InvalidStateError: CANCELLED, from the executor failing pairs the study had cancelled)
    above the one-line message; what was finished stays stored, and the re-run completes it."""
    out = str(tmp_path / "o")
    marker = f"NMPC_COMPARE_TEST_MARKER=int-{os.getpid()}"
    env = {**os.environ, marker.split("=")[0]: marker.split("=")[1]}
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", "robot-wall", *ARGS, "--out", out]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while count_runs(out) < 6 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, proc.stderr.read().decode()
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
    err = proc.stderr.read().decode()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == \
        "nmpc-compare: interrupted; re-run the same command to continue", err
    assert not _gone_within(marker, 20)
    done = count_runs(out)
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{32 - done} (controller, run) pairs computed, {done} already stored" in rerun.stderr


def _study_file(tmp_path, name, text):
    """A study file in tmp_path, its output directory, and a marker in the environment by which
    its processes are found: (path, out, marker, env, the repository's root)."""
    path = tmp_path / f"{name}_study.py"
    path.write_text(text)
    marker = f"NMPC_COMPARE_TEST_MARKER={name}-{os.getpid()}"
    env = {**os.environ, marker.split("=")[0]: marker.split("=")[1]}
    return path, str(tmp_path / "o"), marker, env, os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run_marked(cmd, marker, env, root, timeout):
    """Run ``cmd``; (its CompletedProcess, the pids of its processes still there 20 s after,
    which are then killed)."""
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=root, timeout=timeout)
    finally:
        left = _gone_within(marker, 20)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
    return res, left


def test_a_run_timeout_records_a_hung_closed_loop_as_failed_and_the_study_goes_on(tmp_path, capsys):
    """--run-timeout: a pair computed for longer is recorded as failed (TimeoutError, naming the
    limit), its worker process is stopped, and the study finishes by itself; with --workers 1
    the pairs run in one child process, restarted after each stop (so the controller, which
    hangs in the second run each process resets it for, hangs in runs 1 and 3). The other pairs
    are what an uninterrupted study stores, and no process is left behind."""
    path, out, marker, env, root = _study_file(tmp_path, "timeout", HANGING_STUDY)
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", str(path), "--workers", "1", "--run-timeout", "2",
           "--no-progress", "--out", out]
    res, left = _run_marked(cmd, marker, env, root, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "8 (controller, run) pairs computed, 0 already stored, 2 failed now" in res.stderr
    assert not left, f"processes left behind: {left}"
    records = ResultStore(out).records()
    hung = records["hangs-in-run-1"]
    assert [r.status for r in hung] == ["ok", "failed", "ok", "failed"]
    for r in (hung[1], hung[3]):
        assert r.error == ("TimeoutError: the closed loop took longer than run_timeout_s = 2 s (--run-timeout); "
                           "its worker process was stopped")
    from nmpc_compare.study import load_experiment
    ref = str(tmp_path / "ref")
    run_study(load_experiment(str(path)).replace(controllers=["deterministic"]), ref, workers=1)
    for r in range(4):
        assert records["deterministic"][r].same_result(ResultStore(ref).records()["deterministic"][r])
    # with 2 workers a stop breaks the pool while the other worker computes a pair: that pair is
    # computed again, and every pair not stopped is as above
    out2 = str(tmp_path / "o2")
    res = subprocess.run(cmd[:5] + ["--workers", "2", "--run-timeout", "2", "--no-progress", "--out", out2],
                         capture_output=True, text=True, env=env, cwd=root, timeout=120)
    assert res.returncode == 0, res.stderr
    assert not _gone_within(marker, 20)
    two = ResultStore(out2).records()
    assert any(r.error == hung[1].error for r in two["hangs-in-run-1"])
    assert all(r.ok for r in two["deterministic"])
    for label in two:         # (which runs hang depends on which process computes them)
        for r in range(4):
            if two[label][r].ok and records[label][r].ok:
                assert two[label][r].same_result(records[label][r]), (label, r)
            elif not two[label][r].ok:
                assert two[label][r].error == hung[1].error, (label, r)
    # bad values are refused (here, by the CLI's main: a process each would only add its imports)
    from nmpc_compare.cli import main
    for bad in ("0", "-1", "nan", "x"):
        assert main(["run", str(path), "--run-timeout", bad, "--out", str(tmp_path / "b")]) == 2
        err = capsys.readouterr().err
        assert "expected a positive number of seconds" in err and len(err.strip().splitlines()) == 1, err
    assert not os.path.exists(tmp_path / "b")


@pytest.fixture
def registry_restored():
    """The controller registry as before the test: a study file loaded here registers its
    controllers in this process (a later test lists every registered controller's settings)."""
    from nmpc_compare.interface import _REGISTRY, _load_builtin
    _load_builtin()                    # (loaded once per process: they must be in the copy)
    before = dict(_REGISTRY)
    yield
    _REGISTRY.clear()
    _REGISTRY.update(before)


def _every_worker_computes(client, n: int, within: float = 60.0) -> bool:
    """Whether, within ``within`` s, the scheduler lists ``n`` workers that each compute a new
    task in 5 s (a worker killed meanwhile leaves the list; one whose only thread hangs stays)."""
    import distributed
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        workers = sorted(client.scheduler_info()["workers"])
        futures = [client.submit(sum, [1, 2], workers=[w], allow_other_workers=False, pure=False) for w in workers]
        try:
            distributed.wait(futures, timeout=5)
            if len(workers) == n and all(f.status == "finished" for f in futures):
                return True
        except Exception:              # (distributed's TimeoutError)
            pass
        finally:
            client.cancel(futures)
    return False


#: The imports of the study files below that define controllers.
_STUDY_IMPORTS = '''
import os
import time
from nmpc_compare.interface import Choice, Controller, register_controller
from experiments.robot_wall import make_study
'''

NEAR_HANG_STUDY = _STUDY_IMPORTS + '''

@register_controller("hangs-when-near")
class HangsWhenNear(Controller):
    """Input 0, but hangs (as a solver that never returns) when its first measured distance is
    below 3: in the same runs on any worker."""
    name = "hangs-when-near"

    def _decide(self, k, belief):
        if k == 0 and belief.mean()[0] < 3.0:
            with open(os.path.join(os.path.dirname(__file__), "hung.log"), "a") as fh:
                fh.write(f"{belief.mean()[0]!r}\\n")
            time.sleep(3600)
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="near-hang", runs=5, steps=2, horizon=1, seed=3,
                             controllers=["deterministic", "hangs-when-near"])
'''


def test_a_run_timeout_on_a_real_dask_cluster_stops_the_hung_pairs_and_their_worker_processes(tmp_path, registry_restored):
    """On Dask a hung pair is cancelled and its worker process killed by its nanny: exactly the
    runs whose first measured distance is below 3 fail with the timeout, every other pair is
    what a serial study stores (those the stops took away are computed again), and the nannies'
    new workers compute (no thread is left hung). Workers without a nanny are
    refused before anything runs."""
    import distributed
    path = tmp_path / "near_hang_study.py"
    path.write_text(NEAR_HANG_STUDY)
    study = load_experiment(str(path))
    ref = str(tmp_path / "ref")
    run_study(study.replace(controllers=["deterministic"]), ref, workers=1)
    serial = ResultStore(ref).records()["deterministic"]
    near = {r.run for r in serial if r.measurements[0, 0] < 3.0}
    assert 0 < len(near) < study.runs, near           # some runs hang, some do not
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        t0 = time.monotonic()
        outcome = run_study(study, tmp_path / "dask", scheduler=client, run_timeout_s=1.5)
        took = time.monotonic() - t0
        # the study let go of every future (their results in the cluster's memory) once stored
        assert not client.futures, list(client.futures)
        assert _every_worker_computes(client, 2)         # the nannies' new workers; none hangs
    assert took < 120, took
    assert outcome.computed == 10 and outcome.failed == len(near)
    # each hung pair was computed once: cancelled before its worker was stopped, not computed again
    assert len((tmp_path / "hung.log").read_text().splitlines()) == len(near)
    records = ResultStore(tmp_path / "dask").records()
    _check_timed_out_on_dask(records, "hangs-when-near", serial, near)
    with distributed.LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster:
        with pytest.raises(StudyError, match="nanny of its worker kill the worker process and start a new "
                                             "one, and 1 of the cluster's 1 workers has none"):
            run_study(study, tmp_path / "threads", scheduler=cluster.scheduler_address, run_timeout_s=5)
    assert not os.path.exists(tmp_path / "threads" / "runs")


def _check_timed_out_on_dask(records, hung_label, serial, near):
    """The baseline's runs as the serial study's; the hung controller's runs in ``near`` failed
    by the 1.5 s timeout on Dask, the others completed with input 0 at both steps."""
    for r, base in enumerate(serial):
        assert records["deterministic"][r].same_result(base), r
        hung = records[hung_label][r]
        if r in near:
            assert hung.error == ("TimeoutError: the closed loop took longer than run_timeout_s = 1.5 s "
                                  "(--run-timeout); its Dask worker process was stopped"), hung.error
        else:
            assert hung.ok and list(hung.input_indices) == [0, 0], (r, hung.error)


GIL_HANG_STUDY = _STUDY_IMPORTS + """
import re


@register_controller("hangs-holding-the-gil")
class HangsHoldingTheGil(Controller):
    \"\"\"Input 0, but hangs in native code that holds the GIL (a catastrophic regex) when its
    first measured distance is below 3: its worker cannot even hand over the results it
    computed before.\"\"\"
    name = "hangs-holding-the-gil"

    def _decide(self, k, belief):
        if k == 0 and belief.mean()[0] < 3.0:
            re.match(r"(a+)+$", "a" * 64 + "b")
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="gil-hang", runs=5, steps=2, horizon=1, seed=3,
                             controllers=["deterministic", "hangs-holding-the-gil"])
"""


def test_a_run_timeout_on_dask_stops_a_pair_that_hangs_holding_the_gil_and_the_study_finishes(tmp_path, registry_restored):
    """A review: a worker whose closed loop hung holding the GIL could not hand over the result
    it had computed before, and the study waited for it in the collection, forever (the
    timeout was never checked again; not even the other workers' runs were stored). The hung
    pairs now fail with the timeout, every other pair is what a serial study stores."""
    import distributed
    path, out, marker, env, root = _study_file(tmp_path, "gil", GIL_HANG_STUDY)
    study = load_experiment(str(path))
    ref = str(tmp_path / "ref")
    run_study(study.replace(controllers=["deterministic"]), ref, workers=1)
    serial = ResultStore(ref).records()["deterministic"]
    near = {r.run for r in serial if r.measurements[0, 0] < 3.0}
    assert 0 < len(near) < study.runs, near
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", str(path), "--scheduler", cluster.scheduler_address,
               "--run-timeout", "1.5", "--no-progress", "--out", out]
        try:
            res, left = _run_marked(cmd, marker, env, root, timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the study did not finish in 60 s; {count_runs(out)} runs stored")
    assert res.returncode == 0, res.stderr
    assert f"10 (controller, run) pairs computed, 0 already stored, {len(near)} failed now" in res.stderr, res.stderr
    assert "Couldn't gather" not in res.stderr, res.stderr      # (the study has it computed again)
    records = ResultStore(out).records()
    _check_timed_out_on_dask(records, "hangs-holding-the-gil", serial, near)


FAIL_AND_HANG_STUDY = '''
import os
import time
import multiprocessing
from nmpc_compare.interface import Choice, Controller, register_controller
from experiments.robot_wall import make_study


@register_controller("hangs-always")
class HangsAlways(Controller):
    name = "hangs-always"

    def _decide(self, k, belief):
        time.sleep(3600)
        return Choice(input_index=0, predicted_value=0.0)


@register_controller("raises")
class Raises(Controller):
    name = "raises"

    def _decide(self, k, belief):
        time.sleep(0.3)
        raise RuntimeError("boom")


class BuildsInWorker(Controller):
    """Builds at once in the study's own process (its check before the runs); in a worker,
    ``in_worker`` runs as it builds."""

    def __init__(self, system, reward, **settings):
        super().__init__(system, reward, **settings)
        if multiprocessing.parent_process() is not None:
            self.in_worker()


@register_controller("crashes-building")
class CrashesBuilding(BuildsInWorker):
    """Dies building in a worker."""
    name = "crashes-building"

    def in_worker(self):
        os.kill(os.getpid(), 9)

    def _decide(self, k, belief):
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="fail-hang", runs=3, steps=2, horizon=1,
                             controllers=["deterministic", "hangs-always", "raises"])
crash = make_study().replace(experiment="crash-build", runs=2, steps=2, horizon=1,
                             controllers=["deterministic", "crashes-building"])
'''


def test_fail_fast_with_a_run_timeout_stops_the_hung_pairs_too(tmp_path):
    """A review: --fail-fast left the pool waiting for the pairs in flight, and nothing stopped a
    hung one any more (the command hung for good); the pairs in flight are now stopped when the
    study stops early."""
    path, out, marker, env, root = _study_file(tmp_path, "failfast", FAIL_AND_HANG_STUDY)
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", str(path), "--workers", "2", "--run-timeout", "30",
           "--fail-fast", "--no-progress", "--out", out]
    res, left = _run_marked(cmd, marker, env, root, timeout=25)
    assert res.returncode == 1, res.stderr
    assert "stopped at the first failed run (--fail-fast)" in res.stderr and "Traceback" not in res.stderr
    assert not left, f"processes left behind: {left}"


@contextlib.contextmanager
def _dask_study_stopped_early(tmp_path, text: str):
    """The study of the study file ``text`` on a real LocalCluster of two one-thread workers,
    with a run timeout and fail-fast: yields the client once the study has stopped early (and
    let go of every future)."""
    import distributed
    path = tmp_path / "stopped_early.py"
    path.write_text(text)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        outcome = run_study(load_experiment(str(path)), tmp_path / "out", scheduler=client, run_timeout_s=60,
                            fail_fast=True)
        assert outcome.stopped_early and not client.futures, list(client.futures)
        yield client


def test_a_dask_study_stopped_early_with_a_run_timeout_stops_its_hung_pairs_workers(tmp_path, registry_restored):
    """A review: --fail-fast (or Ctrl-C) on Dask cancelled the pairs in flight, and a hung one
    kept its worker's only thread for good: the next study on the cluster waited forever. The
    workers computing the pairs in flight are stopped (their nannies start new ones), as the
    local pool stops its own."""
    with _dask_study_stopped_early(tmp_path, FAIL_AND_HANG_STUDY) as client:
        assert _every_worker_computes(client, 2)         # no thread is left hung
    records = ResultStore(tmp_path / "out").records()
    assert any(r is not None and r.error == "RuntimeError: boom" for r in records.get("raises", []))


SLOW_BUILD_STUDY = FAIL_AND_HANG_STUDY + '''

@register_controller("slow-build-hangs")
class SlowBuildHangs(BuildsInWorker):
    """Takes 3 s to build in a worker (a DP's offline work, say), then its closed loop hangs."""
    name = "slow-build-hangs"

    def in_worker(self):
        time.sleep(3.0)

    def _decide(self, k, belief):
        with open(os.path.join(os.path.dirname(__file__), "loop_started.log"), "a") as fh:
            fh.write("started\\n")
        time.sleep(3600)
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="slow-build", runs=2, steps=2, horizon=1,
                             controllers=["raises", "slow-build-hangs"], baseline="raises")
'''


def test_a_dask_pair_cancelled_while_it_builds_does_not_start_its_closed_loop(tmp_path, registry_restored):
    """A second review: a study stopped early while a pair was still building its controller
    (not yet announced, so its worker was not stopped) cancelled it, but a cancelled Dask task
    runs on: once built, it started its closed loop, which hung that worker for good."""
    with _dask_study_stopped_early(tmp_path, SLOW_BUILD_STUDY) as client:
        time.sleep(5.0)                                   # its build (3 s) is over
        assert not (tmp_path / "loop_started.log").exists()
        assert _every_worker_computes(client, 2)


def test_a_worker_dying_while_it_builds_its_controller_fails_that_pair_and_the_study_goes_on(tmp_path):
    """A review: with the build moved before the pair's marker, a worker that died building left
    no pair in flight, and the study ended with BrokenProcessPool; the pair is failed as having
    died, as before."""
    path = tmp_path / "crash_build.py"
    path.write_text(FAIL_AND_HANG_STUDY.replace("\\nstudy = make_study()", "\\n_unused = make_study()")
                    .replace("crash = make_study()", "study = make_study()"))
    out = str(tmp_path / "o")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cmd = [sys.executable, "-m", "nmpc_compare.cli", "run", str(path), "--workers", "2", "--no-progress",
           "--out", out]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=root, timeout=120)
    assert res.returncode == 0, res.stderr
    records = ResultStore(out).records()
    assert all(r.ok for r in records["deterministic"])
    assert all(not r.ok and "died computing this pair" in r.error for r in records["crashes-building"])


SLEEPS_STUDY = _STUDY_IMPORTS + '''

@register_controller("sleeps-then-notes")
class SleepsThenNotes(Controller):
    """Sleeps 20 s in its first step, then notes that it woke (a slow solver)."""
    name = "sleeps-then-notes"

    def _decide(self, k, belief):
        time.sleep(20)
        with open(os.path.join(os.path.dirname(__file__), "woke.log"), "a") as fh:
            fh.write("woke\\n")
        return Choice(input_index=0, predicted_value=0.0)


study = make_study().replace(experiment="sleeps", runs=4, steps=1, horizon=1, seed=3,
                             controllers=["sleeps-then-notes"], baseline="sleeps-then-notes")
'''


def test_a_signal_while_the_pool_takes_its_pairs_stops_its_workers(tmp_path, monkeypatch, registry_restored):
    """A review: a SIGTERM (or Ctrl-C) that arrived while the pool was given its pairs left the
    study outside the try that stops the workers; leaving the pool then waited for the pairs in
    flight (forever for a hung one), and a worker being started printed a traceback. Here the
    signal arrives inside the second submit: the workers are stopped, so the pair that sleeps
    never wakes to note it."""
    from concurrent.futures import ProcessPoolExecutor

    class Stop(Exception):
        pass

    def stop(signum, frame):
        raise Stop

    path = tmp_path / "sleeps_study.py"
    path.write_text(SLEEPS_STUDY)
    study = load_experiment(str(path))
    submit, calls = ProcessPoolExecutor.submit, []

    # with another thread running, as tqdm's monitor in the CLI: a signal mask of the main
    # thread held nothing back then, as the kernel handed the signal to that thread (the full
    # suite showed it), so the handlers themselves defer it
    import threading
    threading.Thread(target=time.sleep, args=(30,), daemon=True).start()

    def signalling_submit(self, *args, **kwargs):
        future = submit(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return future

    monkeypatch.setattr(ProcessPoolExecutor, "submit", signalling_submit)
    before = signal.signal(signal.SIGTERM, stop)
    try:
        with pytest.raises(Stop):
            run_study(study, str(tmp_path / "out"), workers=2, progress=False)
    finally:
        signal.signal(signal.SIGTERM, before)
    assert len(calls) == 4                     # the signal waited for the submits to finish
    time.sleep(1.0)
    assert not (tmp_path / "woke.log").exists()


def test_a_deferring_handler_left_in_place_passes_signals_on():
    """A review: a signal between the two handler replacements of hold_signals (or the two
    restores of release_signals) left the deferring handler installed, and every later Ctrl-C
    or SIGTERM of the process was swallowed; once released it passes them on."""
    from nmpc_compare.study._signals import hold_signals, release_signals

    class Stop(Exception):
        pass

    def stop(signum, frame):
        raise Stop

    before = signal.signal(signal.SIGTERM, stop)
    try:
        held = hold_signals()
        deferring = signal.getsignal(signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)                # held back: nothing raised here
        with pytest.raises(Stop):
            release_signals(held)                            # delivered now
        assert signal.getsignal(signal.SIGTERM) is stop
        signal.signal(signal.SIGTERM, deferring)            # as if a signal had cut the restore short
        with pytest.raises(Stop):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)
    finally:
        signal.signal(signal.SIGTERM, before)
