"""The paper's stochastic controllers: hybrid-density tree search and dynamic programming.

Importing this package registers them (``stochastic-tree``, ``stochastic-dp``).
"""
