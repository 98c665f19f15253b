"""The paper's stochastic controllers: hybrid-density tree search and dynamic programming.

Importing this package registers them (``stochastic-tree``, ``stochastic-dp``).
"""

from .tree_search import StochasticTreeSearch  # noqa: F401
from .dp import DynamicProgrammingController, ValueFunction, build_value_function, default_grid  # noqa: F401
