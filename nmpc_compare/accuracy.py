"""How accurate is the closed form for *your* study? The tree search's closed-form values of
every input sequence against Monte Carlo of the true noisy system, from the beliefs the study's
runs start from, or those its closed loop holds at a later time k.

For B beliefs (run r = 0 … B-1 of the study) at time k (``time``, default 0), each belief is the
one the scored tree search holds at step k of run r's closed loop: the tree (its settings, its
estimator) run from the run's initial state with the run's process and measurement noise (the
study's common random numbers, as ``run_closed_loop`` uses them) for k steps, then its
estimator's belief after the measurement y_k. At k = 0 that is the belief from run r's first
measurement. Every open-loop sequence of U^N from that belief is scored twice, with the plans
of time k (the rewards and the model of k … k + N):

- **closed form**: ``StochasticTreeSearch.sequence_values`` with the study's settings (the
  hybrid-density prediction, whose quality ``max_abs_lost_mass`` hints at);
- **Monte Carlo**: S samples of the belief (not of the run's true state x_k, which is
  reported as ``state``: the closed form's objective is the expectation over the belief) pushed
  through the true nonlinear system from time k with its process noise, the stage rewards
  averaged; common random numbers across the sequences, so that differences between sequences
  are estimated far better than the values themselves.

What matters for control is whether the approximation changes the decision, and what that
costs: the *regret* of a belief is Monte Carlo's value of its best sequence minus Monte
Carlo's value of the sequence the closed form picks (>= 0 up to sampling error, with a
paired standard error). Picking the best on the same samples biases it up; ``regret_held_out``
picks Monte Carlo's best on one half of the samples and scores it on the other, which biases
it down (that pick is at most as good as the true best): the true regret lies between the two,
up to sampling error. Value errors are also given relative to the spread of the values
between sequences (the scale on which decisions are made).

    nmpc-compare accuracy EXPERIMENT [--beliefs B] [--samples S] [--controller LABEL] [--time K] [--json FILE]
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ._validation import check_positive_int
from .interface import make_controller
from .mixtures import GaussianMixture

__all__ = ["BeliefAccuracy", "AccuracyReport", "ClosedLoopStart", "check_accuracy", "closed_loop_start",
           "monte_carlo_sequence_values"]

@dataclass(frozen=True)
class BeliefAccuracy:
    """One belief: run ``run``'s measurement y_k (p,) at the report's time k, the belief the
    tree's estimator made of it (``belief_mean`` (d,), ``belief_cov`` (d, d): its moments), the
    run's true state x_k (``state``, (d,)) and the input indices the closed loop applied at
    0 … k-1 (``inputs``, empty at k = 0); and the errors of the closed form.

    error_at_choice : closed form - Monte Carlo for the sequence the closed form picks.
    max_abs_error : the largest |closed form - Monte Carlo| over all sequences.
    value_spread : Monte Carlo's best minus worst sequence value (the scale of decisions).
    mc_se : Monte Carlo's standard error of one sequence value (the largest over sequences).
    regret : Monte Carlo's best value - Monte Carlo's value of the closed form's choice, with its
        paired standard error ``regret_se`` (0 when both pick the same sequence); biased up by
        the sampling error of the best.
    regret_held_out : the same with Monte Carlo's best picked on the first half of the samples
        and both scored on the second (biased down; can be < 0), with ``regret_held_out_se``.
    sequence : the closed form's chosen sequence (input indices, N); ``value_closed_form`` and
        ``value_monte_carlo`` its two values.
    """

    run: int
    measurement: tuple
    max_abs_lost_mass: float
    error_at_choice: float
    max_abs_error: float
    value_spread: float
    mc_se: float
    first_input_closed_form: int
    first_input_monte_carlo: int
    regret: float
    regret_se: float
    regret_held_out: float
    regret_held_out_se: float
    state: tuple
    belief_mean: tuple
    belief_cov: tuple
    inputs: tuple
    sequence: tuple
    value_closed_form: float
    value_monte_carlo: float

    @property
    def same_first_input(self) -> bool:
        return self.first_input_closed_form == self.first_input_monte_carlo


@dataclass(frozen=True)
class AccuracyReport:
    """The closed form against Monte Carlo over ``beliefs`` (tuple of BeliefAccuracy): the beliefs
    of the runs' closed loops at time ``time`` (0: from their first measurements), scored on the
    plans that start at that time (``beliefs_from`` says so in words)."""

    experiment: str
    controller: str
    settings: dict
    horizon: int
    samples: int
    seed: int
    beliefs: tuple
    time: int = 0

    @property
    def beliefs_from(self) -> str:
        """Which beliefs were scored, in words (the table's and the JSON's)."""
        runs = "run 0" if len(self.beliefs) == 1 else f"runs 0 … {len(self.beliefs) - 1}"
        if self.time == 0:
            return (f"the first beliefs of {runs}: the estimator of {self.controller!r} after each run's "
                    f"first measurement y_0")
        return (f"the closed loops of {runs} at time k = {self.time}: {self.controller!r} run for "
                f"{self.time} step{'s' if self.time != 1 else ''} from each run's initial state with the "
                f"run's noise, then its estimator's belief after the measurement y_{self.time}")

    @property
    def agreement(self) -> float:
        """Share of beliefs where the closed form and Monte Carlo pick the same first input."""
        return float(np.mean([b.same_first_input for b in self.beliefs]))

    @property
    def significant_regrets(self) -> int:
        """Beliefs whose regret exceeds 2 of its standard errors (a real loss, not sampling)."""
        return int(sum(b.regret > 2 * b.regret_se for b in self.beliefs))

    def summary(self) -> dict:
        """The figures of the printed table, as a dict."""
        col = {f: np.array([getattr(b, f) for b in self.beliefs], dtype=float)
               for f in ("max_abs_lost_mass", "error_at_choice", "max_abs_error", "value_spread", "regret",
                         "regret_held_out")}
        spread = np.maximum(col["value_spread"], 1e-300)
        rel = np.abs(col["error_at_choice"]) / spread
        return {
            "beliefs": len(self.beliefs), "samples": self.samples, "horizon": self.horizon,
            "lost_mass_median": float(np.median(col["max_abs_lost_mass"])),
            "lost_mass_max": float(np.max(col["max_abs_lost_mass"])),
            "abs_error_at_choice_median": float(np.median(np.abs(col["error_at_choice"]))),
            "abs_error_at_choice_max": float(np.max(np.abs(col["error_at_choice"]))),
            "error_over_spread_median": float(np.median(rel)),
            "max_error_over_spread_median": float(np.median(col["max_abs_error"] / spread)),
            "same_first_input": self.agreement,
            "regret_mean": float(np.mean(col["regret"])),
            "regret_max": float(np.max(col["regret"])),
            "regret_held_out_mean": float(np.mean(col["regret_held_out"])),
            "significant_regrets": self.significant_regrets,
        }

    def to_json(self) -> dict:
        return {"experiment": self.experiment, "controller": self.controller, "settings": self.settings,
                "time": self.time, "beliefs_from": self.beliefs_from, "summary": self.summary(),
                "beliefs": [asdict(b) for b in self.beliefs]}

    def to_frame(self):
        """One row per belief (pandas DataFrame)."""
        import pandas as pd
        rows = [{**asdict(b), "same_first_input": b.same_first_input} for b in self.beliefs]
        return pd.DataFrame(rows).set_index("run")

    def table(self) -> str:
        """The per-belief table and the summary, as text."""
        s = self.summary()
        when = f", plans from time k = {self.time}" if self.time else ""
        lines = [f"{self.experiment}: {self.controller} {self.settings or ''} (horizon N = {self.horizon}{when}), "
                 f"closed form against {self.samples} Monte Carlo samples per belief",
                 f"beliefs: {self.beliefs_from}",
                 f"{'run':>4} {'|lost mass|':>11} {'err@choice':>11} {'max |err|':>10} {'spread':>9} "
                 f"{'MC se':>8} {'u0 cf/mc':>9} {'regret':>9} {'± se':>8} {'held out':>9}"]
        for b in self.beliefs:
            lines.append(f"{b.run:>4} {b.max_abs_lost_mass:>11.3f} {b.error_at_choice:>+11.2e} "
                         f"{b.max_abs_error:>10.2e} {b.value_spread:>9.3g} {b.mc_se:>8.1e} "
                         f"{b.first_input_closed_form:>4}/{b.first_input_monte_carlo:<4} {b.regret:>9.2e} "
                         f"{b.regret_se:>8.1e} {b.regret_held_out:>+9.2e}")
        lines += [
            f"largest |lost mass| of a belief's tree: median {s['lost_mass_median']:.3f}, max {s['lost_mass_max']:.3f}",
            f"|closed form - MC| at the chosen sequence: median {s['abs_error_at_choice_median']:.2e}, "
            f"max {s['abs_error_at_choice_max']:.2e} ({100 * s['error_over_spread_median']:.1f} % of the "
            f"spread between sequences, median); over all sequences, the largest error is "
            f"{100 * s['max_error_over_spread_median']:.1f} % of the spread (median)",
            f"same first input as Monte Carlo's best sequence: {100 * s['same_first_input']:.0f} % of "
            f"{s['beliefs']} beliefs (sequences tied within sampling error count as different); regret "
            f"mean {s['regret_mean']:.2e}, max {s['regret_max']:.2e} (against Monte Carlo's own best, so "
            f"biased up by its sampling error; held out: mean {s['regret_held_out_mean']:+.2e}, biased "
            f"down; the true mean lies between); {s['significant_regrets']} beliefs with a regret above 2 "
            f"standard errors",
        ]
        return "\n".join(lines)


def _sampler(system, reward, horizon: int, samples: int, estimator=None):
    """The particle NMPC as the Monte Carlo of the tree search's objective (its returns are it).
    ``estimator``: the tree's, which the sampler is built with but never uses (it is given the
    beliefs): the default one refuses a measurement model h(x) that the tree's EKF handles."""
    from baselines.particle import ParticleTreeSearch
    try:
        return ParticleTreeSearch(system, reward, horizon=horizon, n_particles=samples, estimator=estimator)
    except ValueError as exc:      # a Dirac reward part, or a tree too large for these samples
        raise ValueError(f"samples: the Monte Carlo check cannot score this study: {exc}") from None


