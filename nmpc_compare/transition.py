"""Hybrid transition densities and closed-form Gaussian-mixture prediction (METHOD.md §3).

The transition density f(x'|x, u) = N(x'; a(x, u), Q(x, u)) is approximated by

    f_u(x'|x) ≈ sum_i omega_i delta(x - mu_i) N(x'; a(mu_i, u), Q(mu_i, u)),

exact in x' and approximate only in the Dirac positions mu_i and quadrature weights omega_i.
Prediction of any density f is then the GM sum_i omega_i f(mu_i) N(x'; a(mu_i, u), Q(mu_i, u)),
renormalised; the lost mass 1 - sum_i omega_i f(mu_i) is reported.

Two placements of the Dirac points:

- ``OnlinePlacement``: n^d points along the principal axes of the current density's
  covariance (default n = 5, L = 25 in 2-D). ``rule="gauss-hermite"`` (default): the tensor
  Gauss-Hermite nodes, omega_i = W_i / N(z_i; 0, I) sqrt(det C), so that for a Gaussian the
  weights are the Gauss-Hermite weights and mean and covariance of a linear map are exact.
  ``rule="grid"``: the paper's plain grid spanning ±c standard deviations, omega_i =
  h^d sqrt(det C) for spacing h; c trades truncation (small c loses the tails and shrinks
  the covariance) against aliasing (large c spaces the points wider than the narrow
  components of a predicted GM). ``rule="moment-matched"``: Gauss-Hermite on the mixture's
  moment-matched Gaussian, which avoids that aliasing when the process noise is much narrower
  than the density, at the cost of the mixture's shape. See docs/hybrid_densities.md, measured.
- ``FixedGrid``: a regular grid over a box, shared by every input, for dynamic programming.
  omega_i = cell volume. ``FixedGrid.aliasing`` measures how far sum_i omega_i N(mu_i; m, C)
  strays from 1 as m moves between grid points (METHOD.md §4): keep the spacing below about
  two kernel standard deviations per axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kernels
from ._validation import as_float_array, check_positive_float, check_positive_int, check_spd, check_time_step
from .mixtures import GaussianMixture
from .systems import System, first_not_finite

_LOG_2PI = math.log(2.0 * math.pi)

__all__ = ["OnlinePlacement", "FixedGrid", "PredictionBatch", "Prediction", "predict_batch", "predict_gaussian",
           "predict_online",
           "HybridTransition"]


PLACEMENT_RULES = ("gauss-hermite", "grid", "moment-matched")
#: The most points a box grid may have (10 million: 160 MB of points in 2-D, before any kernel).
MAX_GRID_POINTS = 10_000_000


def _read_only(arr: np.ndarray) -> np.ndarray:
    arr = np.asarray(arr)
    arr.setflags(write=False)
    return arr


def check_rule(rule, name: str = "rule") -> None:
    """Refuse a placement rule not in PLACEMENT_RULES (``name``: what the caller calls it; the
    controllers' setting is ``placement``)."""
    if not isinstance(rule, str) or rule not in PLACEMENT_RULES:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, PLACEMENT_RULES))}, got {rule!r}")


