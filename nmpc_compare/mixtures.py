"""Immutable, array-backed mixtures and the closed-form expectation E_f{g}.

Conventions (component axis first, full covariances):

- ``GaussianMixture``: a density, weights (L,) >= 0 summing to 1, means (L, d), covs (L, d, d).
- ``DiracMixture``: a density, weights (L,) >= 0 summing to 1, points (L, d).
- ``MixtureFunction``: a signed function (reward or value function) made of a GM part and a
  DM part, each with weights of any sign; either part may be empty.

Every operation returns a new object; the arrays are stored read-only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels
from ._validation import as_float_array, check_positive_int, check_real, check_spd

__all__ = ["GaussianMixture", "DiracMixture", "MixtureFunction", "expectation"]

_WEIGHT_SUM_TOL = 1e-8

_NO_COMPONENT = ("a MixtureFunction needs at least one component: a GM part (gm_weights, gm_means, "
                 "gm_covs) or a DM part (dm_weights, dm_points) with one or more entries; dim alone "
                 "is not enough")


def _frozen(arr: np.ndarray) -> np.ndarray:
    """A read-only float copy (a private snapshot: no caller can change it afterwards)."""
    arr = np.array(arr, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


def _check_density_weights(weights: np.ndarray, name: str) -> None:
    if np.any(weights < 0):
        raise ValueError(f"{name} of a density must be non-negative, got min {weights.min():.3g}")
    total = weights.sum()
    if abs(total - 1.0) > _WEIGHT_SUM_TOL:
        raise ValueError(f"{name} of a density must sum to 1, got {total:.12g}")



def _check_points(points, dim: int, name: str) -> np.ndarray:
    pts = as_float_array(points, name)              # text, objects and NaN refused, naming it
    if pts.ndim == 1 and dim is not None:
        pts = pts[None, :] if pts.shape[0] == dim else pts
    if pts.ndim != 2 or pts.shape[1] != dim:
        raise ValueError(f"{name} must have shape (M, {dim}) (or ({dim},) for one point), got {np.shape(points)}")
    return pts


@dataclass(frozen=True, eq=False)
class GaussianMixture:
    """A Gaussian-mixture density sum_i w_i N(x; m_i, C_i).

    weights (L,), means (L, d), covs (L, d, d). The weights must be >= 0 and sum to 1 within
    1e-8 (``|sum - 1| <= 1e-8``; they are stored as given, not renormalised: pass
    ``w / w.sum()`` for weights such as ``[0.3333333] * 3``); every cov must be symmetric positive
    definite. L >= 1 and d >= 1.
    """

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    def __init__(self, weights, means, covs, *, validate: bool = True):
        if validate:
            means = as_float_array(means, "means", ndim=2)
            L, d = means.shape
            weights = as_float_array(weights, "weights", shape=(L,))
            covs = as_float_array(covs, "covs", shape=(L, d, d))
            _check_density_weights(weights, "weights")
            check_spd(covs, "covs")
        object.__setattr__(self, "weights", _frozen(weights))
        object.__setattr__(self, "means", _frozen(means))
        object.__setattr__(self, "covs", _frozen(covs))

    @classmethod
    def _trusted(cls, weights, means, covs) -> "GaussianMixture":
        """For the package's hot paths: arrays that are already private read-only snapshots
        (made by ``_frozen``) are taken as they are, without checks or copies."""
        gm = object.__new__(cls)
        object.__setattr__(gm, "weights", weights)
        object.__setattr__(gm, "means", means)
        object.__setattr__(gm, "covs", covs)
        return gm

    @classmethod
    def gaussian(cls, mean, cov) -> "GaussianMixture":
        """A single Gaussian N(mean, cov) as a one-component mixture."""
        mean = as_float_array(mean, "mean", ndim=1)
        d = mean.shape[0]
        cov = as_float_array(cov, "cov", shape=(d, d))
        check_spd(cov, "cov")
        return cls(np.ones(1), mean[None], cov[None])

    @property
    def dim(self) -> int:
        """d, the dimension of the state (an int)."""
        return self.means.shape[1]

    @property
    def n_components(self) -> int:
        """L, the number of Gaussian components (an int)."""
        return self.weights.shape[0]

    def mean(self) -> np.ndarray:
        """The mixture's mean sum_i w_i m_i, shape (d,)."""
        return kernels.gm_moments(self.weights, self.means, self.covs)[0]

    def cov(self) -> np.ndarray:
        """The mixture's covariance sum_i w_i (C_i + (m_i - mean)(m_i - mean)^T), shape (d, d)."""
        return kernels.gm_moments(self.weights, self.means, self.covs)[1]

    def pdf(self, points) -> np.ndarray:
        """Density at one point (d,) -> (1,), or at a batch of points (M, d) -> (M,)."""
        pts = _check_points(points, self.dim, "points")
        return kernels.gm_pdf(self.weights, self.means, self.covs, pts)

    def logpdf(self, points) -> np.ndarray:
        """Log density at one point (d,) -> (1,), or at a batch (M, d) -> (M,); accurate far in
        the tails (where ``pdf`` underflows to 0, this stays finite, as long as the squared
        Mahalanobis distance is a float: -inf beyond about 1e154 standard deviations)."""
        pts = _check_points(points, self.dim, "points")
        logk = kernels.log_normal_pairwise(pts, self.means, self.covs)
        with np.errstate(divide="ignore"):
            logw = np.log(self.weights)
        return kernels.log_weighted_sum_exp(logk, logw[:, None], axis=0)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n samples (n, d), drawn with the given generator."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        check_positive_int(n, "n")
        idx = rng.choice(self.n_components, size=n, p=self.weights)
        chol = np.linalg.cholesky(self.covs)
        eps = rng.standard_normal((n, self.dim))
        return self.means[idx] + np.einsum("nij,nj->ni", chol[idx], eps)

    def as_function(self, scale: float = 1.0) -> "MixtureFunction":
        """This density times ``scale`` (a finite real number) as a (signed) mixture function."""
        scale = check_real(scale, "scale")
        return MixtureFunction(gm_weights=scale * self.weights, gm_means=self.means, gm_covs=self.covs)


