"""The closed-form accuracy check (`nmpc-compare accuracy`): its Monte Carlo against exact
Gaussian values, its two evaluation paths against each other, and what it tells apart."""

import itertools
import json

import numpy as np
import pytest
from scipy import stats

from nmpc_compare import MixtureFunction, Reward, StageReward, System
from nmpc_compare.accuracy import check_accuracy, monte_carlo_sequence_values
from nmpc_compare.cli import main
from nmpc_compare.mixtures import GaussianMixture
from nmpc_compare.study import Study, UniformBox, load_experiment
from tests.hybrid_reference import reference_robot_lost_mass

Q, P0 = 0.3, 0.5
INPUTS = [-1.0, 0.0, 1.0]
G = dict(w=[1.0, -0.4], mu=[1.0, -1.0], var=[0.8, 0.3])
TABLE = [-0.05, 0.0, -0.02]
TERMINAL = dict(w=[2.0], mu=[0.5], var=[1.5])


def line():
    return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=INPUTS, process_noise=[[Q]],
                  measurement_noise=[[P0]], region=([-6.0], [6.0]))


def line_reward():
    stage = StageReward(MixtureFunction(gm_weights=G["w"], gm_means=[[m] for m in G["mu"]],
                                        gm_covs=[[[v]] for v in G["var"]]), input_table=TABLE)
    terminal = MixtureFunction(gm_weights=TERMINAL["w"], gm_means=[[m] for m in TERMINAL["mu"]],
                               gm_covs=[[[v]] for v in TERMINAL["var"]])
    return Reward(stage, terminal=terminal)


def expected_gm(g, mean, var):
    """E{sum_j w_j N(x; mu_j, v_j)} for x ~ N(mean, var), by hand (scipy)."""
    return sum(w * stats.norm(mu, np.sqrt(v + var)).pdf(mean) for w, mu, v in zip(g["w"], g["mu"], g["var"]))


def test_the_monte_carlo_equals_the_exact_values_of_a_linear_gaussian_system():
    system, reward, N = line(), line_reward(), 3
    m0 = 0.4
    belief = GaussianMixture.gaussian([m0], [[P0]])
    mc, totals = monte_carlo_sequence_values(system, reward, belief, N, 0, 200_000, np.random.default_rng(1))
    assert mc.shape == (3, 3, 3) and totals.shape == (27, 200_000)
    se = totals.std(axis=1).reshape(mc.shape) / np.sqrt(200_000)
    for seq in itertools.product(range(3), repeat=N):
        mean, var = m0, P0
        exact = expected_gm(G, mean, var)
        for n, i in enumerate(seq):
            mean, var = mean + INPUTS[i], var + Q
            exact += TABLE[i] + expected_gm(TERMINAL if n == N - 1 else G, mean, var)
        assert abs(mc[seq] - exact) < 4.5 * se[seq], (seq, mc[seq], exact, se[seq])


def test_the_check_separates_a_good_placement_from_a_single_point():
    rw = load_experiment("robot-wall")
    good = check_accuracy(rw, beliefs=4, samples=20000)
    one = check_accuracy(rw.replace(controllers=["deterministic", ("stochastic-tree", {"points_per_axis": 1})]),
                         beliefs=4, samples=20000)
    assert good.settings == {} and one.settings == {"points_per_axis": 1}
    g, o = good.summary(), one.summary()
    # the default placement is within a few hundredths of Monte Carlo (docs: 0.4 % relative), the
    # single point (the belief's spread ignored) far from it, well beyond sampling error
    assert g["abs_error_at_choice_max"] < 0.05 and good.agreement == 1.0
    assert o["abs_error_at_choice_median"] > 5 * g["abs_error_at_choice_median"]
    assert all(abs(b.error_at_choice) > 4 * b.mc_se for b in one.beliefs)
    # the lost mass of each belief is the largest |1 - sum_i omega_i f(mu_i)| over its tree,
    # recomputed by the plain-loop reference of METHOD.md from the belief N(y, R)
    for report, n in ((good, 5), (one, 1)):
        want = [reference_robot_lost_mass(b.measurement, rw.horizon, n=n) for b in report.beliefs]
        assert [b.max_abs_lost_mass for b in report.beliefs] == pytest.approx(want, rel=1e-9, abs=1e-12)
        assert report.summary()["lost_mass_median"] == pytest.approx(np.median(want), rel=1e-9, abs=1e-12)
        assert report.summary()["lost_mass_max"] == pytest.approx(np.max(want), rel=1e-9, abs=1e-12)
    # the beliefs are the study's own: run r's first measurement
    from nmpc_compare.study import run_noise
    noise = run_noise(rw, 2, 2, 2)
    y = rw.problem[0].simulate_measurement(noise.x0, 0, noise.measurement[0])
    assert good.beliefs[2].measurement == tuple(y)


