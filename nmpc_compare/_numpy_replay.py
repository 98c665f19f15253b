"""CasADi SX functions replayed on numpy arrays.

CasADi's own numeric evaluation of a function over n points (a wide argument) costs about a
microsecond per point plus a fixed call overhead of tens of microseconds; replaying the
function's SX instructions on arrays of n values evaluates the whole batch at numpy speed,
about 30 times faster on the robot example. Functions with an operation the replay does not
know (``NumpyForm.compile`` returns None) are evaluated by CasADi instead.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy import special

__all__ = ["NumpyForm"]


def _identity(a):
    return a


def _twice(a):
    return 2.0 * a


def _inv(a):
    return 1.0 / a


def _not(a):
    return (a == 0).astype(float)


def _lt(a, b):
    return (a < b).astype(float)


def _le(a, b):
    return (a <= b).astype(float)


def _eq(a, b):
    return (a == b).astype(float)


def _ne(a, b):
    return (a != b).astype(float)


def _and(a, b):
    return ((a != 0) & (b != 0)).astype(float)


def _or(a, b):
    return ((a != 0) | (b != 0)).astype(float)


def _if_else_zero(c, a):
    return np.where(c != 0, a, 0.0)


def _op_table() -> dict:
    """CasADi SX operation codes -> numpy functions (module-level, so forms pickle), for the
    ones a model is likely to use."""
    unary = {"ASSIGN": _identity, "NEG": np.negative, "SQ": np.square, "TWICE": _twice,
             "INV": _inv, "SQRT": np.sqrt, "EXP": np.exp, "LOG": np.log, "SIN": np.sin,
             "COS": np.cos, "TAN": np.tan, "ASIN": np.arcsin, "ACOS": np.arccos, "ATAN": np.arctan,
             "SINH": np.sinh, "COSH": np.cosh, "TANH": np.tanh, "ASINH": np.arcsinh, "ACOSH": np.arccosh,
             "ATANH": np.arctanh, "FABS": np.abs, "SIGN": np.sign, "FLOOR": np.floor, "CEIL": np.ceil,
             "ERF": special.erf, "LOG1P": np.log1p, "EXPM1": np.expm1, "NOT": _not}
    binary = {"ADD": np.add, "SUB": np.subtract, "MUL": np.multiply, "DIV": np.divide, "POW": np.power,
              "CONSTPOW": np.power, "FMIN": np.fmin, "FMAX": np.fmax, "ATAN2": np.arctan2,
              "HYPOT": np.hypot, "COPYSIGN": np.copysign, "FMOD": np.fmod,
              "LT": _lt, "LE": _le, "EQ": _eq, "NE": _ne, "AND": _and, "OR": _or,
              "IF_ELSE_ZERO": _if_else_zero}
    table = {}
    for names, arity in ((unary, 1), (binary, 2)):
        for name, fn in names.items():
            code = getattr(ca, "OP_" + name, None)
            if code is not None:
                table[int(code)] = (arity, fn)
    return table


_OPS = _op_table()


class NumpyForm:
    """A CasADi SX function replayed on numpy arrays, its instructions as one generated function.

    Every value is a vector over a batch of n points, so one pass evaluates the whole batch at
    numpy speed (CasADi's own evaluation of a wide argument costs about a microsecond per
    point, which would make the sampler look slower than it needs to be). ``compile`` returns
    None for an operation it does not know; the caller then uses the CasADi function.
    Inputs are dense columns; outputs come back as dense arrays (n, rows, cols).
    """

    def __init__(self, fn: ca.Function, program, out_shapes, out_nz):
        self.fn, self.program, self.out_shapes, self.out_nz = fn, program, out_shapes, out_nz
        self._run = self._straight_line()

    def __getstate__(self):
        state = dict(self.__dict__)
        del state["_run"]             # generated code: rebuilt from the program on unpickling
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._run = self._straight_line()

    def _straight_line(self):
        """The program as one generated Python function of numpy calls (no per-instruction dispatch)."""
        env = {"_asarray": np.asarray, "_zeros": np.zeros, "_float": float}
        n_in = self.fn.n_in()
        lines = [f"def _run(batch, {', '.join(f'a{j}' for j in range(n_in))}):"]
        for j in range(n_in):
            lines.append(f"    a{j} = _asarray(a{j}, dtype=_float)")
        for j, shape in enumerate(self.out_shapes):
            lines.append(f"    o{j} = _zeros(tuple(batch) + {tuple(shape)!r})")
        for instr in self.program:
            kind = instr[0]
            if kind == "op":
                _, w, f, ins = instr
                name = f"_f{id(f)}"
                env[name] = f
                lines.append(f"    w{w} = {name}({', '.join(f'w{i}' for i in ins)})")
            elif kind == "in":
                _, w, j, nz = instr
                lines.append(f"    w{w} = a{j}[..., {int(nz)}] if a{j}.ndim else a{j}")
            elif kind == "const":            # bound by name: inf and nan have no literal
                name = f"_c{len(env)}"
                env[name] = float(instr[2])
                lines.append(f"    w{instr[1]} = {name}")
            else:
                _, w, j, nz = instr
                rows, cols = self.out_nz[j]
                lines.append(f"    o{j}[..., {int(rows[nz])}, {int(cols[nz])}] = w{w}")
        lines.append(f"    return [{', '.join(f'o{j}' for j in range(len(self.out_shapes)))}]")
        exec(compile("\n".join(lines), f"<numpy replay of {self.fn.name()}>", "exec"), env)
        return env["_run"]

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

    def __call__(self, batch: tuple, *args):
        """args: arrays (..., rows_i) broadcastable to ``batch``, or scalars.

        Returns a list of dense (*batch, rows, cols) arrays. Inputs are not broadcast up
        front: every instruction is a ufunc, so numpy broadcasts them as it goes.
        """
        return self._run(batch, *args)