@dataclass(frozen=True, eq=False)
class DiracMixture:
    """A Dirac-mixture density sum_i w_i delta(x - p_i). weights (L,), points (L, d)."""

    weights: np.ndarray
    points: np.ndarray

    def __init__(self, weights, points, *, validate: bool = True):
        if validate:
            points = as_float_array(points, "points", ndim=2)
            weights = as_float_array(weights, "weights", shape=(points.shape[0],))
            _check_density_weights(weights, "weights")
        object.__setattr__(self, "weights", _frozen(weights))
        object.__setattr__(self, "points", _frozen(points))

    @property
    def dim(self) -> int:
        return self.points.shape[1]

    @property
    def n_components(self) -> int:
        return self.weights.shape[0]

    def mean(self) -> np.ndarray:
        return self.weights @ self.points

    def cov(self) -> np.ndarray:
        dev = self.points - self.mean()
        return np.einsum("l,li,lj->ij", self.weights, dev, dev)


@dataclass(frozen=True, eq=False)
class MixtureFunction:
    """A signed function g(x) = sum_j v_j N(x; n_j, D_j) + sum_j u_j delta(x - p_j).

    gm_weights (M,), gm_means (M, d), gm_covs (M, d, d); dm_weights (K,), dm_points (K, d).
    Weights may be negative. Either part may be empty or left out, but not both: at least one
    component is needed. ``dim``, if given, is checked against the parts' columns.
    """

    gm_weights: np.ndarray
    gm_means: np.ndarray
    gm_covs: np.ndarray
    dm_weights: np.ndarray
    dm_points: np.ndarray

    def __init__(self, *, gm_weights=None, gm_means=None, gm_covs=None, dm_weights=None,
                 dm_points=None, dim: int | None = None, validate: bool = True):
        has_gm = gm_weights is not None or gm_means is not None or gm_covs is not None
        has_dm = dm_weights is not None or dm_points is not None
        if validate:
            if dim is not None:
                dim = check_positive_int(dim, "dim")
            if has_gm:
                if gm_weights is None or gm_means is None or gm_covs is None:
                    raise ValueError("a GM part needs gm_weights, gm_means and gm_covs together")
                gm_means = as_float_array(gm_means, "gm_means", ndim=2, allow_empty=True)
                m, dg = gm_means.shape
                gm_weights = as_float_array(gm_weights, "gm_weights", shape=(m,), allow_empty=True)
                gm_covs = as_float_array(gm_covs, "gm_covs", shape=(m, dg, dg), allow_empty=True)
                if m:
                    check_spd(gm_covs, "gm_covs")
                dim = dg if dim is None else dim
                if dg != dim:
                    raise ValueError(f"gm_means must have {dim} columns, the given dim; got {dg}")
            if has_dm:
                if dm_weights is None or dm_points is None:
                    raise ValueError("a DM part needs dm_weights and dm_points together")
                dm_points = as_float_array(dm_points, "dm_points", ndim=2, allow_empty=True)
                k, dd = dm_points.shape
                dm_weights = as_float_array(dm_weights, "dm_weights", shape=(k,), allow_empty=True)
                dim = dd if dim is None else dim
                if dd != dim:
                    match = "matching gm_means" if has_gm else "the given dim"
                    raise ValueError(f"dm_points must have {dim} columns, {match}; got {dd}")
            n_gm = 0 if gm_weights is None else np.size(gm_weights)
            n_dm = 0 if dm_weights is None else np.size(dm_weights)
            if n_gm + n_dm == 0:        # also without any part (then dim is None): dim alone is no function
                raise ValueError(_NO_COMPONENT)
        if dim is None and (has_gm or has_dm):      # (validate=False: trusted arrays, dim from their shape)
            dim = int(np.shape(gm_means if has_gm else dm_points)[1])
        if not has_gm:
            gm_weights, gm_means, gm_covs = np.zeros(0), np.zeros((0, dim)), np.zeros((0, dim, dim))
        if not has_dm:
            dm_weights, dm_points = np.zeros(0), np.zeros((0, dim))
        for key, val in (("gm_weights", gm_weights), ("gm_means", gm_means), ("gm_covs", gm_covs),
                         ("dm_weights", dm_weights), ("dm_points", dm_points)):
            object.__setattr__(self, key, _frozen(val))

    @property
    def dim(self) -> int:
        return self.gm_means.shape[1]

    @property
    def n_gm(self) -> int:
        return self.gm_weights.shape[0]

    @property
    def n_dm(self) -> int:
        return self.dm_weights.shape[0]

    def __add__(self, other: "MixtureFunction") -> "MixtureFunction":
        if not isinstance(other, MixtureFunction):
            return NotImplemented
        if other.dim != self.dim:
            raise ValueError(f"cannot add mixture functions of dimension {self.dim} and {other.dim}")
        return MixtureFunction(
            gm_weights=np.concatenate([self.gm_weights, other.gm_weights]),
            gm_means=np.concatenate([self.gm_means, other.gm_means]),
            gm_covs=np.concatenate([self.gm_covs, other.gm_covs]),
            dm_weights=np.concatenate([self.dm_weights, other.dm_weights]),
            dm_points=np.concatenate([self.dm_points, other.dm_points]),
            dim=self.dim, validate=False)

    def scaled(self, factor: float) -> "MixtureFunction":
        """factor * g, for a finite real number factor."""
        factor = check_real(factor, "factor")
        with np.errstate(over="ignore"):
            big = not (np.all(np.isfinite(factor * self.gm_weights)) and np.all(np.isfinite(factor * self.dm_weights)))
        if big:
            raise ValueError(f"factor {factor:g} makes a weight overflow to infinity")
        return MixtureFunction(gm_weights=factor * self.gm_weights, gm_means=self.gm_means,
                               gm_covs=self.gm_covs, dm_weights=factor * self.dm_weights,
                               dm_points=self.dm_points, dim=self.dim, validate=False)

    def gm_part(self) -> "MixtureFunction":
        return MixtureFunction(gm_weights=self.gm_weights, gm_means=self.gm_means,
                               gm_covs=self.gm_covs, dim=self.dim, validate=False)

    def __call__(self, points) -> np.ndarray:
        """Pointwise value at points (M, d) -> (M,). Only defined without a DM part."""
        if self.n_dm:
            raise ValueError("a mixture function with a Dirac part has no pointwise value; "
                             "use expectation() against a density instead")
        pts = _check_points(points, self.dim, "points")
        return self.evaluate_gm(pts)

    def evaluate_gm(self, points: np.ndarray) -> np.ndarray:
        """Value of the GM part at points (..., M, d) -> (..., M); no validation (hot path)."""
        if self.n_gm == 0:
            return np.zeros(points.shape[:-1])
        evaluator = self.__dict__.get("_evaluator")
        if evaluator is None:       # built once: the factors of the component covariances
            evaluator = kernels.GMEvaluator(self.gm_weights, self.gm_means, self.gm_covs)
            object.__setattr__(self, "_evaluator", evaluator)
        return evaluator(points)

    def _smoothed(self, cov: np.ndarray):
        """Evaluators of E{g(x)} for x ~ N(m, cov) as functions of m, cached per cov."""
        cache = self.__dict__.get("_smoothed_cache")
        if cache is None:
            cache = {}
            object.__setattr__(self, "_smoothed_cache", cache)
        key = np.ascontiguousarray(cov).tobytes()
        hit = cache.get(key)           # one lookup: another thread may clear the cache meanwhile
        if hit is None:
            gm = kernels.GMEvaluator(self.gm_weights, self.gm_means, self.gm_covs + cov) if self.n_gm else None
            dm = kernels.SharedCovarianceKernel(self.dm_points, self.dm_weights[:, None], cov) if self.n_dm else None
            if len(cache) > 64:
                cache.clear()
            hit = cache[key] = (gm, dm)
        return hit

    def expect_under_gm(self, w, m, c) -> np.ndarray:
        """E_f{g} for a batch of GM densities w (..., L), m (..., L, d), c (..., L, d, d) -> (...,).

        No validation: this is the hot path used by the controllers. When every component
        has the same covariance C (a broadcast copy, as with constant process noise), E{g}
        under N(m, C) is the GM smoothed by C evaluated at m, with factors computed once per C.
        """
        q = kernels.shared_cov(c)
        if q is not None:
            gm, dm = self._smoothed(q)
            per = np.zeros(m.shape[:-1]) if gm is None else gm(m)
            if dm is not None:
                per = per + dm(m)[..., 0]
            return np.dot(w, per) if w.ndim == per.ndim == 1 else np.einsum("...l,...l->...", w, per)
        out = kernels.gm_expect_gm(w, m, c, self.gm_weights, self.gm_means, self.gm_covs)
        if self.n_dm:
            out = out + kernels.gm_expect_dm(w, m, c, self.dm_weights, self.dm_points)
        return out


