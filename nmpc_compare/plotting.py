"""Plots of rewards and value functions (matplotlib, Agg backend; no display needed).

``plot_reward`` draws the GM part of a ``MixtureFunction`` over a planar region (filled
contours or a surface) or, for a one-dimensional function, as a curve. Dirac components, if
any, have no pointwise value and are marked by their positions. By default the axes are named
x_1 (and x_2) and the plotted region is derived from the function's components
(``default_range``); the robot-wall figure passes its own (x in [-1, 7], alpha in [-1, 1]).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numbers  # noqa: E402

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._validation import check_positive_int, check_real  # noqa: E402
from .mixtures import GaussianMixture, MixtureFunction  # noqa: E402

__all__ = ["plot_reward", "default_range"]

#: How many standard deviations of each Gaussian component the default plotting range covers.
RANGE_STDS = 3.0


def _as_function(function) -> MixtureFunction:
    if isinstance(function, GaussianMixture):
        return function.as_function()
    if not isinstance(function, MixtureFunction):
        raise TypeError(f"function must be a MixtureFunction or GaussianMixture, got {type(function).__name__}")
    return function


def _check_range(value, name: str) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"{name} must be (low, high), got {value!r}")
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (low, high) of numbers, got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise ValueError(f"{name} must be (low, high) with finite low < high, got {value!r}")
    return lo, hi


def default_range(function, axis: int) -> tuple[float, float]:
    """The default plotting range of coordinate ``axis`` of a MixtureFunction (or GaussianMixture):
    from the lowest to the highest of its Gaussian components' means -/+ ``RANGE_STDS`` (3)
    standard deviations along that axis and of its Dirac points, whatever the weights' signs.
    A range of zero width (a single Dirac point) is widened to +-1 around it."""
    g = _as_function(function)
    if isinstance(axis, bool) or not isinstance(axis, (int, np.integer)) or not 0 <= axis < g.dim:
        raise ValueError(f"axis must be an integer in 0 .. {g.dim - 1}, got {axis!r}")
    std = np.sqrt(g.gm_covs[:, axis, axis])
    ends = np.concatenate([g.gm_means[:, axis] - RANGE_STDS * std, g.gm_means[:, axis] + RANGE_STDS * std,
                           g.dm_points[:, axis]])
    lo, hi = float(ends.min()), float(ends.max())
    if hi - lo <= 1e-12 * max(1.0, abs(lo)):
        lo, hi = lo - 1.0, hi + 1.0
    return lo, hi


def plot_reward(function, ax=None, x_range=None, alpha_range=None, *,
                kind: str = "contour", resolution: int = 161, levels: int = 25,
                labels=None, title: str | None = None,
                mark_max: bool = True, wall: float | None = None, value_label: str | None = None):
    """Plot a (signed) mixture function; returns the matplotlib Figure.

    function : MixtureFunction (or GaussianMixture) of dimension 1 or 2.
    ax : an Axes to draw into (for ``kind="surface"`` it must be a 3-D Axes); a new figure if None.
    x_range, alpha_range : (low, high), the plotted range of the first and of the second
        coordinate (the names are the robot's x and alpha; any function's first two
        coordinates); None: ``default_range`` (its components' means +- 3 std and Dirac points).
    kind : ``"contour"`` (filled contours, zero level dashed) or ``"surface"`` (2-D only).
    mark_max : mark the largest value on the plotting grid.
    wall : draw a vertical line at this first coordinate (e.g. the robot's wall: 0.0); None: none.
    labels : the axes' names, one per coordinate (more are ignored); default ("x_1", "x_2").
    value_label : the function value's name (colour bar, z axis, 1-D y axis); default "g(x)".
    title : default "reward" in 1-D, "reward g(x)" in 2-D.

    The robot-wall figure of docs/robot_wall_reward.md is ``plot_reward(g, x_range=(-1, 7),
    alpha_range=(-1, 1), labels=("x (distance to the wall)", "alpha (orientation)"),
    value_label="g(x, alpha)", wall=0.0)``.
    """
    g = _as_function(function)
    if g.dim not in (1, 2):
        raise ValueError(f"plot_reward draws functions of dimension 1 or 2, got {g.dim}")
    if kind not in ("contour", "surface"):
        raise ValueError(f"kind must be 'contour' or 'surface', got {kind!r}")
    if value_label is None:
        value_label = "g(x)"
    if labels is None:
        labels = tuple(f"x_{i + 1}" for i in range(g.dim))
    elif isinstance(labels, str) or len(labels) < g.dim:
        raise ValueError(f"labels must name each of the function's {g.dim} coordinate(s), got {labels!r}")
    check_positive_int(resolution, "resolution", minimum=2)
    if not (isinstance(levels, numbers.Integral) and not isinstance(levels, bool) and levels >= 1) and not (
            hasattr(levels, "__len__") and not isinstance(levels, (str, bytes)) and len(levels) >= 1):
        raise ValueError(f"levels must be a number of contour levels >= 1 or a sequence of levels, got {levels!r}")
    if wall is not None:
        wall = check_real(wall, "wall")
    if ax is not None:
        from matplotlib.axes import Axes
        if not isinstance(ax, Axes):
            raise TypeError(f"ax must be a matplotlib Axes, got {type(ax).__name__}")
        if kind == "surface" and getattr(ax, "name", None) != "3d":
            raise ValueError("ax must be a 3-D Axes (projection='3d') for kind='surface'")
    x_lo, x_hi = _check_range(default_range(g, 0) if x_range is None else x_range, "x_range")
    xs = np.linspace(x_lo, x_hi, resolution)

    if g.dim == 1:
        if ax is None:
            fig, ax = plt.subplots(figsize=(6.0, 3.5))
        values = g.evaluate_gm(xs[:, None])
        ax.plot(xs, values)
        ax.axhline(0.0, color="0.5", lw=0.8, ls="--")
        if g.n_dm:
            ax.plot(g.dm_points[:, 0], np.zeros(g.n_dm), "k|", ms=8, label="Dirac positions")
        if mark_max:
            i = int(np.argmax(values))
            ax.plot(xs[i], values[i], "r*", ms=10)
        ax.set_xlabel(labels[0])
        ax.set_ylabel(value_label)
        ax.set_title(title or "reward")
        return ax.figure

    a_lo, a_hi = _check_range(default_range(g, 1) if alpha_range is None else alpha_range, "alpha_range")
    alphas = np.linspace(a_lo, a_hi, resolution)
    X, A = np.meshgrid(xs, alphas)
    Z = g.evaluate_gm(np.stack([X.ravel(), A.ravel()], axis=-1)).reshape(X.shape)
    if ax is None:
        fig = plt.figure(figsize=(7.0, 4.8))
        ax = fig.add_subplot(projection="3d" if kind == "surface" else None)
    fig = ax.figure
    i, j = np.unravel_index(int(np.argmax(Z)), Z.shape)
    if kind == "surface":
        surf = ax.plot_surface(X, A, Z, cmap="viridis", linewidth=0, antialiased=True, rcount=80, ccount=80)
        fig.colorbar(surf, ax=ax, shrink=0.6, pad=0.1)
        ax.set_zlabel(value_label)
        if mark_max:
            ax.scatter([X[i, j]], [A[i, j]], [Z[i, j]], color="r", marker="*", s=80, depthshade=False)
    else:
        filled = ax.contourf(X, A, Z, levels=levels, cmap="viridis")
        fig.colorbar(filled, ax=ax, label=value_label)
        if Z.min() < 0 < Z.max():
            ax.contour(X, A, Z, levels=[0.0], colors="w", linestyles="--", linewidths=1.0)
        if wall is not None:
            ax.axvline(wall, color="k", lw=1.5)
        if g.n_dm:
            ax.plot(g.dm_points[:, 0], g.dm_points[:, 1], "k.", ms=2, label="Dirac positions")
        if mark_max:
            ax.plot(X[i, j], A[i, j], "r*", ms=12, label=f"max {Z[i, j]:.3f} at ({X[i, j]:.2f}, {A[i, j]:.2f})")
            ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_title(title or "reward g(x)")
    return fig
