"""Batched Gaussian kernels: the arithmetic behind every closed-form expression.

All functions take plain arrays with arbitrary leading batch axes and broadcast them;
nothing here validates (the mixture classes do). Shapes: points ``(..., M, d)``,
means ``(..., L, d)``, covariances ``(..., L, d, d)``; pairwise results are ``(..., L, M)``.

Kernels are computed in the log domain through Cholesky factors; signed weighted sums
are taken after shifting by the largest log kernel, so that a sum of tiny kernels keeps
its relative precision instead of underflowing to zero.
"""

from __future__ import annotations

import numpy as np

from . import _compiled

__all__ = [
    "log_normal",
    "log_normal_pairwise",
    "log_normal_product_pairwise",
    "signed_weighted_sum_exp",
    "log_weighted_sum_exp",
    "log_weighted_pairwise",
    "gm_pdf",
    "gm_expect_gm",
    "gm_expect_dm",
    "gm_moments",
    "blocks",
    "shared_cov",
    "SharedCovarianceKernel",
    "SeparableGridKernel",
    "GMEvaluator",
]

_LOG_2PI = np.log(2.0 * np.pi)
#: The largest rounding error (absolute, in the log kernel: a relative error of the kernel)
#: that ``SharedCovarianceKernel`` accepts of its expanded quadratic form |m'|^2 + |p'|^2 - 2 m'.p'
#: (one matrix product); rows whose bound is larger (thin kernels between points many widths
#: apart: a percent-level error at 1e7 widths) are computed from the differences.
EXPANDED_LOG_TOL = 1e-11

#: Entries of the largest intermediate a pairwise kernel builds at once ((..., L, M, d) and
#: alike, 8 bytes each: 128 MB); beyond it the M axis is taken in blocks and the sums added.
BLOCK_ENTRIES = 1 << 24


def blocks(batch: int, M: int, per_pair: int) -> list:
    """Slices of an M axis such that ``batch`` x block x ``per_pair`` <= BLOCK_ENTRIES (one
    slice, the whole axis, when it fits): memory bounded whatever the grid or mixture size."""
    size = max(1, BLOCK_ENTRIES // max(1, int(batch) * int(per_pair)))
    return [slice(i, min(i + size, M)) for i in range(0, M, size)] if M > size else [slice(0, M)]


def _c(arr: np.ndarray, dtype=float) -> np.ndarray:
    """``arr`` as a writeable C-contiguous ``dtype`` array (a copy only if it is not one), for the
    compiled sums: numba compiles one specialisation per combination of read-only and writeable
    arguments (1-4 s each on a cold cache), so every call passes writeable ones (the arrays a
    step computes are; a read-only view per call cost 0.5 µs, a check 0.1 µs)."""
    arr = np.ascontiguousarray(arr, dtype=dtype)
    return arr if arr.flags.writeable else arr.copy()


def _batch(w, m, c) -> int:
    """Density components in a (..., L) batch of w, m, c (broadcast)."""
    return int(np.prod(np.broadcast_shapes(w.shape, m.shape[:-1], c.shape[:-2])))


def _compact(arr: np.ndarray, core: int) -> np.ndarray:
    """View of ``arr`` with its broadcast (zero-stride) leading axes cut to length 1.

    A constant process noise arrives as ``np.broadcast_to(Q, ...)``; factorising the one
    distinct matrix instead of every copy is the whole saving, and the results broadcast back.
    """
    lead = arr.ndim - core
    if lead <= 0 or not any(st == 0 and n > 1 for st, n in zip(arr.strides[:lead], arr.shape[:lead])):
        return arr
    index = tuple(slice(0, 1) if st == 0 else slice(None) for st in arr.strides[:lead])
    return arr[index]


def _chol_inv_logdet(cov: np.ndarray):
    """Inverse Cholesky factor and log-determinant of a stack of SPD matrices (..., d, d).

    Broadcast copies are factorised once (see ``_compact``); results broadcast like ``cov``.
    """
    cov = _compact(cov, 2)
    d = cov.shape[-1]
    if d == 1:
        var = cov[..., 0, 0]
        return (1.0 / np.sqrt(var))[..., None, None], np.log(var)
    if d == 2:
        # Closed form for the common planar case: avoids per-matrix LAPACK calls.
        a = cov[..., 0, 0]
        b = cov[..., 1, 0]
        c = cov[..., 1, 1]
        l11 = np.sqrt(a)
        l21 = b / l11
        l22 = np.sqrt(c - l21 * l21)
        inv = np.zeros(cov.shape)
        inv[..., 0, 0] = 1.0 / l11
        inv[..., 1, 1] = 1.0 / l22
        inv[..., 1, 0] = -l21 / (l11 * l22)
        return inv, 2.0 * (np.log(l11) + np.log(l22))
    chol = np.linalg.cholesky(cov)
    if d == 3:
        # the inverse of a lower-triangular 3 x 3 factor in closed form: np.linalg.inv is a
        # general LU inverse, one LAPACK call per matrix of the stack
        l11, l21, l22 = chol[..., 0, 0], chol[..., 1, 0], chol[..., 1, 1]
        l31, l32, l33 = chol[..., 2, 0], chol[..., 2, 1], chol[..., 2, 2]
        i11, i22, i33 = 1.0 / l11, 1.0 / l22, 1.0 / l33
        inv = np.zeros(cov.shape)
        inv[..., 0, 0], inv[..., 1, 1], inv[..., 2, 2] = i11, i22, i33
        i21 = -l21 * i11 * i22
        inv[..., 1, 0] = i21
        inv[..., 2, 1] = -l32 * i22 * i33
        inv[..., 2, 0] = -(l31 * i11 + l32 * i21) * i33
        return inv, 2.0 * (np.log(l11) + np.log(l22) + np.log(l33))
    inv = np.linalg.inv(chol)
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=-1)
    return inv, logdet


