"""The report's figures, drawn from a study's stored runs (and, where it can be loaded, its
system, reward and DP value function): PNG files on matplotlib's Agg canvas, no display
needed. ``report.py`` says which it draws and writes the text around them."""

from __future__ import annotations

import numpy as np

from ._text import one_line
from .definition import ControllerSpec, initial_from_description, scoring_reward
from .._files import atomic_write

#: A DP grid with more points than this is drawn as its box, not as dots (they would cover the map).
GRID_DOTS_MAX = 2000
def _figure(ncols=1, nrows=1, size=(7.0, 4.0)):
    from matplotlib.figure import Figure
    fig = Figure(figsize=size, layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _example_run(records: dict, runs: int) -> int | None:
    for r in range(runs):
        if all(recs[r] is not None and recs[r].ok for recs in records.values()):
            return r
    return None


def _colours(labels) -> dict:
    """One colour per controller, the same in every figure (matplotlib's cycle, in report order)."""
    return {label: f"C{i % 10}" for i, label in enumerate(labels)}


def _widths(n: int) -> list:
    """Line widths from 3.2 down to 1.0 in drawing order, so that coinciding trajectories stay
    visible as nested lines instead of the last one hiding the others."""
    return [1.0 + 2.2 * (n - 1 - i) / max(n - 1, 1) for i in range(n)]


#: Characters of a label that a figure shows (a 155-character one collapsed the panels).
FIGURE_LABEL_CHARS = 40


def _short(label: str) -> str:
    """A label as a figure shows it: at most FIGURE_LABEL_CHARS characters (report.md has it whole)."""
    return label if len(label) <= FIGURE_LABEL_CHARS else label[:FIGURE_LABEL_CHARS - 1] + "…"


def _saved(path, fig) -> bool:
    if fig is None:
        return False
    import io
    import warnings
    buffer = io.BytesIO()
    with warnings.catch_warnings():     # a label's emoji: the font has no glyph, and says so per figure
        warnings.filterwarnings("ignore", message=r"Glyph \d+ .*missing from", category=UserWarning)
        fig.savefig(buffer, format="png", dpi=110)
    atomic_write(path, buffer.getvalue())      # a kill mid-way leaves the old figure, not half a new one
    return True


def _integer_ticks():
    from matplotlib.ticker import MaxNLocator
    return MaxNLocator(integer=True)


def _same_runs(records: dict, run: int) -> dict:
    """label -> the other labels whose run ``run`` has the same states and inputs (their lines
    coincide, and nested widths alone hide one under the other at the figure's scale)."""
    recs = {label: r[run] for label, r in records.items()}
    return {a: [b for b, rb in recs.items() if b != a and ra is not None and rb is not None
                and np.array_equal(ra.states, rb.states) and np.array_equal(ra.inputs, rb.inputs)]
            for a, ra in recs.items()}


def _said_same(names: list, records: dict, same: dict, which: str) -> list:
    """The legend's names, the records' first (in their order) with the first earlier label whose
    run is the same, which is drawn under it: "stochastic-dp (same as stochastic-tree)"; the
    lines keep their plain labels."""
    out = list(names)
    order = list(records)
    for i, label in enumerate(order[:len(out)]):
        earlier = [o for o in same[label] if order.index(o) < i]
        if earlier:
            out[i] = f"{out[i]} ({which}same as {_short(earlier[0])})"
    return out


def trajectories_figure(records: dict, run: int, state_names=None, best_states=None, input_names=None):
    """Run ``run``'s true states of every controller over the steps, one panel per state (Fig. 4a),
    then the applied inputs u_k, one panel per input component (held over each step).
    ``best_states`` (T, d): for a time-variant reward, the state of largest g_k^x at each step k
    (``reward_peaks``), drawn dashed: the reference the reward tracks."""
    first = next(iter(records.values()))[run]
    d, m = first.states.shape[1], first.inputs.shape[1]
    fig, axes = _figure(1, d + m, (8.4, 2.6 * d + 1.6 * m))
    colours, widths = _colours(records), _widths(len(records))
    same = _same_runs(records, run)
    for (label, recs), lw in zip(records.items(), widths):
        rec = recs[run]
        k = np.arange(rec.states.shape[0])
        for i in range(d):
            axes[i, 0].plot(k, rec.states[:, i], marker=".", ms=2 + lw, lw=lw, color=colours[label],
                            label=_short(label))
        ku = np.arange(rec.inputs.shape[0] + 1)          # u_k applies from step k to k + 1
        for j in range(m):
            axes[d + j, 0].step(ku, np.append(rec.inputs[:, j], rec.inputs[-1, j]), where="post", lw=lw,
                                color=colours[label], label=_short(label))
    if best_states is not None:      # the reward's schedule: held over each step, as g_k is
        for i in range(d):
            axes[i, 0].plot(np.arange(best_states.shape[0]), best_states[:, i], "k--", lw=1.0,
                            drawstyle="steps-post", label="largest g_k^x")
    for i in range(d):
        axes[i, 0].set_ylabel(state_names[i] if state_names else f"x{i}")
    for j in range(m):
        name = input_names[j] if input_names else ("u" if m == 1 else f"u[{j}]")
        axes[d + j, 0].set_ylabel(f"input {name}")
    for ax in axes[:, 0]:
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(_integer_ticks())          # steps: no 2.5
    axes[-1, 0].set_xlabel("step k")
    axes[0, 0].set_title(f"true states and applied inputs of run {run}")
    handles = axes[0, 0].get_lines()            # in drawing order, records first (a label may begin with _)
    fig.legend(handles, _said_same([h.get_label() for h in handles], records, same, ""),
               loc="outside right upper", fontsize=8)  # off the data
    return fig


def step_reward_figure(records: dict, run: int, time_variant: bool = False):
    """Stage reward per step: run ``run`` (Fig. 4b) and the mean over the runs every controller
    completed (a controller's own completed runs would favour one that fails on the hard ones)
    (``time_variant``: the reward varies with k, and its axis says g_k)."""
    fig, axes = _figure(2, 1, (10.0, 3.8))
    colours, widths = _colours(records), _widths(len(records))
    same = _same_runs(records, run)
    n_runs = max(len(recs) for recs in records.values())
    common = [r for r in range(n_runs) if all(r < len(recs) and recs[r] is not None and recs[r].ok
                                              for recs in records.values())]
    for (label, recs), lw in zip(records.items(), widths):
        rec = recs[run]
        axes[0, 0].plot(np.arange(rec.rewards.size), rec.rewards, marker=".", ms=2 + lw, lw=lw,
                        color=colours[label], label=_short(label))
        if common:
            rewards = np.mean([recs[r].rewards for r in common], axis=0)
            axes[0, 1].plot(np.arange(rewards.size), rewards, lw=lw, color=colours[label], label=_short(label))
    axes[0, 0].set_title(f"reward per step, run {run}")
    if not common:
        axes[0, 1].set_title("no run that every controller completed")
    elif all(sum(1 for r in recs if r is not None and r.ok) == len(common) for recs in records.values()):
        axes[0, 1].set_title("mean reward per step over the runs")
    else:
        axes[0, 1].set_title(f"mean reward per step over the {len(common)} run{'s' if len(common) > 1 else ''} "
                             f"every controller completed")
    for ax in axes[0]:
        ax.xaxis.set_major_locator(_integer_ticks())
        ax.set_xlabel("step k")
        ax.set_ylabel("g_k(x_k, u_k)" if time_variant else "g_0(x_k, u_k)")
        ax.grid(alpha=0.3)
    handles = axes[0, 0].get_lines()
    axes[0, 0].legend(handles, _said_same([h.get_label() for h in handles], records, same, f"run {run} "), fontsize=8)
    return fig


def differences_figure(records: dict, baseline: str, stats):
    """Per-run paired differences to the baseline, each controller's points and box."""
    others = [c.a for c in stats.comparisons]
    colours = _colours(records)
    fig, axes = _figure(1, 1, (7.0, 1.0 + 0.7 * max(1, len(others))))
    ax = axes[0, 0]
    base = records[baseline]
    rng = np.random.default_rng(0)      # jitter only
    data = []
    for i, label in enumerate(others):
        diffs = np.array([a.average_reward - b.average_reward for a, b in zip(records[label], base)
                          if a is not None and b is not None and a.ok and b.ok])
        data.append(diffs)
        if diffs.size:
            ax.scatter(diffs, i + rng.uniform(-0.15, 0.15, diffs.size), s=9, alpha=0.6, color=colours[label])
    nonempty = [i for i, d in enumerate(data) if d.size]
    if nonempty:
        import matplotlib
        horizontal = ({"orientation": "horizontal"} if tuple(map(int, matplotlib.__version__.split(".")[:2])) >= (3, 10)
                      else {"vert": False})
        ax.boxplot([data[i] for i in nonempty], positions=nonempty, widths=0.5, showfliers=False, **horizontal)
        # the mean, which the t-test and the intervals are about (the box shows the median)
        ax.scatter([np.mean(data[i]) for i in nonempty], nonempty, marker="D", s=36, color="w",
                   edgecolors="k", linewidths=1.0, zorder=3, label="mean")
        ax.legend(loc="lower right", fontsize=8)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yticks(range(len(others)), [f"{_short(o)}\nn = {d.size}" for o, d in zip(others, data)])
    ax.set_ylim(-0.6, len(others) - 0.4)
    ax.set_xlabel(f"average step reward minus {baseline}'s, per paired run")
    ax.set_title("paired differences (> 0: better than the baseline)\n"
                 "box: quartiles and median, whiskers to 1.5 IQR; diamond: mean", fontsize=10)
    ax.grid(alpha=0.3, axis="x")
    return fig


def _fig_trajectories(path, records, run, state_names, best_states=None, input_names=None):
    return _saved(path, trajectories_figure(records, run, state_names, best_states, input_names))


def _fig_step_reward(path, records, run, time_variant=False):
    return _saved(path, step_reward_figure(records, run, time_variant))


def _fig_differences(path, records, baseline, stats):
    return _saved(path, differences_figure(records, baseline, stats))


def _plot_region(system, definition):
    """The box the reward and value-function figures show: the system's region, else the
    initial box widened by a quarter of its size on each side."""
    if getattr(system, "region", None) is not None:
        lo, hi = (np.asarray(v, dtype=float) for v in system.region)
    else:
        lo, hi = _initial_box(definition["initial"])
        pad = 0.25 * np.maximum(hi - lo, 1e-6)
        lo, hi = lo - pad, hi + pad
    return lo, hi


def _initial_box(described: dict):
    """(lower, upper) of a stored initial distribution: a box's own, a Gaussian's mean ± 3 std."""
    if "low" in described:
        return np.asarray(described["low"], dtype=float), np.asarray(described["high"], dtype=float)
    initial = initial_from_description(described)
    if initial is None:
        raise ValueError(f"the stored initial distribution {described.get('type')!r} is not one this version knows")
    return np.asarray(initial.low, dtype=float), np.asarray(initial.high, dtype=float)


def _trajectory_box(system, definition, records: dict, run: int):
    """The plotted region (``_plot_region``) widened to run ``run``'s states of every controller:
    where the trajectory figure looks for the state each g_k^x rewards most."""
    lo, hi = _plot_region(system, definition)
    states = [recs[run].states for recs in records.values() if recs[run] is not None]
    if states:
        both = np.concatenate(states)
        lo, hi = np.fmin(lo, np.nanmin(both, axis=0)), np.fmax(hi, np.nanmax(both, axis=0))
    return lo, hi


def _state_names(system) -> list:
    names = list(getattr(system, "state_names", None) or [])
    return names if len(names) == system.state_dim else [f"x{i}" for i in range(system.state_dim)]


def _contour(ax, fn, lo, hi, names, title, n=120, levels=30):
    xs, ys = np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)
    X, Y = np.meshgrid(xs, ys)
    Z = fn(np.stack([X.ravel(), Y.ravel()], axis=-1)).reshape(X.shape)
    cs = ax.contourf(X, Y, Z, levels=levels, cmap="viridis")
    ax.figure.colorbar(cs, ax=ax)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title(title)