@dataclass(frozen=True)
class OnlinePlacement:
    """L = n^d Dirac points along the principal axes of the density they are placed on.

    ``rule="gauss-hermite"`` (default): the tensor Gauss-Hermite nodes of n points per axis,
    so that for a single Gaussian the weights omega_i N(mu_i; m, C) are the Gauss-Hermite
    weights and the hybrid prediction integrates polynomials up to degree 2n - 1 exactly
    (mean and covariance of a linear map are exact). ``rule="grid"``: the paper's plain grid of
    n equally spaced points within ±``spread`` standard deviations (its covariance shrinks by
    the grid's truncation, about 1.2 % per axis and step at n = 5, spread = 2.5).
    ``rule="moment-matched"``: the Gauss-Hermite nodes and weights of the mixture's
    moment-matched Gaussian, i.e. each mixture is replaced by one Gaussian before it is
    predicted. It gives up the mixture's shape (several modes) to avoid aliasing: with process
    noise much narrower than the density, a predicted mixture is a comb of narrow components
    that n points per axis sample unevenly, and its spread collapses (docs/hybrid_densities.md,
    "Narrow process noise"); its lost mass is that of a Gaussian (0 for Gauss-Hermite), so the
    lost-mass diagnostic does not see what the collapse costs. ``spread`` is used by the grid only.
    """

    points_per_axis: int = 5
    spread: float = 2.5
    rule: str = "gauss-hermite"

    def __post_init__(self):
        check_positive_int(self.points_per_axis, "points_per_axis")
        check_positive_float(self.spread, "spread")
        check_rule(self.rule)
        if self.rule != "grid" and self.points_per_axis > 100:
            # numpy's Gauss-Hermite weights underflow to NaN from about 400 points
            with np.errstate(all="ignore"):
                w = np.polynomial.hermite_e.hermegauss(self.points_per_axis)[1]
            if not (np.all(np.isfinite(w)) and np.all(w > 0)):
                raise ValueError(f"points_per_axis = {self.points_per_axis} is too many for the {self.rule} rule: "
                                 f"its Gauss-Hermite weights are not all finite and positive (use fewer, or "
                                 f"rule='grid')")

    def n_points(self, dim: int) -> int:
        return self.points_per_axis ** dim

    def unit_rule(self, dim: int):
        """Nodes in standard-normal coordinates z_i (L, d) and log quadrature weights (L,) there.

        log_omega_i is such that exp(log_omega_i) N(z_i; 0, I) is the weight of node i for a
        standard normal; a density with principal-axis map T gets log_omega_i + log|det T|.
        Cached per dim.
        """
        cache = self.__dict__.setdefault("_rule_cache", {})
        if dim not in cache:
            cache[dim] = tuple(_read_only(a) for a in self._make_unit_rule(dim))
        return cache[dim]

    def gaussian_weights(self, dim: int):
        """Normalised weights (L,) and lost mass of the hybrid prediction of a single Gaussian.

        On its own principal-axis nodes, omega_i N(mu_i; m, C) = exp(log_omega_i) N(z_i; 0, I)
        whatever m and C are, so these are fixed numbers of the placement.
        """
        cache = self.__dict__.setdefault("_weight_cache", {})
        if dim not in cache:
            grid, log_omega = self.unit_rule(dim)
            alpha = np.exp(log_omega - 0.5 * np.sum(grid ** 2, axis=1) - 0.5 * dim * _LOG_2PI)
            cache[dim] = (_read_only(alpha / alpha.sum()), 1.0 - float(alpha.sum()))
        return cache[dim]

    def _make_unit_rule(self, dim: int):
        n = self.points_per_axis
        if n == 1:      # one point at the mean: omega N(mean; mean, C) = 1
            return np.zeros((1, dim)), np.full(1, 0.5 * dim * _LOG_2PI)
        if self.rule == "grid":
            axis = np.linspace(-self.spread, self.spread, n)
            log_w = np.full(n, math.log(axis[1] - axis[0]))
        else:
            axis, w = np.polynomial.hermite_e.hermegauss(n)        # for exp(-z^2 / 2)
            log_w = np.log(w / w.sum()) + 0.5 * axis ** 2 + 0.5 * _LOG_2PI
        mesh = np.meshgrid(*([axis] * dim), indexing="ij")
        grid = np.stack(mesh, axis=-1).reshape(-1, dim)
        log_omega = sum(m.ravel() for m in np.meshgrid(*([log_w] * dim), indexing="ij"))
        return grid, np.asarray(log_omega, dtype=float)

    def _transform(self, cov: np.ndarray):
        """Principal-axis map V sqrt(Lambda) (..., d, d) and 0.5 log det C."""
        evals, evecs = np.linalg.eigh(cov)
        evals = np.maximum(evals, 1e-300)
        transform = evecs * np.sqrt(evals)[..., None, :]
        return transform, 0.5 * np.log(evals).sum(axis=-1)

    def place(self, mean: np.ndarray, cov: np.ndarray):
        """Points (..., L, d) and log quadrature weights (..., L) for densities of mean (..., d), cov (..., d, d)."""
        if cov.ndim == 2 or cov.size == cov.shape[-1] ** 2:
            # one density (also as a batch of one, (1, d, d): the tree search's root): the
            # offsets from its mean are cached per covariance (a filter-free belief N(y, R) has
            # the same covariance at every step)
            one = cov.reshape(cov.shape[-2:])
            key = (one.dtype.str, one.shape, one.tobytes())
            last = self.__dict__.get("_last_offsets")
            if last is None or last[0] != key:
                offsets, log_omega = self._offsets(one)
                last = self.__dict__["_last_offsets"] = (key, _read_only(offsets), _read_only(log_omega))
            log_omega = last[2] if cov.ndim == 2 else np.broadcast_to(last[2], cov.shape[:-2] + last[2].shape)
            return mean[..., None, :] + last[1], log_omega
        offsets, log_omega = self._offsets(cov)
        return mean[..., None, :] + offsets, log_omega

    def _offsets(self, cov: np.ndarray):
        """Points relative to the mean (..., L, d) and the log quadrature weights (..., L)."""
        grid, log_omega = self.unit_rule(cov.shape[-1])
        transform, half_logdet = self._transform(cov)
        offsets = np.matmul(grid, np.swapaxes(transform, -1, -2))
        return offsets, log_omega + np.asarray(half_logdet)[..., None]


