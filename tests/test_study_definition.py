"""Study definition: validation, identity, common random numbers, pickling to workers."""

import os
import pickle

import numpy as np
import pytest

from nmpc_compare.examples.robot_wall import robot_wall_reward, robot_wall_system
from nmpc_compare.study import ControllerSpec, Study, StudyError, UniformBox, load_experiment, run_noise
from nmpc_compare.study.definition import run_seed_sequence


def make(**kw):
    base = dict(experiment="t", system=robot_wall_system, reward=robot_wall_reward,
                initial=UniformBox([0.0, -0.5], [6.0, 0.5]), controllers=["deterministic"],
                runs=3, steps=5, seed=7, horizon=2)
    base.update(kw)
    return Study(**base)


def test_validation_names_the_argument():
    with pytest.raises(ValueError, match="runs"):
        make(runs=0)
    with pytest.raises(TypeError, match="steps"):
        make(steps=2.5)
    with pytest.raises(ValueError, match="baseline"):
        make(baseline="nope")
    with pytest.raises(ValueError, match="unique"):
        make(controllers=["deterministic", ("deterministic", {})])
    with pytest.raises(TypeError, match="JSON"):
        make(controllers=[("deterministic", {"x": object()})])
    with pytest.raises(ValueError, match="high"):
        UniformBox([1.0], [0.0])
    with pytest.raises(TypeError, match="system"):
        make(system=3)
    with pytest.raises(ValueError, match="seed"):
        make(seed=-1)


def test_specs_and_baseline_default():
    s = make(controllers=["deterministic", ControllerSpec("deterministic", {"horizon": 1}, label="det1")])
    assert s.labels == ["deterministic", "det1"]
    assert s.baseline == "deterministic"
    assert s.spec("det1").key != s.spec("deterministic").key        # settings enter the key


def test_identity_fixes_the_meaning_of_a_run_only():
    s = make()
    assert make().identity == s.identity
    # more runs or other controllers extend the same study ...
    assert make(runs=10).identity == s.identity
    assert make(controllers=["deterministic", "stochastic-tree"]).identity == s.identity
    # ... other seeds, steps, horizon, initial box or experiment make another
    for kw in (dict(seed=8), dict(steps=6), dict(horizon=3), dict(experiment="u"),
               dict(initial=UniformBox([0.0, -0.5], [5.0, 0.5]))):
        assert make(**kw).identity != s.identity, kw


def _other_reward():
    from nmpc_compare import Reward
    from nmpc_compare.examples.robot_wall import robot_wall_state_reward
    return Reward(robot_wall_state_reward().scaled(2.0))


def test_identity_sees_the_reward_numbers():
    assert make(reward=_other_reward).identity != make().identity


def test_run_seed_is_the_spawned_child():
    for r in (0, 3, 17):
        a = np.random.SeedSequence(7).spawn(20)[r].generate_state(4)
        assert np.array_equal(run_seed_sequence(7, r).generate_state(4), a)


def test_noise_of_a_run_does_not_depend_on_the_run_count_or_length():
    short, long_ = make(steps=5, runs=3), make(steps=12, runs=50)
    for r in range(3):
        a, b = run_noise(short, r, 2, 2), run_noise(long_, r, 2, 2)
        assert np.array_equal(a.x0, b.x0)
        assert np.array_equal(a.process, b.process[:5])
        assert np.array_equal(a.measurement, b.measurement[:5])
        assert a.controller_seed.generate_state(2).tolist() == b.controller_seed.generate_state(2).tolist()
    n0, n1 = run_noise(short, 0, 2, 2), run_noise(short, 1, 2, 2)
    assert not np.array_equal(n0.process, n1.process)
    assert not np.array_equal(n0.process, n0.measurement)


def test_initial_states_are_uniform_in_the_box():
    s = make(runs=4000)
    x0 = np.array([run_noise(s, r, 2, 2).x0 for r in range(2000)])
    low, high = np.array([0.0, -0.5]), np.array([6.0, 0.5])
    assert np.all(x0 >= low) and np.all(x0 <= high)
    se = (high - low) / np.sqrt(12 * len(x0))
    assert np.all(np.abs(x0.mean(0) - 0.5 * (low + high)) < 4.5 * se)
    assert np.allclose(x0.var(0), (high - low) ** 2 / 12, rtol=0.1)
    # the noise is standard normal
    w = np.concatenate([run_noise(s, r, 2, 2).process for r in range(200)])
    assert abs(w.mean()) < 4.5 / np.sqrt(w.size) and abs(w.std() - 1) < 0.05


