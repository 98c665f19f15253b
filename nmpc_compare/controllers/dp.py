"""Stochastic NMPC with a value function computed offline by dynamic programming (METHOD.md §4).

Offline, on a fixed grid of Dirac points mu_i with quadrature weights omega_i shared by all
inputs::

    J_N(x) = g_N(x)
    z_i(u) = ∫ N(x'; a_n(mu_i, u), Q(mu_i, u)) J_{n+1}(x') dx'              (closed form)
    J_n(x) = g_n^x(x) + sum_i omega_i max_u (g_n^u(u) + z_i(u)) delta(x - mu_i)

for n = N-1 … 1: each J_n is a GM part (the stage reward) plus a DM part on the grid.
Online, from the belief f: one closed-form hybrid prediction f_u per input and

    V(u) = E_f{g_0^x} + g_0^u(u) + E_{f_u}{J_1},        u* = argmax_u V(u),

so that the online cost does not depend on N. A belief whose predictions have little mass
on the grid sees only the GM part of J_1; it is detected and the step falls back to the
tree search, with the reason in the decision.

The plans differ by start time k when the system is time-variant (a_k, Q_k) or the reward is
(a ``TimeVariantReward``: the plan that starts at k has the stages k … k + N - 1 and the terminal
of k + N, ``reward.at(k, N)``). Then one value function is built per start time k, from that
plan: each records the k it was built for (``ValueFunction.start_time``; None when neither
varies, and the one value function serves every k), and the fingerprint that refuses a value
function built for something else probes a_k and Q_k at every time its plan covers and hashes
the plan's reward. What depends on the system's noise alone (the default grid, the
constant-noise fast paths, the checks of a grid too coarse for later noise) stays as for the
system: a time-variant reward on a time-invariant system keeps its constant-noise fast paths.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import pathlib
from collections.abc import Mapping
import dataclasses
from dataclasses import dataclass

import numpy as np

from .. import kernels
from .._compiled import WINDOW_STD
from .._files import atomic_write
from .._hashing import significant
from .._validation import check_belief as _check_belief
from .._validation import as_float_array, check_index, check_positive_float, check_positive_int, check_time_step
from ..interface import Choice, Controller, register_controller, search_fits
from ..mixtures import MixtureFunction
from ..rewards import REWARD_TYPES, Reward, TimeVariantReward
from ..systems import System
from ..transition import MAX_GRID_POINTS, FixedGrid, OnlinePlacement, check_rule, predict_online
from .tree_search import StochasticTreeSearch

__all__ = ["ValueFunction", "build_value_function", "default_grid", "DynamicProgrammingController"]

_FORMAT = "nmpc-compare/value-function/1"
#: The fallback tree search (belief off the grid) covers as many steps N' <= N as keep
#: |U|^N' at most this many sequences: the whole horizon for the paper's N = 4 (81).
FALLBACK_SEQUENCES = 20_000
#: Version of the rules for the default grid and the grid-mass check (bump it when one of them,
#: or DEFAULT_SPACING_STD or MAX_SPACING_STD, changes). 4: for correlated process noise, the
#: std per axis is narrowed by sqrt(the smallest eigenvalue of the correlation matrix)
#: (``_spacing_std``; uncorrelated noise, the robot's included, has the grid it had). 3: the default grid is spaced 1.2 noise
#: std per axis (before: 1.8, whose quadrature error changed 2.3 % of the robot study's DP
#: decisions against a converged grid; docs/hybrid_densities.md), for a time-variant system at
#: the first plan's narrowest noise, and plans meeting noise narrower than MAX_SPACING_STD
#: allows fall back (a time-variant system's). 2: spaced
#: for the smallest noise std over the region and the inputs (1: at the region's centre and the
#: first input), and a step falls back on a grid mass above 2 - min_grid_mass as well.
GRID_RULES = 4
#: The default grid's spacing in process-noise standard deviations per axis.
DEFAULT_SPACING_STD = 1.2
#: A box grid spaced wider than this many process-noise std on some axis (the smallest std over
#: the grid and the inputs, ``_spacing_std``), at a time of a plan where the DP integrates
#: against the grid, aliases the noise kernel's mass by up to 8 % (Poisson bound
#: 2 exp(-2 pi^2 / 2.5^2)) and the value functions by far more, which the online mass check
#: does not see: it integrates a constant, and its errors average out over a prediction's
#: components (on the robot study, spaced 2.5 std, 27 % of the DP's first inputs differ from a
#: grid spaced 0.5 std while 4 of 8000 steps fall back; docs/hybrid_densities.md). Refused at
#: construction, and for a time-variant system at start time 0; a later start time's plans
#: that meet narrower noise fall back to the tree search.
MAX_SPACING_STD = 2.5
#: What a value function's fingerprint identifies (``ValueFunction.meta``). Files written before
#: start times were recorded have no "start_time": they are read as time-invariant ones (None).
_META_KEYS = ("system", "reward", "grid", "horizon", "start_time")
#: How the system is probed (``meta["fingerprint"]``). 1: one random input per probe point
#: (files written before version 2, which record no version); 2: every input at every point;
#: 3: its numbers rounded to significant bits (``_hashing.significant``), not to 10 decimals,
#: under which a model in SI units (variances near 1e-13) hashed as noise-free. 4: a and Q at
#: every grid point under every input too (what the build reads): a model changed only where
#: none of the 16 probe points falls (a review: a slippery strip of the robot's floor) was
#: accepted, and 12 % of its decisions differed from a fresh build's; and a and Q as multiples of
#: a small share of each component's scale (``_model_quantised``), not to significant bits, under
#: which the last-bit differences of another machine almost surely changed the grid's digest.
_FINGERPRINT_VERSION = 4
#: Numbers of a and Q per block when they are hashed over the grid (version 4): bounded memory.
_FINGERPRINT_VALUES = 2 ** 22
#: Bits of each model component's scale kept by the version-4 fingerprint (``_model_quantised``).
_QUANTUM_BITS = 20


def _plans_differ(system: System, reward) -> bool:
    """Whether the plans differ by start time k (a time-variant system or reward): then every
    start time has a value function of its own."""
    return bool(system.time_variant or reward.time_variant)


def _what_varies(system: System, reward) -> str:
    """"system", "reward" or "system and reward": what makes the plans differ by start time."""
    return " and ".join(w for w, tv in (("system", system.time_variant), ("reward", reward.time_variant)) if tv)


def _check_start_time(k, name: str) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ValueError(f"{name} must be a non-negative integer start time, got {k!r}")
    return int(k)


def _spacing_std(cov: np.ndarray) -> np.ndarray:
    """Per axis, the std a box grid is spaced by for the noise covariances ``cov`` (..., d, d):
    sqrt(Q_jj) times sqrt(the smallest eigenvalue of Q's correlation matrix), 1 where the axes are
    uncorrelated. A correlated kernel is narrower across the diagonals than along the axes, and
    spaced by sqrt(Q_jj) alone the grid aliases there (correlation 0.9: mass off by 7 %, 2 % of a
    review's decisions changed, no fallback). Spaced c of these, every alias term
    exp(-2 pi^2 nu' Q nu) of the Poisson sum is at most exp(-2 pi^2 |k|^2 / c^2), as for an
    uncorrelated Q: nu' Q nu = k' C k / (c^2 lambda_min(C)) >= |k|^2 / c^2."""
    std = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))                          # (..., d)
    if cov.shape[-1] == 1:
        return std
    corr = cov / (std[..., :, None] * std[..., None, :])
    smallest = np.linalg.eigvalsh(corr)[..., :1]                                 # (..., 1)
    return std * np.sqrt(np.clip(smallest, 0.0, 1.0))


def _smallest_noise_std(system: System, points: np.ndarray, times) -> np.ndarray:
    """The smallest process-noise spacing std per axis (``_spacing_std``: the std, narrowed for
    correlated noise) over ``points`` (P, d), every input and ``times`` (d,)."""
    if system.has_constant_noise:
        return _spacing_std(system.process_noise)
    d = system.state_dim
    points = points[::max(1, -(-points.shape[0] // 4096))]          # at most 4096 of them
    smallest = np.full(d, np.inf)
    for t in times:
        q = system.process_cov(points[:, None, :], system.inputs[None, :, :], t)     # (P, |U|, d, d)
        smallest = np.minimum(smallest, np.min(_spacing_std(q).reshape(-1, d), axis=0))
    return smallest


def default_grid(system: System, spacing_std: float = DEFAULT_SPACING_STD, horizon: int = 1) -> FixedGrid:
    """A box grid over ``system.region`` whose spacing is ``spacing_std`` process-noise std per axis
    (for noise that varies with x, u or k, the smallest std over the region, the inputs and, for
    a time-variant system, the times 0 … ``horizon`` - 2 where the first plan integrates against it;
    for correlated noise, each std times sqrt(the smallest eigenvalue of its correlation matrix),
    ``_spacing_std``: at correlation 0.9 about 3.2x finer per axis).

    At 1.2 standard deviations the aliasing error sum_i omega_i N(mu_i; m, Q) - 1 stays below
    2 exp(-2 pi^2 / 1.2^2) ≈ 2e-6 per axis (Poisson summation), and on the robot study the
    DP's values are within 1.5e-4 (median) of a grid twice as fine and more, its decisions
    unchanged (at 1.8: 0.5 % aliasing, values off by 2.5e-3, 2.3 % of the decisions changed).
    That figure is the robot's: the backups' max over u puts kinks into J_n that the grid
    integrates less well where rewards are narrow or move with k (a user's scalar tracking
    task: values 6e-3 off, 0.3 % of their range, decisions unchanged in 12 of 12 beliefs; 1e-4 at
    a spacing of 0.17 std); ``nmpc-compare accuracy`` and a finer ``spacing_std`` tell.
    """
    spacing_std = check_positive_float(spacing_std, "spacing_std")
    if system.region is None:
        raise ValueError("the system has no region: pass grid=FixedGrid.box(lower, upper, counts) "
                         "or grid=(lower, upper, counts)")
    lo, hi = system.region
    d = system.state_dim
    # for varying noise, the smallest std over a lattice of about 4096 points of the region
    n = max(2, min(65, int(round(4096 ** (1.0 / d)))))
    per_axis = [np.linspace(lo[j], hi[j], n) for j in range(d)]
    probe = np.stack(np.meshgrid(*per_axis, indexing="ij"), axis=-1).reshape(-1, d)
    horizon = check_positive_int(horizon, "horizon")
    # a time-variant system: the times 0 … N - 2 where the first plan integrates against the grid
    std = _smallest_noise_std(system, probe, range(max(horizon - 1, 1)) if system.time_variant else (0,))
    counts = np.ceil((hi - lo) / (spacing_std * std)).astype(int) + 1
    total = math.prod(int(n) for n in counts)                 # Python ints: no int64 overflow
    if total > MAX_GRID_POINTS:
        narrowed = system.has_constant_noise and bool(np.any(std < (1 - 1e-12) * np.sqrt(np.diag(system.process_noise))))
        raise ValueError(f"grid: the default grid over the system's region, spaced {spacing_std} process-noise "
                         f"std per axis{' (narrowed for its correlated noise)' if narrowed else ''}, would have "
                         f"{counts.tolist()} = {total:.3g} points, more than "
                         f"MAX_GRID_POINTS = {MAX_GRID_POINTS:.0e}; pass grid=FixedGrid.box(lower, upper, counts) "
                         f"or give the system a smaller region")
    return FixedGrid.box(lo, hi, counts)


def _box_from_triple(grid, d: int) -> FixedGrid:
    """FixedGrid.box of a ``grid`` setting (lower, upper, counts): for a scalar state the three
    may be numbers, and one count serves every axis; a refusal names the setting."""
    lower, upper, counts = grid
    if d == 1:
        lower, upper = np.atleast_1d(lower), np.atleast_1d(upper)
    if isinstance(counts, (int, np.integer)) and not isinstance(counts, bool):
        counts = [int(counts)] * d
    try:
        return FixedGrid.box(lower, upper, counts)
    except (TypeError, ValueError) as exc:
        example = "(0.0, 6.0, 50)" if d == 1 else f"({[0.0] * d}, {[1.0] * d}, {[20] * d})"
        raise type(exc)(f"grid: {exc} (the setting is (lower (d,), upper (d,), counts (d,) or one count for every "
                        f"axis), e.g. {example} for this state of dimension {d}; got {grid!r})") from None


def _as_grid(grid, system: System, horizon: int = 1) -> FixedGrid:
    if grid is None:
        return default_grid(system, horizon=horizon)
    if isinstance(grid, (tuple, list)) and len(grid) == 3:
        grid = _box_from_triple(grid, system.state_dim)
    if not isinstance(grid, FixedGrid):
        raise TypeError("grid must be a FixedGrid, a (lower, upper, counts) triple, or None for the default")
    if grid.dim != system.state_dim:
        raise ValueError(f"grid has dimension {grid.dim} but the system's state has {system.state_dim} "
                         f"(lower, upper and counts need one entry per state variable)")
    axes = grid.axes
    single = [] if axes is None else [j for j, a in enumerate(axes) if a.size < 2]
    if single:
        raise ValueError(f"grid has a single point on axis {single[0]}; the value function is a Dirac "
                         f"mixture on the grid's points, weighted by their cells, so every axis needs at least "
                         f"2 (with 1, no belief is covered and every step falls back to the tree search)")
    return grid


def _model_quantised(a: np.ndarray, n_component_axes: int) -> tuple:
    """The model's numbers ``a`` (..., components) as integer multiples of 2^-QUANTUM_BITS of each
    component's largest magnitude over the leading (point, input) axes (version 4), with those
    scales' exponents and where ``a`` is finite. Another machine's libm or SIMD path moves a's
    last bits; a number then crosses a rounding boundary with odds near 2^-31 per number (at 40
    significant bits, 2^-12: one of the 17 000 numbers of the robot's grid almost surely did).
    Scaled per component, a variance of 1e-13 beside one of 1 is still told apart."""
    a = np.asarray(a, dtype=float)
    finite = np.isfinite(a)
    a = np.where(finite, a, 0.0)
    lead = tuple(range(a.ndim - n_component_axes))
    top = np.max(np.abs(a), axis=lead, keepdims=True)
    _, e = np.frexp(top * (1.0 + 2.0 ** -10))       # (not at an exact power of two, as 8.0 is)
    q = np.ldexp(1.0, e - _QUANTUM_BITS)
    return np.round(a / q).astype(np.int64), e.astype(np.int64), finite


def _system_digests(system: System, grid: FixedGrid, times, version: int, memo: dict | None = None,
                    grid_key: str = "") -> tuple[str, str | None]:
    """(``meta["system"]``, ``meta["system_on_grid"]``) of ``_fingerprint``: a and Q at 16 probe
    points of the grid's box under every input (version 1: one random input per point) at each
    time of ``times``; from version 4 at every grid point too, in blocks of bounded size (a
    constant Q once, at the probes), None for it before. ``memo``: version 4's digests of each
    time, kept for later calls on the same system (keyed by the grid's digest ``grid_key``), so
    that the files of many start times evaluate the model over the grid once per time."""
    rng = np.random.default_rng(20070709)
    lo, hi = grid.points.min(axis=0), grid.points.max(axis=0)
    probe = rng.uniform(lo, hi, size=(16, system.state_dim))
    if version == 1:
        u = system.inputs[rng.integers(system.n_inputs, size=16)]
    else:                                   # broadcast to (16, |U|, ...): every point, every input
        probe, u = probe[:, None, :], system.inputs[None]

    def update(h, a, n_component_axes):
        a = np.ascontiguousarray(a, dtype=float)
        h.update(repr(a.shape).encode())
        if version >= 4:
            for part in _model_quantised(a, n_component_axes):
                h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update((significant(a) if version >= 3 else np.round(a, 10)).tobytes())

    h = hashlib.sha256()
    update(h, system.inputs, 1)
    if version < 4:
        for t in times:
            update(h, system.mean_next(probe, u, t), 1)
            update(h, system.process_cov(probe, u, t), 2)
        return h.hexdigest()[:16], None
    g = hashlib.sha256()
    pts, d, n_u = grid.points, system.state_dim, system.n_inputs
    block = max(1, _FINGERPRINT_VALUES // (n_u * (d + d * d)))
    for t in times:
        key = (version, int(t), grid_key)
        sub = None if memo is None else memo.get(key)
        if sub is None:
            at_probes, on_grid = hashlib.sha256(), hashlib.sha256()
            update(at_probes, system.mean_next(probe, u, t), 1)
            update(at_probes, system.process_cov(probe, u, t), 2)
            for b in range(0, pts.shape[0], block):
                x = pts[b:b + block, None, :]
                update(on_grid, system.mean_next(x, system.inputs[None], t), 1)
                if not system.has_constant_noise:
                    update(on_grid, system.process_cov(x, system.inputs[None], t), 2)
            sub = (at_probes.digest(), on_grid.digest())
            if memo is not None:
                memo[key] = sub
        h.update(sub[0])
        g.update(sub[1])
    return h.hexdigest()[:16], g.hexdigest()[:16]


def _fingerprint(system: System, reward: Reward | TimeVariantReward, grid: FixedGrid, horizon: int,
                 k0: int = 0, *, probe_horizon: int | None = None, version: int = _FINGERPRINT_VERSION,
                 memo: dict | None = None) -> dict:
    """Hashes identifying what a value function was built for.

    The system's a and Q are probed at 16 points of the grid's box under every input (version
    2; version 1, kept to check old files, under one random input per point). A time-invariant
    system is probed at k = 0; a time-variant one at every time k0 … k0 + N - 1 of the plan
    that starts at k0 (N is ``probe_horizon``, by default ``horizon``). A time-variant reward is
    hashed as the plan's reward ``reward.at(k0, N)`` (its stages k0 … k0 + N - 1 and terminal of
    k0 + N), a plain one as itself. ``start_time`` is k0 when the system or the reward is
    time-variant, else None: that value function serves every start time. Version 4 hashes a
    and Q at every grid point under every input too (``system_on_grid``).

    ``memo``: a dict kept by the caller for one system (``_system_digests``): the model is
    then evaluated over the grid once per time, however many files are checked.
    """
    n_probe = horizon if probe_horizon is None else probe_horizon
    times = range(k0, k0 + n_probe) if system.time_variant else (0,)

    def digest(arrays):
        h = hashlib.sha256()
        for a in arrays:
            a = np.ascontiguousarray(a, dtype=float)
            h.update(repr(a.shape).encode())
            h.update((significant(a) if version >= 3 else np.round(a, 10)).tobytes())
        return h.hexdigest()[:16]

    if reward.time_variant:   # the plan of the value function's own horizon: another horizon shows alone
        plan, n_stages = reward.at(k0, n_probe), n_probe
    else:
        plan, n_stages = reward, (horizon if reward.is_stage_dependent else 1)
    rparts = []
    for n in range(n_stages):
        st = plan.stage(n)
        rparts += [st.state.gm_weights, st.state.gm_means, st.state.gm_covs, st.state.dm_weights,
                   st.state.dm_points, st.input_values(system.n_inputs)]
    t = plan.terminal
    rparts += [t.gm_weights, t.gm_means, t.gm_covs, t.dm_weights, t.dm_points]
    grid_digest = digest([grid.points, grid.weights])
    sys_digest, on_grid_digest = _system_digests(system, grid, times, version, memo, grid_digest)
    meta = {"system": sys_digest, "reward": digest(rparts),
            "grid": grid_digest, "horizon": int(horizon),
            "start_time": int(k0) if _plans_differ(system, reward) else None}
    if version >= 4:    # the model where the build reads it (compared only on the same grid)
        meta["system_on_grid"] = on_grid_digest
    if version >= 2:
        meta["fingerprint"] = int(version)
    return meta


def _values_digest(arrays: Mapping) -> str:
    """SHA-256 of a saved value function's arrays (names, dtypes, shapes, bytes; the header
    aside): a file whose numbers were edited after the save is refused."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != "header"):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _plan_key(meta: dict) -> tuple:
    """What a value function was built for but its start time (its ``meta`` without it): equal
    for the start times of a time-invariant system whose plans have the same reward."""
    return tuple(sorted((key, value) for key, value in meta.items() if key != "start_time"))


@dataclass(frozen=True, eq=False)
class ValueFunction:
    """The offline value functions J_1 … J_N of one horizon on one grid.

    ``stages[n - 1]`` is J_n as a MixtureFunction (GM part: g_n^x; DM part: the grid).
    ``build_time_s`` is the offline wall time; ``meta`` identifies system, reward, grid, N and
    the start time (``start_time``).
    """

    stages: tuple
    grid: FixedGrid
    horizon: int
    meta: dict
    build_time_s: float = 0.0

    @property
    def start_time(self) -> int | None:
        """The time k of stage 0 of the plan this serves (when the system or the reward is
        time-variant), or None: a time-invariant system's with a time-invariant reward, which
        serves every k."""
        return self.meta.get("start_time")

    def J(self, n: int) -> MixtureFunction:
        what = f"a stage 1..{self.horizon} (value functions exist for those)"
        n = check_index(n, "n", what)
        if not 1 <= n <= self.horizon:
            raise ValueError(f"n must be {what}, got {n}")
        return self.stages[n - 1]

    def save(self, path) -> None:
        """Write to an .npz file atomically."""
        arrays = {"grid_points": self.grid.points, "grid_weights": self.grid.weights}
        if self.grid.lower is not None:
            arrays["grid_lower"], arrays["grid_upper"] = self.grid.lower, self.grid.upper
        for n, J in enumerate(self.stages, start=1):
            for key in ("gm_weights", "gm_means", "gm_covs", "dm_weights", "dm_points"):
                arrays[f"J{n}_{key}"] = getattr(J, key)
        header = dict(self.meta, format=_FORMAT, build_time_s=self.build_time_s, values=_values_digest(arrays))
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        atomic_write(os.fspath(path), buffer.getvalue(), suffix=".npz.part")

    @classmethod
    def load(cls, path, system: System | None = None, reward: Reward | TimeVariantReward | None = None,
             grid: FixedGrid | None = None, horizon: int | None = None, *,
             k0: int | None = None) -> "ValueFunction":
        """Read a saved value function; refuse a corrupt file or one built for something else.

        With ``system`` and ``reward`` given, as ``check_matches`` (grid, horizon: the file's
        own by default; ``k0``: the start time it is to serve, by default the one it records).
        """
        if system is not None and reward is None:
            raise TypeError("reward must be given with system: the fingerprint covers both")
        if k0 is not None:
            k0 = _check_start_time(k0, "k0")
            if system is None:
                raise TypeError("k0 is checked against a system: give system and reward with it")
        try:
            with np.load(os.fspath(path), allow_pickle=False) as archive:
                data = {name: archive[name] for name in archive.files}      # each member read once
            header = json.loads(bytes(data["header"]).decode())
            if header.get("format") != _FORMAT:
                raise ValueError("format")
            N = int(header["horizon"])
            start = header.get("start_time")
            if start is not None:
                start = _check_start_time(start, "start_time")
            g = FixedGrid(data["grid_points"], data["grid_weights"], data.get("grid_lower"), data.get("grid_upper"))
            stages = tuple(MixtureFunction(**{key: data[f"J{n}_{key}"] for key in
                                              ("gm_weights", "gm_means", "gm_covs", "dm_weights", "dm_points")})
                           for n in range(1, N + 1))
            if any(name.startswith(f"J{N + 1}_") for name in data):
                raise ValueError(f"it holds value functions beyond its horizon {N}")
            if "values" in header and _values_digest(data) != header["values"]:   # (written since the checksum)
                raise ValueError("its numbers are not those it was saved with (checksum)")
        except FileNotFoundError:
            raise
        except Exception as exc:  # any decoding problem means the file is not a value function
            raise ValueError(f"{os.fspath(path)!r} is not a readable value-function file ({exc})") from None
        meta = {key: header[key] for key in ("system", "reward", "grid", "horizon")}
        meta["start_time"] = start
        if "system_on_grid" in header:
            meta["system_on_grid"] = header["system_on_grid"]
        version = header.get("fingerprint", 1)
        if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= _FINGERPRINT_VERSION:
            raise ValueError(f"{os.fspath(path)!r} records fingerprint version {version!r}; this nmpc-compare "
                             f"reads versions 1 to {_FINGERPRINT_VERSION} (a newer one wrote it?)")
        if version >= 2:
            meta["fingerprint"] = version
        vf = cls(stages, g, N, meta, float(header.get("build_time_s", 0.0)))
        if system is not None:
            vf.check_matches(system, reward, grid if grid is not None else g, horizon if horizon else N, k0=k0)
        return vf

    def check_matches(self, system: System, reward: Reward | TimeVariantReward, grid: FixedGrid, horizon: int,
                      *, k0: int | None = None, memo: dict | None = None) -> None:
        """Refuse this value function for another system, reward, grid, horizon or start time.

        ``k0``: the start time it is to serve. With a time-variant system or reward the value
        function serves only the start time it was built for; None checks it against the one it
        records. Otherwise it serves every k0. ``memo``: as for ``_fingerprint`` (one system's).
        """
        if k0 is not None:
            k0 = _check_start_time(k0, "k0")
        if not isinstance(reward, REWARD_TYPES):
            raise TypeError(f"reward must be a Reward or TimeVariantReward, got {type(reward).__name__}")
        if _plans_differ(system, reward):
            what = _what_varies(system, reward)
            if self.start_time is None:
                raise ValueError(f"value function records no start time (it was built for a time-invariant "
                                 f"system and reward, or saved before start times were recorded), but the "
                                 f"{what} {'are' if ' and ' in what else 'is'} time-variant and needs the one "
                                 f"built for its start time k: build_value_function(..., k0=k)")
            if k0 is not None and k0 != self.start_time:
                raise ValueError(f"value function was built for start time k = {self.start_time}, not "
                                 f"k = {k0}; a time-variant {what} needs the one of each start time")
            k0 = self.start_time
        elif self.start_time is not None:
            # told apart by the system's probes (made at k = 0 alone for a time-invariant one)
            same_system = self.meta.get("system") == _fingerprint(
                system, reward, grid, horizon, probe_horizon=self.horizon,
                version=self.meta.get("fingerprint", 1))["system"]
            if same_system:
                raise ValueError(f"value function was built for start time k = {self.start_time} of a "
                                 "time-variant reward, but the reward is time-invariant (and so is the "
                                 "system): one value function, built for it, serves every start time")
            raise ValueError(f"value function was built for start time k = {self.start_time} of a "
                             "time-variant system (or of a time-variant reward on another system), but "
                             "the system is time-invariant and so is the reward")
        # the system is probed at the times this value function covers, so that another horizon
        # is reported as that alone
        want = _fingerprint(system, reward, grid, horizon, k0 or 0, probe_horizon=self.horizon,
                            version=self.meta.get("fingerprint", 1), memo=memo)
        wrong = [key for key in _META_KEYS if want[key] != self.meta.get(key)]
        if ("system_on_grid" in want and "system" not in wrong and "grid" not in wrong
                and want["system_on_grid"] != self.meta.get("system_on_grid")):
            wrong.insert(0, "system")        # one that differs only at the grid's points (version 4)
        if wrong:
            raise ValueError(f"value function was built for another {', '.join(wrong)} "
                             f"(file: {self.meta}, expected: {want})")

    def expected_next(self, n: int, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
        """E{J_n(x')} for Gaussians x' ~ N(means (..., d), covs (..., d, d)) -> (...,)."""
        one = np.ones(means.shape[:-1] + (1,))
        return self.J(n).expect_under_gm(one, means[..., None, :], covs[..., None, :, :])


def _separable(grid: FixedGrid | None, q: np.ndarray) -> bool:
    """Whether N(mu_i; m, q) over the grid factorises over its axes: a tensor grid, q diagonal."""
    return grid is not None and grid.axes is not None and np.count_nonzero(q - np.diag(np.diag(q))) == 0


class _ExpectationUnderQ:
    """E{J(x')} for x' ~ N(m, Q) at many means m (..., d), for one fixed Q (constant noise).

    GM part: sum_j v_j N(m; n_j, D_j + Q), the GM smoothed by Q. DM part: sum_i u_i N(p_i; m, Q),
    one ``SharedCovarianceKernel``; ``extra`` (K-1 more weight vectors over the DM points) is
    evaluated in the same pass. Returns (..., K); column 0 is E{J}.
    """

    def __init__(self, J: MixtureFunction, Q: np.ndarray, extra: np.ndarray | None = None,
                 grid: FixedGrid | None = None):
        self._gm = MixtureFunction(gm_weights=J.gm_weights, gm_means=J.gm_means, gm_covs=J.gm_covs + Q,
                                   dim=J.dim, validate=False)
        weights = J.dm_weights[:, None] if extra is None else np.column_stack([J.dm_weights, extra])
        self._k = weights.shape[1]
        self._parts = []
        n_rest = J.n_dm
        if _separable(grid, Q) and J.n_dm >= grid.n_points \
                and np.array_equal(J.dm_points[-grid.n_points:], grid.points):
            # the grid part (last, by construction) factorises over the axes
            n_rest = J.n_dm - grid.n_points
            self._parts.append(kernels.SeparableGridKernel(grid.axes, weights[n_rest:], Q))
        if n_rest:
            self._parts.append(kernels.SharedCovarianceKernel(J.dm_points[:n_rest], weights[:n_rest], Q))

    def __call__(self, means: np.ndarray) -> np.ndarray:
        out = None
        for part in self._parts:
            out = part(means) if out is None else out + part(means)
        if out is None:
            out = np.zeros(means.shape[:-1] + (self._k,))
        out[..., 0] += self._gm.evaluate_gm(means)
        return out


#: Above this many entries (|U| G^2) the grid transition matrix is not stored (8 bytes each,
#: 32 MB here; its build needs a few times that): larger grids integrate each backup afresh.
MAX_TRANSITION_ENTRIES = 4_000_000


#: With process noise that varies with x, u or k, every kernel against the grid is a Gaussian of
#: its own: about 2e7 of them a second on one core here, summed pairwise. With diagonal noise on
#: a uniform tensor grid the compiled windowed sum covers only the grid points in each kernel's
#: window, at about 3e8 points a second (a review measured 3e8-9e8), so a window point costs
#: about WINDOWED_COST of a pairwise kernel. A DP controller whose online step would cost more
#: than MAX_ONLINE_KERNELS pairwise kernels (~5 s a step), or whose offline build more than
#: MAX_BUILD_KERNELS (~15 min), is refused at construction.
MAX_ONLINE_KERNELS = 1e8
MAX_BUILD_KERNELS = 2e10
PAIRWISE_PER_S = 2e7
WINDOWED_PER_S = 3e8
WINDOWED_COST = PAIRWISE_PER_S / WINDOWED_PER_S


def _diagonal_grid_kernel(system: System, grid: FixedGrid, weights: np.ndarray):
    """A SeparableGridKernel over the grid with ``weights`` (G, K) for per-mean diagonal
    covariances, when the noise is diagonal (everywhere) and the grid a uniform tensor grid;
    else None. Its sums are windowed to WINDOW_STD per axis: far fewer kernels than G."""
    if system.has_constant_noise or not system.has_diagonal_noise or grid.axes is None:
        return None
    kern = kernels.SeparableGridKernel(grid.axes, np.ascontiguousarray(weights, dtype=float).reshape(grid.n_points, -1),
                                       None)
    return kern if kern._uniform else None


def _expected_under_varying_noise(system: System, grid: FixedGrid, J: MixtureFunction, m: np.ndarray,
                                  c: np.ndarray) -> np.ndarray:
    """E{J(x')} for x' ~ N(m (..., d), c (..., d, d)) -> (...,), each mean with its own noise.
    J's grid part (its last G Dirac points, as the backups build it) is summed windowed per
    mean when the noise is diagonal on a uniform tensor grid; everything else pairwise."""
    one = np.ones(m.shape[:-1] + (1,))
    G = grid.n_points
    if J.n_dm >= G and np.array_equal(J.dm_points[-G:], grid.points):
        diag = _diagonal_grid_kernel(system, grid, J.dm_weights[-G:])
        if diag is not None:
            rest = MixtureFunction(gm_weights=J.gm_weights, gm_means=J.gm_means, gm_covs=J.gm_covs,
                                   dm_weights=J.dm_weights[:-G], dm_points=J.dm_points[:-G],
                                   dim=system.state_dim, validate=False)
            d = system.state_dim
            var = np.diagonal(np.broadcast_to(c, m.shape + (d,)), axis1=-2, axis2=-1)
            grid_part = diag.with_variances(m.reshape(-1, d), var.reshape(-1, d))[:, 0].reshape(m.shape[:-1])
            return rest.expect_under_gm(one, m[..., None, :], c[..., None, :, :]) + grid_part
    return J.expect_under_gm(one, m[..., None, :], c[..., None, :, :])


def _window_points(system: System, grid: FixedGrid, horizon: int, k0: int = 0) -> int:
    """Grid points in one diagonal kernel's window, on average: over a lattice of the grid's box
    (at most 4096 points), every input and the plan's times k0 … k0 + N - 2 (the costliest), the
    nodes per axis within WINDOW_STD std of a(x, u), clipped to the grid, multiplied over the axes."""
    axes = grid.axes
    d = system.state_dim
    n = max(2, min(65, int(round(4096 ** (1.0 / d)))))
    probe = np.stack(np.meshgrid(*[np.linspace(a[0], a[-1], n) for a in axes], indexing="ij"),
                     axis=-1).reshape(-1, d)
    times = range(k0, k0 + max(horizon - 1, 1)) if system.time_variant else (0,)
    worst = 0.0
    for t in times:
        mean = system.mean_next(probe[:, None, :], system.inputs[None, :, :], t)          # (P, |U|, d)
        std = np.sqrt(np.diagonal(system.process_cov(probe[:, None, :], system.inputs[None, :, :], t),
                                  axis1=-2, axis2=-1))
        points = np.ones(mean.shape[:-1])
        for j, a in enumerate(axes):
            lo = np.searchsorted(a, mean[..., j] - WINDOW_STD * std[..., j], side="left")
            hi = np.searchsorted(a, mean[..., j] + WINDOW_STD * std[..., j], side="right")
            points = points * np.maximum(hi - lo, 0)
        worst = max(worst, float(np.mean(points)))
    return max(1, int(np.ceil(worst)))


def _kernel_reach(system: System, grid: FixedGrid, horizon: int, k0: int = 0) -> tuple[int, bool]:
    """(grid points one kernel sum covers, whether they are window points of the compiled sum):
    its window with diagonal noise on a uniform grid, else every grid point."""
    if _diagonal_grid_kernel(system, grid, np.zeros(grid.n_points)) is not None:
        return _window_points(system, grid, horizon, k0), True
    return grid.n_points, False


def _transition_matrix_kept(system: System, grid: FixedGrid, horizon: int) -> bool:
    """Whether build_value_function computes the grid's transition matrix once (pairwise)."""
    return horizon > 2 and not system.time_variant and system.n_inputs * grid.n_points ** 2 <= MAX_TRANSITION_ENTRIES


def dp_kernel_counts(system: System, grid: FixedGrid, horizon: int, points_per_axis: int,
                     k0: int = 0) -> tuple[int, int]:
    """(kernel evaluations of one online step, of one offline build) against the grid, for noise
    that varies with x, u or k ((0, 0) for constant noise, whose kernels are factorised or
    shared). The online count is for a one-component belief (L = points_per_axis^d). With
    diagonal noise on a uniform tensor grid each kernel sum covers only its window of the grid
    (window points, each about WINDOWED_COST of a pairwise kernel); a build that keeps the
    transition matrix computes it once, pairwise."""
    return _costs(system, grid, horizon, points_per_axis, k0)[:2]


def _costs(system: System, grid: FixedGrid, horizon: int, points_per_axis: int, k0: int = 0) -> tuple:
    """(online count, build count, grid points per kernel sum, whether windowed)."""
    if system.has_constant_noise:
        return 0, 0, 0, False
    nu, G = system.n_inputs, grid.n_points
    reach, windowed = _kernel_reach(system, grid, horizon, k0)
    online = nu * points_per_axis ** system.state_dim * reach if horizon > 1 else 0
    if _transition_matrix_kept(system, grid, horizon):
        return online, nu * G * G, reach, windowed
    return online, max(horizon - 2, 0) * nu * G * reach, reach, windowed


def _refuse_costly(system: System, grid: FixedGrid, horizon: int, points_per_axis: int, built: bool,
                   k0: int = 0, per_start: bool = False) -> None:
    """Refuse a DP whose online step or offline build would cost too much (``per_start``: the
    plans differ by start time for another reason than the system, a time-variant reward, so
    that the build is repeated for every start time; it only changes the message)."""
    online, build, reach, windowed = _costs(system, grid, horizon, points_per_axis, k0)
    if not online and not build:
        return
    nu, G, d = system.n_inputs, grid.n_points, system.state_dim
    what = (f"grid points in kernel windows (W = {reach} on average; one costs about "
            f"{WINDOWED_COST:.2g} of a pairwise kernel)") if windowed else "Gaussian kernels"
    scale, rate = (WINDOWED_COST, WINDOWED_PER_S) if windowed else (1.0, PAIRWISE_PER_S)
    fix = ("pass a coarser grid=FixedGrid.box(lower, upper, counts) (or a smaller region on the "
           "System), fewer points_per_axis, or use stochastic-tree")
    R = "W" if windowed else "G"
    if online * scale > MAX_ONLINE_KERNELS:
        raise ValueError(f"grid: with process noise that varies with x, u or k, each DP step evaluates "
                         f"|U| x L x {R} = {nu} x {points_per_axis}^{d} x {reach} = {online:.2g} {what} "
                         f"(about {online / rate:.0f} s), more than MAX_ONLINE_KERNELS = "
                         f"{MAX_ONLINE_KERNELS:.0e} pairwise kernels' worth; {fix}")
    kept = _transition_matrix_kept(system, grid, horizon)
    if not built and (build if kept else build * scale) > MAX_BUILD_KERNELS:
        every = (f" (and again for every start time of a time-variant "
                 f"{'system' if system.time_variant else 'reward'})" if system.time_variant or per_start else "")
        raise ValueError(f"grid: with process noise that varies with x, u or k, the DP build evaluates "
                         f"(N - 2) x |U| x G x {R} = {horizon - 2} x {nu} x {G} x {reach} = {build:.2g} {what} "
                         f"(about {build / rate / 60:.0f} min){every}, more than MAX_BUILD_KERNELS = "
                         f"{MAX_BUILD_KERNELS:.0e} pairwise kernels' worth; {fix}")


def _grid_kernel_matrix(grid: FixedGrid, means: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """N(mu_j; means_b, covs_b) for every grid point j: (B, G), for means (B, d), covs (B, d, d).

    A constant diagonal covariance on a tensor grid factorises over the axes (one outer
    product of 1-D kernels); otherwise the pairwise log kernels are exponentiated.
    """
    q = kernels.shared_cov(covs)
    if q is not None and _separable(grid, q):
        return kernels.SeparableGridKernel(grid.axes, np.zeros((grid.n_points, 1)), q).matrix(means)   # weights unused
    return np.exp(kernels.log_normal_pairwise(grid.points, means, covs))


def build_value_function(system: System, reward: Reward | TimeVariantReward, horizon: int, grid=None, *,
                         k0: int = 0) -> ValueFunction:
    """Dynamic programming J_N … J_1 on a fixed grid (``k0``: the time of stage 0).

    ``reward``: a ``Reward``, or a ``TimeVariantReward``, of which the plan that starts at k0 is
    used, ``reward.at(k0, horizon)`` (stages k0 … k0 + N - 1, terminal of k0 + N). The result
    records ``start_time = k0`` when the system or the reward is time-variant, and None when
    neither is (that value function serves every start time).

    For a time-invariant system the grid is a finite Markov chain: the kernel matrix
    T_u[i, j] = N(mu_j; a(mu_i, u), Q(mu_i, u)) and the expected stage rewards are computed
    once, and every backup against a J_{n+1} with a grid part is one matrix-vector product,
    z_u = E{g_{n+1}^x} + T_u (omega * b_{n+1}). Time-variant systems (or grids too large for
    T) integrate each backup afresh.
    """
    import time

    horizon = check_positive_int(horizon, "horizon")
    k0 = _check_start_time(k0, "k0")
    if not isinstance(system, System):
        raise TypeError(f"system must be a System, got {type(system).__name__}")
    if not isinstance(reward, REWARD_TYPES):
        raise TypeError(f"reward must be a Reward or TimeVariantReward, got {type(reward).__name__}")
    plan = reward.at(k0, horizon)           # the reward itself, unless it is time-variant
    plan.check(system.state_dim, system.n_inputs, horizon)
    grid = _as_grid(grid, system, horizon)
    t0 = time.perf_counter()
    mu, omega = grid.points, grid.weights
    nu, G = system.n_inputs, grid.n_points
    pts = np.broadcast_to(mu, (nu,) + mu.shape)
    us = system.inputs[:, None, :]
    fixed = not system.time_variant
    if fixed:
        means = system.mean_next(pts, us, k0)                          # (|U|, G, d)
        covs = system.process_cov(pts, us, k0)                         # (|U|, G, d, d)
        _check_model_finite(system, mu, means, covs, k0)
    T = None
    if fixed and horizon > 2 and nu * G * G <= MAX_TRANSITION_ENTRIES:
        T = _grid_kernel_matrix(grid, means.reshape(nu * G, -1),
                                covs.reshape((nu * G,) + covs.shape[-2:])).reshape(nu, G, G)
    expected_state = {}     # id(MixtureFunction) -> E{g^x(x')} at every (u, mu_i): (|U|, G)

    def expect(J, n):
        if not fixed:
            m, c = system.mean_next(pts, us, k0 + n), system.process_cov(pts, us, k0 + n)
            _check_model_finite(system, mu, m, c, k0 + n)
        else:
            m, c = means, covs
        if system.has_constant_noise:
            return _ExpectationUnderQ(J, system.process_noise, grid=grid)(m)[..., 0]
        return _expected_under_varying_noise(system, grid, J, m, c)

    J = plan.terminal
    stages = [J]
    best = None
    for n in range(horizon - 1, 0, -1):
        if T is not None and best is not None:          # J_{n+1} = g_{n+1}^x + grid part
            g_next = plan.stage(n + 1).state
            if id(g_next) not in expected_state:
                expected_state[id(g_next)] = expect(g_next, n)
            z = expected_state[id(g_next)] + T @ (omega * best)                # (|U|, G)
        else:
            z = expect(J, n)                                                   # (|U|, G)
        stage = plan.stage(n)
        best = np.max(stage.input_values(nu)[:, None] + z, axis=0)     # (G,)
        if not np.all(np.isfinite(best)):
            i = int(np.flatnonzero(~np.isfinite(best))[0])
            raise FloatingPointError(f"the value function J_{n} is not finite ({best[i]}) at grid point "
                                     f"{mu[i].tolist()}; check the reward and the noise there")
        J = stage.state + MixtureFunction(dm_weights=omega * best, dm_points=mu, validate=False,
                                          dim=system.state_dim)
        stages.append(J)
    stages.reverse()
    meta = _fingerprint(system, reward, grid, horizon, k0)
    return ValueFunction(tuple(stages), grid, horizon, meta, time.perf_counter() - t0)


def _check_model_finite(system: System, mu, means, covs, k: int) -> None:
    """Refuse a grid where a_k or Q_k is not finite (means (|U|, G, d), covs (|U|, G, d, d)),
    naming the first such grid point and input: it would make the whole value function NaN."""
    bad = ~np.isfinite(means).all(axis=-1) | ~np.isfinite(covs).all(axis=(-2, -1))      # (|U|, G)
    if bad.any():
        j, i = (int(v[0]) for v in np.nonzero(bad))
        raise ValueError(f"grid: the system's a(x, u) or Q(x, u) is not finite at the grid point x = "
                         f"{mu[i].tolist()} under u = {system.inputs[j].tolist()} (k = {k}; {int(bad.sum())} "
                         f"of {bad.size} point-input pairs); give a grid (or the system a region) "
                         f"inside the model's domain")


_KINDS = ("a ValueFunction, the path of a saved one, the path of a folder of saved ones, or "
          "(time-variant system or reward) a mapping {k: ValueFunction or path}")


def _one_value_function(item, label: str, kinds: str = "a ValueFunction or the path of a saved .npz file"):
    """A ValueFunction from one ValueFunction or path; errors name ``label``."""
    if isinstance(item, ValueFunction):
        return item
    if not isinstance(item, (str, os.PathLike)):
        raise TypeError(f"{label} must be {kinds}, got {type(item).__name__}")
    if os.path.isdir(item):
        raise ValueError(f"{label}: {os.fspath(item)!r} is a folder; expected {kinds}")
    if not os.path.exists(item):
        raise FileNotFoundError(f"{label}: no such file or folder {os.fspath(item)!r}; expected {kinds}")
    try:
        return ValueFunction.load(item)
    except ValueError as exc:
        raise ValueError(f"{label}: {exc}") from None


def _mapping_start_time(key) -> int:
    """A start time from a mapping key: an int k >= 0, or its decimal string (as after JSON)."""
    if isinstance(key, str) and key.isdecimal():
        return int(key)
    if isinstance(key, bool) or not isinstance(key, (int, np.integer)) or key < 0:
        raise ValueError(f"value_function: the mapping's keys must be start times k (non-negative "
                         f"integers), got {key!r}")
    return int(key)


def _value_function_folder(folder, time_variant: bool) -> dict:
    """{recorded start time: (ValueFunction, label)} from every .npz in ``folder``
    (``time_variant``: whether the plans differ by start time, a time-variant system or reward)."""
    folder = os.fspath(folder)
    names = sorted(n for n in os.listdir(folder) if n.endswith(".npz") and os.path.isfile(os.path.join(folder, n)))
    if not names:
        raise ValueError(f"value_function: the folder {folder!r} holds no .npz value-function files")
    if not time_variant and len(names) > 1:
        raise ValueError(f"value_function: the folder {folder!r} holds {len(names)} value-function files "
                         f"({', '.join(names)}), but a time-invariant system uses one for every start time "
                         f"(its reward being time-invariant too)")
    out, where = {}, {}
    for name in names:
        path = os.path.join(folder, name)
        label = f"value_function: {path!r}"
        vf = _one_value_function(path, "value_function")
        k = vf.start_time
        if k is not None and k in out:      # (None, when the plans vary: refused by the check)
            raise ValueError(f"value_function: {where[k]!r} and {path!r} both hold start time k = {k}")
        out[k], where[k] = (vf, label), path
    return out


@register_controller("stochastic-dp")
class DynamicProgrammingController(Controller):
    """Online step from an offline value function: one hybrid prediction per input against J_1.

    value_function : None to build the value function here, or the offline work of an earlier
        build (each one checked against system, reward, grid, horizon and start time):

        - a ``ValueFunction``, or the path of one saved by ``ValueFunction.save``;
        - the path of a folder of them, as written by ``save_value_functions`` (every ``*.npz``
          in it is read; each file is placed at the start time it records);
        - for a time-variant system or reward, a mapping {k: ValueFunction or path} by start time k.

        A time-invariant system with a ``Reward`` has one value function, which serves every k.
        A time-variant system (a_k, Q_k) or a ``TimeVariantReward`` (whose plan at k is
        ``reward.at(k, N)``) needs one per start time k: those not supplied are built on first
        use of each k, before the step's clock starts, and kept, up to ``MAX_START_TIMES``
        (supplied ones are always kept). On a time-invariant system, start times whose plans
        have the same reward (a schedule that repeats, a reference that holds) share one build
        (``ValueFunction.start_time`` still records each k). ``value_function_at(k)`` returns
        (and if need be builds) the one of start time k; ``save_value_functions(folder)`` saves
        all that are held.
    grid : the DP grid (FixedGrid, (lower, upper, counts), or None for ``default_grid``, or
        the supplied value functions' grid); a box grid spaced more than ``MAX_SPACING_STD``
        process-noise std on some axis is refused (its values alias; docs/hybrid_densities.md).
    min_grid_mass : below this predicted mass on the grid (or above 2 - min_grid_mass) the step
        falls back to the tree search, and says whether the belief or its prediction leaves the
        grid or the grid is too coarse for it.
    points_per_axis, placement, spread : the online Dirac placement, as for stochastic-tree.

    The fallback (``_fall_back``) is a stochastic-tree of the controller's reward over its own
    horizon N' <= N (``FALLBACK_SEQUENCES``): from time k it plans with ``reward.at(k, N')``,
    the first N' stages of the DP's plan and the terminal reward of a plan that ends at k + N'.
    For a ``Reward`` that is its one terminal g_N, as for any horizon; for a
    ``TimeVariantReward`` the terminal of time k + N' (the time at which the fallback's last
    state is scored), not that of k + N, which would score the state at k + N' with the
    reward of a later time. For N' = N (the paper's N = 4 with |U| = 3) it is the DP's plan.

    Offline once, then reuse (time-variant system or reward)::

        dp = DynamicProgrammingController(system, reward, horizon=4)
        for k in range(T):
            dp.value_function_at(k)               # builds the value function of start time k
        dp.save_value_functions("vf")             # vf/value_function_k0.npz, ...
        dp = DynamicProgrammingController(system, reward, horizon=4, value_function="vf")
    """

    name = "stochastic-dp"
    default_estimator = "measurement"      # the paper's N(y_k, R)

    @staticmethod
    def result_constants() -> dict:
        """Package constants that shape its results (recorded by studies): the length of the
        fallback tree search, the default grid and the grid-mass check."""
        from .. import interface
        return {"FALLBACK_SEQUENCES": FALLBACK_SEQUENCES, "EXHAUSTIVE_MEMORY_LIMIT": interface.EXHAUSTIVE_MEMORY_LIMIT,
                "GRID_RULES": GRID_RULES}

    #: Built value functions held besides the supplied ones; beyond it the built ones are dropped.
    MAX_START_TIMES = 4096

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None, grid=None,
                 value_function=None, points_per_axis: int = 5, placement: str = "gauss-hermite",
                 spread: float = 2.5, min_grid_mass: float = 0.9):
        super().__init__(system, reward, horizon=horizon, estimator=estimator)
        #: whether the plans differ by start time (a time-variant system or reward): one value
        #: function per start time k, else one for every k
        self._per_start = _plans_differ(system, reward)
        #: the model's fingerprint digests of each time (``_system_digests``), computed once
        self._fingerprints = {}
        self.min_grid_mass = check_positive_float(min_grid_mass, "min_grid_mass")
        if self.min_grid_mass > 1.0:
            raise ValueError(f"min_grid_mass must be in (0, 1] (a share of probability mass), got {min_grid_mass}")
        check_rule(placement, "placement")
        self.placement = OnlinePlacement(points_per_axis, spread, placement)
        if value_function is None:
            self.grid = _as_grid(grid, system, self.horizon)
            self._refuse_coarse(0)                # before the build, which would be for nothing
            _refuse_costly(system, self.grid, self.horizon, points_per_axis, built=False,
                           per_start=self._per_start)
            vf = build_value_function(system, reward, self.horizon, self.grid)
            self.grid = vf.grid
            self._tables = {0: self._online_tables(vf)}
        else:
            given = self._given_value_functions(value_function)       # {start time: (vf, label)}
            first = next(iter(given.values()))[0]
            g = _as_grid(grid, system, self.horizon) if grid is not None else first.grid
            refused = []
            for k, (vf, label) in given.items():
                try:
                    vf.check_matches(system, reward, g, self.horizon, k0=k, memo=self._fingerprints)
                except ValueError as exc:
                    refused.append((k, f"{label}: {exc}"))
            if refused:              # the first in full, and which start times are refused in all
                more = "" if len(refused) == 1 else (
                    f" ({len(refused)} of the {len(given)} value functions supplied are refused, those of "
                    f"start time {', '.join(str(k) for k, _ in refused)})")
                raise ValueError(refused[0][1] + more)
            self.grid = first.grid
            # built value functions: only the online cost counts here (when the plans differ by
            # start time, those that were not supplied are checked when one is to be built)
            _refuse_costly(system, self.grid, self.horizon, points_per_axis, built=True)
            self._tables = {(k or 0): self._online_tables(vf) for k, (vf, _) in sorted(given.items())}
        self._kept = dict(self._tables)          # never dropped when MAX_START_TIMES is reached
        self._by_plan = None     # {_plan_key: online tables} of held start times (``_same_plan_tables``)
        # the fallback searches the first N' <= N steps, N' as large as keeps |U|^N' <= FALLBACK_SEQUENCES
        # and fits in memory (at least one step)
        per_sequence = StochasticTreeSearch.bytes_per_sequence(points_per_axis, system.state_dim)
        n_fb = 1
        while (n_fb < self.horizon and system.n_inputs ** (n_fb + 1) <= FALLBACK_SEQUENCES
               and search_fits(system.n_inputs, n_fb + 1, per_sequence)):
            n_fb += 1
        if not search_fits(system.n_inputs, 1, per_sequence):
            raise ValueError(f"points_per_axis: {points_per_axis} points per axis in {system.state_dim} dimensions "
                             f"make the fallback tree search's one-step prediction too large for memory")
        # (the fallback only evaluates sequences from the DP's own belief: it gets the DP's
        # estimator, never steps, and so never builds a default one that might not fit h(x))
        self._fallback = StochasticTreeSearch(system, reward, horizon=n_fb,
                                              points_per_axis=points_per_axis, placement=placement,
                                              spread=spread, estimator=self.estimator)

    # ------------------------------------------------------------ supplied value functions
    def _given_value_functions(self, value_function) -> dict:
        """{start time (None: one for every k): (ValueFunction, label for errors)} from the argument."""
        tv = self._per_start
        if isinstance(value_function, Mapping):
            if not tv:
                raise ValueError("value_function: a time-invariant system's value function serves every "
                                 "start time; pass one ValueFunction or the path of one, not a mapping "
                                 "(a mapping by start time is for a time-variant system or reward)")
            if not value_function:
                raise ValueError("value_function: the mapping {k: ValueFunction or path} is empty; "
                                 "pass None to build the value functions here")
            out = {}
            for key, item in value_function.items():
                label = f"value_function[{key!r}]"
                k = _mapping_start_time(key)
                if k in out:
                    raise ValueError(f"{label}: start time k = {k} is given twice")
                out[k] = (_one_value_function(item, label), label)
            return out
        if isinstance(value_function, (str, os.PathLike)) and os.path.isdir(value_function):
            return _value_function_folder(value_function, tv)
        vf = _one_value_function(value_function, "value_function", kinds=_KINDS)
        return {vf.start_time if tv else None: (vf, "value_function")}

    def save_value_functions(self, folder) -> list[pathlib.Path]:
        """Save every value function held (built or supplied) into ``folder``, created if missing.

        One .npz per start time, ``value_function_k{k}.npz``, for a time-variant system or
        reward; one ``value_function.npz`` when neither varies. Pass the folder as ``value_function=``
        to reuse them: every ``*.npz`` in it is read back, so give it a folder of its own.
        Returns the paths written, by start time.
        """
        if not isinstance(folder, (str, os.PathLike)):
            raise TypeError(f"folder must be a path (str or os.PathLike), got {type(folder).__name__}")
        folder = pathlib.Path(folder)
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"folder: {os.fspath(folder)!r} exists and is not a folder")
        if self._per_start:      # (a start time whose plans fall back has none built)
            todo = {folder / f"value_function_k{k}.npz": self._tables[k][0]
                    for k in sorted(self._tables) if self._tables[k][0] is not None}
        else:
            todo = {folder / "value_function.npz": self._tables[0][0]}
        self._refuse_foreign_files(folder, todo)
        folder.mkdir(parents=True, exist_ok=True)
        for path, vf in todo.items():
            vf.save(path)
        return list(todo)

    def _refuse_foreign_files(self, folder: pathlib.Path, todo: dict) -> None:
        """Refuse to save into a folder whose other ``*.npz`` files, all read back with these,
        would make it unusable: any other one for a time-invariant plan (which reads one file),
        one of another problem (system, reward, grid or horizon) or of a start time saved now for
        a time-variant one; or a folder named as a file to be written (``todo``: {path: the
        value function to be saved there})."""
        if not folder.is_dir():
            return
        taken = sorted(p.name for p in todo if p.exists() and not p.is_file())
        if taken:
            raise ValueError(f"folder: {os.fspath(folder)!r} holds folders named as the files to be written "
                             f"({', '.join(taken)})")
        others = sorted(p for p in folder.glob("*.npz") if p not in todo and p.is_file())
        if others and not self._per_start:
            raise ValueError(f"folder: {os.fspath(folder)!r} holds other .npz files ({', '.join(p.name for p in others)}); "
                             f"a time-invariant value function is read back from a folder that holds it alone: "
                             f"give it a folder of its own")
        starts = {vf.start_time for vf in todo.values()}
        for p in others:
            try:
                vf = ValueFunction.load(p)
                vf.check_matches(self.system, self.reward, self.grid, self.horizon, memo=self._fingerprints)
            except ValueError as exc:
                raise ValueError(f"folder: {os.fspath(folder)!r} holds {p.name}, which is not one of this "
                                 f"controller's value functions ({exc}); every .npz in the folder is read back: "
                                 f"give it a folder of its own") from None
            if vf.start_time in starts:
                raise ValueError(f"folder: {os.fspath(folder)!r} holds {p.name}, the value function of start time "
                                 f"k = {vf.start_time}, which value_function_k{vf.start_time}.npz is to hold: the "
                                 f"folder would hold it twice (and be refused); remove {p.name}")

    def _too_coarse(self, k0: int) -> str | None:
        """Why the box grid is too coarse for the plans that start at ``k0``, or None
        (``MAX_SPACING_STD``): at k0 … k0 + N - 2 the DP integrates against the grid (for a
        time-invariant system, with the same noise at every k)."""
        spacing = self.grid.spacing
        if spacing is None or self.horizon == 1:
            return None
        varies = self.system.time_variant and not self.system.has_constant_noise
        for t in (range(k0, k0 + self.horizon - 1) if varies else (k0,)):
            ratio = spacing / _smallest_noise_std(self.system, self.grid.points, (t,))
            j = int(np.argmax(ratio))
            if ratio[j] > MAX_SPACING_STD:
                at = f" at k = {t}" if varies else ""
                return (f"the DP grid is too coarse for the process noise{at}: its spacing on axis {j} "
                        f"is {ratio[j]:.3g} noise std (at most MAX_SPACING_STD = {MAX_SPACING_STD})")
        return None

    def _refuse_coarse(self, k0: int) -> str | None:
        """``_too_coarse(k0)``, refused with ValueError for the first plan (k0 = 0) and, where the
        noise is the same at every k, for every plan."""
        coarse = self._too_coarse(k0)
        if coarse is not None and (k0 == 0 or not self.system.time_variant or self.system.has_constant_noise):
            raise ValueError(f"grid: {coarse}; pass a finer grid= (default_grid spaces it "
                             f"{DEFAULT_SPACING_STD} std)")
        return coarse

    def _online_tables(self, vf: ValueFunction) -> tuple:
        """(value function, constant-noise fast path or None, g_1^x of its plan, grid weights of
        J_1, the windowed grid kernel of those weights and the grid's own (for the mass) when the
        noise varies but is diagonal on a uniform grid, else None, the reason the grid is too
        coarse for its plans or None)."""
        k0 = vf.start_time or 0
        coarse = self._refuse_coarse(k0)
        if self.horizon == 1:
            return vf, None, None, None, None, None
        # J_1 = g_1^x + sum_i omega_i b_i delta(x - mu_i): the grid part is appended last, so one
        # kernel against the grid serves both E{J_1} and the predicted mass on the grid.
        J1, G = vf.J(1), self.grid.n_points
        if not np.array_equal(J1.dm_points[-G:], self.grid.points):
            raise ValueError("value function's J_1 does not end with its grid's Dirac part")
        fast = None
        if self.system.has_constant_noise:
            mass_weights = np.concatenate([np.zeros(J1.n_dm - G), self.grid.weights])
            fast = _ExpectationUnderQ(J1, self.system.process_noise, mass_weights, self.grid)
        diag = _diagonal_grid_kernel(self.system, self.grid, np.column_stack([J1.dm_weights[-G:], self.grid.weights]))
        return vf, fast, self.plan_reward(k0).stage(1).state, J1.dm_weights[-G:], diag, coarse

    @property
    def value_function(self) -> ValueFunction:
        """The value functions of the plan that starts at k = 0 (at every k, when neither the
        system nor the reward is time-variant).

        A controller whose plans differ by start time, given value functions without k = 0,
        builds that one here, on first access (an offline DP build, as ``value_function_at(0)``)."""
        return self._tables_at(0)[0]

    def value_function_at(self, k: int) -> ValueFunction:
        """The value functions J_1 … J_N of the plan that starts at time k (built if not held)."""
        vf, *_, coarse = self._tables_at(_check_start_time(k, "k"))
        if vf is None:
            raise ValueError(f"k: no value function for start time {k}, whose plans fall back ({coarse})")
        return vf

    def _tables_at(self, k: int) -> tuple:
        """The online tables (``_online_tables``) of start time k, built if not held."""
        if not self._per_start:
            return self._tables[0]
        hit = self._tables.get(k)
        if hit is None:
            if len(self._tables) - len(self._kept) >= self.MAX_START_TIMES:
                self._tables, self._by_plan = dict(self._kept), None
            hit = self._same_plan_tables(k)
            if hit is not None:
                self._tables[k] = hit
                return hit
            coarse = self._too_coarse(k)
            if coarse is not None and k > 0:   # its plans fall back: no value function to build
                hit = self._tables[k] = (None, None, None, None, None, coarse)
            else:
                try:
                    _refuse_costly(self.system, self.grid, self.horizon, self.placement.points_per_axis,
                                   built=False, k0=k, per_start=True)
                except ValueError as exc:
                    raise ValueError(f"k: no value function of start time {k} was supplied, and building it "
                                     f"here is refused: {exc}") from None
                vf = build_value_function(self.system, self.reward, self.horizon, self.grid, k0=k)
                hit = self._tables[k] = self._online_tables(vf)
                if not self.system.time_variant:
                    self._by_plan[_plan_key(vf.meta)] = hit
        return hit

    def _same_plan_tables(self, k: int) -> tuple | None:
        """The online tables of start time k taken from a held start time whose plan is the same
        (a time-variant reward on a time-invariant system: a schedule that repeats, a reference
        that holds), or None. The value functions of the same system, grid, horizon and plan
        reward are the same; only the recorded start time differs, so the held ones are shared
        with ``start_time`` k, as a build at k would record it."""
        if self.system.time_variant:
            return None
        index = self._by_plan
        if index is None:           # (re)built from what is held, after a reset to the kept ones
            index = self._by_plan = {}
            for held in self._tables.values():
                if held[0] is not None:
                    index.setdefault(_plan_key(held[0].meta), held)
        want = _fingerprint(self.system, self.reward, self.grid, self.horizon, k, memo=self._fingerprints)
        held = index.get(_plan_key(want))
        if held is None:
            return None
        return (dataclasses.replace(held[0], meta=want, build_time_s=0.0),) + held[1:]

    def _prepare(self, k: int) -> None:
        self._tables_at(k)         # the value functions of start time k (time-variant system or reward)

    @property
    def _fast(self):
        """The constant-noise fast path of start time 0 (for introspection and tests; one for
        every start time when neither the system nor the reward varies)."""
        return self._tables_at(0)[1]

    def input_values(self, k: int, belief) -> tuple[np.ndarray, np.ndarray]:
        """V(u) over U (|U|,) and the predicted mass on the grid per input (|U|,)."""
        sys = self.system
        _check_belief(belief, sys.state_dim)
        vf, fast, rest, grid_weights, diag, _ = self._tables_at(k)
        w, m, c = belief.weights, belief.means, belief.covs
        plan = self.plan_reward(k)
        stage = plan.stage(0)
        now = stage.state.expect_under_gm(w, m, c) + stage.input_values(sys.n_inputs)
        pred = predict_online(sys, self.placement, w, m, c, sys.inputs, k)
        if self.horizon == 1:
            pw = np.broadcast_to(pred.weights, pred.means.shape[:-1])
            return now + plan.terminal.expect_under_gm(pw, pred.means, pred.covs), np.ones(sys.n_inputs)
        if fast is not None:   # constant Q: every predicted component has covariance Q
            sums = pred.weights @ fast(pred.means)                                  # (|U|, 2)
            return now + sums[:, 0], sums[:, 1]
        pw = np.broadcast_to(pred.weights, pred.means.shape[:-1])         # (|U|, L)
        if diag is not None:     # diagonal noise on a uniform grid: each component's window only
            d = sys.state_dim
            var = np.diagonal(np.broadcast_to(pred.covs, pred.means.shape + (d,)), axis1=-2, axis2=-1)
            sums = diag.with_variances(pred.means.reshape(-1, d), var.reshape(-1, d)).reshape(pw.shape + (2,))
            values = now + rest.expect_under_gm(pw, pred.means, pred.covs) + np.einsum("ul,ul->u", pw, sums[..., 0])
            return values, np.einsum("ul,ul->u", pw, sums[..., 1])
        grid_part = mass = 0.0
        for b in kernels.blocks(pw.size, self.grid.n_points, sys.state_dim):    # memory-bounded
            logk = kernels.log_normal_pairwise(self.grid.points[b], pred.means, pred.covs)   # (|U|, L, G_b)
            grid_part = grid_part + kernels.signed_weighted_sum_exp(
                logk, pw[..., None] * grid_weights[b], axis=(-2, -1))
            mass = mass + kernels.signed_weighted_sum_exp(logk, pw[..., None] * self.grid.weights[b], axis=(-2, -1))
        values = now + rest.expect_under_gm(pw, pred.means, pred.covs) + grid_part
        return values, mass

    def _why_off(self, k: int, belief, masses: list) -> str:
        """Why the grid's mass of a prediction is off 1: the prediction (or the belief) leaves
        the grid, or the grid is too coarse for it. Told apart by the prediction's own mass in
        the box the grid covers (its cells included), per axis from the marginals."""
        from scipy.stats import norm
        j = int(np.argmax(np.abs(np.asarray(masses) - 1.0)))             # the input furthest off
        grid_mass = masses[j]
        pred = predict_online(self.system, self.placement, belief.weights, belief.means, belief.covs,
                              self.system.inputs[j:j + 1], k)
        pts = self.grid.points
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        half = 0.5 * (self.grid.spacing if self.grid.lower is not None else np.zeros(pts.shape[1]))
        m = pred.means[0]                                                   # (L, d)
        sd = np.sqrt(np.diagonal(np.broadcast_to(pred.covs[0], m.shape + m.shape[-1:]), axis1=-2, axis2=-1))
        inside = np.prod(norm.cdf((hi + half - m) / sd) - norm.cdf((lo - half - m) / sd), axis=-1)
        in_box = float(np.asarray(pred.weights).reshape(-1) @ inside)
        text = f"predicted mass on the DP grid {grid_mass:.3f}, {in_box:.3f} of the prediction in its box"
        if abs(grid_mass - in_box) <= 1.0 - self.min_grid_mass:           # the quadrature is right
            mean = belief.mean()
            off = not bool(np.all((mean >= lo) & (mean <= hi)))
            return ("belief off the DP grid: " if off else "the prediction leaves the DP grid: ") + text
        return "the DP grid is too coarse here: " + text

    def _decide(self, k, belief) -> Choice:
        coarse = self._tables_at(k)[-1]
        if coarse is not None:          # a later start time whose noise the grid cannot resolve
            return self._fall_back(k, belief, coarse, {})
        values, mass = self.input_values(k, belief)
        # the grid's quadrature of a predicted density should carry its mass, ~1; off it, the
        # step falls back, and _why_off tells why
        masses = mass.tolist()             # (a few inputs: Python's min/max beat numpy's dispatch)
        low, high = min(masses), max(masses)
        if self.horizon > 1 and (low < self.min_grid_mass or high > 2.0 - self.min_grid_mass):
            return self._fall_back(k, belief, self._why_off(k, belief, masses), {"grid_mass": masses})
        best = int(values.argmax())
        return Choice(input_index=best, predicted_value=float(values[best]),
                      diagnostics={"grid_mass": masses, "values": values.tolist()})

    def _fall_back(self, k, belief, why: str, diagnostics: dict) -> Choice:
        """The fallback tree search's choice, with ``why`` as the step's reason. It plans with
        ``reward.at(k, N')`` over its horizon N' (see the class docstring): the DP plan's first N'
        stages and, for a time-variant reward, the terminal reward of time k + N'."""
        seq = self._fallback.sequence_values(k, belief)
        flat = int(np.argmax(seq))
        first = int(np.unravel_index(flat, seq.shape)[0])
        return Choice(input_index=first, predicted_value=float(seq.flat[flat]), fell_back=True,
                      fallback_reason=why + "; used the tree search"
                                      + ("" if self._fallback.horizon == self.horizon else
                                         f" over the first {self._fallback.horizon} of the {self.horizon} steps"),
                      diagnostics=diagnostics)

    def check_initial_states(self, lower, upper) -> None:
        """Refuse a grid whose box covers none of the initial states in [lower, upper]."""
        d = self.system.state_dim
        lo = as_float_array(np.atleast_1d(lower) if np.ndim(lower) == 0 else lower, "lower", shape=(d,))
        hi = as_float_array(np.atleast_1d(upper) if np.ndim(upper) == 0 else upper, "upper", shape=(d,))
        if np.any(hi < lo):
            raise ValueError(f"upper must not be below lower, got lower={lo.tolist()}, upper={hi.tolist()}")
        glo, ghi = self.grid.points.min(axis=0), self.grid.points.max(axis=0)
        if np.any(hi < glo) or np.any(lo > ghi):
            raise ValueError(f"the DP grid [{glo.tolist()}, {ghi.tolist()}] covers none of the initial "
                             f"states in [{lo.tolist()}, {hi.tolist()}]; widen grid= or the system's region")

    # ------------------------------------------------------------ state-known policy
    def state_values(self, x, n: int = 0, k: int = 0) -> np.ndarray:
        """Q_n(x, u) = g_n^x(x) + g_n^u(u) + E{J_{n+1}(x') | x, u} for states x (B, d) -> (B, |U|),
        at stage n of the plan that starts at time k (its stage rewards ``plan_reward(k)``).

        With the state known, argmax_u is the DP (feedback) policy at stage n and max_u is J_n(x).
        """
        sys = self.system
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if x.ndim != 2 or x.shape[1] != sys.state_dim or not np.all(np.isfinite(x)):
            raise ValueError(f"x must be finite states of shape (B, {sys.state_dim}), got shape {x.shape}"
                             + ("" if np.all(np.isfinite(x)) else " with NaN or inf"))
        what = f"a stage 0..{self.horizon - 1} of the plan"
        n, k = check_index(n, "n", what), check_time_step(k)
        if n >= self.horizon:
            raise ValueError(f"n must be {what}, got {n}")
        vf = self.value_function_at(k)
        means = sys.mean_next(x[:, None, :], sys.inputs[None], k + n)      # (B, |U|, d)
        if sys.has_constant_noise and not sys.time_variant:   # the separable grid kernel, once per stage
            cache = self.__dict__.setdefault("_state_value_kernels", {})
            key = (vf.start_time, n + 1)          # a time-variant reward's J_n differ by start time
            if key not in cache:
                if len(cache) >= self.MAX_START_TIMES:
                    cache.clear()
                cache[key] = _ExpectationUnderQ(vf.J(n + 1), sys.process_noise, grid=self.grid)
            z = cache[key](means)[..., 0]                                   # (B, |U|)
        else:               # the grid part windowed where the noise is diagonal, as in the build
            covs = sys.process_cov(x[:, None, :], sys.inputs[None], k + n)
            z = _expected_under_varying_noise(sys, self.grid, vf.J(n + 1), means, covs)
        stage = self.plan_reward(k).stage(n)
        return stage.state.evaluate_gm(x)[:, None] + stage.input_values(sys.n_inputs)[None] + z