def _dirac_study(q):
    """The line with a Dirac terminal reward (g_0 needs pointwise values in any study)."""
    def system():
        return System(dynamics=lambda x, u: x + u, state_dim=1, inputs=INPUTS, process_noise=[[q]],
                      measurement_noise=[[P0]], region=([-6.0], [6.0]))

    def reward():
        return Reward(line_reward().stage(0), terminal=MixtureFunction(dm_weights=[1.0, -0.5], dm_points=[[0.0], [1.5]]))
    return Study(experiment="d", system=system, reward=reward, initial=UniformBox([-1.0], [1.0]),
                 controllers=["deterministic", "stochastic-tree"], baseline="deterministic", runs=4, steps=2,
                 seed=0, horizon=2)


def test_a_dirac_reward_is_scored_and_narrow_noise_against_the_belief_shows():
    """Dirac parts are scored by the particle Monte Carlo's conditional expectation. With process
    noise comparable to the belief (Q = 0.3, R = 0.5) the closed form is close; with Q = 0.002
    the tree's five points per axis integrate a Gaussian 16 times narrower than the belief, and
    the check must show it (a reviewer's 3-D study had had no diagnostic for this)."""
    wide = check_accuracy(_dirac_study(0.3), beliefs=4, samples=20000)
    assert wide.agreement == 1.0 and wide.summary()["error_over_spread_median"] < 0.1
    narrow = check_accuracy(_dirac_study(0.002), beliefs=4, samples=20000)
    assert all(b.max_abs_error > 10 * b.mc_se for b in narrow.beliefs)
    assert narrow.significant_regrets >= 2 and narrow.summary()["lost_mass_median"] > 1.0
    # the largest error over all sequences, against the spread between them (median over beliefs)
    assert narrow.summary()["max_error_over_spread_median"] > 0.5 > 0.1 > wide.summary()["max_error_over_spread_median"]


def test_a_controller_that_is_not_a_tree_search_or_a_bad_count_is_refused():
    with pytest.raises(ValueError, match="'deterministic' is 'deterministic'"):
        check_accuracy(load_experiment("robot-wall"), controller="deterministic")
    with pytest.raises(ValueError, match="no controller labelled 'tree-9'"):
        check_accuracy(load_experiment("robot-wall"), controller="tree-9")
    with pytest.raises(ValueError, match="beliefs: the study has 2 runs"):
        check_accuracy(load_experiment("robot-wall").replace(runs=2), beliefs=3)
    # by default 20, or as many as the study has runs
    assert len(check_accuracy(_dirac_study(0.3), samples=200).beliefs) == 4


