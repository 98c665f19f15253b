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

import importlib

#: Public name -> the module that holds it, imported when the name is first used: the modules
#: bring numpy, numba, scipy and CasADi (1-2 s), which the command line need not load to answer
#: ``--help`` or a mistyped argument.
_PUBLIC = {**dict.fromkeys(("DiracMixture", "GaussianMixture", "MixtureFunction", "expectation"), "mixtures"),
           **dict.fromkeys(("Reward", "StageReward", "TimeVariantReward"), "rewards"),
           "System": "systems",
           **dict.fromkeys(("FixedGrid", "HybridTransition", "OnlinePlacement", "Prediction"), "transition"),
           **dict.fromkeys(("Controller", "Decision", "controller_names", "controller_settings", "make_controller",
                            "register_controller"), "interface")}


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(f"{__name__}.{_PUBLIC[name]}"), name)
    elif not name.startswith("__"):
        try:            # a submodule used as an attribute (nmpc_compare.kernels), as before
            value = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))


__all__ = [
    "DiracMixture", "GaussianMixture", "MixtureFunction", "expectation",
    "Reward", "StageReward", "TimeVariantReward", "System",
    "FixedGrid", "HybridTransition", "OnlinePlacement", "Prediction",
    "Controller", "Decision", "controller_names", "controller_settings", "make_controller", "register_controller",
]

__version__ = "0.1.0"