def reward_figure(study, definition, records=None, run=None):
    """The stage reward g_0^x over the plotted region (Fig. 3), labelled with the system's state
    names, for two dimensions with run ``run``'s paths of every controller (given ``records``);
    None for more than two state dimensions."""
    system, reward = study.problem
    fn = scoring_reward(reward, 0).state
    if fn.dim > 2:
        return None
    from ..plotting import plot_reward
    fig, axes = _figure(1, 1, (6.5, 4.5))
    lo, hi = _plot_region(system, definition)
    names = _state_names(system)
    ax = axes[0, 0]
    if reward.time_variant and fn.dim == 1:
        _time_variant_reward(ax, reward, study.steps, lo[0], hi[0], names[0])
        if records is not None and run is not None:         # the runs' x_k over it: the tracking
            colours, widths = _colours(records), _widths(len(records))
            for (label, recs), lw in zip(records.items(), widths):
                if recs[run] is not None:
                    x = recs[run].states[:study.steps, 0]
                    ax.plot(np.arange(x.size), x, "-", lw=lw, color=colours[label], label=f"{_short(label)}, run {run}")
            ax.set_ylim(lo[0], hi[0])
            ax.legend(loc="best", fontsize=8)        # (upper right unless the runs pass there)
        return fig
    title = "stage reward g_0^x(x)" + (" at k = 0 (it varies with k)" if reward.time_variant else "")
    plot_reward(fn, ax=ax, x_range=(lo[0], hi[0]), alpha_range=(lo[-1], hi[-1]),
                labels=(names[0], names[-1]), title=title, value_label="g_0^x")
    paths = []
    if fn.dim == 2 and records is not None and run is not None:     # where the runs went on it
        paths = [(label, recs[run].states) for label, recs in records.items() if recs[run] is not None]
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    peaks = reward_peaks(reward, study.steps, lo, hi) if fn.dim == 2 else None
    if peaks is not None:       # what a time-variant reward tracks, over the steps (the map is k = 0's)
        # points, not a line: a reference that jumps would look like a path between its two peaks
        ax.plot(peaks[:, 0], peaks[:, 1], "k.", ms=4, label="largest g_k^x at each k = 0 … T-1")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    _draw_paths(ax, records, run, paths)
    if peaks is not None and not paths:
        ax.legend(loc="best", fontsize=8)
    return fig


