"""Particle (sampling) stochastic NMPC: what a practitioner would otherwise write (METHOD.md §5).

The belief (a GaussianMixture from the estimator; by default the paper's N(y_k, R)) is drawn
into S particles with the controller's generator. Every node of the exhaustive tree over U^N
pushes its particles through x' = a_k(x, u) + chol(Q_k(x, u)) eps, and the expected reward of a
sequence is the sample mean of the particles' total rewards

    J(u_{0:N-1}) ≈ (1/S) sum_s [ sum_{n<N} ( g_n^x(x_n^s) + g_n^u(u_n) ) + g_N(x_N^s) ].

Common random numbers: the initial particles and the standard-normal draws eps_n^s of each
level are shared by every branch, so that the comparison between sequences is not drowned in
independent sampling noise. Each level of the tree is one batch of |U|^n * S particles.

Rewards are evaluated at the particles, so a reward with a Dirac-mixture part (which has no
pointwise value) is refused.

The model a_k and Q_k are evaluated on the whole batch with numpy: the system's CasADi SX
functions are replayed instruction by instruction on arrays (``_NumpyForm``), about 30 times
faster than CasADi's own evaluation of a wide argument on the robot example; a model with an
operation the replay does not know is evaluated by CasADi instead.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy import special

from nmpc_compare._validation import check_positive_int
from nmpc_compare.interface import Choice, Controller, register_controller
from nmpc_compare.mixtures import GaussianMixture

__all__ = ["ParticleTreeSearch", "DEFAULT_PARTICLES"]

def _op_table() -> dict:
    """CasADi SX operation codes -> numpy functions, for the ones a model is likely to use."""
    unary = {"ASSIGN": lambda a: a, "NEG": np.negative, "SQ": np.square, "TWICE": lambda a: 2.0 * a,
             "INV": lambda a: 1.0 / a, "SQRT": np.sqrt, "EXP": np.exp, "LOG": np.log, "SIN": np.sin,
             "COS": np.cos, "TAN": np.tan, "ASIN": np.arcsin, "ACOS": np.arccos, "ATAN": np.arctan,
             "SINH": np.sinh, "COSH": np.cosh, "TANH": np.tanh, "ASINH": np.arcsinh, "ACOSH": np.arccosh,
             "ATANH": np.arctanh, "FABS": np.abs, "SIGN": np.sign, "FLOOR": np.floor, "CEIL": np.ceil,
             "ERF": special.erf, "LOG1P": np.log1p, "EXPM1": np.expm1,
             "NOT": lambda a: (a == 0).astype(float)}
    binary = {"ADD": np.add, "SUB": np.subtract, "MUL": np.multiply, "DIV": np.divide, "POW": np.power,
              "CONSTPOW": np.power, "FMIN": np.fmin, "FMAX": np.fmax, "ATAN2": np.arctan2,
              "HYPOT": np.hypot, "COPYSIGN": np.copysign, "FMOD": np.fmod,
              "LT": lambda a, b: (a < b).astype(float), "LE": lambda a, b: (a <= b).astype(float),
              "EQ": lambda a, b: (a == b).astype(float), "NE": lambda a, b: (a != b).astype(float),
              "AND": lambda a, b: ((a != 0) & (b != 0)).astype(float),
              "OR": lambda a, b: ((a != 0) | (b != 0)).astype(float),
              "IF_ELSE_ZERO": lambda c, a: np.where(c != 0, a, 0.0)}
    table = {}
    for names, arity in ((unary, 1), (binary, 2)):
        for name, fn in names.items():
            code = getattr(ca, "OP_" + name, None)
            if code is not None:
                table[int(code)] = (arity, fn)
    return table


_OPS = _op_table()


class _NumpyForm:
    """A CasADi SX function replayed instruction by instruction on numpy arrays.

    Every value is a vector over a batch of n points, so one pass evaluates the whole batch at
    numpy speed (CasADi's own evaluation of a wide argument costs about a microsecond per
    point, which would make the sampler look slower than it needs to be). ``compile`` returns
    None for an operation it does not know; the caller then uses the CasADi function.
    Inputs are dense columns; outputs come back as dense arrays (n, rows, cols).
    """

    def __init__(self, fn: ca.Function, program, out_shapes, out_nz):
        self.fn, self.program, self.out_shapes, self.out_nz = fn, program, out_shapes, out_nz

    @classmethod
    def compile(cls, fn: ca.Function):
        if not fn.is_a("SXFunction"):
            return None
        program = []
        for i in range(fn.n_instructions()):
            op = int(fn.instruction_id(i))
            ins, outs = fn.instruction_input(i), fn.instruction_output(i)
            if op == ca.OP_INPUT:
                program.append(("in", outs[0], ins[0], ins[1]))
            elif op == ca.OP_OUTPUT:
                program.append(("out", ins[0], outs[0], outs[1]))
            elif op == ca.OP_CONST:
                program.append(("const", outs[0], float(fn.instruction_constant(i))))
            elif op in _OPS:
                arity, f = _OPS[op]
                program.append(("op", outs[0], f, tuple(ins[:arity])))
            else:
                return None
        shapes, nzs = [], []
        for j in range(fn.n_out()):
            sp = fn.sparsity_out(j)
            shapes.append((sp.size1(), sp.size2()))
            nzs.append((np.asarray(sp.row(), dtype=int), np.asarray(sp.get_col(), dtype=int)))
        return cls(fn, program, shapes, nzs)

    def __call__(self, n: int, *args):
        """args: arrays (n, rows_i) or scalars; returns a list of dense (n, rows, cols) arrays."""
        cols = [np.asarray(arg, dtype=float) for arg in args]
        work = {}
        outs = [np.zeros((n,) + shape) for shape in self.out_shapes]
        for instr in self.program:
            kind = instr[0]
            if kind == "op":
                _, w, f, ins = instr
                work[w] = f(*(work[i] for i in ins))
            elif kind == "in":
                _, w, j, nz = instr
                work[w] = cols[j] if cols[j].ndim == 0 else cols[j][:, nz]
            elif kind == "const":
                work[instr[1]] = instr[2]
            else:
                _, w, j, nz = instr
                rows, cs = self.out_nz[j]
                outs[j][:, rows[nz], cs[nz]] = work[w]
        return outs


#: Default S: on the robot example at N = 4 a particle step then takes about as long as a
#: step of the hybrid-density tree search (stochastic-tree, L = 25): measured medians over
#: closed-loop steps, S = 200: 9.2 ms, S = 400: 17.4 ms, stochastic-tree: 13.4 ms (same run).
DEFAULT_PARTICLES = 250


@register_controller("particle")
class ParticleTreeSearch(Controller):
    """Exhaustive tree search over U^N with sampled particles and sample-mean rewards.

    n_particles : S, the number of particles drawn from the belief at every step.
    """

    name = "particle"

    def __init__(self, system, reward, *, horizon: int = 4, estimator=None,
                 n_particles: int = DEFAULT_PARTICLES):
        super().__init__(system, reward, horizon=horizon, estimator=estimator)
        self.n_particles = check_positive_int(n_particles, "n_particles")
        for n in range(self.horizon):
            if self.reward.stage(n).state.n_dm:
                raise ValueError(f"the particle controller evaluates rewards at samples and cannot use a "
                                 f"reward with a Dirac-mixture part (stage {n})")
        if self.reward.terminal.n_dm:
            raise ValueError("the particle controller cannot use a terminal reward with a Dirac-mixture part")
        self._chol_q = np.linalg.cholesky(system.process_noise) if system.has_constant_noise else None
        fns = system.casadi_functions
        self._a_np = _NumpyForm.compile(fns["a"])
        self._q_np = None if self._chol_q is not None else _NumpyForm.compile(fns["Q"])

    def _mean_next(self, x, u, k):
        """a_k at points x (n, d) with inputs u (n, m) -> (n, d)."""
        if self._a_np is None:
            return self.system.mean_next(x, u, k)
        return self._a_np(x.shape[0], x, u, float(k))[0][..., 0]

    def _process_cov(self, x, u, k):
        if self._q_np is None:
            return self.system.process_cov(x, u, k)
        return self._q_np(x.shape[0], x, u, float(k))[0]

    def particle_returns(self, k: int, belief: GaussianMixture) -> np.ndarray:
        """Total reward of every particle under every sequence, as (|U|,)*N + (S,).

        Draws S particles and N levels of noise from ``self.rng``.
        """
        sysm, U, S, d = self.system, self.system.inputs, self.n_particles, self.system.state_dim
        nu = sysm.n_inputs
        x = belief.sample(S, self.rng)[None]                         # (1, S, d): level 0
        eps = self.rng.standard_normal((self.horizon, S, d))         # common random numbers
        value = self.reward.stage(0).state.evaluate_gm(x.reshape(-1, d)).reshape(1, S)
        for n in range(self.horizon):
            B = x.shape[0]
            xx = np.broadcast_to(x[:, None], (B, nu, S, d)).reshape(-1, d)
            uu = np.broadcast_to(U[None, :, None, :], (B, nu, S, U.shape[1])).reshape(-1, U.shape[1])
            mean = self._mean_next(xx, uu, k + n).reshape(B, nu, S, d)
            if self._chol_q is not None:
                noise = eps[n] @ self._chol_q.T                       # (S, d), the same in every branch
            else:
                chol = np.linalg.cholesky(self._process_cov(xx, uu, k + n)).reshape(B, nu, S, d, d)
                noise = np.einsum("busij,sj->busi", chol, eps[n])
            x = (mean + noise).reshape(B * nu, S, d)
            value = (value[:, None, :] + self.reward.stage(n).input_values(nu)[None, :, None]).reshape(B * nu, S)
            g = self.reward.stage(n + 1).state if n + 1 < self.horizon else self.reward.terminal
            value = value + g.evaluate_gm(x.reshape(-1, d)).reshape(B * nu, S)
        return value.reshape((nu,) * self.horizon + (S,))

    def sequence_values(self, k: int, belief: GaussianMixture) -> np.ndarray:
        """Sample-mean expected total reward of every sequence in U^N, as (|U|,)*N."""
        return self.particle_returns(k, belief).mean(axis=-1)

    def _decide(self, k, belief) -> Choice:
        returns = self.particle_returns(k, belief)
        values = returns.mean(axis=-1)
        flat = int(np.argmax(values))
        best = np.unravel_index(flat, values.shape)
        se = float(returns[best].std(ddof=1) / np.sqrt(self.n_particles)) if self.n_particles > 1 else float("nan")
        return Choice(input_index=int(best[0]), predicted_value=float(values.flat[flat]),
                      diagnostics={"sequence": [int(i) for i in best], "n_particles": self.n_particles,
                                   "value_standard_error": se})