def test_pickled_study_equals_itself():
    s = make(controllers=["deterministic", ("stochastic-tree", {"points_per_axis": 3})])
    t = pickle.loads(pickle.dumps(s))
    assert t == s and t.identity == s.identity


def test_a_study_from_a_file_reloads_from_the_file(tmp_path):
    f = tmp_path / "mystudy.py"
    f.write_text(
        "from nmpc_compare.examples.robot_wall import robot_wall_system, robot_wall_reward\n"
        "from nmpc_compare.study import Study, UniformBox\n"
        "def system():\n    return robot_wall_system()\n"
        "study = Study(experiment='mine', system=system, reward=robot_wall_reward,\n"
        "              initial=UniformBox([1, 0], [2, 0.1]), controllers=['deterministic'], runs=2, steps=3)\n")
    s = load_experiment(str(f))
    assert s.source == str(f) and s.experiment == "mine"
    payload = pickle.dumps(s.replace(runs=5))
    assert b"mystudy" in payload          # by its path, not by the module of its functions
    t = pickle.loads(payload)
    assert t.runs == 5 and t.identity == s.identity


def test_unknown_experiment_and_bad_files(tmp_path):
    with pytest.raises(StudyError, match="unknown experiment"):
        load_experiment("no-such-experiment")
    with pytest.raises(StudyError, match="no study file"):
        load_experiment(str(tmp_path / "missing.py"))
    f = tmp_path / "empty.py"
    f.write_text("x = 1\n")
    with pytest.raises(StudyError, match="neither"):
        load_experiment(str(f))


def test_robot_wall_is_the_papers_study():
    s = load_experiment("robot-wall")
    assert (s.runs, s.steps, s.horizon, s.baseline) == (100, 40, 4, "deterministic")
    assert s.initial.low == (0.0, -np.pi / 4) and s.initial.high == (6.0, np.pi / 4)
    from nmpc_compare.interface import controller_names
    assert set(s.labels) <= set(controller_names()) and "deterministic" in s.labels


def test_result_keys_do_not_depend_on_the_registry_and_changed_defaults_are_refused(tmp_path):
    import json

    from nmpc_compare.interface import _describe_default, register_controller
    from nmpc_compare.study import ResultStore, run_study
    from nmpc_compare.study.definition import ControllerSpec

    # the key is the same before and after the controller is registered (a report in a fresh
    # process reads the runs before the study file has registered its controllers)
    from nmpc_compare.interface import _REGISTRY

    spec = ControllerSpec("keys-test-controller", {"n": 3})
    before = spec.key
    register_controller("keys-test-controller", lambda system, reward, *, horizon=4, n=1, tags=frozenset("ba"): None)
    try:
        assert spec.key == before
        assert spec.defaults() == {"tags": ["a", "b"]}             # sets sorted: the same in every process
    finally:
        _REGISTRY.pop("keys-test-controller")
    assert _describe_default(np.tanh) == "numpy.tanh"

    # runs stored with other defaults than the code's current ones are not mixed with new runs
    study = load_experiment("robot-wall").replace(runs=2, steps=2, horizon=1, controllers=["deterministic", "stochastic-tree"])
    out = str(tmp_path / "s")
    run_study(study, out, workers=1)
    store = ResultStore(out)
    manifest = store.manifest()
    tree_key = study.spec("stochastic-tree").key
    assert manifest["defaults"][tree_key]["placement"] == "gauss-hermite"
    manifest["defaults"][tree_key]["placement"] = "grid"           # as if stored by older code
    with open(store.manifest_path, "w") as fh:
        json.dump(manifest, fh)
    with pytest.raises(StudyError, match=r"defaults of controller 'stochastic-tree' changed .*placement: 'grid' -> 'gauss-hermite'"):
        run_study(study, out, workers=1)
    # giving the old value as a setting is another result key: it runs, next to the stored ones
    run_study(study.replace(controllers=["deterministic", ("stochastic-tree", {"placement": "grid"})]), out, workers=1)


