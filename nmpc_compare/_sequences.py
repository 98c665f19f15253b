"""Enumeration of input sequences over U^N, as index arrays."""

from __future__ import annotations

import numpy as np

__all__ = ["all_sequences"]


def all_sequences(n_inputs: int, horizon: int) -> np.ndarray:
    """Every index sequence in U^N as (n_inputs**horizon, horizon), first input slowest-varying.

    Row r is the base-|U| digits of r, so the rows of one first input are contiguous and
    level n of a tree search corresponds to the prefixes of length n in the same order.
    """
    grids = np.meshgrid(*([np.arange(n_inputs)] * horizon), indexing="ij")
    return np.stack(grids, axis=-1).reshape(-1, horizon)
