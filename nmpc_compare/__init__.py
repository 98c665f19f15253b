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

from ._lazy import lazy_names

#: Public name -> the module that holds it, imported when the name is first used: the modules
#: bring numpy, numba, scipy and CasADi (1-2 s), which the command line need not load to answer
#: ``--help`` or a mistyped argument.
_PUBLIC = {**dict.fromkeys(("DiracMixture", "GaussianMixture", "MixtureFunction", "expectation"), "mixtures"),
           **dict.fromkeys(("Reward", "StageReward", "TimeVariantReward"), "rewards"),
           "System": "systems",
           **dict.fromkeys(("FixedGrid", "HybridTransition", "OnlinePlacement", "Prediction"), "transition"),
           **dict.fromkeys(("Controller", "Decision", "controller_names", "controller_settings", "make_controller",
                            "register_controller"), "interface")}
__getattr__, __dir__ = lazy_names(__name__, _PUBLIC, globals(), submodules=True)   # (and submodules, as before)

__all__ = [
    "DiracMixture", "GaussianMixture", "MixtureFunction", "expectation",
    "Reward", "StageReward", "TimeVariantReward", "System",
    "FixedGrid", "HybridTransition", "OnlinePlacement", "Prediction",
    "Controller", "Decision", "controller_names", "controller_settings", "make_controller", "register_controller",
]

__version__ = "0.1.0"