def _stored_study(tmp_path, controllers):
    """A tiny robot-wall study run into tmp_path/s: (study, out, its ResultStore)."""
    from nmpc_compare.study import ResultStore, run_study
    study = load_experiment("robot-wall").replace(runs=2, steps=2, horizon=1, controllers=controllers)
    out = str(tmp_path / "s")
    run_study(study, out, workers=1)
    return study, out, ResultStore(out)


def _edit_manifest(store, edit):
    """Rewrite the stored manifest through ``edit(manifest)``, as if older code had written it."""
    import json
    manifest = store.manifest()
    edit(manifest)
    with open(store.manifest_path, "w") as fh:
        json.dump(manifest, fh)


def test_runs_made_with_other_package_constants_are_not_mixed(tmp_path, monkeypatch):
    from baselines import ekf_nmpc
    from nmpc_compare.study import run_study

    study, out, store = _stored_study(tmp_path, ["deterministic", "ekf-ipopt"])
    key = study.spec("ekf-ipopt").key
    assert store.manifest()["constants"][key] == {"KINK_SMOOTHING": 0.02, "OBJECTIVE_SCALE_BELOW": 1.0}
    run_study(study.replace(runs=3), out, workers=1)                   # same constants: it extends
    # runs stored before the objective was scaled (no such constant then) are not extended
    _edit_manifest(store, lambda m: m["constants"][key].pop("OBJECTIVE_SCALE_BELOW"))
    with pytest.raises(StudyError, match=r"'ekf-ipopt' changed .*OBJECTIVE_SCALE_BELOW: None -> 1.0"):
        run_study(study.replace(runs=3), out, workers=1)
    _edit_manifest(store, lambda m: m["constants"][key].update(OBJECTIVE_SCALE_BELOW=1.0))
    monkeypatch.setattr(ekf_nmpc, "KINK_SMOOTHING", 0.05)
    with pytest.raises(StudyError, match=r"package constants .* 'ekf-ipopt' changed .*KINK_SMOOTHING: 0.02 -> 0.05"):
        run_study(study.replace(runs=4), out, workers=1)
    # a manifest from before constants were recorded cannot be checked: it is extended as before
    _edit_manifest(store, lambda m: m.pop("constants"))
    assert run_study(study.replace(runs=4), out, workers=1).computed == 2


def test_a_setting_added_since_the_runs_were_stored_is_not_a_change(tmp_path):
    from nmpc_compare.study import run_study

    study, out, store = _stored_study(tmp_path, ["deterministic", "stochastic-tree"])
    key = study.spec("stochastic-tree").key
    _edit_manifest(store, lambda m: m["defaults"][key].pop("spread"))     # stored before 'spread' existed
    assert run_study(study.replace(runs=3), out, workers=1).computed == 2
    _edit_manifest(store, lambda m: m["defaults"][key].update(gone=1))    # a vanished setting is a change
    with pytest.raises(StudyError, match=r"defaults of controller 'stochastic-tree' changed .*gone: 1 -> None"):
        run_study(study.replace(runs=4), out, workers=1)


def test_a_system_defined_only_on_its_region_gets_a_study_identity():
    # Q = 0.002 + 0.01 x is positive definite only for x > -0.2: the standard identity probe
    # (standard normal points x 2) fails, so the study probes inside the system's region
    import casadi as ca

    from nmpc_compare import MixtureFunction, Reward, StageReward, System
    from nmpc_compare.study import Study, UniformBox

    def tank():
        return System(dynamics=lambda x, u: x - 0.2 * ca.sqrt(ca.fmax(x, 0)) + u, state_dim=1, inputs=[0.0, 0.2],
                      process_noise=lambda x, u: 0.002 + 0.01 * x, measurement_noise=[[0.05 ** 2]],
                      region=([0.0], [4.0]))

    def level():
        return Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[2.0]], gm_covs=[[[0.3]]])))

    study = Study(experiment="tank", system=tank, reward=level, initial=UniformBox(low=[1.0], high=[3.0]),
                  controllers=["deterministic"], runs=2, steps=3, horizon=2)
    with pytest.raises(ValueError, match="not positive definite"):
        tank().process_cov(np.array([[-2.8]]), np.array([[0.0]]))
    assert study.identity == study.replace(runs=5).identity           # computed, and stable
    assert study.identity != study.replace(seed=1).identity


