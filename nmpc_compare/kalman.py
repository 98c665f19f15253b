"""Extended and unscented Kalman filters built on filterpy, with the nonlinear model in the prediction.

Both adapters implement the estimator protocol of ``nmpc_compare.estimators``: ``reset(rng)``,
``update(k, y) -> GaussianMixture`` (one component, the filter's N(m, P)) and ``applied(k, u)``,
which predicts from step k to k + 1 with the system's own model:

    EKF:  m' = a_k(m, u),   P' = A P A^T + Q_k(m, u),   A = da_k/dx at (m, u)
    UKF:  sigma points of N(m, P) through a_k(., u), plus Q_k(m, u)

filterpy's ``ExtendedKalmanFilter.predict`` propagates the mean as ``F @ x``; here its
``predict_x`` is replaced by the nonlinear a_k, and F, Q are set to A and Q_k(m, u) before
every prediction. The measurement update uses h_k and H = dh_k/dx (EKF) or the sigma points
through h_k (UKF). Means leave the adapters as (d,) arrays and covariances as (d, d), never as
filterpy's column vectors.

Initialisation at the first update of a run (normally k = 0):

- no prior given and the identity measurement y = x + v: the belief is N(y_0, R) — the
  posterior of an uninformative prior, and the paper's belief at k = 0;
- a prior (``initial_mean``, ``initial_cov``) given: the filter starts from N(initial_mean,
  initial_cov) and performs a measurement update with y_0. A general h(x) needs a prior;
  constructing an estimator for such a system without one raises ``ValueError``.
- ``initial_cov`` alone (identity measurement): N(y_0, initial_cov).

State-dependent process noise enters the UKF as Q_k evaluated at the current mean (the
EKF's choice too), so both filters add the same Q_k(m, u).
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from ._validation import as_float_array, check_positive_float, check_spd, check_time_step
from .estimators import Estimator
from .mixtures import GaussianMixture
from .systems import System

__all__ = ["EKFEstimator", "UKFEstimator"]


def _symmetric(p: np.ndarray) -> np.ndarray:
    return 0.5 * (p + p.T)


class _NonlinearEKF(ExtendedKalmanFilter):
    """filterpy's EKF with ``predict_x`` replaced by the nonlinear model ``fx(x, u)``."""

    def __init__(self, dim_x: int, dim_z: int, fx):
        super().__init__(dim_x, dim_z)
        self._fx = fx

    def predict_x(self, u=0):
        self.x = self._fx(self.x, u)