def reward_peaks(reward, steps: int, lo, hi, n: int | None = None) -> np.ndarray | None:
    """(T, d): the state of largest g_k^x in the box [lo, hi] at each step k = 0 … T-1, for a
    time-variant reward of one or two state dimensions (else None): the best of a grid (161
    points for d = 1, 81 per axis for d = 2), polished by a bounded local search from there, so
    that the reference is drawn where it is, not on the grid's points."""
    d = reward.dim
    if not reward.time_variant or d > 2:
        return None
    n = n or (161 if d == 1 else 81)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [np.linspace(lo[i], hi[i], n) for i in range(d)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    return np.stack([_polished_peak(reward.stage_at(k).state, pts, lo, hi) for k in range(steps)])


def _polished_peak(g, pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The grid point of ``pts`` where g's GM part is largest, moved to the local maximum near
    it in [lo, hi] (L-BFGS-B; kept on the grid point where the search ends no higher)."""
    from scipy.optimize import minimize
    values = g.evaluate_gm(pts)
    i = int(np.argmax(values))
    found = minimize(lambda x: -float(g.evaluate_gm(x[None])[0]), pts[i], method="L-BFGS-B",
                     bounds=list(zip(lo, hi)))
    return found.x if np.all(np.isfinite(found.x)) and -found.fun > values[i] else pts[i]


def _time_variant_reward(ax, reward, steps: int, lo: float, hi: float, name: str) -> None:
    """A 1-D time-variant reward g_k^x(x) over the study's steps k (x axis) and x, with the
    state of largest reward at each k."""
    ks, xs = np.arange(steps), np.linspace(lo, hi, 161)
    Z = np.stack([reward.stage_at(int(k)).state.evaluate_gm(xs[:, None]) for k in ks], axis=1)   # (x, k)
    cs = ax.pcolormesh(ks, xs, Z, cmap="viridis", shading="nearest")
    ax.figure.colorbar(cs, ax=ax, label="g_k^x")
    ax.plot(ks, xs[np.argmax(Z, axis=0)], "r.", ms=4, label="largest g_k^x at each k")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("step k")
    ax.set_ylabel(name)
    ax.set_title("stage reward g_k^x(x) over the steps")


def _label_zero_level(ax) -> None:
    """Give plot_reward's white dashed zero-level contour (drawn where a signed reward changes
    sign) a legend entry; the legend is grey so that the white line shows in it."""
    from matplotlib.contour import ContourSet
    from matplotlib.lines import Line2D
    zero = [c for c in ax.collections
            if isinstance(c, ContourSet) and not c.filled and np.array_equal(c.levels, [0.0])]
    if not zero:
        return
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Line2D([], [], color="w", ls="--", lw=1.2))
    labels.append("g_0^x = 0")
    legend = ax.legend(handles, labels, loc="best", fontsize=8, handlelength=3.0, framealpha=0.85)
    legend.get_frame().set_facecolor("0.55")


def reward_slice(fn, fixed):
    """The 2-D mixture function x01 -> g(x01, fixed) of a d-D one (d >= 3), in closed form: a
    Gaussian component v N(x; n, D) is v N(fixed; n_b, D_bb) times the Gaussian in x01 with the
    conditional mean n_a + D_ab D_bb^-1 (fixed - n_b) and covariance D_aa - D_ab D_bb^-1 D_ba.
    Dirac components keep their weights, at their points' first two coordinates (projected:
    what the figure marks)."""
    from ..mixtures import MixtureFunction
    fixed = np.asarray(fixed, dtype=float)
    n, D = fn.gm_means, fn.gm_covs
    gain = np.linalg.solve(D[:, 2:, 2:], np.swapaxes(D[:, :2, 2:], 1, 2))             # D_bb^-1 D_ba, (M, d-2, 2)
    off = fixed - n[:, 2:]                                                           # (M, d-2)
    sign, logdet = np.linalg.slogdet(D[:, 2:, 2:])
    quad = np.einsum("mi,mi->m", off, np.linalg.solve(D[:, 2:, 2:], off[..., None])[..., 0])
    scale = np.exp(-0.5 * (quad + logdet + off.shape[1] * np.log(2 * np.pi)))
    means = n[:, :2] + np.einsum("mij,mi->mj", gain, off)
    covs = D[:, :2, :2] - D[:, :2, 2:] @ gain
    covs = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    return MixtureFunction(gm_weights=fn.gm_weights * scale, gm_means=means, gm_covs=covs,
                           dm_weights=fn.dm_weights, dm_points=fn.dm_points[:, :2], dim=2)


def _largest_at(fn, lo, hi, points: int = 200_000) -> tuple:
    """(point (d,), whether by size): where in the box [lo, hi] the Gaussian part of ``fn`` is
    largest, or, if it is nowhere positive (a reward of obstacles only), largest in size; among
    a grid of at most ``points`` (none below 3 per axis) and the components' means in the box."""
    d = fn.dim
    n = int(points ** (1.0 / d))
    candidates = [np.clip(fn.gm_means, lo, hi), (0.5 * (np.asarray(lo) + np.asarray(hi)))[None]]
    if n >= 3:
        axes = [np.linspace(lo[i], hi[i], n) for i in range(d)]
        candidates.append(np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d))
    pts = np.concatenate(candidates)
    values = fn.evaluate_gm(pts)
    if np.max(values) > 0:
        return pts[int(np.argmax(values))], False
    return pts[int(np.argmax(np.abs(values)))], True