def test_preflight_names_every_refusing_controller():
    from nmpc_compare import MixtureFunction, Reward, StageReward
    from nmpc_compare.examples.robot_wall import robot_wall_reward
    from nmpc_compare.study import run_study

    def with_dirac_terminal():
        g = robot_wall_reward().stage(0).state
        return Reward(StageReward(g), terminal=g + MixtureFunction(dm_weights=[0.1], dm_points=[[1.0, 0.0]]))

    study = load_experiment("robot-wall").replace(runs=1, steps=2, horizon=2, reward=with_dirac_terminal,
                                                  controllers=["deterministic", "stochastic-tree", "particle",
                                                               ("particle", {"n_particles": 0}, "particle-0")])
    # (the particle NMPC takes a Dirac terminal reward: its expectation given the previous state)
    with pytest.raises(StudyError, match=r"controller 'deterministic' \(the study's baseline, always run; the study "
                                         r"file's baseline= chooses another\): .*Dirac.*; controller 'particle-0': "
                                         r".*n_particles"):
        run_study(study, "/nonexistent/never-created", workers=1)
    # several refused for the same reason: one sentence naming them (a new-user review read six
    # copies of one sentence)
    study = study.replace(controllers=["deterministic", ("deterministic", {"horizon": 3}, "det-3"), "particle"])
    with pytest.raises(StudyError) as info:
        run_study(study, "/nonexistent/never-created", workers=1)
    text = str(info.value)
    assert text.startswith("controllers 'deterministic' (the study's baseline, always run; the study file's "
                           "baseline= chooses another), 'det-3': ") and text.count("Dirac") == 1, text


def test_a_constant_added_to_the_record_is_a_change(tmp_path):
    from nmpc_compare.study import run_study

    study, out, store = _stored_study(tmp_path, ["deterministic", "stochastic-dp"])
    key = study.spec("stochastic-dp").key
    _edit_manifest(store, lambda m: m["constants"][key].pop("GRID_RULES"))    # made before the grid rules
    with pytest.raises(StudyError, match=r"package constants .* 'stochastic-dp' changed .*GRID_RULES: None -> 4"):
        run_study(study.replace(runs=3), out, workers=1)


def test_a_vanished_setting_whose_default_was_none_is_a_change(tmp_path):
    from nmpc_compare.study import run_study

    study, out, store = _stored_study(tmp_path, ["deterministic", "stochastic-tree"])
    key = study.spec("stochastic-tree").key
    _edit_manifest(store, lambda m: m["defaults"][key].update(was_none=None))
    with pytest.raises(StudyError, match=r"defaults of controller 'stochastic-tree' changed .*was_none"):
        run_study(study.replace(runs=3), out, workers=1)


def _drifting(drift_from):
    import casadi as ca
    from nmpc_compare import System
    return System(dynamics=lambda x, u, k: x + u + 0.1 * ca.if_else(k >= drift_from, 1.0, 0.0), state_dim=1,
                  inputs=[-0.5, 0.0, 0.5], process_noise=[[0.1]], measurement_noise=[[0.1]], time_variant=True)


def drifting_late():
    return _drifting(3)


def drifting_never():
    return _drifting(10 ** 6)


def one_d_reward():
    from nmpc_compare import MixtureFunction, Reward
    return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[0.0]], gm_covs=[[[1.0]]]))


def test_a_time_variant_system_is_identified_at_every_time_its_study_reaches():
    from nmpc_compare.study import Study, UniformBox
    make = lambda system, steps: Study(experiment="tv", system=system, reward=one_d_reward,  # noqa: E731
                                       initial=UniformBox([-1.0], [1.0]), controllers=["deterministic"],
                                       runs=2, steps=steps, seed=0, horizon=2)
    # the dynamics differ from k = 3 on: before, only k = 0 entered the identity, and runs of
    # the two systems were stored as one study
    assert make(drifting_late, 5).identity != make(drifting_never, 5).identity
    # a study that never reaches k = 3 (steps 2, horizon 2: k = 0 … 2) cannot tell them apart
    assert make(drifting_late, 2).identity == make(drifting_never, 2).identity
    # with horizon 3 it reaches k = 3 (its last step k = 1 predicts through k + N - 1 = 3)
    deeper = lambda system: make(system, 2).replace(horizon=3)     # noqa: E731
    assert deeper(drifting_late).identity != deeper(drifting_never).identity


