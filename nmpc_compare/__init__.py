"""nmpc-compare: stochastic NMPC with hybrid transition densities, and honest comparisons.

Public names are re-exported here; the modules hold:

- ``mixtures``: GaussianMixture, DiracMixture, MixtureFunction, expectation
- ``kernels``: the batched (L, M) Gaussian kernels behind every closed form
- ``systems``: System (defined once with CasADi symbols)
- ``transition``: hybrid transition densities and closed-form prediction
- ``rewards``: StageReward, Reward, TimeVariantReward
- ``interface``: Controller, Decision, the controller registry
- ``estimators`` / ``kalman``: beliefs from measurements
"""

from .mixtures import DiracMixture, GaussianMixture, MixtureFunction, expectation
from .rewards import Reward, StageReward, TimeVariantReward
from .systems import System
from .transition import FixedGrid, HybridTransition, OnlinePlacement, Prediction
from .interface import (Controller, Decision, controller_names, controller_settings, make_controller,
                        register_controller)

__all__ = [
    "DiracMixture", "GaussianMixture", "MixtureFunction", "expectation",
    "Reward", "StageReward", "TimeVariantReward", "System",
    "FixedGrid", "HybridTransition", "OnlinePlacement", "Prediction",
    "Controller", "Decision", "controller_names", "controller_settings", "make_controller", "register_controller",
]

__version__ = "0.1.0"