def reward_plane_figure(study, definition, records=None, run=None):
    """For three or more state dimensions: g_0^x over the plane of the first two coordinates,
    the others held where g_0^x is largest (``reward_slice``), with run ``run``'s paths of every
    controller in that plane (start: a circle). The region: the plotted one (``_plot_region``),
    widened to the paths and to the reward's positive components' means and Dirac points."""
    from ..plotting import plot_reward
    system, reward = study.problem
    fn = scoring_reward(reward, 0).state
    lo, hi = _plot_region(system, definition)
    names = _state_names(system)
    paths = []
    if records is not None and run is not None:
        paths = [(label, recs[run].states) for label, recs in records.items() if recs[run] is not None]
    # the region widened to the paths and to where the reward pulls (its positive components'
    # means and Dirac points), by a twentieth of the span on each side if it grew
    seen = [states for _, states in paths] + [fn.gm_means[fn.gm_weights > 0], fn.dm_points[fn.dm_weights > 0]]
    both = np.concatenate([lo[None], hi[None]] + [np.asarray(v, dtype=float).reshape(-1, fn.dim) for v in seen])
    wide_lo, wide_hi = np.nanmin(both, axis=0), np.nanmax(both, axis=0)
    pad = 0.05 * (wide_hi - wide_lo)
    lo = np.where(wide_lo < lo, wide_lo - pad, lo)
    hi = np.where(wide_hi > hi, wide_hi + pad, hi)
    peak, by_size = _largest_at(fn, lo, hi)
    fixed = peak[2:]
    at = ", ".join(f"{names[i]} = {v:.3g}" for i, v in zip(range(2, fn.dim), fixed))
    fig, axes = _figure(1, 1, (6.5, 5.0))
    ax = axes[0, 0]
    where = "where |g_0^x| is largest" if by_size else "where it is largest"
    plot_reward(reward_slice(fn, fixed), ax=ax, x_range=(lo[0], hi[0]), alpha_range=(lo[1], hi[1]),
                labels=(names[0], names[1]), value_label="g_0^x",
                title=f"stage reward g_0^x at {at}\n({where}"
                      + ("; at k = 0, it varies with k)" if reward.time_variant else ")"))
    _draw_paths(ax, records, run, paths)
    return fig