def test_a_pickled_study_carries_its_identity_to_the_workers(monkeypatch):
    from nmpc_compare.study import definition
    study = Study(experiment="tv", system=drifting_late, reward=one_d_reward, initial=UniformBox([-1.0], [1.0]),
                  controllers=["deterministic"], runs=2, steps=40, seed=0, horizon=4)
    known = study.identity
    copy = pickle.loads(pickle.dumps(study))

    def no(*args, **kwargs):
        raise AssertionError("the identity was computed again")

    monkeypatch.setattr(definition, "_problem_fingerprint", no)
    assert copy.identity == known          # carried, not recomputed (4 ms a task at T = 40)
    fresh = pickle.loads(pickle.dumps(study.replace(seed=1)))       # never computed: nothing carried
    with pytest.raises(AssertionError, match="computed again"):
        fresh.identity


# ------------------------------------------- one controller at two settings (review M5)
def test_a_name_settings_label_triple_is_a_controller_spec():
    s = make(controllers=["deterministic", ("stochastic-tree", {"points_per_axis": 3}, "tree-3"),
                          ["stochastic-tree", {"points_per_axis": 5}, "tree-5"]])
    assert s.labels == ["deterministic", "tree-3", "tree-5"]
    assert s.spec("tree-5").settings == {"points_per_axis": 5}
    # the triple is exactly the ControllerSpec: same label, same result key, same identity
    spelled = make(controllers=["deterministic", ControllerSpec("stochastic-tree", {"points_per_axis": 3}, "tree-3"),
                                ControllerSpec("stochastic-tree", {"points_per_axis": 5}, "tree-5")])
    assert [c.key for c in s.controllers] == [c.key for c in spelled.controllers]
    assert s.controllers == spelled.controllers and s.identity == spelled.identity
    assert s.spec("tree-3").key.startswith("tree-3-") and s.spec("tree-3").key != s.spec("tree-5").key
    t = pickle.loads(pickle.dumps(s))
    assert t.labels == s.labels and t == s
    # a pair keeps its name as the label; other lengths are still refused, naming the triple
    assert make(controllers=[("stochastic-tree", {"points_per_axis": 3})]).labels == ["stochastic-tree"]
    with pytest.raises(TypeError, match=r"a \(name, settings, label\) triple"):
        make(controllers=[("stochastic-tree", {}, "a", "b")])
    with pytest.raises(ValueError, match="controller label must be a non-empty string without '/'"):
        make(controllers=[("stochastic-tree", {}, "a/b")])
    # a review: a 260-character label failed at the folder, blamed on --out ("File name too long")
    with pytest.raises(ValueError, match=r"controller label must be at most 200 bytes long \(its runs' folder "
                                         r"is named after it\), got 260"):
        make(controllers=[("stochastic-tree", {}, "t" * 260)])
    long_ok = make(controllers=[("stochastic-tree", {}, "t" * 200)], baseline="t" * 200)
    assert len(long_ok.spec("t" * 200).key.encode()) <= 255
    # file names are limited in bytes: 120 characters of two bytes each are 240 bytes
    with pytest.raises(ValueError, match=r"at most 200 bytes long .* got 240"):
        make(controllers=[("stochastic-tree", {}, "\u00e9" * 120)])
    with pytest.raises(ValueError, match="controller label must be a non-empty string without '/'"):
        make(controllers=[("stochastic-tree", {}, "a\0b")])           # no file name holds a NUL


def test_duplicate_labels_say_how_to_label_them():
    with pytest.raises(ValueError) as err:
        make(controllers=[("stochastic-tree", {"points_per_axis": 5}), ("stochastic-tree", {"points_per_axis": 9}),
                          "deterministic"])
    message = str(err.value)
    assert message.startswith("controller labels must be unique, got "
                              "['stochastic-tree', 'stochastic-tree', 'deterministic']")
    assert "labelled 'stochastic-tree' a label" in message and "'deterministic' a label" not in message
    assert message.endswith("(name, settings, label) or ControllerSpec(name, settings, label)")


def _peak_at_3_reward():
    """The robot-wall reward with its peak moved to x = 3: another problem than the file's."""
    from nmpc_compare import MixtureFunction, Reward, StageReward
    return Reward(StageReward(MixtureFunction(gm_weights=[1.0], gm_means=[[3.0, 0.0]],
                                              gm_covs=[[[1.0, 0.0], [0.0, 0.1]]])))


