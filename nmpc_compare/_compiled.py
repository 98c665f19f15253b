"""Compiled (numba) loops for the two Gaussian-kernel sums on the online hot path.

On small batches, as in one controller step (75 predicted means against a few hundred
kernels), numpy spends most of its time between calls rather than in arithmetic; these
fused loops do each sum in one pass with no temporaries. ``kernels.GMEvaluator`` and
``kernels.SeparableGridKernel`` call them; the numpy forms in ``kernels`` remain the
reference they are tested against. Compiled once, then cached on disk by numba.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["gm_sum", "grid_sum", "shifted_log_pairwise_2d"]


def _jit(**options):
    """numba.njit with an on-disk cache where one can be written (next to this file or in the
    user's cache directory), and without one otherwise (compiled again in every process)."""
    def wrap(fn):
        try:
            return njit(cache=True, **options)(fn)
        except RuntimeError:       # numba: "cannot cache function ...: no locator available"
            return njit(cache=False, **options)(fn)
    return wrap


#: Grid kernels beyond this many standard deviations along an axis are left out of the
#: separable sum: each such factor is below exp(-8^2 / 2) = 1.3e-14 of its peak. The bound is
#: absolute (relative to the kernel's peak value): a mean t standard deviations outside the
#: grid keeps a relative precision of about exp(t^2 / 2 - 32), and beyond 8 the sum is 0.
WINDOW_STD = 8.0


@_jit(nogil=True)
def gm_sum(points, means, inv, log_c, weights):  # pragma: no cover - compiled
    """sum_j weights_j exp(log_c_j - |inv_j (x - means_j)|^2 / 2) for each x in points (B, d) -> (B,).

    inv (M, d, d) lower-triangular inverse Cholesky factors. Each point's sum is shifted by
    its largest log kernel, so far from every component it keeps its relative precision.
    """
    B, d = points.shape
    M = means.shape[0]
    out = np.empty(B)
    logk = np.empty(M)
    for b in range(B):
        top = -np.inf
        if d == 2:          # the planar case spelled out: the same operations in the same order
            x0 = points[b, 0]
            x1 = points[b, 1]
            for j in range(M):
                e0 = x0 - means[j, 0]
                e1 = x1 - means[j, 1]
                s0 = inv[j, 0, 0] * e0
                s1 = inv[j, 1, 0] * e0 + inv[j, 1, 1] * e1
                lk = log_c[j] - 0.5 * (s0 * s0 + s1 * s1)
                logk[j] = lk
                if lk > top:
                    top = lk
        else:
            for j in range(M):
                q = 0.0
                for r in range(d):
                    s = 0.0
                    for c in range(r + 1):
                        s += inv[j, r, c] * (points[b, c] - means[j, c])
                    q += s * s
                lk = log_c[j] - 0.5 * q
                logk[j] = lk
                if lk > top:
                    top = lk
        if top == -np.inf:      # every kernel underflows (|x - n_j|^2 overflowed): the sum is 0,
            nan = False         # but a NaN kernel or an infinite covariance (a broken model) is NaN
            for j in range(M):
                if math.isnan(logk[j]) or not math.isfinite(log_c[j]):
                    nan = True
            out[b] = np.nan if nan else 0.0
            continue
        acc = 0.0
        for j in range(M):
            acc += weights[j] * math.exp(logk[j] - top)
        out[b] = acc * math.exp(top)
    return out


@_jit(nogil=True)
def grid_sum(means, first, spacing, sizes, half_inv_var, log_c, weights, window):  # pragma: no cover
    """sum_i weights[i, k] N(p_i; m, diag(var)) over a uniform tensor grid, per m in means (B, d) -> (B, K).

    Axis a has ``sizes[a]`` nodes first[a] + j spacing[a]; ``weights`` (G, K) in C order over
    the axes; ``half_inv_var`` (R, d) = 1 / (2 var); ``log_c`` (R,) the log normalising
    constant; ``window`` (R, d) the half-width kept per axis; R = 1 (one variance for every
    mean) or R = B (mean b's own diagonal covariance). The kernel factorises over the axes, and on
    a uniform axis the factors exp(-h t_j^2) follow from the one at the nearest node by the
    recurrence f_{j+1} = f_j r_j, r_{j+1} = r_j exp(-2 h spacing^2): three exponentials per
    axis, then one multiply-add per grid point and weight column within the window.
    """
    B, d = means.shape
    K = weights.shape[1]
    out = np.zeros((B, K))
    offsets = np.zeros(d + 1, np.int64)
    for a in range(d):
        offsets[a + 1] = offsets[a] + sizes[a]
    f = np.empty(offsets[d])
    lo = np.empty(d, np.int64)
    hi = np.empty(d, np.int64)
    stride = np.empty(d, np.int64)
    idx = np.empty(d, np.int64)
    pre = np.empty(d + 1)
    kappa = np.empty(d)
    step = 1
    for a in range(d - 1, -1, -1):
        stride[a] = step
        step *= sizes[a]
        kappa[a] = math.exp(-2.0 * half_inv_var[0, a] * spacing[a] * spacing[a])
    per_row = half_inv_var.shape[0] > 1
    last = d - 1
    for b in range(B):
        row = b if per_row else 0
        if per_row:
            for a in range(d):
                kappa[a] = math.exp(-2.0 * half_inv_var[row, a] * spacing[a] * spacing[a])
        empty = False
        for a in range(d):
            n = sizes[a]
            h = half_inv_var[row, a]
            delta = spacing[a]
            u = (means[b, a] - first[a]) / delta
            if math.isnan(u):               # a NaN mean gives NaN, not "no grid point nearby"
                for k in range(K):
                    out[b, k] = math.nan
                empty = True
                break
            lo[a] = max(0, int(math.ceil(u - window[row, a] / delta)))
            hi[a] = min(n, int(math.floor(u + window[row, a] / delta)) + 1)
            if lo[a] >= hi[a]:
                empty = True
                break
            c = int(math.floor(u + 0.5))                   # the nearest node within the window
            c = lo[a] if c < lo[a] else (hi[a] - 1 if c > hi[a] - 1 else c)
            t = first[a] + c * delta - means[b, a]
            o = offsets[a]
            fc = math.exp(-h * t * t)
            f[o + c] = fc
            r = math.exp(-h * (2.0 * t * delta + delta * delta))      # f_{c+1} / f_c
            v = fc
            for j in range(c + 1, hi[a]):
                v *= r
                f[o + j] = v
                r *= kappa[a]
            r = math.exp(-h * (-2.0 * t * delta + delta * delta))     # f_{c-1} / f_c
            v = fc
            for j in range(c - 1, lo[a] - 1, -1):
                v *= r
                f[o + j] = v
                r *= kappa[a]
        if empty:
            continue
        # odometer over the window's outer axes; the last axis is the inner contiguous loop
        for a in range(last):
            idx[a] = lo[a]
        pre[0] = math.exp(log_c[row])
        for a in range(last):
            pre[a + 1] = pre[a] * f[offsets[a] + idx[a]]
        ol = offsets[last]
        while True:
            base = 0
            for a in range(last):
                base += idx[a] * stride[a]
            p = pre[last]
            if K == 2:          # the DP's case (value and mass): accumulators in registers
                s0 = 0.0
                s1 = 0.0
                for i in range(lo[last], hi[last]):
                    fi = f[ol + i]
                    s0 += fi * weights[base + i, 0]
                    s1 += fi * weights[base + i, 1]
                out[b, 0] += p * s0
                out[b, 1] += p * s1
            else:
                for k in range(K):
                    s0 = 0.0
                    for i in range(lo[last], hi[last]):
                        s0 += f[ol + i] * weights[base + i, k]
                    out[b, k] += p * s0
            a = last - 1
            while a >= 0:
                idx[a] += 1
                if idx[a] < hi[a]:
                    break
                idx[a] = lo[a]
                a -= 1
            if a < 0:
                break
            for e in range(a, last):
                pre[e + 1] = pre[e] * f[offsets[e] + idx[e]]
    return out


@_jit(nogil=True)
def shifted_log_pairwise_2d(points, means, a00, a10, a11, logdet, const, log_w):  # pragma: no cover
    """The first half of ``kernels.log_weighted_pairwise`` in the plane, fused into one pass.

    points (B, L, 2), means (B, K, 2); the inverse Cholesky factors' entries a00, a10, a11 and
    the log-determinants (Bc, Kc) with Bc in {1, B}, Kc in {1, K} (broadcast); const = 2 log 2 pi;
    log_w (B, K). Returns s (B, K, L) = log N(points_l; means_k, C_k) + log_w_k - shift_l and
    shift (B, 1, L), the largest of those sums over k (0 where it is not finite). Every value is
    computed with the same operations in the same order as numpy's ``log_normal_pairwise``
    (``_maha_coords``), ``logk + log_w``, ``np.max`` and the shift, so the results are the same
    to the last bit; the exponential and the sums stay with numpy (whose exp this is not).
    """
    B, L, _ = points.shape
    K = means.shape[1]
    Bc, Kc = a00.shape
    s = np.empty((B, K, L))
    shift = np.empty((B, 1, L))
    for b in range(B):
        bc = b if Bc > 1 else 0
        for k in range(K):
            kc = k if Kc > 1 else 0
            i00 = a00[bc, kc]
            i10 = a10[bc, kc]
            i11 = a11[bc, kc]
            ld = logdet[bc, kc]
            lw = log_w[b, k]
            m0 = means[b, k, 0]
            m1 = means[b, k, 1]
            for l in range(L):
                d0 = points[b, l, 0] - m0
                d1 = points[b, l, 1] - m1
                z0 = i00 * d0
                out = z0 * z0
                z1 = i10 * d0
                z1 = z1 + i11 * d1
                out = out + z1 * z1
                out = out + ld
                out = out + const
                out = out * -0.5
                v = out + lw
                s[b, k, l] = v
                if k == 0:
                    shift[b, 0, l] = v
                else:                          # np.maximum: NaN propagates
                    top = shift[b, 0, l]
                    if not (top >= v or math.isnan(top)):
                        shift[b, 0, l] = v
        for l in range(L):
            top = shift[b, 0, l]
            if not math.isfinite(top):
                top = 0.0
                shift[b, 0, l] = 0.0
            for k in range(K):
                s[b, k, l] = s[b, k, l] - top
    return s, shift