def test_the_command_prints_the_table_and_writes_strict_json(tmp_path, capsys):
    out = tmp_path / "acc.json"
    assert main(["accuracy", "robot-wall", "--beliefs", "2", "--samples", "2000", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "closed form against 2000 Monte Carlo samples per belief" in printed
    assert "same first input as Monte Carlo's best sequence" in printed
    data = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(c))
    assert data["summary"]["beliefs"] == 2 and len(data["beliefs"]) == 2
    assert main(["accuracy", "robot-wall", "--samples", "0"]) == 2
    assert main(["accuracy", "robot-wall", "--controller", "particle"]) == 2
    assert "the check scores the closed form of 'stochastic-tree'" in capsys.readouterr().err


def test_the_held_out_regret_removes_the_upward_bias_of_picking_the_best_on_the_same_samples():
    from nmpc_compare.accuracy import regrets

    rng = np.random.default_rng(3)
    # eight sequences of equal true value: the true regret of any pick is 0
    tied = [regrets(rng.normal(0.0, 1.0, (8, 400)), pick=0) for _ in range(400)]
    full = np.array([r["regret"] for r in tied])
    held = np.array([r["regret_held_out"] for r in tied])
    # picking the best of eight noisy means on the same samples: E = E{max of 8 normals} * sd of
    # a mean (1.42 / 20) minus nothing, far above zero; held out it is zero up to sampling error
    assert abs(full.mean() - 1.4236 / 20) < 0.1 / 20
    assert abs(held.mean()) < 3 * held.std(ddof=1) / np.sqrt(held.size)
    # a clear best, 0.5 above the pick: both estimate 0.5, with the standard errors they state
    means = np.array([0.0, 0.5, 0.1, -0.2])[:, None]
    one = [regrets(means + rng.normal(0.0, 1.0, (4, 2000)), pick=0) for _ in range(200)]
    for key in ("regret", "regret_held_out"):
        values = np.array([r[key] for r in one])
        assert abs(values.mean() - 0.5) < 3 * values.std(ddof=1) / np.sqrt(values.size)
        stated = np.mean([r[key + "_se"] for r in one])
        assert 0.85 < stated / values.std(ddof=1) < 1.15


def _observed_position_study():
    """A cart (position, velocity) measured in position only, y = x_1 + v: the trees use an
    EKF from a prior, as a system with a measurement model must."""
    import casadi as ca

    def system():
        return System(dynamics=lambda x, u: ca.vertcat(x[0] + 0.5 * x[1], 0.9 * x[1] + u), state_dim=2,
                      inputs=[-0.5, 0.0, 0.5], process_noise=np.diag([0.05, 0.05]),
                      measurement=lambda x: [x[0]], measurement_noise=[[0.2]])

    def reward():
        return Reward(MixtureFunction(gm_weights=[1.0], gm_means=[[1.5, 0.0]], gm_covs=[np.diag([0.8, 0.8])]))
    prior = {"name": "ekf", "initial_mean": [0.0, 0.0], "initial_cov": [[0.3, 0.0], [0.0, 0.3]]}
    return Study(experiment="cart", system=system, reward=reward, initial=UniformBox([-1.0, -0.5], [1.0, 0.5]),
                 controllers=[("deterministic", {"estimator": prior}), ("stochastic-tree", {"estimator": prior})],
                 baseline="deterministic", runs=3, steps=2, seed=0, horizon=2), prior


def test_a_study_with_a_measurement_model_is_scored_from_its_ekf_beliefs():
    """New-user review M2: the check built its Monte Carlo sampler with the default estimator,
    which refuses a measurement model h(x), and so refused every such study (blaming
    `samples`) though its trees use an EKF. The measurements scored are the study's first ones
    (computed here by hand), and the Monte Carlo from the trees' beliefs agrees with the
    closed form."""
    from nmpc_compare.study import run_noise
    study, _ = _observed_position_study()
    report = check_accuracy(study, samples=20000)
    H, R = np.array([[1.0, 0.0]]), np.array([[0.2]])
    for row in report.beliefs:
        noise = run_noise(study, row.run, 2, 1)
        y = H @ noise.x0 + np.linalg.cholesky(R) @ noise.measurement[0]
        assert row.measurement == pytest.approx(tuple(y), rel=1e-12)
        assert abs(row.error_at_choice) < 5 * row.mc_se + 1e-3
    assert report.agreement == 1.0