def _draw_paths(ax, records, run, paths) -> None:
    """Run ``run``'s paths (label, states (T + 1, d)) in the plane of the first two coordinates,
    one colour per controller as in every figure (start: a circle), and the legend."""
    colours, widths = _colours(records or {}), _widths(len(paths))
    for (label, states), lw in zip(paths, widths):
        ax.plot(states[:, 0], states[:, 1], "-", lw=lw, color=colours[label], label=f"{_short(label)}, run {run}")
        ax.plot(states[0, 0], states[0, 1], "o", ms=5, mfc="none", color=colours[label])
    if paths:
        ax.legend(loc="best", fontsize=8)      # (upper right unless the paths pass there)
    _label_zero_level(ax)          # (rebuilds the legend with a zero-level entry, if there is one)


def _fig_reward(path, study, definition, records=None, run=None):
    if study.problem[1].dim > 2:
        return _saved(path, reward_plane_figure(study, definition, records, run))
    return _saved(path, reward_figure(study, definition, records, run))


def _input_label(system) -> str:
    """The input's name: its one component's, or (a, b) of its components'."""
    names = getattr(system, "input_names", None) or ("u",)
    return names[0] if len(names) == 1 else "(" + ", ".join(names) + ")"


def _input_text(u: np.ndarray) -> str:
    return f"{u[0]:g}" if u.size == 1 else "(" + ", ".join(f"{v:g}" for v in u) + ")"