class _KalmanEstimator(Estimator):
    """Shared bookkeeping: prior, initialisation, the order of update/applied calls."""

    sequential = True

    def __init__(self, system: System, initial_mean=None, initial_cov=None):
        super().__init__(system)
        d = system.state_dim
        if initial_mean is not None and initial_cov is None:
            raise ValueError("initial_mean needs initial_cov as well (the prior N(initial_mean, initial_cov))")
        self._prior_mean = None if initial_mean is None else system.check_state(initial_mean, "initial_mean")
        if initial_cov is not None:
            initial_cov = as_float_array(initial_cov, "initial_cov", shape=(d, d))
            check_spd(initial_cov, "initial_cov")
        self._prior_cov = initial_cov
        if self._prior_mean is None and not system.has_identity_measurement:
            raise ValueError("a system with a general measurement h(x) needs a prior: pass initial_mean "
                             "and initial_cov (the filter then updates the prior with y_0); to a controller, "
                             "as estimator={'name': 'ekf' (or 'ukf'), 'initial_mean': [...], 'initial_cov': [[...]]}")
        self._next_k = None          # step index the next update expects; None: first update of a run
        self._awaiting_input = False

    # subclasses: _set(mean, cov), _get() -> (mean, cov), _measure(k, y), _predict(k, u)

    def reset(self, rng: np.random.Generator | None = None) -> None:
        self._next_k = None
        self._awaiting_input = False
        self._set(np.zeros(self.system.state_dim), np.eye(self.system.state_dim))

    def update(self, k: int, y) -> GaussianMixture:
        k = check_time_step(k)
        y = self.system.check_measurement(y, "y")
        if self._next_k is None:
            if self._prior_mean is None:
                cov = self.system.measurement_noise if self._prior_cov is None else self._prior_cov
                self._set(y.copy(), np.array(cov, dtype=float))
            else:
                self._set(self._prior_mean.copy(), self._prior_cov.copy())
                self._measure(k, y)
        else:
            if self._awaiting_input or k != self._next_k:
                raise RuntimeError(f"{type(self).__name__}: update({k}) out of order; after update(j) call "
                                   f"applied(j, u) before update(j + 1) (expected k = {self._next_k})")
            self._measure(k, y)
        self._check_belief("the measurement update with y_{} = {}", k, y)
        self._next_k = k
        self._awaiting_input = True
        return self.belief()

    def applied(self, k: int, u) -> None:
        if not self._awaiting_input or k != self._next_k:
            raise RuntimeError(f"{type(self).__name__}: applied({k}) without a preceding update({k})")
        u = as_float_array(u, "u", allow_empty=True)       # text and objects refused, naming u
        u = as_float_array(np.atleast_1d(u), "u", shape=(self.system.input_dim,))
        self._predict(k, u)
        self._check_belief("the prediction from step {} with u = {}", k, u)
        self._next_k = k + 1
        self._awaiting_input = False

    def _check_belief(self, after: str, k: int, value: np.ndarray) -> None:
        """FloatingPointError if the filter's mean or covariance is not finite after a step
        (``after``, formatted with k and the measurement or input ``value`` only then): a model
        undefined or not differentiable there (sqrt(max(x, 0)) at x <= 0) would otherwise reach
        filterpy's next step as a NaN covariance and fail deep inside scipy."""
        mean, cov = self._get()
        if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
            after = after.format(k, np.asarray(value).tolist())
            raise FloatingPointError(f"{type(self).__name__}: the belief is not finite after {after} "
                                     f"(mean {np.asarray(mean).reshape(-1).tolist()}); check that the model "
                                     f"is defined around the belief")

    def _check_matrix(self, value, what: str, x, k: int, u=None) -> np.ndarray:
        """``value`` (a model's Jacobian or noise at the mean), FloatingPointError naming it if not finite."""
        value = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(value)):
            at = f"x = {np.asarray(x).reshape(-1).tolist()}" + ("" if u is None else f", u = {u.tolist()}")
            raise FloatingPointError(f"{type(self).__name__}: {what} is {value.tolist()} at the belief's mean "
                                     f"{at} (step {k}); the filter needs a model that is finite and "
                                     f"differentiable there (e.g. sqrt(fmax(x, eps)) rather than sqrt(max(x, 0)))")
        return value

    def belief(self) -> GaussianMixture:
        """The current N(m, P) as a one-component GaussianMixture: mean (1, d), cov (1, d, d)."""
        mean, cov = self._get()
        return GaussianMixture(np.ones(1), np.array(mean, dtype=float).reshape(1, -1),
                               _symmetric(np.asarray(cov, dtype=float))[None], validate=False)


class EKFEstimator(_KalmanEstimator):
    """Extended Kalman filter (filterpy) with the nonlinear prediction m' = a_k(m, u).

    Parameters: ``initial_mean``, ``initial_cov`` — the optional prior (see the module text).
    """

    def __init__(self, system: System, *, initial_mean=None, initial_cov=None):
        super().__init__(system, initial_mean, initial_cov)
        sysm = system
        self._filter = _NonlinearEKF(sysm.state_dim, sysm.measurement_dim, self._fx)
        self._filter.R = np.array(sysm.measurement_noise)
        self._k = 0
        self.reset()

    def _fx(self, x, u):
        return self.system.mean_next(x, u, self._k)

    def _set(self, mean, cov):
        self._filter.x = np.asarray(mean, dtype=float).reshape(-1)
        self._filter.P = np.asarray(cov, dtype=float)

    def _get(self):
        return self._filter.x.reshape(-1), self._filter.P

    def _measure(self, k, y):
        sysm = self.system
        jacobian = lambda x: self._check_matrix(sysm.measurement_jacobian(x, k), "dh/dx", x, k)  # noqa: E731
        self._filter.update(y, HJacobian=jacobian, Hx=lambda x: sysm.measure_mean(x, k))
        self._filter.x = self._filter.x.reshape(-1)

    def _predict(self, k, u):
        f, sysm = self._filter, self.system
        x = f.x.reshape(-1)
        with np.errstate(all="ignore"):          # checked here, not warned about by numpy
            A, Q = sysm.jacobian_x(x, u, k), sysm.process_cov(x, u, k)
        f.F = self._check_matrix(A, "da/dx", x, k, u)
        f.Q = self._check_matrix(Q, "Q(x, u)", x, k, u)
        self._k = k
        f.predict(u)
        f.x = f.x.reshape(-1)
        f.P = _symmetric(f.P)