def _maha(inv: np.ndarray, diff: np.ndarray) -> np.ndarray:
    """|inv @ diff|^2 for lower-triangular inv (..., d, d) broadcast against diff (..., d).

    For small d the triangular product is spelled out over the d(d+1)/2 entries: elementwise
    products over the whole batch beat einsum/matmul on tiny matrices by 2-7x.
    """
    d = diff.shape[-1]
    if d > 4:
        z = np.matmul(inv, diff[..., None])[..., 0]
        return np.einsum("...i,...i->...", z, z)
    return _maha_coords(inv, [diff[..., j] for j in range(d)])


def _maha_coords(inv: np.ndarray, diff: list) -> np.ndarray:
    """``_maha`` for small d with the difference given as one array per coordinate, (...) each:
    the triangular product row by row, in place (one buffer per row), into a fresh array."""
    out = None
    for i in range(len(diff)):
        zi = np.asarray(inv[..., i, 0] * diff[0])      # (a 0-d array for one vector: in place too)
        for j in range(1, i + 1):
            zi += inv[..., i, j] * diff[j]
        if out is None:
            out = np.multiply(zi, zi, out=zi)
        else:
            out += np.multiply(zi, zi, out=zi)
    return out


def log_normal(diff: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log N(diff; 0, cov) for diff (..., d) and cov (..., d, d), broadcast against each other.

    The Cholesky factorisation is done once per distinct covariance (its own shape),
    not per broadcast pair.
    """
    d = diff.shape[-1]
    inv, logdet = _chol_inv_logdet(cov)
    return -0.5 * (_maha(inv, diff) + logdet + d * _LOG_2PI)


def log_normal_pairwise(points: np.ndarray, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """log N(points_j; means_i, covs_i) as an (..., L, M) array."""
    inv, logdet = _chol_inv_logdet(covs)                                # (..., L, d, d), (..., L)
    d = points.shape[-1]
    if d > 4:
        diff = points[..., None, :, :] - means[..., :, None, :]       # (..., L, M, d)
        return -0.5 * (_maha(inv[..., :, None, :, :], diff) + logdet[..., None] + d * _LOG_2PI)
    # one (..., L, M) difference per coordinate: a broadcast subtraction whose last axis is d
    # (2 here) runs numpy's inner loop d elements at a time, 2-4x slower than along M
    diff = [points[..., None, :, j] - means[..., :, None, j] for j in range(d)]
    maha = _maha_coords(inv[..., :, None, :, :], diff)                 # a fresh (..., L, M) array
    maha += logdet[..., None]            # -0.5 * (maha + logdet + d log 2 pi), in place
    maha += d * _LOG_2PI
    maha *= -0.5
    return maha


def log_normal_product_pairwise(means_a, covs_a, means_b, covs_b) -> np.ndarray:
    """log ∫ N(x; a_i, A_i) N(x; b_j, B_j) dx = log N(a_i; b_j, A_i + B_j), as (..., L, M)."""
    diff = means_a[..., :, None, :] - means_b[..., None, :, :]       # (..., L, M, d)
    cov = _compact(covs_a, 2)[..., :, None, :, :] + covs_b[..., None, :, :, :]     # (..., L, M, d, d)
    return log_normal(diff, cov)


def _finite_or_zero(shift: np.ndarray) -> np.ndarray:
    """A max shift of log kernels with 0 where it is not finite: where every kernel is
    exp(-inf) = 0 (a squared distance that overflowed), exp(logk - 0) gives 0, not NaN."""
    return np.where(np.isfinite(shift), shift, 0.0)


def signed_weighted_sum_exp(logk: np.ndarray, weights: np.ndarray, axis) -> np.ndarray:
    """sum(weights * exp(logk)) over ``axis``, computed with a max shift (weights may be signed)."""
    shift = _finite_or_zero(np.max(logk, axis=axis, keepdims=True))
    total = np.sum(weights * np.exp(logk - shift), axis=axis, keepdims=True)
    return np.squeeze(total * np.exp(shift), axis=axis)


def log_weighted_sum_exp(logk: np.ndarray, log_weights: np.ndarray, axis) -> np.ndarray:
    """log sum(exp(log_weights + logk)) over ``axis`` for non-negative weights."""
    s = logk + log_weights
    shift = _finite_or_zero(np.max(s, axis=axis, keepdims=True))
    s -= shift                       # in place: s is this function's own array
    np.exp(s, out=s)
    out = np.log(np.sum(s, axis=axis, keepdims=True)) + shift
    return np.squeeze(out, axis=axis)


#: (the bytes of a shared planar covariance) -> its inverse Cholesky factor's entries and its
#: log-determinant as (1, 1) arrays: constant process noise is factorised once, not per level.
_PLANAR_FACTORS: dict = {}


def _planar_factors(covs: np.ndarray):
    """(a00, a10, a11, logdet), each (Bc, Kc), of the planar covariances covs (B, K, 2, 2) (their
    broadcast axes of length 1), as ``_chol_inv_logdet`` computes them; None for another shape."""
    if covs.ndim != 4:
        return None
    q = shared_cov(covs)
    key = None if q is None else q.tobytes()
    hit = None if key is None else _PLANAR_FACTORS.get(key)
    if hit is None:
        inv, logdet = _chol_inv_logdet(covs if q is None else q[None, None])
        if inv.ndim != 4 or logdet.shape != inv.shape[:2]:
            return None
        hit = tuple(_c(a) for a in (inv[..., 0, 0], inv[..., 1, 0], inv[..., 1, 1], logdet))
        if key is not None:
            if len(_PLANAR_FACTORS) >= 64:
                _PLANAR_FACTORS.clear()
            _PLANAR_FACTORS[key] = hit
    return hit


def log_weighted_pairwise(points: np.ndarray, means: np.ndarray, covs: np.ndarray,
                          log_weights: np.ndarray) -> np.ndarray:
    """log sum_k exp(log_weights_k) N(points_l; means_k, covs_k) -> (..., L), for points
    (..., L, d), means (..., K, d), covs (..., K, d, d), log_weights (..., K).

    The same numbers as ``log_weighted_sum_exp(log_normal_pairwise(points, means, covs),
    log_weights[..., :, None], axis=-2)``, bit for bit. For a batch (B, ...) of planar float64
    densities (the tree search's levels) the kernels, the weights and the shift are one
    compiled pass instead of a dozen numpy passes over (B, K, L); the exponential and the
    sums stay numpy's. Where the density is 0, the result is -inf (without a warning).
    """
    if (points.ndim == 3 and means.ndim == 3 and points.shape[-1] == 2 and means.shape[-1] == 2
            and points.dtype == np.float64 and means.dtype == np.float64     # numpy's differences in their dtype
            and points.shape[0] == means.shape[0] and means.shape[1] > 0
            and log_weights.shape == means.shape[:-1]):
        B, K = means.shape[:2]
        factors = _planar_factors(covs)
        if factors is not None and factors[0].shape[0] in (1, B) and factors[0].shape[1] in (1, K):
            s, shift = _compiled.shifted_log_pairwise_2d(_c(points), _c(means), *factors,
                                                         2 * _LOG_2PI, _c(log_weights))
            np.exp(s, out=s)
            with np.errstate(divide="ignore"):
                out = np.log(np.sum(s, axis=-2, keepdims=True)) + shift
            return np.squeeze(out, axis=-2)
    logk = log_normal_pairwise(points, means, covs)
    with np.errstate(divide="ignore"):
        return log_weighted_sum_exp(logk, log_weights[..., :, None], axis=-2)


def gm_pdf(weights, means, covs, points) -> np.ndarray:
    """Value of the (signed) GM sum_i w_i N(x; m_i, C_i) at points (..., M, d) -> (..., M)."""
    logk = log_normal_pairwise(points, means, covs)                     # (..., L, M)
    return signed_weighted_sum_exp(logk, weights[..., :, None], axis=-2)


def gm_expect_gm(w, m, c, v, n, dcov) -> np.ndarray:
    """E_f{g} = sum_ij w_i v_j N(m_i; n_j, C_i + D_j) for GM density f and GM function g.

    f: w (..., L), m (..., L, d), c (..., L, d, d); g: v (M,), n (M, d), dcov (M, d, d).
    Returns (...,).
    """
    if v.shape[-1] == 0:
        return np.zeros(w.shape[:-1])
    d = m.shape[-1]
    parts = blocks(_batch(w, m, c), v.shape[-1], d * (d + 1))
    if len(parts) > 1:
        return sum(gm_expect_gm(w, m, c, v[b], n[b], dcov[b]) for b in parts)
    logk = log_normal_product_pairwise(m, c, n, dcov)                   # (..., L, M)
    weights = w[..., :, None] * v[..., None, :]
    return signed_weighted_sum_exp(logk, weights, axis=(-2, -1))


def gm_expect_dm(w, m, c, v, p) -> np.ndarray:
    """E_f{g} = sum_ij w_i v_j N(p_j; m_i, C_i) for GM density f and DM function g (eq. 9).

    f: w (..., L), m (..., L, d), c (..., L, d, d); g: v (M,), p (M, d). Returns (...,).
    """
    if v.shape[-1] == 0:
        return np.zeros(w.shape[:-1])
    parts = blocks(_batch(w, m, c), v.shape[-1], m.shape[-1])
    if len(parts) > 1:
        return sum(gm_expect_dm(w, m, c, v[b], p[b]) for b in parts)
    logk = log_normal_pairwise(p, m, c)                                 # (..., L, M)
    weights = w[..., :, None] * v[..., None, :]
    return signed_weighted_sum_exp(logk, weights, axis=(-2, -1))


def gm_moments(w, m, c):
    """Mean (..., d) and covariance (..., d, d) of a GM density with weights summing to 1."""
    mean = np.einsum("...l,...ld->...d", w, m)
    dev = m - mean[..., None, :]
    cov = np.einsum("...l,...lij->...ij", w, c) + np.einsum("...l,...li,...lj->...ij", w, dev, dev)
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


class SharedCovarianceKernel:
    """sum_i W[i, :] N(p_i; m, Q) for many means m and one fixed covariance Q.

    With Q shared, the Mahalanobis distances of all (mean, point) pairs are one matrix
    product in whitened coordinates, |P'|^2 + |M'|^2 - 2 M' P'^T, and the weighted sum is a
    second one. points (G, d), weights (G, K); ``__call__(means (..., d)) -> (..., K)``.
    Each row is shifted by its largest log kernel before exponentiating.
    """

    def __init__(self, points: np.ndarray, weights: np.ndarray, cov: np.ndarray):
        inv, logdet = _chol_inv_logdet(np.asarray(cov, dtype=float))
        self._inv_t = np.ascontiguousarray(inv.T)
        # centred first: the expanded quadratic form loses precision far from the origin
        self._centre = points.mean(axis=0)
        self._pt = np.ascontiguousarray((points - self._centre) @ self._inv_t)   # (G, d) whitened
        self._sq_p = np.einsum("gi,gi->g", self._pt, self._pt)
        self._weights = np.ascontiguousarray(weights)
        self._log_c = -0.5 * (logdet + points.shape[-1] * _LOG_2PI)
        # a row's rounding error in its log kernels, per unit of |m'|^2 + max |p'|^2 (whitened):
        # the expanded form cancels where the points lie many kernel widths apart
        self._err_per_sq = (points.shape[-1] + 2) * np.finfo(float).eps
        self._sq_p_max = float(self._sq_p.max()) if self._sq_p.size else 0.0
        self._points = np.ascontiguousarray(points, dtype=float)

    def __call__(self, means: np.ndarray) -> np.ndarray:
        batch = means.shape[:-1]
        rows = means.reshape(-1, means.shape[-1])
        parts = blocks(self._pt.shape[0], rows.shape[0], 1)          # (B_b, G) at a time
        out = self._rows(rows) if len(parts) == 1 else np.concatenate([self._rows(rows[b]) for b in parts])
        return out.reshape(batch + (self._weights.shape[1],))

    def _rows(self, means: np.ndarray) -> np.ndarray:
        """(B, K) for means (B, d)."""
        mt = (means - self._centre) @ self._inv_t                            # (B, d)
        sq_m = np.einsum("bi,bi->b", mt, mt)
        far = self._err_per_sq * (sq_m + self._sq_p_max) > EXPANDED_LOG_TOL
        if far.any():                   # their distances from the differences themselves
            out = np.empty((mt.shape[0], self._weights.shape[1]))
            idx = np.flatnonzero(far)
            for part in blocks(self._pt.shape[0], idx.size, means.shape[1] + 4):   # (B, G) arrays held at once
                out[idx[part]] = self._exact_rows(means[idx[part]])
            near = ~far
            if near.any():
                out[near] = self._expanded_rows(mt[near], sq_m[near])
            return out
        return self._expanded_rows(mt, sq_m)

    def _expanded_rows(self, mt: np.ndarray, sq_m: np.ndarray) -> np.ndarray:
        logk = (mt @ self._pt.T) - 0.5 * self._sq_p                        # (B, G), without -|m|^2/2
        shift = _finite_or_zero(logk.max(axis=1, keepdims=True))
        vals = np.exp(logk - shift) @ self._weights                        # (B, K)
        scale = np.exp(shift[:, 0] - 0.5 * sq_m + self._log_c)
        return vals * scale[:, None]

    def _exact_rows(self, means: np.ndarray) -> np.ndarray:
        # the differences in the given coordinates (whitening against a far centre loses the
        # digits of a thin kernel), then whitened: (B, G) arrays, one axis at a time
        d = means.shape[1]
        diff = [means[:, None, j] - self._points[None, :, j] for j in range(d)]
        sq = 0.0
        for i in range(d):
            w = diff[0] * self._inv_t[0, i]
            for j in range(1, d):
                w = w + diff[j] * self._inv_t[j, i]
            sq = sq + w * w
        logk = -0.5 * sq
        shift = _finite_or_zero(logk.max(axis=1, keepdims=True))     # -inf: every kernel underflows
        vals = np.exp(logk - shift) @ self._weights
        return vals * np.exp(shift[:, 0] + self._log_c)[:, None]


class SeparableGridKernel:
    """sum_i W[i, :] N(p_i; m, Q) for points p_i on a tensor grid and a diagonal Q.

    N(p; m, Q) factorises over the axes, so the kernel of B means against the n_0 x n_1 x ...
    grid needs only B (n_0 + n_1 + ...) one-dimensional kernels, contracted with the weights
    reshaped to (n_0, n_1, ..., K): far fewer exponentials than the B x G pairs.
    axes: tuple of d coordinate arrays; weights (G, K) in the grid's 'ij' point order.
    ``with_variances`` gives each mean a diagonal covariance of its own (noise that varies with
    x, u or k); ``cov`` may then be None.
    """

    def __init__(self, axes, weights: np.ndarray, cov: np.ndarray | None):
        axes = [np.asarray(a, dtype=float) for a in axes]
        var = np.ones(len(axes)) if cov is None else np.diag(np.asarray(cov, dtype=float))
        self._has_cov = cov is not None
        self._sizes = [a.size for a in axes]
        self._split = np.cumsum(self._sizes)[:-1]
        # all axes side by side, so that one exp serves every factor
        self._coords = np.concatenate(axes)
        self._which = np.repeat(np.arange(len(axes)), self._sizes)
        self._half_inv_var = np.repeat(0.5 / var, self._sizes)
        self._log_c = np.repeat(-0.5 * np.log(2 * np.pi * var), self._sizes)
        self._k = weights.shape[1]
        self._weights = np.ascontiguousarray(weights.reshape(self._sizes[0], -1))   # (n_0, n_1 ... K)
        # the compiled sum needs uniform axes (as FixedGrid.box makes); others use ``reference``
        self._first = np.array([a[0] for a in axes])
        self._spacing = np.array([(a[-1] - a[0]) / (a.size - 1) if a.size > 1 else 1.0 for a in axes])
        self._uniform = all(a.size == 1 or np.allclose(np.diff(a), sp, rtol=1e-9, atol=0)
                            for a, sp in zip(axes, self._spacing)) and np.all(self._spacing > 0)
        self._sizes_arr = _c(np.array(self._sizes), dtype=np.int64)
        self._axis_half_inv_var = _c(0.5 / var)
        self._total_log_c = float(-0.5 * np.log(2 * np.pi * var).sum())
        self._weights_gk = _c(weights)
        self._window = _c(_compiled.WINDOW_STD * np.sqrt(var))
        self._first, self._spacing = _c(self._first), _c(self._spacing)

    def _factors(self, m: np.ndarray, variances: np.ndarray | None = None) -> list:
        diff = self._coords - m[:, self._which]                               # (B, n_0 + n_1 + ...)
        if variances is None:
            return np.split(np.exp(self._log_c - self._half_inv_var * diff * diff), self._split, axis=1)
        v = variances[:, self._which]
        return np.split(np.exp(-0.5 * np.log(2 * np.pi * v) - 0.5 * diff * diff / v), self._split, axis=1)

    def matrix(self, means: np.ndarray) -> np.ndarray:
        """The kernels N(p_i; m, Q) themselves, (B, G) for means (B, d): outer products of the factors."""
        factors = self._factors(means)
        out = factors[0]
        for f in factors[1:]:
            out = (out[:, :, None] * f[:, None, :]).reshape(out.shape[0], -1)
        return out

    def __call__(self, means: np.ndarray) -> np.ndarray:
        if not self._has_cov:
            raise TypeError("this kernel was built without a covariance: call with_variances(means, variances)")
        batch = means.shape[:-1]
        if means.shape[-1] != len(self._sizes):
            raise ValueError(f"means must have {len(self._sizes)} coordinates (the grid's dimension), "
                             f"got shape {means.shape}")
        m = np.ascontiguousarray(means.reshape(-1, means.shape[-1]), dtype=float)
        if self._uniform:
            out = _compiled.grid_sum(_c(m), self._first, self._spacing, self._sizes_arr,
                                     self._axis_half_inv_var[None], _c(np.array([self._total_log_c])),
                                     self._weights_gk, self._window[None])
            return out.reshape(batch + (self._k,))
        return self.reference(m).reshape(batch + (self._k,))

    def with_variances(self, means: np.ndarray, variances: np.ndarray) -> np.ndarray:
        """sum_i W[i, :] N(p_i; m_b, diag(variances_b)) for means and variances (B, d) -> (B, K):
        the kernel still factorises over the axes, with factors of each mean's own widths
        (windowed as ``__call__``'s on uniform axes)."""
        m = np.ascontiguousarray(means, dtype=float).reshape(-1, len(self._sizes))
        v = np.ascontiguousarray(variances, dtype=float).reshape(m.shape)
        if self._uniform:
            return _compiled.grid_sum(_c(m), self._first, self._spacing, self._sizes_arr, _c(0.5 / v),
                                      _c(-0.5 * np.log(2 * np.pi * v).sum(axis=1)), self._weights_gk,
                                      _c(_compiled.WINDOW_STD * np.sqrt(v)))
        return self.reference(m, v)

    def reference(self, means: np.ndarray, variances: np.ndarray | None = None) -> np.ndarray:
        """The same sum in plain numpy, over every grid point (no window): (B, K) for means (B, d)
        (and, as ``with_variances``, per-mean variances (B, d))."""
        m = means.reshape(-1, means.shape[-1])
        factors = self._factors(m, None if variances is None else variances.reshape(m.shape))
        t = (factors[0] @ self._weights).reshape((m.shape[0],) + tuple(self._sizes[1:]) + (self._k,))
        for f in factors[1:]:
            t = np.matmul(f[:, None, :], t.reshape(t.shape[0], f.shape[1], -1))[:, 0]
        return t.reshape(m.shape[0], self._k)


class GMEvaluator:
    """A signed GM sum_j v_j N(x; n_j, D_j) with its Cholesky factors computed once.

    weights (M,), means (M, d), covs (M, d, d); ``__call__(points (..., d)) -> (...,)``.
    """

    def __init__(self, weights: np.ndarray, means: np.ndarray, covs: np.ndarray):
        self._inv, logdet = _chol_inv_logdet(np.array(covs, dtype=float))     # a copy: one factor each
        self._inv = _c(np.tril(self._inv))
        self._means = _c(means)
        d = self._means.shape[-1]
        self._log_c = _c(-0.5 * (logdet + d * _LOG_2PI))                  # (M,)
        self._weights = _c(weights)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        d = self._means.shape[-1]
        flat = _c(points.reshape(-1, d))
        return _compiled.gm_sum(flat, self._means, self._inv, self._log_c, self._weights).reshape(points.shape[:-1])

    def reference(self, points: np.ndarray) -> np.ndarray:
        """The same sum in plain numpy (component axis first, vectorised along the points)."""
        extra = (1,) * (points.ndim - 1)
        M, d = self._means.shape
        diff = points[None] - self._means.reshape((M,) + extra + (d,))      # (M, ..., d)
        inv = self._inv.reshape((M,) + extra + (d, d))
        logk = self._log_c.reshape((M,) + extra) - 0.5 * _maha(inv, diff)   # (M, ...), finite
        shift = logk.max(axis=0)
        if np.all(np.isfinite(self._log_c)):     # as the compiled sum: 0 where every kernel underflows
            shift = _finite_or_zero(shift)
        terms = np.exp(logk - shift) * self._weights.reshape((M,) + extra)
        return terms.sum(axis=0) * np.exp(shift)


def shared_cov(c: np.ndarray) -> np.ndarray | None:
    """The one covariance (d, d) if every matrix of the stack c (..., d, d) is the same broadcast copy."""
    if c.ndim == 3 and c.shape[0] == 1:
        return c[0]
    if c.ndim > 2 and all(st == 0 or n == 1 for st, n in zip(c.strides[:-2], c.shape[:-2])):
        return c[(0,) * (c.ndim - 2)]
    return None