def _value_function_dp(study, definition):
    """(the study's first DP controller, None), or (None, why there is no value-function figure:
    None when no DP controller takes part, a sentence when one does)."""
    specs = [ControllerSpec(c["name"], c["settings"], c["label"]) for c in definition["controllers"]]
    spec = next((s for s in specs if s.name == "stochastic-dp"), None)
    if spec is None:
        return None, None
    if definition["horizon"] < 2:
        return None, f"J_1 needs a horizon of at least 2, and this study's is {definition['horizon']}"
    d = study.problem[0].state_dim
    if d > 2:          # (before building it: a 3-D DP's offline work is the report's longest part)
        return None, f"the state has {d} dimensions; the figure shows 1 or 2"
    from .closed_loop import _controller
    ctrl = _controller(study, spec)
    if not callable(getattr(ctrl, "state_values", None)):
        return None, f"the DP controller `{spec.label}` has no state_values to draw"
    return ctrl, None


_J1_TITLE = "DP value function J_1(x) = max_u {g_1(x, u) + E[J_2(x') | x, u]}"


def _second_line(when: str) -> str:
    """A title's addition " (plan starting at k = 0)" on a line of its own (the long J_1 title
    ran out of the canvas with it)."""
    return "\n" + when.strip() if when else ""


def value_function_figure(study, definition):
    """The DP controller's J_1 over the plotted region, with its grid, and its stage-0 input for a
    known state, one colour per member of U: for a 1-D state a curve over the state above a
    strip of the input, for 2-D two maps. None without a DP controller, for a horizon < 2 or
    for d > 2."""
    ctrl, _ = _value_function_dp(study, definition)
    return None if ctrl is None else _value_function_drawing(ctrl, definition)