@dataclass(frozen=True, eq=False)
class FixedGrid:
    """A fixed set of Dirac points mu_i (L, d) with quadrature weights omega_i (L,).

    Build a regular one with ``FixedGrid.box(lower, upper, counts)``.
    """

    points: np.ndarray
    weights: np.ndarray
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None

    def __post_init__(self):
        pts = as_float_array(self.points, "points", ndim=2, allow_empty=True)
        if pts.shape[0] == 0:
            raise ValueError("points of a grid must hold at least one point, got none")
        w = as_float_array(self.weights, "weights", shape=(pts.shape[0],))
        if np.any(w <= 0):
            raise ValueError("weights (quadrature weights) of a grid must be positive")
        n_unique = np.unique(pts, axis=0).shape[0]
        if n_unique < pts.shape[0]:
            raise ValueError(f"points of a grid must be distinct: {pts.shape[0] - n_unique} duplicated "
                             "point(s) would count their mass twice")
        for name, arr in (("points", pts), ("weights", w)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if (self.lower is None) != (self.upper is None):
            raise ValueError("lower and upper (the grid's box) must be given together, or neither")
        if self.lower is not None:
            d = pts.shape[1]
            lower = as_float_array(self.lower, "lower", shape=(d,))
            upper = as_float_array(self.upper, "upper", shape=(d,))
            if np.any(upper <= lower):
                raise ValueError(f"upper must exceed lower on every axis, got lower={lower.tolist()}, "
                                 f"upper={upper.tolist()}")
            for name, arr in (("lower", lower), ("upper", upper)):
                arr.setflags(write=False)
                object.__setattr__(self, name, arr)

    @classmethod
    def box(cls, lower, upper, counts) -> "FixedGrid":
        """Regular grid with ``counts[j]`` points from ``lower[j]`` to ``upper[j]`` (cell-centred weights)."""
        lower = as_float_array(lower, "lower", ndim=1)
        d = lower.shape[0]
        upper = as_float_array(upper, "upper", shape=(d,))
        counts = np.asarray(counts)
        if counts.shape != (d,) or not np.issubdtype(counts.dtype, np.integer) or np.any(counts < 1):
            raise ValueError(f"counts must be {d} positive integer(s), the points per axis, got {counts.tolist()}")
        if np.any(upper <= lower):
            raise ValueError(f"upper must exceed lower on every axis, got lower={lower.tolist()}, upper={upper.tolist()}")
        total = math.prod(int(n) for n in counts)               # Python ints: no int64 overflow
        if total > MAX_GRID_POINTS:
            raise ValueError(f"counts {counts.tolist()} make {total:.3g} grid points, more than MAX_GRID_POINTS = "
                             f"{MAX_GRID_POINTS:.0e} (nmpc_compare.transition); use fewer points per axis or a "
                             f"smaller box")
        axes = [np.linspace(lo, hi, n) if n > 1 else np.array([(lo + hi) / 2])
                for lo, hi, n in zip(lower, upper, counts)]
        spacing = np.array([(hi - lo) / (n - 1) if n > 1 else hi - lo for lo, hi, n in zip(lower, upper, counts)])
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
        return cls(pts, np.full(pts.shape[0], np.prod(spacing)), lower, upper)

    @property
    def dim(self) -> int:
        return self.points.shape[1]

    @property
    def n_points(self) -> int:
        return self.points.shape[0]

    @property
    def spacing(self) -> np.ndarray | None:
        """Spacing per axis of a box grid, else None."""
        if self.lower is None:
            return None
        counts = [np.unique(self.points[:, j]).size for j in range(self.dim)]
        return np.array([(hi - lo) / (n - 1) if n > 1 else hi - lo
                         for lo, hi, n in zip(self.lower, self.upper, counts)])

    @property
    def axes(self) -> tuple | None:
        """The per-axis coordinates of a tensor (box) grid whose points are their 'ij' product, else None."""
        axes = tuple(np.unique(self.points[:, j]) for j in range(self.dim))
        if math.prod(a.size for a in axes) != self.n_points:
            return None
        mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, self.dim)
        return axes if np.array_equal(mesh, self.points) else None

    def mass(self, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """sum_i omega_i N(mu_i; m, C) for Gaussians means (..., d), covs (..., d, d) -> (...,).

        Close to 1 for a Gaussian well inside the grid, 0 for one off it.
        """
        logk = kernels.log_normal_pairwise(self.points, means[..., None, :], covs[..., None, :, :])[..., 0, :]
        return np.exp(kernels.log_weighted_sum_exp(logk, np.log(self.weights), axis=-1))

    def aliasing(self, cov, n_probe: int = 200, margin: float = 4.0,
                 rng: np.random.Generator | None = None) -> float:
        """Largest |sum_i omega_i N(mu_i; m, cov) - 1| over random m in the grid's interior.

        The interior stays ``margin`` standard deviations away from the box edges, so that
        only aliasing (spacing too coarse for the kernel width) shows, not truncation.
        """
        if self.lower is None:
            raise ValueError("aliasing needs a box grid (FixedGrid.box)")
        cov = as_float_array(cov, "cov", shape=(self.dim, self.dim))
        check_spd(cov, "cov")
        n_probe = check_positive_int(n_probe, "n_probe")
        margin = check_positive_float(margin, "margin", strict=False)
        if rng is not None and not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator or None, got {type(rng).__name__}")
        rng = np.random.default_rng(0) if rng is None else rng
        std = np.sqrt(np.diag(cov))
        lo, hi = self.lower + margin * std, self.upper - margin * std
        if np.any(hi <= lo):
            raise ValueError("the grid is too small for this covariance to have an interior")
        probes = rng.uniform(lo, hi, size=(n_probe, self.dim))
        mass = self.mass(probes, np.broadcast_to(cov, (n_probe, self.dim, self.dim)))
        return float(np.max(np.abs(mass - 1.0)))


@dataclass(frozen=True)
class PredictionBatch:
    """Predicted GMs for a batch of densities and every input.

    weights (..., L), means (..., |U|, L, d), covs (..., |U|, L, d, d), lost_mass (...,).
    The weights do not depend on u because the Dirac points are shared by all inputs.
    """

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    lost_mass: np.ndarray


def predict_batch(system: System, w, m, c, points, log_omega, inputs, k: int = 0) -> PredictionBatch:
    """Closed-form hybrid prediction of GM densities w (..., K), m (..., K, d), c (..., K, d, d).

    points (..., L, d) are the Dirac positions and log_omega (..., L) their log quadrature
    weights (points (L, d) and log_omega (L,) for one set of points, as on a FixedGrid); inputs (U, m).
    Only the shape of log_omega is checked: this is the hot path.
    """
    with np.errstate(divide="ignore"):
        log_w = np.log(w)
    log_f = kernels.log_weighted_pairwise(points, m, c, log_w)                      # (..., L)
    log_omega = np.asarray(log_omega)
    if log_omega.shape != points.shape[:-1]:
        raise ValueError(f"log_omega must have the points' shape without their last axis, "
                         f"{points.shape[:-1]}, got {log_omega.shape}")
    log_alpha = log_f + log_omega
    log_mass = kernels.log_weighted_sum_exp(log_alpha, 0.0, axis=-1)
    weights = np.exp(log_alpha - log_mass[..., None])
    means, covs = _propagate(system, points, inputs, k)
    return PredictionBatch(weights, means, covs, 1.0 - np.exp(log_mass))


def _propagate(system: System, points, inputs, k):
    """The Gaussian factors N(a(mu_i, u), Q(mu_i, u)) of points (..., L, d) for every input."""
    pts = points[..., None, :, :]
    us = inputs[:, None, :]
    return system.mean_next(pts, us, k), system.process_cov(pts, us, k)      # (..., |U|, L, d[, d])


def predict_gaussian(system: System, placement: OnlinePlacement, mean, cov, inputs, k: int = 0) -> PredictionBatch:
    """``predict_batch`` for single Gaussians N(mean (..., d), cov (..., d, d)) on their own online grid.

    The weights are the placement's fixed ``gaussian_weights``; only the points move.
    """
    points, _ = placement.place(mean, cov)
    weights, lost = placement.gaussian_weights(mean.shape[-1])
    means, covs = _propagate(system, points, inputs, k)
    batch = mean.shape[:-1]
    if batch:
        weights = np.broadcast_to(weights, batch + weights.shape)
    return PredictionBatch(weights, means, covs, np.full(batch, lost) if batch else np.float64(lost))


def predict_online(system: System, placement: OnlinePlacement, w, m, c, inputs, k: int = 0) -> PredictionBatch:
    """Hybrid prediction of GM densities w (..., K), m (..., K, d), c (..., K, d, d) on their own
    online grids (placed on each density's moments) for every input; with the rule
    "moment-matched", of each density's moment-matched Gaussian."""
    if w.shape[-1] == 1:
        return predict_gaussian(system, placement, m[..., 0, :], c[..., 0, :, :], inputs, k)
    mean, cov = kernels.gm_moments(w, m, c)
    if placement.rule == "moment-matched":
        return predict_gaussian(system, placement, mean, cov, inputs, k)
    points, log_omega = placement.place(mean, cov)
    return predict_batch(system, w, m, c, points, log_omega, inputs, k)


@dataclass(frozen=True)
class Prediction:
    """One predicted density and the probability mass the Dirac points did not capture."""

    density: GaussianMixture
    lost_mass: float


class HybridTransition:
    """Closed-form prediction of Gaussian mixtures through a system's hybrid transition density.

    ``placement``: an ``OnlinePlacement`` (points follow the density) or a ``FixedGrid``.
    """

    def __init__(self, system: System, placement: OnlinePlacement | FixedGrid | None = None):
        if not isinstance(system, System):
            raise TypeError(f"system must be a System, got {type(system).__name__}")
        placement = OnlinePlacement() if placement is None else placement
        if not isinstance(placement, (OnlinePlacement, FixedGrid)):
            raise TypeError("placement must be an OnlinePlacement or a FixedGrid")
        if isinstance(placement, FixedGrid) and placement.dim != system.state_dim:
            raise ValueError(f"grid has dimension {placement.dim} but the system's state has {system.state_dim}")
        self.system = system
        self.placement = placement

    def predict_all(self, density: GaussianMixture, k: int = 0) -> list[Prediction]:
        """Predicted densities for every input of U, in the order of ``system.inputs``.

        ``k``: the time step, a non-negative integer (as ``Controller.step`` requires).
        """
        k = check_time_step(k)
        if not isinstance(density, GaussianMixture):
            raise TypeError(f"density must be a GaussianMixture, got {type(density).__name__}")
        if density.dim != self.system.state_dim:
            raise ValueError(f"density has dimension {density.dim} but the system's state has "
                             f"{self.system.state_dim}")
        w, m, c = density.weights, density.means, density.covs
        if isinstance(self.placement, FixedGrid):
            batch = predict_batch(self.system, w, m, c, self.placement.points, np.log(self.placement.weights),
                                  self.system.inputs, k)
        else:                       # as the controllers predict, whatever the rule
            batch = predict_online(self.system, self.placement, w, m, c, self.system.inputs, k)
        if not np.isfinite(batch.lost_mass) or batch.lost_mass >= 1.0 - 1e-12:
            if isinstance(self.placement, FixedGrid):
                raise ValueError("the density has no mass on the Dirac points (it lies off the grid)")
            raise ValueError("the density has no mass on its own Dirac points: its components lie far apart "
                             "against their widths for the placement's points, which sit on its overall moments; "
                             "use more points per axis, or OnlinePlacement(rule=\"moment-matched\")")
        if not (np.all(np.isfinite(batch.means)) and np.all(np.isfinite(batch.covs))):
            raise FloatingPointError(self._where_not_finite(density, k))
        return [Prediction(GaussianMixture(batch.weights, batch.means[j], batch.covs[j], validate=False),
                           float(batch.lost_mass)) for j in range(self.system.n_inputs)]

    def _where_not_finite(self, density: GaussianMixture, k: int) -> str:
        """The first Dirac point of the prediction (error path) where a(x, u) or Q(x, u) is not finite."""
        if isinstance(self.placement, FixedGrid):
            points = self.placement.points
        else:                                   # placed on the density's moments, as predict_online
            points = self.placement.place(*kernels.gm_moments(density.weights, density.means, density.covs))[0]
        found = first_not_finite(self.system, points, k, (("a(x, u)", self.system.mean_next),
                                                           ("Q(x, u)", self.system.process_cov)))
        if found is None:
            return "the prediction is not finite (a(x, u) and Q(x, u) are finite at its Dirac points)"
        what, value, x, u = found
        return (f"the system's {what} is {value.tolist()} at the Dirac point x = {x.tolist()} (u = {u.tolist()}, "
                f"k = {k}): the density's spread reaches where the model is not defined")

    def predict(self, density: GaussianMixture, u, k: int = 0) -> Prediction:
        """Predicted density for one input value u (a member of U)."""
        return self.predict_all(density, k)[self.system.input_index(u)]
