"""`nmpc-compare accuracy --time K`: the beliefs the tree search holds at step K of each run's
closed loop, and the closed form and Monte Carlo from them with the plans of time K.

The reference is an exact Kalman filter written out here, on a linear-Gaussian system whose
dynamics drift with k (so that a plan of time K differs from one of time 0): the belief the
check scores at K must be that filter's after the run's K measurements and the K inputs the
loop applied, and the values of the chosen sequence the exact expectation under that belief."""

import itertools
import json

import numpy as np
import pytest
from scipy import stats

from nmpc_compare import MixtureFunction, Reward, StageReward, System
from nmpc_compare.accuracy import check_accuracy, monte_carlo_sequence_values
from nmpc_compare.cli import main
from nmpc_compare.mixtures import GaussianMixture
from nmpc_compare.study import Study, UniformBox, load_experiment, run_noise
from nmpc_compare.study.closed_loop import run_closed_loop

F = np.array([[1.0, 0.5], [0.0, 0.9]])
B = np.array([0.0, 1.0])
DRIFT = 0.15                               # a_k(x, u) = F x + B u + [0, DRIFT k]
Q = np.diag([0.05, 0.05])
H, R = np.array([[1.0, 0.0]]), np.array([[0.2]])
INPUTS = [-0.5, 0.0, 0.5]
TABLE = [-0.02, 0.0, -0.03]
PRIOR = {"name": "ekf", "initial_mean": [0.0, 0.0], "initial_cov": [[0.3, 0.0], [0.0, 0.3]]}
STAGE = dict(w=[1.0, -0.3], m=[[1.0, 0.5], [-0.5, 0.0]], c=[np.diag([1.0, 0.5]), np.diag([0.3, 0.4])])
TERMINAL = dict(w=[2.0], m=[[1.0, 0.0]], c=[np.diag([1.0, 0.6])])
N, STEPS, K = 2, 6, 4


def drift(k):
    return np.array([0.0, DRIFT * k])


def cart():
    import casadi as ca
    return System(dynamics=lambda x, u, k: ca.vertcat(x[0] + 0.5 * x[1], 0.9 * x[1] + u + DRIFT * k), state_dim=2,
                  inputs=INPUTS, process_noise=Q, measurement=lambda x: [x[0]], measurement_noise=R,
                  time_variant=True)


def gm(g):
    return MixtureFunction(gm_weights=g["w"], gm_means=g["m"], gm_covs=g["c"])


def cart_reward():
    return Reward(StageReward(gm(STAGE), input_table=TABLE), terminal=gm(TERMINAL))


def cart_study(**changes):
    base = dict(experiment="drifting-cart", system=cart, reward=cart_reward, initial=UniformBox([-1.0, -0.5], [1.0, 0.5]),
                controllers=["deterministic", ("stochastic-tree", {"estimator": PRIOR})], baseline="deterministic",
                runs=3, steps=STEPS, seed=3, horizon=N)
    base.update(changes)
    return Study(**base)


def kalman_closed_loop(study, run, inputs, upto):
    """By hand: run ``run``'s true states and measurements under the given input indices, and the
    exact Kalman filter from PRIOR over them; (x_upto, y_upto, mean, cov) after the update at ``upto``."""
    noise = run_noise(study, run, 2, 1)
    x = noise.x0
    m, P = np.array(PRIOR["initial_mean"]), np.array(PRIOR["initial_cov"])
    for k in range(upto + 1):
        y = H @ x + np.sqrt(R[0, 0]) * noise.measurement[k]
        S = H @ P @ H.T + R
        G = P @ H.T / S[0, 0]
        m, P = m + G @ (y - H @ m), P - G @ S @ G.T
        if k == upto:
            return x, y, m, P
        u = INPUTS[inputs[k]]
        x = F @ x + B * u + drift(k) + np.linalg.cholesky(Q) @ noise.process[k]
        m, P = F @ m + B * u + drift(k), F @ P @ F.T + Q


def exact_value(k, m, P, seq):
    """E{g^x(x_0) + sum_n [g^u(u_n) + g_{n+1}(x_{n+1})]} from x_0 ~ N(m, P) at time k, by hand:
    the Kalman prediction with the drift of k + n, and E N(x; n, D) = N(m; n, P + D)."""
    def expect(g, m, P):
        return sum(w * stats.multivariate_normal(mu, P + c).pdf(m) for w, mu, c in zip(g["w"], g["m"], g["c"]))
    value = expect(STAGE, m, P)
    for n, i in enumerate(seq):
        m, P = F @ m + B * INPUTS[i] + drift(k + n), F @ P @ F.T + Q
        value += TABLE[i] + expect(TERMINAL if n == N - 1 else STAGE, m, P)
    return value


@pytest.fixture(scope="module")
def at_k():
    return check_accuracy(cart_study(), samples=20000, time=K)


