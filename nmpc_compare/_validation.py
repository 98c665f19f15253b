"""Input validation shared by every public constructor.

Each helper names the argument it checks and states what was expected, so that bad
input is refused before any computation with a readable ``ValueError``/``TypeError``.
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = [
    "as_float_array",
    "check_finite",
    "check_spd",
    "check_positive_int",
    "check_positive_float",
    "check_real",
    "check_time_step",
    "check_index",
]


def as_float_array(value, name: str, *, ndim: int | None = None, shape: tuple | None = None,
                   allow_empty: bool = False, finite: bool = True) -> np.ndarray:
    """Convert ``value`` to a finite float64 array, checking its rank and shape.

    ``shape`` may contain ``None`` for a free axis; ``finite=False`` lets NaN and infinity
    through (for the caller to say what they mean there).
    """
    if isinstance(value, (str, bytes)) or value is None:
        raise TypeError(f"{name} must be an array of numbers, got {type(value).__name__}")
    if isinstance(value, (np.ndarray, np.generic)) and value.dtype.kind == "c":     # numpy would drop the imaginary part
        raise TypeError(f"{name} must be an array of real numbers, got complex ones ({value.dtype})")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be an array of numbers ({exc})") from None
    if not (isinstance(value, np.ndarray) and value.dtype.kind in "iuf"):
        kind = _kind(value)
        if kind == "b":              # numpy reads True as 1.0: a mask passed where numbers belong
            raise TypeError(f"{name} must be an array of numbers, got booleans")
        if kind == "text":
            raise TypeError(f"{name} must be an array of numbers, got text")    # numpy reads "1.0" as 1.0
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {arr.shape}")
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not allow_empty and arr.size == 0:
        raise ValueError(f"{name} must not be empty, got shape {arr.shape}")
    if finite:
        check_finite(arr, name)
    return arr


def _kind(value) -> str:
    """numpy's dtype kind of a nested sequence or array (convertible to floats), or "text" if it
    holds a str or bytes entry: numpy gives such a one a text dtype, unless it also holds
    objects (then each is looked at)."""
    kind = value.dtype.kind if isinstance(value, np.ndarray) else np.asarray(value).dtype.kind
    if kind in "US":
        return "text"
    if kind == "O" and any(isinstance(v, (str, bytes)) for v in np.asarray(value, dtype=object).reshape(-1)):
        return "text"
    return kind


def check_finite(arr: np.ndarray, name: str) -> None:
    """Refuse NaN and infinity."""
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got NaN or inf")


def _which(name: str, index: tuple) -> str:
    """``name`` of one matrix of a stack: "covs[1]" ("covs[1, 0]" for two leading axes)."""
    return f"{name}[{', '.join(map(str, index))}]"


def check_spd(covs: np.ndarray, name: str, *, rtol: float = 1e-9) -> None:
    """Refuse covariances (..., d, d) that are not symmetric positive definite.

    For a stack of matrices the message names the first bad one by its index (and, when it is
    not positive definite, its smallest eigenvalue): "covs must be positive definite; covs[1]
    is not (smallest eigenvalue -1)".
    """
    if covs.ndim < 2 or covs.shape[-1] != covs.shape[-2]:
        raise ValueError(f"{name} must be square matrices (..., d, d), got shape {covs.shape}")
    # relative to each matrix's own size only: an absolute slack (1e-15 until a review) let a
    # covariance in SI units (1e-14) be 9 % asymmetric, and the kernels read one triangle
    scale = np.maximum(np.abs(covs).max(axis=(-1, -2), keepdims=True), 1e-300)
    gap = np.abs(covs - np.swapaxes(covs, -1, -2))
    symmetric = np.all(gap <= rtol * scale, axis=(-1, -2))
    if not np.all(symmetric):
        if covs.ndim == 2:
            raise ValueError(f"{name} must be symmetric (largest |C - C^T| {gap.max():.3g})")
        bad = np.unravel_index(int(np.argmin(symmetric)), symmetric.shape)
        raise ValueError(f"{name} must be symmetric; {_which(name, bad)} is not "
                         f"(largest |C - C^T| {gap[bad].max():.3g})")
    try:
        np.linalg.cholesky(covs)
    except np.linalg.LinAlgError:
        pass
    else:
        return
    # only on failure: find the first matrix Cholesky refuses (one at a time) and its eigenvalue
    for index in np.ndindex(covs.shape[:-2]):
        try:
            np.linalg.cholesky(covs[index])
        except np.linalg.LinAlgError:
            smallest = np.linalg.eigvalsh(covs[index])[0]
            if covs.ndim == 2:
                raise ValueError(f"{name} must be positive definite (smallest eigenvalue {smallest:.3g})") from None
            raise ValueError(f"{name} must be positive definite; {_which(name, index)} is not "
                             f"(smallest eigenvalue {smallest:.3g})") from None
    raise ValueError(f"{name} must be positive definite")      # pragma: no cover - batched != one by one


def check_positive_int(value, name: str, *, minimum: int = 1) -> int:
    """Refuse anything but an integer >= ``minimum`` (bools included)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")
    return int(value)


def check_time_step(k) -> int:
    """``k`` as an int if it is a time step (a non-negative integer: an int, a numpy integer or a
    0-d array of one), else ValueError naming it (a time-variant model would be evaluated at
    k = NaN or 1.5 without complaint). Bools are refused."""
    if type(k) is int and k >= 0:            # the common case, in hot paths
        return k
    return check_index(k, "k", "a non-negative integer time step")


def check_index(value, name: str, what: str) -> int:
    """``value`` as an int if it is a non-negative integer (an int, a numpy integer or a 0-d
    integer array; no bool), else ValueError "``name`` must be ``what``, got ..."."""
    if (isinstance(value, (int, np.integer)) and not isinstance(value, bool)) or (
            isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iu"):
        if value >= 0:
            return int(value)
    raise ValueError(f"{name} must be {what}, got {value!r}")


def _real(value, name: str) -> float:
    """``value`` as a float if it is a real number (no bool, no string), else TypeError."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    return float(value)


def check_real(value, name: str) -> float:
    """Refuse anything but a finite real number (bools and strings included)."""
    value = _real(value, name)
    if not np.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value}")
    return value


def check_positive_float(value, name: str, *, strict: bool = True) -> float:
    """Refuse a non-finite, negative (or, if ``strict``, zero) number."""
    value = _real(value, name)
    if not np.isfinite(value) or value < 0 or (strict and value == 0):
        raise ValueError(f"{name} must be a {'positive' if strict else 'non-negative'} finite number, got {value}")
    return value


_GAUSSIAN_MIXTURE = []      # the class, once imported (mixtures imports this module)


def check_belief(belief, state_dim: int, name: str = "belief") -> None:
    """Refuse a belief that is not a GaussianMixture over the system's d-dimensional state."""
    if not _GAUSSIAN_MIXTURE:
        from .mixtures import GaussianMixture
        _GAUSSIAN_MIXTURE.append(GaussianMixture)
    if not isinstance(belief, _GAUSSIAN_MIXTURE[0]):
        raise TypeError(f"{name} must be a GaussianMixture, got {type(belief).__name__}")
    if belief.dim != state_dim:
        raise ValueError(f"{name} is a density over {belief.dim} dimension(s), but the system's state has "
                         f"{state_dim}")