def test_a_loaded_study_given_another_reward_is_rebuilt_with_it_in_the_workers():
    import pickle
    loaded = load_experiment("robot-wall").replace(runs=2, steps=3)
    other = loaded.replace(reward=_peak_at_3_reward)
    assert loaded.source == "robot-wall" and other.source is None
    again = pickle.loads(pickle.dumps(other))            # what a worker process receives
    assert again.reward is _peak_at_3_reward
    assert again.identity == other.identity != loaded.identity
    # the scores follow the new reward: g at the peak (3, 0) is 1 / (2 pi sqrt(0.1))
    g = again.problem[1].stage(0).state
    assert float(g(np.array([[3.0, 0.0]]))[0]) == pytest.approx(1 / (2 * np.pi * np.sqrt(0.1)), rel=1e-12)
    # changes that keep the problem keep the source
    assert loaded.replace(runs=5).source == "robot-wall"
    assert loaded.replace(reward=loaded.reward).source == "robot-wall"


STUDY_FILE = """
from experiments.robot_wall import make_study
from nmpc_compare import MixtureFunction, Reward
def reward():
    return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[PEAK, 0.0]], gm_covs=[[[1.0, 0.0], [0.0, 0.1]]]))
study = make_study().replace(experiment="edited", runs=2, steps=3, horizon=2, reward=reward,
                             controllers=["deterministic"])
"""


def test_an_edited_study_file_is_loaded_anew_and_its_running_study_refuses_the_edit(tmp_path):
    import pickle
    from nmpc_compare.study import execution
    path = tmp_path / "edited.py"
    path.write_text(STUDY_FILE.replace("PEAK", "1.0"))
    first = load_experiment(str(path))
    first.identity                                      # computed, as run_study does
    sent = pickle.dumps(first)                          # what a worker receives (identity included)
    assert pickle.loads(sent).__dict__.get("stale") is None
    path.write_text(STUDY_FILE.replace("PEAK", "3.0"))  # edited while the study runs
    second = load_experiment(str(path))                 # this process sees the edit, as a new one would
    g = second.problem[1].stage(0).state
    assert float(g(np.array([[3.0, 0.0]]))[0]) == pytest.approx(1 / (2 * np.pi * np.sqrt(0.1)), rel=1e-12)
    assert second.identity != first.identity
    worker = pickle.loads(sent)                         # a worker rebuilding the first study now
    with pytest.raises(StudyError, match="is not the one the runs are stored under: the file"):
        execution._task(worker, "deterministic", 0)


def test_a_factory_from_a_study_file_given_by_replace_reaches_a_fresh_process(tmp_path):
    # the file's module exists only where the file was loaded: a worker failed to unpickle it
    import pickle
    import subprocess
    import sys
    path = tmp_path / "two_rewards.py"
    path.write_text(STUDY_FILE.replace("PEAK", "1.0") + "\n\ndef other_reward():\n    return reward()\n")
    loaded = load_experiment(str(path))
    other = loaded.replace(reward=loaded.reward.__globals__["other_reward"])
    assert other.source is None
    (tmp_path / "study.pkl").write_bytes(pickle.dumps(other))
    code = ("import pickle, sys; s = pickle.load(open(sys.argv[1], 'rb')); "
            "print(s.reward.__name__, s.reward.__module__.startswith('_nmpc_study_two_rewards'), s.identity)")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "study.pkl")], capture_output=True,
                         text=True, timeout=120, cwd=str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["other_reward", "True", other.identity]


def _unpickle_elsewhere(tmp_path, study, code: str):
    """Unpickle ``study`` in a fresh interpreter started in another folder; run ``code`` on it (s)."""
    import pickle
    import subprocess
    import sys
    (tmp_path / "study.pkl").write_bytes(pickle.dumps(study))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir(exist_ok=True)
    prog = f"import pickle, sys; s = pickle.load(open({str(tmp_path / 'study.pkl')!r}, 'rb')); {code}"
    return subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=120,
                          cwd=str(elsewhere))