def test_the_belief_at_k_is_the_exact_kalman_filter_of_the_runs_closed_loop(at_k):
    study = cart_study()
    assert at_k.time == K and len(at_k.beliefs) == 3
    for row in at_k.beliefs:
        # the inputs are those the tree applied in the study's own closed loop of that run
        rec = run_closed_loop(study.replace(steps=K + 1), "stochastic-tree", row.run)
        assert rec.status == "ok" and row.inputs == tuple(rec.input_indices[:K])
        x, y, m, P = kalman_closed_loop(study, row.run, row.inputs, K)
        np.testing.assert_allclose(row.state, x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(row.measurement, y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(row.belief_mean, m, rtol=0, atol=1e-10)
        np.testing.assert_allclose(row.belief_cov, P, rtol=0, atol=1e-10)
        # ... and not the belief of time 0 (the filter's first update)
        _, _, m0, P0 = kalman_closed_loop(study, row.run, row.inputs, 0)
        assert np.max(np.abs(np.subtract(row.belief_mean, m0))) > 0.2
        assert np.max(np.abs(np.subtract(row.belief_cov, P0))) > 0.01


def test_the_closed_form_and_monte_carlo_at_k_are_the_exact_values_of_the_plans_of_k(at_k):
    study, off = cart_study(), []
    for row in at_k.beliefs:
        _, _, m, P = kalman_closed_loop(study, row.run, row.inputs, K)
        exact = {seq: exact_value(K, m, P, seq) for seq in itertools.product(range(3), repeat=N)}
        want = exact[row.sequence]
        # the closed form's choice is the exact best, and both its values are the exact one
        assert row.sequence == max(exact, key=exact.get)
        assert abs(row.value_closed_form - want) < 2e-3
        assert abs(row.value_monte_carlo - want) < 4.5 * row.mc_se
        # which tells apart the plans of time 0 from the same belief, and a Monte Carlo of the
        # true state x_K instead of the belief
        for wrong in (exact_value(0, m, P, row.sequence), exact_value(K, np.asarray(row.state), 0 * P, row.sequence)):
            assert abs(wrong - want) > 10 * row.mc_se + 2e-3
        _, _, m0, P0 = kalman_closed_loop(study, row.run, row.inputs, 0)
        off.append((abs(exact_value(K, m0, P0, row.sequence) - want) - 2e-3) / row.mc_se)
    # and, in some run, the belief of time 0 (test above: it is never the belief at K)
    assert max(off) > 10


def test_time_zero_scores_the_first_beliefs_as_before():
    """At K = 0 the check is what it was before --time took beliefs from the closed loop: the
    belief from run r's first measurement, and closed form and Monte Carlo from it drawn in run
    order from one generator of the seed — computed here from the pieces, bit for bit."""
    from nmpc_compare.interface import make_controller
    from nmpc_compare.accuracy import _sampler
    rw = load_experiment("robot-wall").replace(runs=3)
    report = check_accuracy(rw, samples=2000, seed=7)
    system, reward = rw.problem
    tree = make_controller("stochastic-tree", system, reward, horizon=rw.horizon)
    sampler, rng = _sampler(system, reward, rw.horizon, 2000), np.random.default_rng(7)
    R_ = np.asarray(system.measurement_noise)
    for r, row in enumerate(report.beliefs):
        noise = run_noise(rw, r, 2, 2)
        y = noise.x0 + np.linalg.cholesky(R_) @ noise.measurement[0]
        belief = GaussianMixture.gaussian(y, R_)
        closed = tree.sequence_values(0, belief)
        mc, totals = monte_carlo_sequence_values(system, reward, belief, rw.horizon, 0, 2000, rng, sampler)
        pick = int(np.argmax(closed))
        assert row.measurement == pytest.approx(tuple(y), rel=1e-15, abs=1e-15)
        assert row.state == tuple(noise.x0) and row.inputs == ()
        assert row.error_at_choice == closed.flat[pick] - mc.flat[pick]
        assert row.max_abs_error == np.max(np.abs(closed - mc))
        assert row.value_spread == np.max(mc) - np.min(mc)
        assert row.first_input_closed_form == np.unravel_index(pick, closed.shape)[0]
        assert row.first_input_monte_carlo == np.unravel_index(int(np.argmax(mc)), mc.shape)[0]
    assert report.to_json()["beliefs_from"].startswith("the first beliefs of runs 0 … 2")
    assert "beliefs: the first beliefs of runs 0 … 2" in report.table()


def test_the_command_says_which_beliefs_and_refuses_a_bad_time(tmp_path, capsys):
    at0, at5 = tmp_path / "t0.json", tmp_path / "t5.json"
    common = ["accuracy", "robot-wall", "--beliefs", "2", "--samples", "400"]
    assert main(common + ["--json", str(at0)]) == 0
    assert main(common + ["--time", "5", "--json", str(at5)]) == 0
    printed = capsys.readouterr().out
    assert "beliefs: the first beliefs of runs 0 … 1" in printed
    assert ("horizon N = 4, plans from time k = 5" in printed and "beliefs: the closed loops of runs 0 … 1 at time "
            "k = 5: 'stochastic-tree' run for 5 steps from each run's initial state" in printed)
    d0, d5 = (json.loads(p.read_text()) for p in (at0, at5))
    assert d0["time"] == 0 and d5["time"] == 5 and "at time k = 5" in d5["beliefs_from"]
    for b0, b5 in zip(d0["beliefs"], d5["beliefs"]):
        assert len(b0["inputs"]) == 0 and len(b5["inputs"]) == 5
        assert np.max(np.abs(np.subtract(b0["state"], b5["state"]))) > 0.1
        assert np.max(np.abs(np.subtract(b0["measurement"], b5["measurement"]))) > 0.1
    for bad, says in ((["--time", "40"], "nmpc-compare: error: time: the study's runs have 40 steps (k = 0 … 39)"),
                      (["--time", "-1"], "argument --time: expected a non-negative integer, got -1"),
                      (["--time", "1.5"], "argument --time: expected a non-negative integer, got '1.5'")):
        assert main(common + bad) == 2
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1, err


def test_a_bad_time_is_refused_from_python():
    study = cart_study()
    with pytest.raises(ValueError, match=r"time: the study's runs have 6 steps \(k = 0 … 5\).*got 6 \(give at most 5"):
        check_accuracy(study, samples=100, time=STEPS)
    with pytest.raises(TypeError, match="time must be an integer >= 0, got 1.5"):
        check_accuracy(study, samples=100, time=1.5)
    with pytest.raises(ValueError, match="time must be an integer >= 0, got -1"):
        check_accuracy(study, samples=100, time=-1)
    # the last step's beliefs are allowed
    assert check_accuracy(study, beliefs=1, samples=100, time=STEPS - 1).beliefs[0].inputs.__len__() == STEPS - 1


class JitteredMeasurement:
    """N(y_k + 0.01 e_k, R) with e_k drawn from the controller's generator: a belief that shows
    which seed the closed loop gives the controller."""

    def __init__(self, system):
        self.system, self.R = system, np.asarray(system.measurement_noise)

    def reset(self, rng):
        self.rng = rng

    def update(self, k, y):
        return GaussianMixture.gaussian(y + 0.01 * self.rng.standard_normal(y.shape[0]), self.R)

    def applied(self, k, u):
        pass


def test_the_closed_loop_gives_the_controller_the_runs_own_seed_and_noise():
    """closed_loop_start resets the controller with run r's controller seed (as run_closed_loop
    does) and steps it on run r's measurements: replayed here with the system's own simulation."""
    from nmpc_compare.accuracy import closed_loop_start
    from nmpc_compare.interface import make_controller
    rw = load_experiment("robot-wall").replace(runs=2, steps=5)
    system, reward = rw.problem
    tree = make_controller("stochastic-tree", system, reward, horizon=2, estimator=JitteredMeasurement(system))
    start = closed_loop_start(rw, tree, 1, 3)
    noise = run_noise(rw, 1, 2, 2)
    rng, x = np.random.default_rng(noise.controller_seed), noise.x0
    for k in range(3):
        rng.standard_normal(2)                    # the jitter of the belief at k
        x = system.simulate_step(x, system.inputs[start.inputs[k]], k, noise.process[k])
    y = system.simulate_measurement(x, 3, noise.measurement[3])
    np.testing.assert_array_equal(start.state, x)
    np.testing.assert_array_equal(start.measurement, y)
    np.testing.assert_allclose(start.belief.mean(), y + 0.01 * rng.standard_normal(2), rtol=0, atol=1e-15)
    assert start.run == 1 and start.time == 3 and len(start.inputs) == 3


def test_a_closed_loop_that_fails_before_the_time_is_refused_naming_the_run_and_step():
    from nmpc_compare.accuracy import closed_loop_start
    from nmpc_compare.interface import make_controller

    class FailsAtTwo(JitteredMeasurement):
        def update(self, k, y):
            if k == 2:
                raise FloatingPointError("the filter diverged")
            return super().update(k, y)
    rw = load_experiment("robot-wall").replace(runs=2, steps=5)
    system, reward = rw.problem
    tree = make_controller("stochastic-tree", system, reward, horizon=2, estimator=FailsAtTwo(system))
    assert len(closed_loop_start(rw, tree, 0, 1).inputs) == 1
    with pytest.raises(ValueError, match=r"^time: run 1's closed loop of 'tree' failed at step 2, so it holds no "
                                         r"belief at time 3 \(FloatingPointError: the filter diverged\)$"):
        closed_loop_start(rw, tree, 1, 3, "'tree'")
