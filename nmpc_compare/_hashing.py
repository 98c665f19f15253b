"""Rounding before hashing: fingerprints of models and rewards that last-bit differences
between machines do not change, and that tell apart numbers of any size."""

from __future__ import annotations

import numpy as np

#: Significant bits kept (about 12 decimal digits).
SIGNIFICANT_BITS = 40


def significant(a) -> np.ndarray:
    """``a`` (any shape) rounded to SIGNIFICANT_BITS significant bits, -0.0 as 0.0. Rounding to
    decimals instead makes every number below half the last decimal 0: a model in SI units,
    its variances near 1e-13, would hash as noise-free."""
    m, e = np.frexp(np.asarray(a, dtype=float))
    scale = 2.0 ** SIGNIFICANT_BITS
    return np.ldexp(np.round(m * scale) / scale, e) + 0.0
