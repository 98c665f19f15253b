"""Baselines the paper's controllers are compared with.

Importing this package registers them: ``deterministic`` (noise-free tree search), and, as
they land, ``ekf-ipopt``, ``ekf-bonmin`` (EKF-linearised NMPC with CasADi) and ``particle``.
"""

#: Marks this package as nmpc-compare's own (interface.builtin_package checks it); set before
#: the imports, so that a module that looks it up while it is imported finds it.
NMPC_COMPARE_BUILTIN = True

from . import deterministic  # noqa: E402,F401
from . import ekf_nmpc  # noqa: E402,F401
from . import particle  # noqa: E402,F401