class UKFEstimator(_KalmanEstimator):
    """Unscented Kalman filter (filterpy, Van der Merwe's scaled sigma points).

    ``alpha``, ``beta``, ``kappa``: the sigma-point parameters (defaults 1, 2, 0: the points sit
    at ±sqrt(d) standard deviations; a small alpha concentrates them near the mean).
    ``initial_mean``, ``initial_cov``: the optional prior (see the module text).
    """

    def __init__(self, system: System, *, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                 initial_mean=None, initial_cov=None):
        super().__init__(system, initial_mean, initial_cov)
        self.alpha = check_positive_float(alpha, "alpha")
        if isinstance(beta, bool) or not isinstance(beta, (int, float, np.integer, np.floating)) \
                or not np.isfinite(beta):
            raise ValueError(f"beta must be a finite number, got {beta!r}")
        d = system.state_dim
        if isinstance(kappa, bool) or not isinstance(kappa, (int, float, np.integer, np.floating)) \
                or not np.isfinite(kappa) or d + kappa <= 0:
            raise ValueError(f"kappa must be a finite number with state_dim + kappa > 0, got {kappa!r}")
        self.beta, self.kappa = float(beta), float(kappa)
        self._points = MerweScaledSigmaPoints(d, alpha=self.alpha, beta=self.beta, kappa=self.kappa)
        self._u = np.zeros(system.input_dim)
        self._k = 0
        self._filter = UnscentedKalmanFilter(d, system.measurement_dim, 1.0, hx=self._hx, fx=self._fx,
                                             points=self._points)
        self._filter.R = np.array(system.measurement_noise)
        self.reset()

    def _fx(self, x, dt):
        return self.system.mean_next(x, self._u, self._k)

    def _hx(self, x):
        return self.system.measure_mean(x, self._k)

    def _set(self, mean, cov):
        f = self._filter
        f.x = np.asarray(mean, dtype=float).reshape(-1)
        f.P = np.asarray(cov, dtype=float)
        # the update uses the sigma points of the current (prior) density
        f.sigmas_f = self._points.sigma_points(f.x, f.P)

    def _get(self):
        return self._filter.x, self._filter.P

    def _measure(self, k, y):
        self._k = k
        self._filter.update(y)
        self._filter.P = _symmetric(self._filter.P)

    def _predict(self, k, u):
        f = self._filter
        self._u, self._k = u, k
        f.Q = self._check_matrix(self.system.process_cov(f.x, u, k), "Q(x, u)", f.x, k, u)
        x, P = f.x.copy(), f.P.copy()
        try:
            with np.errstate(all="ignore"):
                f.predict()
        except (ValueError, np.linalg.LinAlgError):
            # a sigma point where a(x, u) is not finite makes filterpy fail in its next Cholesky
            # (f.sigmas_f then holds the points' images); said here, on the error path only
            bad = ~np.isfinite(f.sigmas_f).all(axis=-1)
            if not bad.any():
                raise
            points = self._points.sigma_points(x, P)
            raise FloatingPointError(f"UKFEstimator: a(x, u) is not finite at the sigma point x = "
                                     f"{points[bad][0].tolist()} of the belief (mean {x.tolist()}; step {k}, "
                                     f"u = {u.tolist()}); the filter needs a model defined around the belief") from None
        f.P = _symmetric(f.P)
        f.sigmas_f = self._points.sigma_points(f.x, f.P)