def _value_function_drawing(ctrl, definition):
    """The figure of ``value_function_figure`` for a DP controller ``ctrl`` (d = 1 or 2)."""
    system = ctrl.system
    lo, hi = _plot_region(system, definition)
    names = _state_names(system)
    when = " (plan starting at k = 0)" if system.time_variant or ctrl.reward.time_variant else ""
    draw = _value_function_1d if system.state_dim == 1 else _value_function_2d
    return draw(ctrl, lo, hi, names, when)


def _policy_colours(n_u: int):
    from matplotlib.colors import BoundaryNorm, ListedColormap
    cmap = ListedColormap([_category_colour(i, n_u) for i in range(n_u)])
    return cmap, BoundaryNorm(np.arange(n_u + 1) - 0.5, n_u)


def _value_function_1d(ctrl, lo, hi, names, when):
    """J_1 as a curve over the one state (the DP grid's points as ticks along the axis), and
    below it the stage-0 input as a categorical strip over the same axis."""
    from matplotlib.figure import Figure
    system, n_u, n = ctrl.system, ctrl.system.n_inputs, 400
    fig = Figure(figsize=(7.0, 4.8), layout="constrained")
    ax, strip = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [4, 1]})
    xs = np.linspace(lo[0], hi[0], n)
    ax.plot(xs, np.max(ctrl.state_values(xs[:, None], n=1), axis=1), color="C0", lw=1.6, label="J_1")
    grid = getattr(ctrl, "grid", None)
    if grid is not None:
        g = grid.points[:, 0]
        g = g[(g >= lo[0]) & (g <= hi[0])]
        if g.size <= GRID_DOTS_MAX:
            ax.plot(g, np.zeros_like(g), "|", color="C1", ms=6, transform=ax.get_xaxis_transform(),
                    label=f"DP grid ({grid.points.shape[0]} points)")
    ax.set_ylabel("J_1")
    ax.set_title(_J1_TITLE + _second_line(when), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    edges = np.concatenate([[xs[0]], 0.5 * (xs[1:] + xs[:-1]), [xs[-1]]])
    choice = np.argmax(ctrl.state_values(xs[:, None], n=0), axis=1)
    cmap, norm = _policy_colours(n_u)
    mesh = strip.pcolormesh(edges, [0.0, 1.0], choice[None, :], cmap=cmap, norm=norm, shading="flat",
                            rasterized=True)
    strip.set_yticks([])
    strip.set_xlabel(names[0])
    strip.set_title(f"DP input {_input_label(system)} at stage 0 (state known)" + when, fontsize=10)
    bar = fig.colorbar(mesh, ax=strip, ticks=np.arange(n_u), location="bottom", label=_input_label(system))
    bar.ax.set_xticklabels([_input_text(u) for u in system.inputs])
    return fig


def _value_function_2d(ctrl, lo, hi, names, when):
    """J_1 as a filled contour map (the DP grid as faint dots, or its box for a large grid), and
    the stage-0 input as a categorical map."""
    system = ctrl.system
    fig, axes = _figure(2, 1, (11.0, 4.5))

    def J1(x):
        return np.max(ctrl.state_values(x, n=1), axis=1)

    _contour(axes[0, 0], J1, lo, hi, names, _J1_TITLE + _second_line(when))
    axes[0, 0].title.set_fontsize(10)
    grid = getattr(ctrl, "grid", None)
    if grid is not None:
        pts, count = grid.points, grid.points.shape[0]
        if count <= GRID_DOTS_MAX:
            axes[0, 0].scatter(pts[:, 0], pts[:, 1], s=1.0, c="w", alpha=0.4, linewidths=0,
                               label=f"DP grid ({count} points)")
        else:           # dots would cover the map in stripes: its box instead
            from matplotlib.patches import Rectangle
            (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
            if x0 <= lo[0] and y0 <= lo[1] and x1 >= hi[0] and y1 >= hi[1]:   # its outline: the axes' frame
                axes[0, 0].plot([], [], " ", label=f"DP grid: {count} points over the whole map")
            else:
                axes[0, 0].add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="w", ls="--",
                                               lw=1.6, label=f"DP grid box ({count} points, not marked)"))
        legend = axes[0, 0].legend(loc="upper right", fontsize=8, framealpha=0.6, markerscale=4)
        legend.get_frame().set_facecolor("0.5")       # white marks show on it
    # the policy is categorical: colour by the index of the chosen member of U
    ax, n_u, n = axes[0, 1], system.n_inputs, 160
    xs, ys = np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)
    X, Y = np.meshgrid(xs, ys)
    choice = np.argmax(ctrl.state_values(np.stack([X.ravel(), Y.ravel()], axis=-1), n=0), axis=1).reshape(X.shape)
    cmap, norm = _policy_colours(n_u)
    mesh = ax.pcolormesh(X, Y, choice, cmap=cmap, norm=norm, shading="nearest", rasterized=True)
    bar = fig.colorbar(mesh, ax=ax, ticks=np.arange(n_u), label=_input_label(system))
    bar.ax.set_yticklabels([_input_text(u) for u in system.inputs])
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    title = f"DP input {_input_label(system)} at stage 0 (state known)" + when
    if len(title) > 50:         # long input names: two lines, not into the value panel's title
        title = title.replace(" at stage 0", "\nat stage 0", 1)
    ax.set_title(title, fontsize=10)
    return fig