def expectation(density, function) -> float:
    """Closed-form E_f{g} of Section 2 for a density f and a (signed) mixture function g.

    ``density``: GaussianMixture or DiracMixture. ``function``: MixtureFunction, or a
    GaussianMixture/DiracMixture taken as a function with its weights. A Dirac-mixture
    density against a function with a Dirac part is refused (delta times delta).
    """
    if isinstance(function, GaussianMixture):
        function = function.as_function()
    elif isinstance(function, DiracMixture):
        function = MixtureFunction(dm_weights=function.weights, dm_points=function.points)
    if not isinstance(function, MixtureFunction):
        raise TypeError(f"function must be a MixtureFunction, GaussianMixture or DiracMixture, "
                        f"got {type(function).__name__}")
    if not isinstance(density, (GaussianMixture, DiracMixture)):
        raise TypeError(f"density must be a GaussianMixture or DiracMixture, got {type(density).__name__}")
    if density.dim != function.dim:
        raise ValueError(f"density has dimension {density.dim} but function has dimension {function.dim}")
    if isinstance(density, DiracMixture):
        if function.n_dm:
            raise ValueError("the expectation of a Dirac-mixture function under a Dirac-mixture "
                             "density is undefined (delta times delta); use a Gaussian-mixture density")
        return float(density.weights @ function.evaluate_gm(density.points))
    return float(function.expect_under_gm(density.weights, density.means, density.covs))