def monte_carlo_sequence_values(system, reward, belief: GaussianMixture, horizon: int, k: int,
                                samples: int, rng: np.random.Generator, sampler=None):
    """Monte Carlo of E{g_0^x(x_0) + sum_n [g_n^u(u_n) + g_{n+1}^x(x_{n+1})]} (g_N the terminal
    reward) for every sequence of U^N from x_0 ~ ``belief`` at time k: the objective of the
    tree search, on the true system, with common random numbers across the sequences (the
    particle NMPC's ``particle_returns``, with ``samples`` particles drawn from ``rng``).

    Returns ``(means, totals)``: means (|U|,)*N and, per sequence, the S sample totals
    (|U|^N, S), from which paired differences and their standard errors follow.
    """
    sampler = _sampler(system, reward, horizon, samples) if sampler is None else sampler
    sampler.reset(rng)                     # its particles and noise come from rng
    returns = sampler.particle_returns(k, belief)
    return returns.mean(axis=-1), returns.reshape(-1, samples)


def regrets(totals: np.ndarray, pick: int) -> dict:
    """The regret of choosing sequence ``pick`` from Monte Carlo totals (sequences, S), with
    paired standard errors: against the best sequence on all S samples (``regret``, biased up),
    and against the best on the first half, scored on the second (``regret_held_out``, biased
    down)."""
    def paired(diff):
        return float(diff.mean()), float(diff.std(ddof=1) / math.sqrt(diff.size))

    half = totals.shape[1] // 2
    best = int(np.argmax(totals.mean(axis=1)))
    best_first_half = int(np.argmax(totals[:, :half].mean(axis=1)))
    regret, se = paired(totals[best] - totals[pick])
    held, held_se = paired(totals[best_first_half, half:] - totals[pick, half:])
    return {"regret": regret, "regret_se": se, "regret_held_out": held, "regret_held_out_se": held_se}