def _category_colour(i: int, n: int):
    """Colour ``i`` of ``n`` evenly spaced over viridis (the policy's categories)."""
    from matplotlib import colormaps
    return colormaps["viridis"](i / max(n - 1, 1))


#: The longest exception message a note of the report quotes.
NOTE_LIMIT = 300


#: What building or evaluating the DP for the figure can raise for a model it cannot handle
#: (a grid too large, a value-function file that does not fit, non-finite values, no memory).
_EXPECTED_FIGURE_ERRORS = (ValueError, ArithmeticError, MemoryError, OSError)


# ------------------------------------------------------------------------- public
def _draw_value_function(path, study, definition):
    """True when drawn; else None (no DP controller) or the sentence report.md gives for its
    absence. The figure is optional: an error does not fail the report, but is named there, and
    an unexpected kind (a bug, not the model) also warns with its traceback."""
    try:
        ctrl, why = _value_function_dp(study, definition)
        if ctrl is None:
            return why
        return _saved(path, _value_function_drawing(ctrl, definition))
    except _EXPECTED_FIGURE_ERRORS as exc:
        return f"building or evaluating the DP controller for it failed ({one_line(exc, NOTE_LIMIT)})"
    except Exception as exc:
        import traceback
        import warnings
        warnings.warn("value_function.png: drawing it raised an unexpected error:\n" + traceback.format_exc(),
                      RuntimeWarning, stacklevel=2)
        return (f"drawing it raised an unexpected error ({one_line(exc, NOTE_LIMIT)}), a bug in nmpc-compare; "
                "its traceback was given as a RuntimeWarning")


def _draw(jobs, workers: int) -> list:
    """Run the figure jobs (fn, args) -> True (drawn), a falsy value (nothing to draw) or a str
    (why it is left out), in up to ``workers`` processes when > 1."""
    if workers <= 1 or len(jobs) <= 1:
        return [fn(*args) for fn, args in jobs]
    import multiprocessing

    # the same fork server as the study's pool (already running after a study: no re-import),
    # its workers watching this process (a SIGKILL here must not leave them behind either) and
    # started with the signals held (a Ctrl-C while a worker started printed its traceback)
    from ._signals import release_signals
    from .execution import start_pool
    ctx = multiprocessing.get_context("forkserver")
    ex, futures, held = start_pool(ctx, min(workers, len(jobs)),
                                   lambda ex: [ex.submit(fn, *args) for fn, args in jobs])
    with ex:
        release_signals(held)
        done = []
        for (fn, args), f in zip(jobs, futures):
            try:
                done.append(f.result())
            except Exception:   # e.g. a model that does not pickle: draw it here instead
                done.append(fn(*args))
        return done
