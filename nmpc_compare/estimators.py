"""State estimators: turn measurements into the belief a controller plans from.

Every estimator has ``reset(rng)`` (new run), ``update(k, y) -> GaussianMixture`` (the belief
at step k after measurement y_k) and ``applied(k, u)`` (the input applied at step k, so that
a filter can predict to k + 1). The extended and unscented Kalman filters built on filterpy
live in ``nmpc_compare.kalman``.
"""

from __future__ import annotations

import abc

import numpy as np

from .mixtures import GaussianMixture, _frozen
from .systems import System

__all__ = ["Estimator", "MeasurementBelief"]


class Estimator(abc.ABC):
    """Base of the pluggable state estimators.

    ``sequential``: whether the belief carries information from one step to the next (a
    filter); a controller then refuses a step k other than the previous one + 1 within a run.
    A memoryless estimator's controller may be asked for any k, e.g. to map its decisions."""

    sequential = False

    def __init__(self, system: System):
        if not isinstance(system, System):
            raise TypeError(f"system must be a System, got {type(system).__name__}")
        self.system = system

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Forget everything from the previous run."""

    @abc.abstractmethod
    def update(self, k: int, y: np.ndarray) -> GaussianMixture:
        """The belief at step k after measurement y (p,)."""

    def applied(self, k: int, u: np.ndarray) -> None:
        """The input u (m,) was applied at step k."""


class MeasurementBelief(Estimator):
    """The paper's belief N(y_k, R): the measurement with its noise, no memory.

    Needs the identity measurement y = x + v.
    """

    def __init__(self, system: System):
        super().__init__(system)
        if not system.has_identity_measurement:
            raise ValueError("MeasurementBelief needs the identity measurement y = x + v; "
                             "use an EKF or UKF estimator for a general h(x) (in a study: the setting "
                             "estimator={'name': 'ekf', 'initial_mean': [...], 'initial_cov': [[...]]})")
        self._cov = _frozen(np.array(system.measurement_noise, dtype=float)[None])   # shared, read-only
        self._one = _frozen(np.ones(1))

    def update(self, k: int, y: np.ndarray) -> GaussianMixture:
        y = self.system.check_measurement(y, "y")      # (a float (p,) array in a few comparisons)
        return GaussianMixture._trusted(self._one, _frozen(np.array(y, dtype=float)[None]), self._cov)