def _tree_spec(study, label: str | None):
    if label is not None:
        try:
            spec = study.spec(label)
        except KeyError:
            raise ValueError(f"controller: the study has no controller labelled {label!r}; "
                             f"its controllers: {', '.join(study.labels)}") from None
        if spec.name != "stochastic-tree":
            raise ValueError(f"controller: {label!r} is {spec.name!r}; the check scores the closed form "
                             f"of 'stochastic-tree' (give a label of one, or none for its defaults)")
        return spec.label, dict(spec.settings)
    specs = [s for s in study.controllers if s.name == "stochastic-tree"]
    return ("stochastic-tree", dict(specs[0].settings)) if specs else ("stochastic-tree", {})


@dataclass(frozen=True)
class ClosedLoopStart:
    """Where run ``run``'s closed loop of a controller is at time ``time``: the true state x_k
    (d,), the measurement y_k (p,), the controller's belief after it, and the input indices
    applied at 0 … k-1."""

    run: int
    time: int
    state: np.ndarray
    measurement: np.ndarray
    belief: GaussianMixture
    inputs: tuple


def closed_loop_start(study, ctrl, run: int, time: int, label: str = "the controller") -> ClosedLoopStart:
    """Run ``ctrl`` (built for ``study``'s problem) in run ``run``'s closed loop for ``time``
    steps, as ``run_closed_loop`` does (the run's initial state, process and measurement noise
    and controller seed; BLAS on one thread), then give its estimator the measurement y_time:
    the belief it decides from at step ``time``. ``time`` < study.steps (the run's noise has
    study.steps steps). A step that raises, or a non-finite state, raises ValueError naming the
    run and the step."""
    from .study.definition import run_noise
    from .study.closed_loop import _applied, _one_blas_thread, next_state
    system = ctrl.system
    noise = run_noise(study, run, system.state_dim, system.measurement_dim)
    inputs = []
    with _one_blas_thread():
        ctrl.reset(noise.controller_generator())
        x = noise.x0
        k = 0
        try:
            for k in range(time):
                decision = ctrl.step(k, system.simulate_measurement(x, k, noise.measurement[k]))
                u, idx = _applied(decision, system, k)
                inputs.append(idx)
                x = next_state(system, x, u, k, noise)
            k = time
            y = system.simulate_measurement(x, time, noise.measurement[time])
            belief = ctrl.estimator.update(time, y)
        except Exception as exc:       # a failed run is the study's data; here it has no belief
            raise ValueError(f"time: run {run}'s closed loop of {label} failed at step {k}, so it holds no "
                             f"belief at time {time} ({type(exc).__name__}: {exc})") from None
    return ClosedLoopStart(run=run, time=time, state=np.array(x, dtype=float), measurement=np.array(y, dtype=float),
                           belief=belief, inputs=tuple(inputs))