def test_partials_and_sibling_module_factories_reach_a_fresh_process_and_instances_are_refused(tmp_path):
    import functools
    import pickle
    folder = tmp_path / "study"
    folder.mkdir()
    (folder / "plants.py").write_text(
        "from nmpc_compare.examples.robot_wall import robot_wall_system\n"
        "def plant():\n    return robot_wall_system()\n")
    path = folder / "s.py"
    path.write_text(STUDY_FILE.replace("PEAK", "1.0") + "\n\ndef scaled(factor):\n    return reward()\n"
                    "\n\nclass Maker:\n    def __call__(self):\n        return reward()\n")
    loaded = load_experiment(str(path))
    module = loaded.reward.__globals__
    import plants                                  # beside the study file: its folder is on sys.path here
    study = loaded.replace(reward=functools.partial(module["scaled"], 2.0), system=plants.plant)
    out = _unpickle_elsewhere(tmp_path, study, "print(s.reward.args, s.system.__module__, s.identity)")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(2.0,)", "plants", study.identity]
    with pytest.raises(StudyError, match=r"cannot be sent to worker processes: give a module-level function"):
        pickle.dumps(loaded.replace(reward=module["Maker"]()))


def test_a_factory_file_edited_after_the_study_started_is_refused_in_the_worker(tmp_path):
    from nmpc_compare.study import execution
    path = tmp_path / "f.py"
    path.write_text(STUDY_FILE.replace("PEAK", "1.0") + "\n\ndef other():\n    return reward()\n")
    loaded = load_experiment(str(path))
    study = loaded.replace(reward=loaded.reward.__globals__["other"])
    study.identity
    path.write_text(STUDY_FILE.replace("PEAK", "2.0") + "\n\ndef other():\n    return reward()\n")
    out = _unpickle_elsewhere(tmp_path, study, "print(s.__dict__.get('stale', 'fresh'))")
    assert out.returncode == 0, out.stderr
    assert "is not the one the runs are stored under" in out.stdout
    path.write_text(STUDY_FILE.replace("PEAK", "1.0") + "\n\ndef other():\n    return reward()\n")
    out = _unpickle_elsewhere(tmp_path, study, "print(s.__dict__.get('stale', 'fresh'))")
    assert out.stdout.strip() == "fresh"


# ------------------------------------------- study.json is strict JSON
def test_non_finite_settings_are_refused_and_the_manifest_is_strict_json(tmp_path):
    import json
    import math

    from nmpc_compare.interface import _REGISTRY, register_controller
    from nmpc_compare.study import run_study

    for bad in (math.inf, -math.inf, math.nan):
        with pytest.raises(ValueError, match=r"settings of controller 'deterministic' must be finite .* NaN or infinity"):
            make(controllers=[("deterministic", {"limit": [1.0, bad]})])

    # a user's controller whose default is an infinity: study.json holds null for it, and the
    # same study opens that directory again (no "defaults changed" against its own record)
    def factory(system, reward, *, horizon=4, budget=math.inf):
        return make_controller("deterministic", system, reward, horizon=horizon)

    from nmpc_compare.interface import make_controller
    register_controller("inf-default-controller", factory)
    try:
        study = make(controllers=["deterministic", "inf-default-controller"], runs=1, steps=1, horizon=1)
        out = tmp_path / "s"
        run_study(study, str(out), workers=1)

        def no_constant(token):
            raise AssertionError(f"study.json holds {token}, which strict JSON readers refuse")

        manifest = json.loads((out / "study.json").read_text(), parse_constant=no_constant)
        assert manifest["defaults"][study.spec("inf-default-controller").key] == {"budget": None}
        assert run_study(study, str(out), workers=1).computed == 0
    finally:
        _REGISTRY.pop("inf-default-controller")


def test_the_text_of_a_module_constant_in_a_controllers_recorded_code():
    """What a user controller's recorded code holds for the plain constants it reads (a second
    mutation audit found these rules unguarded): a value per kind, containers told apart by
    kind, None a plain value, anything else (an object, a dict with an object key) not plain,
    and a set's text the same under every hash seed."""
    import subprocess
    import sys
    from nmpc_compare.study.definition import _plain_value
    assert _plain_value({"gain": None, "steps": [1, 2]}) == "{'gain': None, 'steps': list[1, 2]}"
    assert _plain_value({"a": [1, 2]}) != _plain_value({"a": (1, 2)}) != _plain_value({"a": {1, 2}})
    assert _plain_value([0.5, "x"]) == "list[0.5, 'x']"
    assert _plain_value({object(): 1}) is None and _plain_value([object()]) is None
    code = ("from nmpc_compare.study.definition import _plain_value; "
            "print(_plain_value({'alpha', 'beta', 'gamma', 'delta', 'epsilon'}))")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))        # this checkout's package
    path = root + os.pathsep + os.environ.get("PYTHONPATH", "")
    texts = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                            env={**os.environ, "PYTHONHASHSEED": seed, "PYTHONPATH": path}).stdout
             for seed in ("1", "2")}
    assert texts == {"set['alpha', 'beta', 'delta', 'epsilon', 'gamma']\n"}, texts


