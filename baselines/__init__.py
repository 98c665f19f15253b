"""Baselines the paper's controllers are compared with.

Importing this package registers them: ``deterministic`` (noise-free tree search), and, as
they land, ``ekf-ipopt``, ``ekf-bonmin`` (EKF-linearised NMPC with CasADi) and ``particle``.
"""

from . import deterministic  # noqa: F401
from . import ekf_nmpc  # noqa: F401
from . import particle  # noqa: F401

#: Marks this package as nmpc-compare's own (interface.builtin_package checks it).
NMPC_COMPARE_BUILTIN = True