def check_accuracy(study, *, beliefs: int | None = None, samples: int = 20000, controller: str | None = None,
                   seed: int = 0, time: int = 0, progress=None) -> AccuracyReport:
    """Score the closed form of the study's tree search (``controller``: the label of one of its
    ``stochastic-tree`` controllers; default the first, or the defaults) against Monte Carlo
    from the beliefs of runs 0 … ``beliefs``-1 (default 20, or the study's runs if fewer), with
    ``samples`` samples each.

    ``time``: the time k of the beliefs and of the plans scored (0 … study.steps - 1). Each
    belief is the one that tree holds at step k of the run's closed loop (``closed_loop_start``:
    k steps from the run's initial state with its noise, then the measurement y_k); at k = 0 the
    run's first belief. The plans are those of k … k + N (a reward or system that varies with k).
    ``seed`` seeds the Monte Carlo samples (the beliefs are the study's own). ``progress``: an
    optional callable given each finished BeliefAccuracy.
    """
    from .study.definition import Study
    if not isinstance(study, Study):
        raise TypeError(f"study must be a Study (load_experiment gives one), got {type(study).__name__}")
    beliefs = min(20, study.runs) if beliefs is None else check_positive_int(beliefs, "beliefs")
    samples = check_positive_int(samples, "samples", minimum=4)
    seed = check_positive_int(seed, "seed", minimum=0)
    time = check_positive_int(time, "time", minimum=0)
    if beliefs > study.runs:
        raise ValueError(f"beliefs: the study has {study.runs} runs, whose beliefs are the ones checked; "
                         f"got {beliefs} (give at most {study.runs}, or more runs to the study)")
    if time >= study.steps:
        raise ValueError(f"time: the study's runs have {study.steps} steps (k = 0 … {study.steps - 1}), and the "
                         f"belief at time k needs the run's measurement y_k; got {time} (give at most "
                         f"{study.steps - 1}, or more steps to the study)")
    system, reward = study.problem
    label, settings = _tree_spec(study, controller)
    tree = make_controller("stochastic-tree", system, reward, **{"horizon": study.horizon, **settings})
    horizon = tree.horizon                    # a setting may give the tree its own horizon
    sampler = _sampler(system, reward, horizon, samples, settings.get("estimator"))
    rng = np.random.default_rng(seed)
    rows = []
    for r in range(beliefs):
        start = closed_loop_start(study, tree, r, time, repr(label))
        belief = start.belief
        closed = tree.sequence_values(time, belief)
        lost = tree._max_lost
        mc, totals = monte_carlo_sequence_values(system, reward, belief, horizon, time, samples, rng, sampler)
        pick, best = int(np.argmax(closed)), int(np.argmax(mc))
        shape = closed.shape
        rows.append(BeliefAccuracy(
            run=r, measurement=tuple(float(v) for v in start.measurement), max_abs_lost_mass=float(lost),
            error_at_choice=float(closed.flat[pick] - mc.flat[pick]),
            max_abs_error=float(np.max(np.abs(closed - mc))),
            value_spread=float(np.max(mc) - np.min(mc)),
            mc_se=float(np.max(totals.std(axis=1, ddof=1)) / math.sqrt(samples)),
            first_input_closed_form=int(np.unravel_index(pick, shape)[0]),
            first_input_monte_carlo=int(np.unravel_index(best, shape)[0]),
            **regrets(totals, pick),
            state=tuple(float(v) for v in start.state),
            belief_mean=tuple(float(v) for v in belief.mean()),
            belief_cov=tuple(tuple(float(v) for v in row) for row in belief.cov()),
            inputs=start.inputs, sequence=tuple(int(i) for i in np.unravel_index(pick, shape)),
            value_closed_form=float(closed.flat[pick]), value_monte_carlo=float(mc.flat[pick])))
        if progress is not None:
            progress(rows[-1])
    return AccuracyReport(experiment=study.experiment, controller=label, settings=settings, horizon=horizon,
                          samples=samples, seed=seed, beliefs=tuple(rows), time=time)