def test_numpy_values_in_controller_settings_are_taken_as_the_lists_and_numbers_they_hold():
    """New-user review L3: a prior given as numpy arrays (as make_controller takes it) was refused
    in a study ("must be JSON-serialisable"). It is the same controller as with lists: the same
    settings, the same result key; a NaN inside an array is still refused."""
    from nmpc_compare.study import ControllerSpec
    prior = {"name": "ekf", "initial_mean": np.array([0.5, 0.5]), "initial_cov": np.diag([0.1, 0.2])}
    spec = ControllerSpec("stochastic-tree", {"estimator": prior, "points_per_axis": np.int64(3),
                                              "spread": (np.float64(2.5),)}, "t")
    plain = ControllerSpec("stochastic-tree", {"estimator": {"name": "ekf", "initial_mean": [0.5, 0.5],
                                                             "initial_cov": [[0.1, 0.0], [0.0, 0.2]]},
                                               "points_per_axis": 3, "spread": (2.5,)}, "t")
    assert dict(spec.settings) == dict(plain.settings) and spec.key == plain.key
    assert type(spec.settings["points_per_axis"]) is int and type(spec.settings["spread"][0]) is float
    with pytest.raises(ValueError, match="NaN or infinity"):
        ControllerSpec("stochastic-tree", {"estimator": {"name": "ekf", "initial_mean": np.array([np.nan, 0.0])}})


def test_gaussian_initial_states_have_the_given_moments_and_are_another_study(tmp_path):
    """GaussianInitial (new-user review L6: initial states could only be uniform): the initial
    states of 4000 runs have its mean and covariance (within 4 standard errors); a study with
    it is another study than the uniform one; its report names it, and re-loading the study
    from its file for the figures restores it (else the identity would not match)."""
    from experiments.robot_wall import make_study
    from nmpc_compare.cli import main
    from nmpc_compare.study import GaussianInitial
    mean, cov = np.array([3.0, 0.1]), np.array([[1.0, 0.06], [0.06, 0.04]])
    g = GaussianInitial(mean, cov)
    study = make_study().replace(initial=g, runs=4000)
    x0 = np.array([run_noise(study, r, 2, 2).x0 for r in range(4000)])
    se_mean = np.sqrt(np.diag(cov) / 4000)
    assert np.all(np.abs(x0.mean(axis=0) - mean) < 4 * se_mean)
    se_cov = np.sqrt((cov ** 2 + np.outer(np.diag(cov), np.diag(cov))) / 4000)    # Gaussian: var of x_i x_j
    assert np.all(np.abs(np.cov(x0.T) - cov) < 4 * se_cov)
    assert study.identity != study.replace(initial=UniformBox(g.low, g.high)).identity
    np.testing.assert_allclose(g.low, mean - 3 * np.sqrt(np.diag(cov)))
    with pytest.raises(ValueError, match="cov"):
        GaussianInitial([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]])            # not positive definite
    with pytest.raises(ValueError, match=r"cov must have shape \(2, 2\)"):
        GaussianInitial([0.0, 0.0], np.eye(3))
    # the registered experiment with Gaussian initial states, run from Python: its report loads
    # "robot-wall" again and gives it the stored initial distribution
    from nmpc_compare.study import run_study, write_report
    out = tmp_path / "out"
    run_study(load_experiment("robot-wall").replace(runs=2, steps=2, horizon=2, controllers=["deterministic"],
                                                    initial=g), out, workers=1)
    write_report(out)
    assert main(["report", str(out)]) == 0
    text = (out / "report.md").read_text()
    assert "initial states Gaussian with mean (3, 0.1) and standard deviations (1, 0.2), correlated" in text
    assert (out / "reward.png").exists() and "not redrawn" not in text and "left out" not in text


def test_an_unknown_experiment_with_a_py_file_of_its_name_here_suggests_the_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(StudyError, match=r"unknown experiment 'tank'; .*\.py file\)$"):
        load_experiment("tank")
    (tmp_path / "tank.py").write_text("study = None\n")
    with pytest.raises(StudyError, match=r"unknown experiment 'tank'; .*; did you mean tank\.py\?$"):
        load_experiment("tank")
