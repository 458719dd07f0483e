"""A generated C kernel for the closed loop: the step's jaxpr emitted as C.

XLA's CPU program for one plant step is a few hundred separate operations
(thunks); at batch 1 each is dispatched on its own, and at large batches each
streams the batch through memory. This module emits the step as one C
function instead: every array element of every traced value is a C variable,
so that the structural operations (slices, reshapes, broadcasts,
concatenations, transposes: more than half of the step's equations) cost no
code, constants fold, and the compiler keeps the state in registers.
Members run ``LANES`` at a time, each value a ``LANES``-wide array, which
the compiler turns into SIMD instructions across members.

The kernel runs the whole rollout of a block of members (every step, the
recorded samples, the running totals) in one call, through ``jax.ffi``; it
is the forward path for sweeps, without derivative rules. Reverse mode
through a kernel is :mod:`jdvs.kernel_vjp` (the step's VJP emitted by this
module's :class:`Emitter` in its ``symbolic`` mode). :func:`rollout` equals
``jax.vmap(sim.rollout)`` (the test holds joint angles to 1e-12 rad).

What it covers: the primitives of the step (arithmetic, comparisons,
selects, small dots and reductions, static and dynamic slices, ``cond``,
static ``scan``, ``eigh`` as Jacobi rotations in C, the threefry random bits
behind the pixel noise). A carry leaf of more than ``MEM_MIN`` elements (the
DFC ring buffer: thousands of rows per member) is kept in memory and updated
in place (:class:`Mem`), not copied every step. A primitive outside that set
raises :class:`Unsupported`, and so does a machine without a C compiler
(:func:`unavailable_reason`); callers then keep the XLA path.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import dataclasses
import functools
import hashlib
import os
import pickle
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore

LANES = 4  # members per SIMD group by default: four float64 in an AVX2 register
CFLAGS = ("-O2", "-march=native", "-ffp-contract=off", "-fwrapv", "-fno-math-errno",
          "-fPIC", "-std=c11", "-Werror=implicit-function-declaration",
          "-Werror=incompatible-pointer-types")
# -ffp-contract=off: a*b + c stays two roundings, as in the traced program;
# -fwrapv: int32 arithmetic wraps as XLA's does; -fno-math-errno: sqrt inlines;
# the -Werror ones: a helper the emitter names but the prelude lacks is an error
# (with one lane, plain C would only warn and convert silently).


class Unsupported(RuntimeError):
    """The step holds an operation the emitter does not translate."""



# ---------------------------------------------------------------------------
# Values: each array element is a literal or a C vector of LANES lanes
# (GCC's vector extensions: straight-line code that is SIMD by construction).

_SCALAR = {np.dtype(np.float64): "double", np.dtype(np.float32): "float",
           np.dtype(np.int32): "int32_t", np.dtype(np.int64): "int64_t",
           np.dtype(np.uint32): "uint32_t", np.dtype(np.uint64): "uint64_t",
           np.dtype(np.bool_): "int64_t"}
# bool is a 64-bit lane holding 0 or 1: -b is then the mask that blends doubles
_VECTOR = {np.dtype(np.float64): "vd", np.dtype(np.float32): "vf", np.dtype(np.int32): "vi",
           np.dtype(np.int64): "vl", np.dtype(np.uint32): "vu", np.dtype(np.uint64): "vul",
           np.dtype(np.bool_): "vl"}


@dataclasses.dataclass(frozen=True)
class Lit:
    """A lane-invariant constant."""
    value: np.generic

    @property
    def dtype(self):
        return self.value.dtype


@dataclasses.dataclass(frozen=True)
class Var:
    """A C vector of LANES values."""
    name: str
    dtype: np.dtype


@dataclasses.dataclass(eq=False)
class Mem:
    """A large carry leaf (DFC's ring buffer: thousands of elements per member)
    kept in memory, ``LANES``-wide vectors at ``name[i]``, read by dynamic
    slices and written in place by dynamic updates. ``clock[0]`` counts the
    writes: a version other than the newest cannot be read or written, so that
    writing in place computes what the traced program's copies do."""
    name: str
    shape: tuple
    dtype: np.dtype
    clock: list
    version: int = 0

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))

    def current(self, what: str) -> None:
        if self.version != self.clock[0]:
            raise Unsupported(f"{what} of an in-memory carry array after it was updated")


@dataclasses.dataclass(frozen=True)
class Zeros:
    """A large array of zeros not yet written (a cotangent's start in a
    step's VJP); used by reverse mode (``Emitter(symbolic=True)``)."""
    shape: tuple
    dtype: np.dtype

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))


@dataclasses.dataclass(frozen=True)
class Windows:
    """Zeros but for a sum of windows, ``parts`` = ((starts, values), ...): the
    transposes of dynamic slices of a large array, added in place to the
    array's cotangent (a :class:`Mem`) by ``add_any``."""
    shape: tuple
    dtype: np.dtype
    parts: tuple

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))


_SYMBOLIC = (Mem, Zeros, Windows)

# a carry leaf of more elements than this is kept in memory (Mem): element by
# element it would be copied every step, and a dynamic slice of it would copy it
MEM_MIN = 256
# what may take a Mem: its reads and writes, and the calls that pass it on
_MEM_PRIMITIVES = ("dynamic_slice", "dynamic_update_slice", "jit", "pjit", "closed_call",
                   "core_call", "custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr",
                   "remat", "checkpoint", "add_any")


def _vtype(dtype) -> str:
    try:
        return _VECTOR[np.dtype(dtype)]
    except (KeyError, TypeError):
        raise Unsupported(f"dtype {dtype}")


def _literal(v: np.generic) -> str:
    dt = np.dtype(v.dtype)
    if dt == np.bool_:
        return "1" if v else "0"
    if dt.kind == "f":
        x = float(v)
        if np.isnan(x):
            s = "NAN"
        elif np.isinf(x):
            s = "INFINITY" if x > 0 else "(-INFINITY)"
        else:
            s = "(" + x.hex() + ")"
        return s if dt == np.float64 else f"((float){s})"
    if dt.kind == "u":
        return f"((uint{dt.itemsize * 8}_t){int(v)}ULL)"
    return f"((int{dt.itemsize * 8}_t){int(v)}LL)"


def _same(a, b) -> bool:
    """The same element: one C variable, or literals of the same dtype and bits
    (``Lit(0.0) == Lit(-0.0)`` compares values)."""
    if isinstance(a, Lit) and isinstance(b, Lit):
        return a.value.dtype == b.value.dtype and a.value.tobytes() == b.value.tobytes()
    return a is b or (isinstance(a, Var) and a == b)


def _lits(x) -> np.ndarray:
    a = np.asarray(x)
    out = np.empty(a.shape, dtype=object)
    for idx in np.ndindex(a.shape):
        out[idx] = Lit(a[idx])
    return out


def _bits(dtype) -> int:
    """Bits per lane (a bool lane is 64-bit)."""
    return 64 if np.dtype(dtype) == np.bool_ else np.dtype(dtype).itemsize * 8


def _as_bool(expr: str, operand_dtype) -> str:
    """A comparison's vector (lanes -1 / 0, the operands' width) as a 0/1 bool vector."""
    return f"JD_CMP{64 if _bits(operand_dtype) == 64 else 32}({expr})"


def _blend(mask64: str, a: str, b: str, dtype) -> str:
    """a where the 64-bit lane mask is set, else b."""
    t = _vtype(dtype)
    if _bits(dtype) == 64:
        return f"(({t})((((vl)({a})) & {mask64}) | (((vl)({b})) & ~{mask64})))"
    m = f"__builtin_convertvector({mask64}, vi)"
    return f"(({t})((((vi)({a})) & {m}) | (((vi)({b})) & ~{m})))"


_FLOAT_FN = ("sin", "cos", "tan", "tanh", "exp", "log", "log1p", "expm1", "sqrt", "atan",
             "asin", "acos", "sinh", "cosh", "floor", "ceil", "cbrt", "exp2", "round", "rint",
             "fabs")
_ARITH = {"add": "+", "sub": "-", "mul": "*", "and": "&", "or": "|", "xor": "^"}
_COMPARE = {"eq": "==", "ne": "!=", "lt": "<", "le": "<=", "gt": ">", "ge": ">="}
_FOLD = {"add": np.add, "sub": np.subtract, "mul": np.multiply, "eq": np.equal,
         "ne": np.not_equal, "lt": np.less, "le": np.less_equal, "gt": np.greater,
         "ge": np.greater_equal, "and": np.bitwise_and, "or": np.bitwise_or,
         "xor": np.bitwise_xor}


class Emitter:
    """Walks a jaxpr and writes C statements; values are object arrays of
    :class:`Lit` / :class:`Var` with the traced shapes."""

    def __init__(self, lanes: int = LANES, symbolic: bool = False, undo: tuple = ()):
        """``symbolic``: reverse mode's large cotangents (:class:`Zeros`,
        :class:`Windows`, added in place into a :class:`Mem`), and each
        jaxpr's dynamic slices read as early as their operands allow (a
        transposed update reads the old version of the array it writes);
        ``undo``: the in-memory arrays whose in-place writes are recorded
        (``saved``: (array, position, old value) per element written), so that
        the caller can restore them (:meth:`restore_lines`)."""
        self.lanes = lanes
        self.lines: list[str] = []
        self.count = 0
        self.indent = 1
        self.symbolic = symbolic
        self.undo = tuple(undo)
        self.saved: list = []

    def restore_lines(self) -> list:
        """C statements that undo the recorded writes, last first (in place)."""
        out = []
        for name, pos, old in reversed(self.saved):
            out.append(f"    {name}[{pos}] = {old};" if isinstance(pos, str) and pos.isdigit()
                       else f"    L LN({name}[LN({pos})]) = LN({old});")
        return out

    def blend(self, mask64: str, a: str, b: str, dtype) -> str:
        """a where the 64-bit lane mask is set, else b (one lane: a select of scalars)."""
        if self.lanes == 1:
            return f"(({mask64}) ? ({a}) : ({b}))"
        return _blend(mask64, a, b, dtype)

    def ref(self, e) -> str:
        """A vector expression for element ``e`` (a literal is splatted)."""
        if isinstance(e, Lit):
            return f"(({_vtype(e.dtype)}){{{', '.join([_literal(e.value)] * self.lanes)}}})"
        return e.name

    def line(self, s: str) -> None:
        self.lines.append("    " * self.indent + s)

    def new(self, dtype, expr: str) -> Var:
        v = Var(f"v{self.count}", np.dtype(dtype))
        self.count += 1
        self.line(f"{_vtype(dtype)} {v.name} = {expr};")
        return v

    # -- jaxprs ---------------------------------------------------------------
    def jaxpr(self, jaxpr, consts, args):
        env = {}
        read = lambda a: _lits(a.val) if isinstance(a, jcore.Literal) else env[a]
        for v, c in zip(jaxpr.constvars, consts):
            env[v] = _lits(c)
        for v, a in zip(jaxpr.invars, args):
            env[v] = a
        for eqn in (_reads_first(jaxpr.eqns) if self.symbolic else jaxpr.eqns):
            ins = [read(a) for a in eqn.invars]
            if eqn.primitive.name not in _MEM_PRIMITIVES:
                ins = [_materialised(x) if isinstance(x, Zeros) else x for x in ins]
            mem = next((x for x in ins if isinstance(x, _SYMBOLIC)), None)
            if mem is not None and eqn.primitive.name not in _MEM_PRIMITIVES:
                raise Unsupported(f"{eqn.primitive.name} of a carry array of {mem.size} elements")
            outs = self.eqn(eqn, ins)
            if not eqn.primitive.multiple_results:
                outs = [outs]
            for v, o in zip(eqn.outvars, outs):
                want = tuple(v.aval.shape) + ((2,) if _is_key(v.aval) else ())
                if tuple(o.shape if isinstance(o, _SYMBOLIC) else np.shape(o)) != want:
                    raise Unsupported(f"{eqn.primitive.name}: shape {np.shape(o)} != {want}")
                env[v] = o
        return [read(a) for a in jaxpr.outvars]

    def closed(self, closed, args):
        return self.jaxpr(closed.jaxpr, closed.consts, args)

    def eqn(self, eqn, ins):
        """The element arrays of one equation's outputs (a list if it has several)."""
        name, p = eqn.primitive.name, eqn.params
        handler = getattr(self, "p_" + name, None)
        if handler is not None:
            return handler(ins, p, eqn)
        dt = eqn.outvars[0].aval.dtype
        if name in ("add", "sub", "mul"):
            return self.arith(name, ins, dt)
        if name == "add_any":  # the sum of two cotangents (a gradient traced in the step)
            if any(isinstance(x, _SYMBOLIC) for x in ins):
                return self.add_large(ins[0], ins[1])
            return self.arith("add", ins, dt)
        if name in _ARITH:
            op = _ARITH[name]
            return self.elementwise(lambda a, b: f"({a} {op} {b})", ins, dt, _FOLD[name])
        if name in _COMPARE:
            op, src = _COMPARE[name], eqn.invars[0].aval.dtype
            return self.elementwise(lambda a, b: _as_bool(f"{a} {op} {b}", src), ins, dt,
                                    _FOLD[name])
        if name in _FLOAT_FN:
            return self.call(name, ins, dt)
        if name in ("atan2", "pow", "nextafter"):
            return self.call(name, ins, dt)
        raise Unsupported(f"primitive {name}")

    # -- element-wise ---------------------------------------------------------
    def elementwise(self, fn: Callable, arrays, dtype, fold=None) -> np.ndarray:
        """``fn`` of the elements' vector expressions, element by element; all-literal
        elements fold (``fold``: numpy's form of the same operation)."""
        arrays = np.broadcast_arrays(*arrays)
        out = np.empty(arrays[0].shape, dtype=object)
        for idx in np.ndindex(out.shape):
            es = [a[idx] for a in arrays]
            if fold is not None and all(isinstance(e, Lit) for e in es):
                with np.errstate(all="ignore"):
                    out[idx] = Lit(np.asarray(fold(*[e.value for e in es])).astype(dtype)[()])
            else:
                out[idx] = self.new(dtype, fn(*[self.ref(e) for e in es]))
        return out

    def arith(self, name: str, ins, dtype) -> np.ndarray:
        """add, sub, mul with the identities x + 0 = x - 0 = x * 1 = x and x * 0 = 0.

        x * 1 is exact. The others are exact up to two IEEE details, which the
        kernel accepts: x * 0 is +0 where IEEE gives NaN (x infinite or NaN)
        or -0 (x < 0), and x + 0 keeps a -0 that IEEE turns into +0. A state
        or torque that is not finite already stops the member (the guard's
        ``diverged``), and the sign of a zero matters only to a function that
        distinguishes it (atan2, 1/x), which the shipped loops do not apply to
        such products; sums of products (:meth:`sum_of`, :meth:`p_dot_general`)
        drop zero terms by the same rule. Literals that the member data fixes
        (the arm's axes, zero offsets) make these common."""
        op = _ARITH[name]
        a, b = np.broadcast_arrays(*ins)
        out = np.empty(a.shape, dtype=object)
        for idx in np.ndindex(out.shape):
            x, y = a[idx], b[idx]
            lx, ly = isinstance(x, Lit), isinstance(y, Lit)
            if lx and ly:
                with np.errstate(all="ignore"):
                    out[idx] = Lit(np.asarray(_FOLD[name](x.value, y.value)).astype(dtype)[()])
            elif name == "mul" and ((lx and x.value == 0) or (ly and y.value == 0)):
                out[idx] = Lit(np.asarray(0, dtype)[()])
            elif name == "mul" and lx and x.value == 1 and np.dtype(y.dtype) == np.dtype(dtype):
                out[idx] = y
            elif name == "mul" and ly and y.value == 1 and np.dtype(x.dtype) == np.dtype(dtype):
                out[idx] = x
            elif name in ("add", "sub") and ly and y.value == 0 and np.dtype(x.dtype) == np.dtype(dtype):
                out[idx] = x
            elif name == "add" and lx and x.value == 0 and np.dtype(y.dtype) == np.dtype(dtype):
                out[idx] = y
            else:
                out[idx] = self.new(dtype, f"({self.ref(x)} {op} {self.ref(y)})")
        return out

    def call(self, fn: str, ins, dtype, fold=None):
        """A lane-wise C function (``jd_<fn>_<type>``, a loop over the lanes)."""
        suffix = _vtype(dtype)
        return self.elementwise(lambda *a: f"jd_{fn}_{suffix}({', '.join(a)})", ins, dtype, fold)

    def p_div(self, ins, p, eqn):
        dt = eqn.outvars[0].aval.dtype
        if np.issubdtype(dt, np.floating):
            return self.elementwise(lambda a, b: f"({a} / {b})", ins, dt, np.divide)
        return self.call("idiv", ins, dt)

    def p_rem(self, ins, p, eqn):
        dt = eqn.outvars[0].aval.dtype
        return self.call("fmod" if np.issubdtype(dt, np.floating) else "irem", ins, dt,
                         np.fmod if np.issubdtype(dt, np.floating) else None)

    def p_max(self, ins, p, eqn):
        return self.call("max", ins, eqn.outvars[0].aval.dtype, np.maximum)

    def p_min(self, ins, p, eqn):
        return self.call("min", ins, eqn.outvars[0].aval.dtype, np.minimum)

    def p_neg(self, ins, p, eqn):
        return self.elementwise(lambda a: f"(-{a})", ins, eqn.outvars[0].aval.dtype, np.negative)

    def p_not(self, ins, p, eqn):
        dt = eqn.outvars[0].aval.dtype
        if np.dtype(dt) == np.bool_:
            return self.elementwise(lambda a: f"({a} ^ 1)", ins, dt, np.logical_not)
        return self.elementwise(lambda a: f"(~{a})", ins, dt, np.invert)

    def p_abs(self, ins, p, eqn):
        dt = eqn.outvars[0].aval.dtype
        return self.call("fabs" if np.issubdtype(dt, np.floating) else "iabs", ins, dt, np.abs)

    def p_sign(self, ins, p, eqn):
        return self.call("sign", ins, eqn.outvars[0].aval.dtype, np.sign)

    def p_sqrt(self, ins, p, eqn):
        return self.call("sqrt", ins, eqn.outvars[0].aval.dtype, np.sqrt)

    def p_rsqrt(self, ins, p, eqn):
        dt = eqn.outvars[0].aval.dtype
        return self.elementwise(lambda a: f"(1.0 / jd_sqrt_{_vtype(dt)}({a}))", ins, dt)

    def p_square(self, ins, p, eqn):
        return self.elementwise(lambda a: f"({a} * {a})", ins, eqn.outvars[0].aval.dtype, np.square)

    def p_logistic(self, ins, p, eqn):
        dt = eqn.outvars[0].aval.dtype
        return self.elementwise(lambda a: f"(1.0 / (1.0 + jd_exp_{_vtype(dt)}(-{a})))", ins, dt)

    def p_is_finite(self, ins, p, eqn):
        src = eqn.invars[0].aval.dtype
        return self.elementwise(lambda a: _as_bool(f"({a} - {a}) == 0", src), ins, np.bool_,
                                np.isfinite)

    def p_round(self, ins, p, eqn):
        # rounding_method 0: half away from zero (C round); 1: half to even (rint)
        fn = "round" if int(p["rounding_method"]) == 0 else "rint"
        return self.call(fn, ins, eqn.outvars[0].aval.dtype)

    def p_integer_pow(self, ins, p, eqn):
        """x^y as lax lowers it: binary exponentiation, 1/x^|y| for y < 0."""
        y, dt = int(p["y"]), eqn.outvars[0].aval.dtype
        out = np.empty(ins[0].shape, dtype=object)
        for idx in np.ndindex(out.shape):
            x, acc, k = ins[0][idx], None, abs(y)
            if isinstance(x, Lit):  # folded by the same chain, not numpy's pow
                v, r, k2 = x.value, None, abs(y)
                while k2 > 0:
                    if k2 & 1:
                        r = v if r is None else r * v
                    k2 >>= 1
                    if k2:
                        v = v * v
                r = np.asarray(1, dt)[()] if r is None else r
                out[idx] = Lit(np.asarray(1.0 / r if y < 0 else r).astype(dt)[()])
                continue
            if k == 0:
                out[idx] = Lit(np.asarray(1, dt)[()])
                continue
            while k > 0:
                if k & 1:
                    acc = x if acc is None else self.new(dt, f"({self.ref(acc)} * {self.ref(x)})")
                k >>= 1
                if k:
                    x = self.new(dt, f"({self.ref(x)} * {self.ref(x)})")
            out[idx] = self.new(dt, f"(1.0 / {self.ref(acc)})") if y < 0 else acc
        return out

    def p_clamp(self, ins, p, eqn):
        dt = eqn.outvars[0].aval.dtype
        lo, x, hi = ins
        return self.call("min", [self.call("max", [x, lo], dt, np.maximum), hi], dt, np.minimum)

    def p_select_n(self, ins, p, eqn):
        which, cases = ins[0], ins[1:]
        dt = eqn.outvars[0].aval.dtype
        wdt = np.dtype(eqn.invars[0].aval.dtype)
        if len(cases) == 1:
            return cases[0]
        arrays = np.broadcast_arrays(which, *cases)
        out = np.empty(arrays[0].shape, dtype=object)
        for idx in np.ndindex(out.shape):
            w, cs = arrays[0][idx], [a[idx] for a in arrays[1:]]
            if isinstance(w, Lit):
                out[idx] = cs[int(w.value)]
            elif all(_same(c, cs[0]) for c in cs):
                out[idx] = cs[0]
            elif wdt == np.bool_:
                out[idx] = self.new(dt, self.blend(f"(-{self.ref(w)})", self.ref(cs[1]), self.ref(cs[0]), dt))
            else:
                expr = self.ref(cs[-1])
                for k in range(len(cs) - 2, -1, -1):
                    mask = _as_bool(f"{self.ref(w)} == {k}", wdt)
                    expr = self.blend(f"(-{mask})", self.ref(cs[k]), expr, dt)
                out[idx] = self.new(dt, expr)
        return out

    def p_convert_element_type(self, ins, p, eqn):
        new, src = np.dtype(p["new_dtype"]), np.dtype(eqn.invars[0].aval.dtype)
        if new == src:
            return ins[0]
        if new == np.bool_:
            return self.elementwise(lambda a: _as_bool(f"{a} != 0", src), ins, new,
                                    lambda v: np.asarray(v) != 0)
        if src.kind == "f" and new.kind != "f":
            return self.elementwise(lambda a: f"jd_f2i_{_vtype(src)}_{_vtype(new)}({a})", ins, new)
        return self.elementwise(lambda a: f"JD_CONV({a}, {_vtype(new)})", ins, new,
                                lambda v: np.asarray(v).astype(new))

    def p_bitcast_convert_type(self, ins, p, eqn):
        new, src = np.dtype(p["new_dtype"]), np.dtype(eqn.invars[0].aval.dtype)
        if new.itemsize != src.itemsize or np.bool_ in (new, src):
            raise Unsupported("bitcast_convert_type between sizes")
        return self.elementwise(lambda a: f"JD_BITCAST({a}, {_vtype(new)})", ins, new,
                                lambda v: np.asarray(v).view(new))

    def shift(self, ins, eqn, kind):
        dt = np.dtype(eqn.outvars[0].aval.dtype)
        out = np.empty(np.broadcast_shapes(ins[0].shape, ins[1].shape), dtype=object)
        a, b = np.broadcast_arrays(*ins)
        bits = dt.itemsize * 8
        for idx in np.ndindex(out.shape):
            x, s = a[idx], b[idx]
            if isinstance(s, Lit) and 0 <= int(s.value) < bits:
                k = int(s.value)
                if kind == "<<":
                    out[idx] = self.new(dt, f"({self.ref(x)} << {k})")
                elif kind == ">>>":
                    u = "vul" if bits == 64 else "vu"
                    out[idx] = self.new(dt, f"(({_vtype(dt)})((({u}){self.ref(x)}) >> {k}))")
                else:
                    out[idx] = self.new(dt, f"({self.ref(x)} >> {k})")
            else:
                out[idx] = self.new(dt, f"jd_shift{ {'<<': 'l', '>>>': 'rl', '>>': 'ra'}[kind]}_"
                                        f"{_vtype(dt)}({self.ref(x)}, {self.ref(s)})")
        return out

    def p_shift_left(self, ins, p, eqn):
        return self.shift(ins, eqn, "<<")

    def p_shift_right_logical(self, ins, p, eqn):
        return self.shift(ins, eqn, ">>>")

    def p_shift_right_arithmetic(self, ins, p, eqn):
        return self.shift(ins, eqn, ">>")

    def p_erf_inv(self, ins, p, eqn):
        # erf^-1(x) = ndtri((x + 1) / 2) / sqrt(2), through jax's own ndtri (its jaxpr)
        from jax.scipy.special import ndtri

        dt = eqn.outvars[0].aval.dtype
        closed = jax.make_jaxpr(lambda x: ndtri((x + 1.0) * 0.5) * np.sqrt(0.5).astype(dt))(
            jnp.zeros((), dt))
        out = np.empty(ins[0].shape, dtype=object)
        for idx in np.ndindex(out.shape):
            out[idx] = self.closed(closed, [np.array(ins[0][idx], dtype=object)])[0][()]
        return out

    # -- structure (no code) --------------------------------------------------
    def p_broadcast_in_dim(self, ins, p, eqn):
        a, shape, dims = ins[0], tuple(p["shape"]), tuple(p["broadcast_dimensions"])
        if (self.symbolic and int(np.prod(shape, dtype=int)) > MEM_MIN and a.size == 1
                and isinstance(a.reshape(-1)[0], Lit) and a.reshape(-1)[0].value == 0):
            return Zeros(shape, np.dtype(eqn.outvars[0].aval.dtype))
        expanded = a.reshape([a.shape[dims.index(d)] if d in dims else 1 for d in range(len(shape))])
        return np.broadcast_to(expanded, shape).copy()

    def p_reshape(self, ins, p, eqn):
        if p.get("dimensions") is not None:
            raise Unsupported("reshape with dimensions")
        return ins[0].reshape(tuple(p["new_sizes"]))

    def p_squeeze(self, ins, p, eqn):
        return np.squeeze(ins[0], axis=tuple(p["dimensions"]))

    def p_expand_dims(self, ins, p, eqn):
        return np.expand_dims(ins[0], tuple(p["dimensions"]))

    def p_transpose(self, ins, p, eqn):
        return np.transpose(ins[0], tuple(p["permutation"]))

    def p_slice(self, ins, p, eqn):
        strides = p["strides"] or (1,) * ins[0].ndim
        return ins[0][tuple(slice(s, e, k) for s, e, k in
                            zip(p["start_indices"], p["limit_indices"], strides))]

    def p_concatenate(self, ins, p, eqn):
        return np.concatenate(ins, axis=int(p["dimension"]))

    def p_stack(self, ins, p, eqn):
        return np.stack(ins, axis=int(p["axis"]))

    def p_unstack(self, ins, p, eqn):
        axis = int(p["axis"])
        # take along a 1-D array's only axis gives the element itself, not a 0-d array
        return [np.take(ins[0], [i], axis=axis).squeeze(axis) for i in range(ins[0].shape[axis])]

    def p_split(self, ins, p, eqn):
        cuts = np.cumsum(p["sizes"])[:-1]
        return list(np.split(ins[0], cuts, axis=int(p["axis"])))

    def p_rev(self, ins, p, eqn):
        return np.flip(ins[0], axis=tuple(p["dimensions"]))

    def p_pad(self, ins, p, eqn):
        a, fill = ins[0], ins[1][()]
        for axis, (lo, hi, interior) in enumerate(p["padding_config"]):
            n = a.shape[axis]
            size = lo + hi + n + max(n - 1, 0) * interior
            shape = list(a.shape)
            shape[axis] = max(size, 0)
            out = np.empty(shape, dtype=object)
            out[...] = fill
            for i in range(n):
                j = lo + i * (interior + 1)
                if 0 <= j < size:
                    dst = [slice(None)] * a.ndim
                    src = [slice(None)] * a.ndim
                    dst[axis], src[axis] = j, i
                    out[tuple(dst)] = a[tuple(src)]
            a = out
        return a

    def p_iota(self, ins, p, eqn):
        shape, dim = tuple(p["shape"]), int(p["dimension"])
        return _lits(np.broadcast_to(
            np.arange(shape[dim], dtype=p["dtype"]).reshape(
                [shape[dim] if d == dim else 1 for d in range(len(shape))]), shape))

    def p_copy(self, ins, p, eqn):
        return ins[0]

    p_copy_p = p_copy
    p_stop_gradient = p_copy

    def p_empty2(self, ins, p, eqn):
        """An uninitialised scalar (a placeholder in a transposed cond): 0, as XLA lowers it."""
        out = np.empty((), dtype=object)
        out[()] = Lit(np.zeros((), eqn.outvars[0].aval.dtype)[()])
        return out

    def p_optimization_barrier(self, ins, p, eqn):
        return list(ins)

    def p_reduce_precision(self, ins, p, eqn):
        dt = np.dtype(eqn.outvars[0].aval.dtype)
        if (int(p["exponent_bits"]), int(p["mantissa_bits"])) == (np.finfo(dt).nexp, np.finfo(dt).nmant):
            return ins[0]
        raise Unsupported("reduce_precision")

    # -- contractions and reductions ------------------------------------------
    def sum_of(self, terms, dt):
        """One statement: ((t0 + t1) + t2) + ..., left to right; zero literals
        dropped (:meth:`arith` says what that leaves out)."""
        terms = [t for t in terms if not (isinstance(t, Lit) and t.value == 0)]
        if not terms:
            return Lit(np.asarray(0, dt)[()])
        if len(terms) == 1:
            return terms[0]
        expr = self.ref(terms[0])
        for t in terms[1:]:
            expr = f"({expr} + {self.ref(t)})"
        return self.new(dt, expr)

    def p_dot_general(self, ins, p, eqn):
        (lc, rc), (lb, rb) = p["dimension_numbers"]
        a, b = ins
        dt = eqn.outvars[0].aval.dtype
        lf = [d for d in range(a.ndim) if d not in lc and d not in lb]
        rf = [d for d in range(b.ndim) if d not in rc and d not in rb]
        a_t = np.transpose(a, list(lb) + lf + list(lc))
        b_t = np.transpose(b, list(rb) + rf + list(rc))
        nb, nl, nr = len(lb), len(lf), len(rf)
        kc = int(np.prod([a.shape[d] for d in lc], dtype=int))  # explicit: arrays may be empty
        a_t = a_t.reshape(a_t.shape[:nb + nl] + (kc,))
        b_t = b_t.reshape(b_t.shape[:nb + nr] + (kc,))
        out_shape = a_t.shape[:nb + nl] + b_t.shape[nb:nb + nr]
        out = np.empty(out_shape, dtype=object)
        for idx in np.ndindex(out_shape):
            bi, li, ri = idx[:nb], idx[nb:nb + nl], idx[nb + nl:]
            terms = []
            for k in range(a_t.shape[-1]):
                x, y = a_t[bi + li + (k,)], b_t[bi + ri + (k,)]
                if isinstance(x, Lit) and isinstance(y, Lit):
                    terms.append(Lit(np.asarray(x.value * y.value).astype(dt)[()]))
                elif (isinstance(x, Lit) and x.value == 0) or (isinstance(y, Lit) and y.value == 0):
                    continue
                else:
                    terms.append(self.new(dt, f"({self.ref(x)} * {self.ref(y)})"))
            out[idx] = self.sum_of(terms, dt)
        return out

    def reduce(self, ins, p, eqn, combine: Callable):
        a, axes = ins[0], tuple(p["axes"])
        keep = [d for d in range(a.ndim) if d not in axes]
        a_t = np.transpose(a, keep + list(axes)).reshape(
            [a.shape[d] for d in keep] + [int(np.prod([a.shape[d] for d in axes], dtype=int))])
        out = np.empty(a_t.shape[:-1], dtype=object)
        for idx in np.ndindex(out.shape):
            out[idx] = combine(list(a_t[idx]), eqn.outvars[0].aval.dtype)
        return out

    def p_reduce_sum(self, ins, p, eqn):
        return self.reduce(ins, p, eqn, self.sum_of)

    def chain(self, fn: str, fold):
        def combine(terms, dt):
            acc = terms[0]
            for t in terms[1:]:
                acc = self.call(fn, [np.array(acc, dtype=object), np.array(t, dtype=object)],
                                dt, fold)[()]
            return acc
        return combine

    def p_reduce_max(self, ins, p, eqn):
        return self.reduce(ins, p, eqn, self.chain("max", np.maximum))

    def p_reduce_min(self, ins, p, eqn):
        return self.reduce(ins, p, eqn, self.chain("min", np.minimum))

    def p_reduce_and(self, ins, p, eqn):
        return self.reduce(ins, p, eqn, self.chain("and", np.bitwise_and))

    def p_reduce_or(self, ins, p, eqn):
        return self.reduce(ins, p, eqn, self.chain("or", np.bitwise_or))

    def p_reduce_prod(self, ins, p, eqn):
        return self.reduce(ins, p, eqn, self.chain("mul", np.multiply))

    # -- dynamic indexing (small arrays) ----------------------------------------
    def lanes_array(self, a: np.ndarray, dt) -> str:
        """The elements of ``a`` in one C array of vectors ``t[size]``."""
        name = f"t{self.count}"
        self.count += 1
        self.line(f"{_vtype(dt)} {name}[{max(a.size, 1)}] = {{"
                  + ", ".join(self.ref(e) for e in a.reshape(-1)) + "};")
        return name

    def starts(self, starts, operand_shape, window):
        """Clamped start indices (XLA's rule: into [0, dim - window]), int64 vectors."""
        out = []
        for s, n, w in zip(starts, operand_shape, window):
            s = s[()]
            if isinstance(s, Lit):
                out.append(Lit(np.asarray(min(max(int(s.value), 0), n - w), np.int64)[()]))
            else:
                wide = s if np.dtype(s.dtype) == np.int64 else \
                    self.new(np.int64, f"JD_CONV({self.ref(s)}, vl)")
                out.append(self.new(np.int64, f"jd_clampi_vl({self.ref(wide)}, 0, {n - w})"))
        return out

    def window_masks(self, starts, operand_shape, window):
        """For a few possible window positions (at most 8): [(position, mask)]
        per combination of the dynamic starts, the mask a 64-bit lane mask
        (``-1`` where the start is there); None when there are more."""
        dims = [d for d, s in enumerate(starts) if not isinstance(s, Lit)]
        choices = [range(n - w + 1) for n, w in zip(operand_shape, window)]
        combos = int(np.prod([len(choices[d]) for d in dims], dtype=int))
        if combos > 8 or self.lanes == 1:  # one lane: an indexed load is cheaper than blends
            return None
        out = []
        for combo in np.ndindex(*[len(choices[d]) for d in dims]):
            pos = [int(s.value) if isinstance(s, Lit) else None for s in starts]
            terms = []
            for d, k in zip(dims, combo):
                pos[d] = k
                terms.append(f"({self.ref(starts[d])} == {k})")
            out.append((tuple(pos), self.new(np.int64, " & ".join(terms))))
        return out

    def flat_index(self, starts, offsets, shape) -> str:
        """The row-major position of element ``starts + offsets`` of an array of
        ``shape``: an int64 vector expression, or an integer when every start is a literal."""
        strides = np.cumprod((tuple(shape[1:]) + (1,))[::-1])[::-1]
        if all(isinstance(s, Lit) for s in starts):
            return str(sum((int(s.value) + j) * int(k) for s, j, k in zip(starts, offsets, strides)))
        return " + ".join(f"({self.ref(s)} + {j}) * {int(k)}" for s, j, k in zip(starts, offsets, strides))

    def mem_slice(self, a: Mem, starts, sizes, dt) -> np.ndarray:
        """A window of an in-memory array: one indexed load per lane and element."""
        a.current("a dynamic_slice")
        out = np.empty(sizes, dtype=object)
        for idx in np.ndindex(sizes):
            if all(isinstance(s, Lit) for s in starts):  # the same element in every lane
                out[idx] = self.new(dt, f"{a.name}[{self.flat_index(starts, idx, a.shape)}]")
                continue
            pos = self.new(np.int64, self.flat_index(starts, idx, a.shape))
            v = self.new(dt, "{0}")
            self.line(f"L LN({v.name}) = LN({a.name}[LN({pos.name})]);")
            out[idx] = v
        return out

    def mem_update(self, a: Mem, u: np.ndarray, starts, dt) -> Mem:
        """The array with a window written in place: one indexed store per lane and element."""
        a.current("a dynamic_update_slice")
        for idx in np.ndindex(u.shape):
            x = u[idx] if isinstance(u[idx], Var) else self.new(dt, self.ref(u[idx]))
            if all(isinstance(s, Lit) for s in starts):
                at = self.flat_index(starts, idx, a.shape)
                if a.name in self.undo:
                    self.saved.append((a.name, at, self.new(dt, f"{a.name}[{at}]").name))
                self.line(f"{a.name}[{at}] = {x.name};")
                continue
            pos = self.new(np.int64, self.flat_index(starts, idx, a.shape))
            if a.name in self.undo:
                old = self.new(dt, "{0}")
                self.line(f"L LN({old.name}) = LN({a.name}[LN({pos.name})]);")
                self.saved.append((a.name, pos.name, old.name))
            self.line(f"L LN({a.name}[LN({pos.name})]) = LN({x.name});")
        a.clock[0] += 1
        return dataclasses.replace(a, version=a.clock[0])

    def add_large(self, x, y):
        """add_any of cotangents of which one is large: a :class:`Windows` added
        into a :class:`Mem` in place (a new version of it), windows gathered,
        zeros dropped."""
        if isinstance(x, Zeros):
            return y
        if isinstance(y, Zeros):
            return x
        if isinstance(x, Windows) and isinstance(y, Windows):
            return Windows(x.shape, x.dtype, x.parts + y.parts)
        if isinstance(x, Windows):
            x, y = y, x
        if not (isinstance(x, Mem) and isinstance(y, Windows)):
            raise Unsupported("add_any of two large arrays")
        x.current("add_any")
        for starts, u in y.parts:
            for idx in np.ndindex(u.shape):
                if all(isinstance(s, Lit) for s in starts):
                    at = self.flat_index(starts, idx, x.shape)
                    self.line(f"{x.name}[{at}] += {self.ref(u[idx])};")
                    continue
                pos = self.new(np.int64, self.flat_index(starts, idx, x.shape))
                val = u[idx] if isinstance(u[idx], Var) else self.new(x.dtype, self.ref(u[idx]))
                self.line(f"L LN({x.name}[LN({pos.name})]) += LN({val.name});")
        x.clock[0] += 1
        return dataclasses.replace(x, version=x.clock[0])

    def mem_output(self, dst: Mem, value) -> None:
        """An in-memory leaf of the outputs: the newest version of ``dst`` itself
        (updated in place: nothing to write), zeros (plus windows), or element
        values to store."""
        if isinstance(value, (Zeros, Windows)):
            self.line(f"for (long i = 0; i < {dst.size}; ++i) {dst.name}[i] = ({_vtype(dst.dtype)}){{0}};")
            if isinstance(value, Windows):
                dst.clock[0] += 1
                self.add_large(dataclasses.replace(dst, version=dst.clock[0]), value)
            return
        if isinstance(value, Mem):
            if value.clock is not dst.clock:
                raise Unsupported("a carry array that the step does not update in place")
            value.current("the output")
            return
        elems = np.asarray(value).reshape(-1)
        if all(_same(e, elems[0]) for e in elems):
            self.line(f"for (long i = 0; i < {elems.size}; ++i) {dst.name}[i] = {self.ref(elems[0])};")
            return
        for i, e in enumerate(elems):
            self.line(f"{dst.name}[{i}] = {self.ref(e)};")

    def p_dynamic_slice(self, ins, p, eqn):
        a, sizes = ins[0], tuple(p["slice_sizes"])
        dt = eqn.outvars[0].aval.dtype
        if isinstance(a, Zeros):
            return _materialised(Zeros(sizes, np.dtype(dt)))
        if isinstance(a, Windows):
            raise Unsupported("dynamic_slice of a sum of windows")
        if isinstance(a, Mem):
            return self.mem_slice(a, self.starts(ins[1:], a.shape, sizes), sizes, dt)
        starts = self.starts(ins[1:], a.shape, sizes)
        if all(isinstance(s, Lit) for s in starts):
            return a[tuple(slice(int(s.value), int(s.value) + n) for s, n in zip(starts, sizes))].copy()
        out = np.empty(sizes, dtype=object)
        masks = self.window_masks(starts, a.shape, sizes)
        if masks is not None:  # a blend over the few places the window can be (SIMD)
            for idx in np.ndindex(sizes):
                (pos0, _), rest = masks[0], masks[1:]
                expr = self.ref(a[tuple(p0 + j for p0, j in zip(pos0, idx))])
                for pos, mask in rest:
                    expr = self.blend(mask.name, self.ref(a[tuple(p0 + j for p0, j in zip(pos, idx))]),
                                  expr, dt)
                out[idx] = self.new(dt, expr)
            return out
        if a.size > 4096:
            raise Unsupported(f"dynamic_slice of {a.size} elements")
        arr = self.lanes_array(a, dt)
        for idx in np.ndindex(sizes):
            v = self.new(dt, "{0}")
            pos = self.new(np.int64, self.flat_index(starts, idx, a.shape))
            self.line(f"L LN({v.name}) = LN({arr}[LN({pos.name})]);")
            out[idx] = v
        return out

    def p_dynamic_update_slice(self, ins, p, eqn):
        a, u = ins[0], ins[1]
        dt = eqn.outvars[0].aval.dtype
        if isinstance(u, _SYMBOLIC):
            raise Unsupported(f"dynamic_update_slice by a carry array of {u.size} elements")
        if isinstance(a, Zeros):
            return Windows(a.shape, a.dtype, ((self.starts(ins[2:], a.shape, u.shape), u),))
        if isinstance(a, Windows):
            raise Unsupported("dynamic_update_slice of a sum of windows")
        if isinstance(a, Mem):
            return self.mem_update(a, u, self.starts(ins[2:], a.shape, u.shape), dt)
        starts = self.starts(ins[2:], a.shape, u.shape)
        if all(isinstance(s, Lit) for s in starts):
            out = a.copy()
            out[tuple(slice(int(s.value), int(s.value) + n) for s, n in zip(starts, u.shape))] = u
            return out
        out = np.empty(a.shape, dtype=object)
        masks = self.window_masks(starts, a.shape, u.shape)
        if masks is not None:  # each element: the update's where a window position covers it
            for idx in np.ndindex(a.shape):
                expr = None
                for pos, mask in masks:
                    rel = tuple(c - p0 for c, p0 in zip(idx, pos))
                    if all(0 <= r < n for r, n in zip(rel, u.shape)):
                        expr = self.blend(mask.name, self.ref(u[rel]), expr or self.ref(a[idx]), dt)
                out[idx] = a[idx] if expr is None else self.new(dt, expr)
            return out
        if u.size > 4096:
            raise Unsupported(f"dynamic_update_slice of {u.size} elements")
        arr = self.lanes_array(u, dt)
        ustrides = np.cumprod((u.shape[1:] + (1,))[::-1])[::-1]
        for idx in np.ndindex(a.shape):
            inside = self.new(np.bool_, " & ".join(
                f"JD_CMP64(({c} >= {self.ref(s)}) & ({c} < {self.ref(s)} + {n}))"
                for c, s, n in zip(idx, starts, u.shape)) or "(vl){1}")
            flat = self.new(np.int64, " + ".join(
                f"({c} - {self.ref(s)}) * {int(k)}" for c, s, k in zip(idx, starts, ustrides)) or "(vl){0}")
            v = self.new(dt, self.ref(a[idx]))
            # the update's index is read only where it lies inside the update
            self.line(f"L if (LN({inside.name})) LN({v.name}) = LN({arr}[LN({flat.name})]);")
            out[idx] = v
        return out

    # -- calls and control flow -----------------------------------------------
    def p_jit(self, ins, p, eqn):
        return self.closed(p["jaxpr"], ins)

    p_pjit = p_jit

    def p_closed_call(self, ins, p, eqn):
        return self.closed(p["call_jaxpr"], ins)

    p_core_call = p_closed_call
    p_custom_jvp_call = p_closed_call
    p_custom_vjp_call = p_closed_call

    def p_custom_vjp_call_jaxpr(self, ins, p, eqn):
        return self.closed(p["fun_jaxpr"], ins)

    def p_remat(self, ins, p, eqn):
        return self.jaxpr(p["jaxpr"], [], ins)

    p_checkpoint = p_remat

    def p_cond(self, ins, p, eqn):
        """Each branch runs when some lane takes it; each lane keeps its own."""
        index, ops, branches = ins[0][()], ins[1:], p["branches"]
        if isinstance(index, Lit):
            k = min(max(int(index.value), 0), len(branches) - 1)
            return self.closed(branches[k], ops)
        outs = []
        for v in eqn.outvars:
            shape = tuple(v.aval.shape) + ((2,) if _is_key(v.aval) else ())
            arr = np.empty(shape, dtype=object)
            for idx in np.ndindex(shape):
                arr[idx] = self.new(_elem_dtype(v.aval), "{0}")
            outs.append(arr)
        wide = self.new(np.int64, f"JD_CONV({self.ref(index)}, vl)")
        sel = self.new(np.int64, f"jd_clampi_vl({wide.name}, 0, {len(branches) - 1})")
        for k, br in enumerate(branches):
            self.line(f"if (jd_any_eq({sel.name}, {k})) {{")
            self.indent += 1
            res = self.closed(br, ops)
            for o, r in zip(outs, res):
                for idx in np.ndindex(o.shape):
                    self.line(f"L if (LN({sel.name}) == {k}) LN({o[idx].name}) = LN({self.ref(r[idx])});")
            self.indent -= 1
            self.line("}")
        return outs

    def p_scan(self, ins, p, eqn):
        """A scan of static length, unrolled (RK4's four stages)."""
        length, n_consts, n_carry = int(p["length"]), int(p["num_consts"]), int(p["num_carry"])
        if length > 64:
            raise Unsupported(f"scan of length {length}")
        consts = ins[:n_consts]
        carry, xs = list(ins[n_consts:n_consts + n_carry]), ins[n_consts + n_carry:]
        ys = [None] * length
        for i in (range(length - 1, -1, -1) if p.get("reverse") else range(length)):
            out = self.closed(p["jaxpr"], list(consts) + carry + [x[i] for x in xs])
            carry, ys[i] = out[:n_carry], out[n_carry:]
        n_ys = len(eqn.outvars) - n_carry
        return carry + [np.stack([y[j] for y in ys]) for j in range(n_ys)]

    def lane(self, e) -> str:
        """Element ``e``'s value in lane l (a C scalar expression)."""
        return _literal(e.value) if isinstance(e, Lit) else f"LN({e.name})"

    def p_eigh(self, ins, p, eqn):
        """lax.linalg.eigh of one symmetric matrix per member: (vectors, values
        ascending), by Jacobi rotations in C (``jd_eigh``) lane by lane.

        LAPACK may choose another sign for a vector (and another basis of a
        repeated value's space): the shipped loops use the vectors only in
        V f(w) V^T, which does not see either choice."""
        A = ins[0]
        if A.ndim != 2 or p.get("subset_by_index") not in (None, (0, A.shape[0])):
            raise Unsupported("eigh of a batch of matrices or of a subset of the values")
        if not p.get("sort_eigenvalues", True):
            raise Unsupported("eigh with sort_eigenvalues=False")
        n = A.shape[0]
        v_dt, w_dt = (np.dtype(o.aval.dtype) for o in eqn.outvars)
        if v_dt != np.float64:  # jd_eigh is double precision: a float32 loop would round otherwise
            raise Unsupported(f"eigh of {v_dt}")
        V = np.empty((n, n), dtype=object)
        W = np.empty((n,), dtype=object)
        for idx in np.ndindex(V.shape):
            V[idx] = self.new(v_dt, "{0}")
        for i in range(n):
            W[i] = self.new(w_dt, "{0}")
        tri = (lambda i, j: A[max(i, j), min(i, j)]) if p.get("lower", True) else \
            (lambda i, j: A[min(i, j), max(i, j)])
        self.line(f"L {{ double a[{n * n}], v[{n * n}], w[{n}];")
        self.indent += 1
        for i in range(n):
            self.line(" ".join(f"a[{i * n + j}] = {self.lane(tri(i, j))};" for j in range(n)))
        self.line(f"jd_eigh({n}, a, v, w);")
        for i in range(n):
            self.line(" ".join(f"LN({V[i, j].name}) = v[{i * n + j}];" for j in range(n))
                      + f" LN({W[i].name}) = w[{i}];")
        self.indent -= 1
        self.line("}")
        return [V, W]

    # -- random bits (threefry) -----------------------------------------------
    def p_random_wrap(self, ins, p, eqn):
        return ins[0]

    p_random_unwrap = p_random_wrap

    def p_random_fold_in(self, ins, p, eqn):
        from jax._src.random import threefry2x32 as tf

        key, msg = ins
        if key.shape != (2,):
            raise Unsupported("random_fold_in of a batch of keys")
        closed = jax.make_jaxpr(lambda k, d: tf.threefry_fold_in(k, d))(
            jnp.zeros(2, jnp.uint32), jnp.zeros((), eqn.invars[1].aval.dtype))
        return self.closed(closed, [key, msg])[0]

    def p_random_bits(self, ins, p, eqn):
        from jax._src.random import threefry2x32 as tf

        key = ins[0]
        if key.shape != (2,):
            raise Unsupported("random_bits of a batch of keys")
        closed = jax.make_jaxpr(lambda k: tf.threefry_random_bits(
            k, int(p["bit_width"]), tuple(p["shape"])))(jnp.zeros(2, jnp.uint32))
        return self.closed(closed, [key])[0]

    def p_iota_2x32_shape(self, ins, p, eqn):
        shape = tuple(p["shape"])
        flat = np.arange(int(np.prod(shape, dtype=np.int64)), dtype=np.uint64).reshape(shape)
        return [_lits((flat >> np.uint64(32)).astype(np.uint32)),
                _lits((flat & np.uint64(0xFFFFFFFF)).astype(np.uint32))]

    def p_threefry2x32(self, ins, p, eqn):
        k1, k2, x1, x2 = np.broadcast_arrays(*ins)
        o1, o2 = (np.empty(k1.shape, dtype=object) for _ in range(2))
        for idx in np.ndindex(k1.shape):
            a, b = self.new(np.uint32, "{0}"), self.new(np.uint32, "{0}")
            self.line(f"jd_threefry({self.ref(k1[idx])}, {self.ref(k2[idx])}, {self.ref(x1[idx])}, "
                      f"{self.ref(x2[idx])}, &{a.name}, &{b.name});")
            o1[idx], o2[idx] = a, b
        return [o1, o2]


def _materialised(z: Zeros) -> np.ndarray:
    """Zeros as an element array of literals."""
    out = np.empty(z.shape, dtype=object)
    out[...] = Lit(np.zeros((), z.dtype)[()])
    return out


def _reads_first(eqns) -> list:
    """The equations with every dynamic_slice moved up to just after the last
    definition of its operands (a topological order still): a transposed
    dynamic update then writes an array in place after the slices that read
    its old version. Pure operations: the values do not change."""
    pos, keys = {}, []
    for i, e in enumerate(eqns):
        if e.primitive.name == "dynamic_slice":
            at = max((pos[v] for v in e.invars if not isinstance(v, jcore.Literal) and v in pos),
                     default=-1)
            key = (at, 1, i)
        else:
            at, key = i, (i, 0, i)
        for v in e.outvars:
            pos[v] = at
        keys.append(key)
    return [e for _, e in sorted(zip(keys, eqns), key=lambda ke: ke[0])]


def _is_key(aval) -> bool:
    return jax.dtypes.issubdtype(aval.dtype, jax.dtypes.prng_key)


def _elem_dtype(aval):
    return np.dtype(np.uint32) if _is_key(aval) else np.dtype(aval.dtype)


# ---------------------------------------------------------------------------
# The C source: helpers, the step, the rollout of a block of members.

_PRELUDE = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <pthread.h>
#define LANES %(lanes)d
#define JD_HIDDEN __attribute__((visibility("hidden")))  /* a unit's function: this library's own */
#define L for (int l = 0; l < LANES; ++l)
#if LANES == 1  /* plain scalars: GCC moves one-lane vectors through integer registers */
typedef double vd; typedef float vf; typedef int64_t vl; typedef uint64_t vul;
typedef int32_t vi; typedef uint32_t vu;
#define LN(x) (x)
#define JD_CONV(x, T) ((T)(x))
#define JD_CMP64(e) ((int64_t)(e))
#define JD_CMP32(e) ((int64_t)(e))
#else
typedef double vd __attribute__((vector_size(8 * LANES)));
typedef float vf __attribute__((vector_size(4 * LANES)));
typedef int64_t vl __attribute__((vector_size(8 * LANES)));
typedef uint64_t vul __attribute__((vector_size(8 * LANES)));
typedef int32_t vi __attribute__((vector_size(4 * LANES)));
typedef uint32_t vu __attribute__((vector_size(4 * LANES)));
#define LN(x) (x)[l]                                  /* lane l */
#define JD_CONV(x, T) __builtin_convertvector(x, T)   /* value conversion, lane by lane */
#define JD_CMP64(e) (-(e))                            /* lanes -1 / 0 -> a 0 / 1 bool */
#define JD_CMP32(e) (-__builtin_convertvector(e, vl))
#endif
/* the same bits as another type of the same size */
#define JD_BITCAST(x, T) ({ __typeof__(x) jd_s_ = (x); T jd_r_; memcpy(&jd_r_, &jd_s_, sizeof jd_r_); jd_r_; })

/* lane-wise functions of one and two arguments */
#define JD_F1(NAME, V, S, EXPR) static inline V jd_##NAME##_##V(V a) { V r; L { S x = LN(a); LN(r) = (EXPR); } return r; }
#define JD_F2(NAME, V, S, EXPR) static inline V jd_##NAME##_##V(V a, V b) { V r; L { S x = LN(a), y = LN(b); LN(r) = (EXPR); } return r; }
#define JD_FLOAT(V, S, SUF) \
    JD_F1(sin, V, S, sin##SUF(x)) JD_F1(cos, V, S, cos##SUF(x)) JD_F1(tan, V, S, tan##SUF(x)) \
    JD_F1(tanh, V, S, tanh##SUF(x)) JD_F1(exp, V, S, exp##SUF(x)) JD_F1(log, V, S, log##SUF(x)) \
    JD_F1(log1p, V, S, log1p##SUF(x)) JD_F1(expm1, V, S, expm1##SUF(x)) JD_F1(sqrt, V, S, sqrt##SUF(x)) \
    JD_F1(atan, V, S, atan##SUF(x)) JD_F1(asin, V, S, asin##SUF(x)) JD_F1(acos, V, S, acos##SUF(x)) \
    JD_F1(sinh, V, S, sinh##SUF(x)) JD_F1(cosh, V, S, cosh##SUF(x)) JD_F1(floor, V, S, floor##SUF(x)) \
    JD_F1(ceil, V, S, ceil##SUF(x)) JD_F1(cbrt, V, S, cbrt##SUF(x)) JD_F1(exp2, V, S, exp2##SUF(x)) \
    JD_F1(round, V, S, round##SUF(x)) JD_F1(rint, V, S, rint##SUF(x)) JD_F1(fabs, V, S, fabs##SUF(x)) \
    JD_F1(sign, V, S, x != x ? x : (x > 0 ? (S)1 : (x < 0 ? (S)-1 : x))) \
    JD_F2(atan2, V, S, atan2##SUF(x, y)) JD_F2(pow, V, S, pow##SUF(x, y)) \
    JD_F2(nextafter, V, S, nextafter##SUF(x, y)) JD_F2(fmod, V, S, fmod##SUF(x, y)) \
    JD_F2(max, V, S, (x > y || x != x) ? x : y) JD_F2(min, V, S, (x < y || x != x) ? x : y) \
    JD_F2(mul, V, S, x * y)
JD_FLOAT(vd, double, ) JD_FLOAT(vf, float, f)
#define JD_INT(V, S, SMIN) \
    JD_F2(idiv, V, S, y == 0 ? (S)-1 : ((SMIN) && y == (S)-1 ? (S)(0 - (uint64_t)x) : x / y)) \
    JD_F2(irem, V, S, y == 0 ? x : ((SMIN) && y == (S)-1 ? 0 : x %% y)) \
    JD_F2(max, V, S, x > y ? x : y) JD_F2(min, V, S, x < y ? x : y) \
    JD_F1(iabs, V, S, x < 0 ? (S)(0 - x) : x) JD_F1(sign, V, S, (S)((x > 0) - (x < 0))) \
    JD_F2(and, V, S, x & y) JD_F2(or, V, S, x | y) JD_F2(mul, V, S, x * y) \
    JD_F2(shiftl, V, S, (uint64_t)y < 8 * sizeof(S) ? (S)((uint64_t)x << y) : 0) \
    JD_F2(shiftra, V, S, x >> ((uint64_t)y < 8 * sizeof(S) ? y : 8 * sizeof(S) - 1))
JD_INT(vl, int64_t, 1) JD_INT(vi, int32_t, 1) JD_INT(vul, uint64_t, 0) JD_INT(vu, uint32_t, 0)
JD_F2(shiftrl, vu, uint32_t, (uint64_t)y < 32 ? x >> y : 0)
JD_F2(shiftrl, vul, uint64_t, (uint64_t)y < 64 ? x >> y : 0)
/* float to integer as XLA converts: truncation, saturated, NaN to 0 */
#define JD_F2I(VF, SF, VI, SI, LO, HI) static inline VI jd_f2i_##VF##_##VI(VF a) { VI r; \
    L { SF x = LN(a); LN(r) = x != x ? 0 : (x >= (SF)HI ? HI : (x <= (SF)LO ? LO : (SI)x)); } return r; }
JD_F2I(vd, double, vi, int32_t, INT32_MIN, INT32_MAX) JD_F2I(vd, double, vl, int64_t, INT64_MIN, INT64_MAX)
JD_F2I(vd, double, vu, uint32_t, 0, UINT32_MAX) JD_F2I(vf, float, vi, int32_t, INT32_MIN, INT32_MAX)
static inline vl jd_clampi_vl(vl a, int64_t lo, int64_t hi) { vl r; L LN(r) = LN(a) < lo ? lo : (LN(a) > hi ? hi : LN(a)); return r; }
static inline int jd_any_eq(vl a, int64_t k) { int r = 0; L r |= (LN(a) == k); return r; }
/* The symmetric n x n matrix a (row-major, overwritten) as v diag(w) v^T: cyclic
   Jacobi rotations (each zeroes a_pq; t the smaller root of t^2 + 2 theta t - 1 = 0)
   until the off-diagonal part is below 1e-16 of the diagonal (or 30 sweeps, or a
   NaN); w ascending, the columns of v its eigenvectors, as LAPACK's syevd orders them */
static void jd_eigh(int n, double *a, double *v, double *w) {
    for (int i = 0; i < n * n; ++i) v[i] = (i %% (n + 1)) == 0;
    for (int sweep = 0; sweep < 30; ++sweep) {
        double off = 0, diag = 0;
        for (int p = 0; p < n; ++p) {
            diag += a[p * n + p] * a[p * n + p];
            for (int q = p + 1; q < n; ++q) off += a[p * n + q] * a[p * n + q];
        }
        if (!(off > 1e-32 * diag)) break;
        for (int p = 0; p < n - 1; ++p) for (int q = p + 1; q < n; ++q) {
            double apq = a[p * n + q];
            if (apq == 0) continue;
            double theta = (a[q * n + q] - a[p * n + p]) / (2 * apq);
            double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1));
            double c = 1 / sqrt(t * t + 1), s = t * c;
            for (int r = 0; r < n; ++r) {
                if (r == p || r == q) continue;
                double arp = a[r * n + p], arq = a[r * n + q];
                a[r * n + p] = a[p * n + r] = c * arp - s * arq;
                a[r * n + q] = a[q * n + r] = s * arp + c * arq;
            }
            a[p * n + p] -= t * apq; a[q * n + q] += t * apq;
            a[p * n + q] = a[q * n + p] = 0;
            for (int r = 0; r < n; ++r) {
                double vrp = v[r * n + p], vrq = v[r * n + q];
                v[r * n + p] = c * vrp - s * vrq;
                v[r * n + q] = s * vrp + c * vrq;
            }
        }
    }
    for (int i = 0; i < n; ++i) w[i] = a[i * n + i];
    for (int i = 0; i < n - 1; ++i) {  /* ascending, the vectors with their values */
        int k = i;
        for (int j = i + 1; j < n; ++j) if (w[j] < w[k]) k = j;
        if (k == i) continue;
        double x = w[i]; w[i] = w[k]; w[k] = x;
        for (int r = 0; r < n; ++r) { x = v[r * n + i]; v[r * n + i] = v[r * n + k]; v[r * n + k] = x; }
    }
}
static inline vu jd_rotl(vu x, int r) { return (x << r) | (x >> (32 - r)); }
/* Threefry-2x32, 20 rounds: jax's threefry2x32 primitive, lane-wise */
static inline void jd_threefry(vu k0, vu k1, vu x0, vu x1, vu *o0, vu *o1) {
    static const int R[2][4] = {{13, 15, 26, 6}, {17, 29, 16, 24}};
    vu ks[3] = {k0, k1, k0 ^ k1 ^ 0x1BD11BDAu};
    x0 += ks[0]; x1 += ks[1];
    for (int i = 0; i < 5; ++i) {
        for (int j = 0; j < 4; ++j) { x0 += x1; x1 = jd_rotl(x1, R[i %% 2][j]); x1 ^= x0; }
        x0 += ks[(i + 1) %% 3]; x1 += ks[(i + 2) %% 3] + (uint32_t)(i + 1);
    }
    *o0 = x0; *o1 = x1;
}
"""

# a driver's output stores (its %-template fills store_totals and store_sample)
STORES = r"""
/* The outputs, one buffer per leaf in its own dtype: the final running totals
   (from the carry S), then each trace leaf (one sample per block, from P). */
static void jd_store_totals(void **outs, long b, int l, vd S[]) {
    (void)outs; (void)b; (void)l; (void)S;
%(store_totals)s
}
static void jd_store_sample(void **outs, long b, long k, int l, vd P[]) {
    (void)outs; (void)b; (void)k; (void)l; (void)P;
%(store_sample)s
}
"""

_DRIVER = r"""
enum { NS = %(ns)d, NM = %(nm)d, NP = %(np)d, NB = %(nb)d, NIN = NM };
""" + STORES + r"""

typedef struct { const double *in; void **outs; long members; int thread, threads; } jd_job;

/* rows [b0, b0 + LANES) of the batch: every step, a sample kept per block of %(rec)d steps */
static void jd_block(const double *in, void **outs, long b0, long members, void *B[]) {
    vd S[NS > 0 ? NS : 1], N[NS > 0 ? NS : 1], M[NM > 0 ? NM : 1], P[NP > 0 ? NP : 1];
    L { long b = b0 + l < members ? b0 + l : members - 1;
        for (int i = 0; i < NM; ++i) LN(M[i]) = in[b * NIN + i]; }
    jd_init(S, M, N, P, B);  /* writes the carry at t = 0 into S and B */
    for (long k = 0; k < %(blocks)d; ++k) {
        for (long r = 0; r < %(rec)d; ++r) {
            jd_step(S, M, N, P, B);  /* N: the next carry; B is updated in place */
            memcpy(S, N, sizeof S);
        }
        L if (b0 + l < members) jd_store_sample(outs, b0 + l, k, l, P);
    }
    L if (b0 + l < members) jd_store_totals(outs, b0 + l, l, S);
}

/* a thread's share of the groups; its in-memory carry arrays (B) are its own */
static void *jd_worker(void *arg) {
    jd_job *j = (jd_job *)arg;
    long groups = (j->members + LANES - 1) / LANES;
    void *B[NB > 0 ? NB : 1] = {0};
    int failed = 0;
%(alloc)s
    if (!failed)
        for (long g = j->thread; g < groups; g += j->threads) jd_block(j->in, j->outs, g * LANES, j->members, B);
    for (int i = 0; i < NB; ++i) free(B[i]);
    return failed ? (void *)1 : 0;
}

/* the rollouts of `members` rows of member data `in` (members x NM) into the
   output buffers `outs` (jd_store_totals, jd_store_sample) */
int jd_rollout(const double *in, void **outs, long members, int threads) {
    long groups = (members + LANES - 1) / LANES;
    if (threads > groups) threads = (int)groups;
    if (threads > 64) threads = 64;
    if (threads <= 1) { jd_job j = {in, outs, members, 0, 1}; return jd_worker(&j) != 0; }
    pthread_t tid[64]; jd_job jobs[64];
    int started[64], failed = 0;
    for (int t = 0; t < threads; ++t) {
        jobs[t] = (jd_job){in, outs, members, t, threads};
        started[t] = pthread_create(&tid[t], 0, jd_worker, &jobs[t]) == 0;
        /* no thread to be had: its share runs here */
        if (!started[t]) failed |= jd_worker(&jobs[t]) != 0;
    }
    for (int t = 0; t < threads; ++t)
        if (started[t]) { void *r = 0; pthread_join(tid[t], &r); failed |= r != 0; }
    return failed;  /* 1: a thread could not allocate its carry arrays */
}
"""

# the start of every kernel's C++ FFI source: jd_outputs gathers a handler's
# output buffers (one per leaf, any dtype) after checking its input is 2-D
FFI_HEAD = r"""
#include <cstdint>
#include <vector>
#include "xla/ffi/api/ffi.h"
namespace ffi = xla::ffi;
static ffi::Error jd_outputs(ffi::Buffer<ffi::F64> &in, ffi::RemainingRets &rets,
                             std::vector<void *> &outs) {
    if (in.dimensions().size() != 2)
        return ffi::Error::InvalidArgument("jdvs kernel: input must be 2-D");
    outs.resize(rets.size());
    for (size_t i = 0; i < rets.size(); ++i) {
        auto r = rets.get<ffi::AnyBuffer>(i);
        if (r.has_error()) return r.error();
        outs[i] = r.value()->untyped_data();
    }
    return ffi::Error::Success();
}
"""

_FFI = FFI_HEAD + r"""
extern "C" int jd_rollout(const double *in, void **outs, long members, int threads);
static ffi::Error jd_impl(ffi::Buffer<ffi::F64> in, ffi::RemainingRets rets, int64_t threads) {
    std::vector<void *> outs;
    ffi::Error err = jd_outputs(in, rets, outs);
    if (err.failure()) return err;
    if (jd_rollout(in.typed_data(), outs.data(), (long)in.dimensions()[0], (int)threads))
        return ffi::Error(ffi::ErrorCode::kResourceExhausted,
                          "jdvs kernel: no memory for the carry's in-memory arrays");
    return ffi::Error::Success();
}
XLA_FFI_DEFINE_HANDLER_SYMBOL(jd_handler, jd_impl,
    ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::F64>>().RemainingRets().Attr<int64_t>("threads"));
"""


def _stores(leaves, positions, src: str, index: str, first: int = 0) -> str:
    """C statements that write each leaf's elements (lane l of ``src[position]``) into
    its output buffer ``outs[j]`` in the leaf's dtype; ``index`` is the C
    expression of the element's row (per member, and per block for the trace);
    the leaves' buffers are ``outs[first]`` on."""
    lines, k = [], 0
    for j, (shape, dt) in enumerate(leaves):
        n = int(np.prod(shape, dtype=int))
        ctype = "uint8_t" if np.dtype(dt) == np.bool_ else _SCALAR[np.dtype(dt)]
        for e in range(n):
            value = f"(LN({src}[{positions[k]}]) != 0)" if np.dtype(dt) == np.bool_ else \
                f"({ctype})LN({src}[{positions[k]}])"
            lines.append(f"    (({ctype} *)outs[{first + j}])[({index}) * {n} + {e}] = {value};")
            k += 1
    return "\n".join(lines)


def function_source(name: str, closed, inputs, outputs, lanes: int = LANES,
                    arrays: tuple = ("S", "M", "N", "P"), em: Optional["Emitter"] = None,
                    epilogue: Optional[Callable] = None) -> str:
    """``static inline void <name>(vd S[], vd M[], vd N[], vd P[], void *B[])``
    (the vector arrays named by ``arrays``):
    the traced function ``closed``, its flat input elements read from the
    slots ``inputs`` ((C name, dtype) per element, e.g. ("S[3]", int32), or a
    :class:`Lit` for a value that every member shares: what depends on such
    values alone folds) and its outputs written to the slots ``outputs`` (C
    names). Every slot holds doubles (exact for the int32, uint32 and bool
    leaves). A leaf kept in memory (``B[j]``) is a :class:`Mem` in the
    slot of its first element, None in the others: as an input it is read in
    place, and as an output it must be the newest version of that same array
    (the step updates it in place) or, from ``jd_init``, values to store. An
    output slot None is not written. ``em``: the emitter (default a plain
    one); ``epilogue(em)``: C lines to end the function with (after the
    outputs are written)."""
    em = Emitter(lanes) if em is None else em
    flat = []
    for slot in inputs:
        if slot is None or isinstance(slot, (Lit, Mem)):
            flat.append(slot)
            continue
        slot, dt = slot
        if np.dtype(dt) == np.float64:
            flat.append(Var(slot, np.dtype(np.float64)))
        else:
            flat.append(em.new(dt, f"JD_CONV({slot}, {_vtype(dt)})"))
    args, k = [], 0
    for v in closed.jaxpr.invars:
        n = int(np.prod(v.aval.shape, dtype=int))
        if isinstance(flat[k], Mem):
            args.append(flat[k])
        else:
            arr = np.empty(n, dtype=object)
            arr[:] = flat[k:k + n]
            args.append(arr.reshape(v.aval.shape))
        k += n
    outs = em.closed(closed, args)
    k = 0
    for o, aval in zip(outs, closed.out_avals):
        n = int(np.prod(aval.shape, dtype=int))
        if isinstance(outputs[k], Mem):
            em.mem_output(outputs[k], o)
        else:
            for dst, e in zip(outputs[k:k + n], np.asarray(o).reshape(-1)):
                if dst is None:
                    continue
                src = em.ref(e)
                em.line(f"{dst} = {src};" if np.dtype(aval.dtype) == np.float64 else
                        f"{dst} = JD_CONV({src}, vd);")
        k += n
    mems = {m.name: m for m in inputs + outputs if isinstance(m, Mem)}
    decls = "".join(f"\n    {_vtype(m.dtype)} *{m.name} = ({_vtype(m.dtype)} *)B[{m.name[1:]}];"
                    for m in mems.values())
    head = (f"static inline void {name}({', '.join(f'vd {a}[]' for a in arrays)}, void *B[]) {{\n    "
            + " ".join(f"(void){a};" for a in arrays + ("B",)) + decls)
    tail = epilogue(em) if epilogue is not None else []
    return head + "\n" + "\n".join(em.lines + tail) + "\n}\n"


# ---------------------------------------------------------------------------
# Building: one shared library per source, cached on disk and in the process.

def compiler() -> Optional[str]:
    """The C compiler ($CC, else cc, gcc or clang), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cxx() -> Optional[str]:
    """The C++ compiler for the jax.ffi handler (the C++ reference's: $CXX, g++, ...), or None."""
    from jdvs import reference_cpp

    try:
        return reference_cpp.compiler()
    except reference_cpp.Unavailable:
        return None


def cache_dir() -> str:
    """Where built kernels and their C sources are kept: $JDVS_KERNEL_CACHE_DIR
    if set (the test suite keeps its own), else $XDG_CACHE_HOME/jdvs/kernels."""
    from jdvs.cpu import user_cache_dir

    return os.environ.get("JDVS_KERNEL_CACHE_DIR") or user_cache_dir("kernels")


_LOCK = threading.Lock()
_LOADED: dict[str, tuple] = {}  # source hash -> registered FFI target names
_LIBS: list = []               # keeps the loaded libraries alive
_PROGRAMS: dict = {}           # (settings, periods, threads, shared data) -> the jitted rollout


def _run(cmd):
    """Run a compiler command; its failure is Unsupported, with the compiler's message."""
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise Unsupported(f"{' '.join(cmd[:2])} failed: {r.stderr[-2000:]}")


def _wrapper_object(folder: str, ffi_source: str) -> str:
    """The jax.ffi handlers of ``ffi_source`` (C++, the XLA FFI headers of this
    jaxlib), built once."""
    import jaxlib

    key = hashlib.sha256((ffi_source + jaxlib.__version__).encode()).hexdigest()[:16]
    obj = os.path.join(folder, f"ffi-{key}.o")
    if not os.path.exists(obj):
        cxx = _cxx()
        if cxx is None:
            raise Unsupported("no C++ compiler for the jax.ffi handler (set CXX)")
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            src = os.path.join(tmp, "ffi.cc")
            with open(src, "w") as fh:
                fh.write(ffi_source)
            _run([cxx, "-std=c++17", "-O2", "-fPIC", "-c", "-I", jax.ffi.include_dir(), src,
                  "-o", os.path.join(tmp, "ffi.o")])
            os.replace(os.path.join(tmp, "ffi.o"), obj)
    return obj


@functools.lru_cache(maxsize=None)
def _toolchain() -> str:
    """What a built library depends on beyond its source: jaxlib (the FFI
    handler), the compilers' versions and this CPU's features (-march=native)."""
    import jaxlib

    parts = [jaxlib.__version__, " ".join(CFLAGS)]
    for tool in (compiler(), _cxx()):
        if tool:
            r = subprocess.run([tool, "--version"], capture_output=True, text=True)
            parts.append(tool + r.stdout.splitlines()[0] if r.stdout else tool)
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            parts.append(next((ln for ln in fh if ln.startswith("flags")), ""))
    except OSError:
        parts.append(platform.processor() or platform.machine())
    return "\n".join(parts)


def build(source: str) -> tuple[str, float]:
    """(FFI target name, seconds spent compiling: 0 when cached) for ``source``,
    a rollout kernel (``jd_rollout``) behind the handler of :data:`_FFI`."""
    targets, spent = build_library(source, _FFI, ("jd_handler",))
    return targets[0], spent


def translation_units(prelude: str, separate, rest: str) -> tuple:
    """C sources that the build compiles side by side: each function of
    ``separate`` (``static inline void`` functions, :func:`function_source`) in
    a unit of its own after ``prelude``, with hidden visibility, and ``rest``
    after ``prelude`` and their prototypes. The C compiler's time grows with a
    unit's length, and two cores build two units in the time of the longer;
    a separate function is called, not inlined."""
    units, prototypes = [], []
    for fn in separate:
        head = "static inline void "
        assert fn.startswith(head), fn[:40]
        fn = "JD_HIDDEN void " + fn[len(head):]
        units.append(prelude + fn)
        prototypes.append(fn[:fn.index(") {") + 1] + ";\n")
    return tuple(units) + (prelude + "".join(prototypes) + rest,)


def build_library(source, ffi_source: str, handlers: tuple) -> tuple[tuple, float]:
    """(FFI target name per handler, seconds spent compiling: 0 when cached):
    the C ``source`` (one string, or a tuple of translation units compiled
    in parallel) linked with the C++ ``ffi_source`` that defines the XLA FFI
    ``handlers`` (``XLA_FFI_DEFINE_HANDLER_SYMBOL``), loaded and registered."""
    units = (source,) if isinstance(source, str) else tuple(source)
    key = hashlib.sha256(("\f".join(units) + ffi_source + repr(handlers) + _toolchain()).encode()
                         ).hexdigest()[:20]
    with _LOCK:
        if key in _LOADED:
            return _LOADED[key], 0.0
        cc = compiler()
        if cc is None:
            raise Unsupported("no C compiler (set CC, or install gcc or clang)")
        folder = cache_dir()
        os.makedirs(folder, exist_ok=True)
        lib = os.path.join(folder, f"rollout-{key}.so")
        t0 = time.perf_counter()
        if not os.path.exists(lib):
            wrapper = _wrapper_object(folder, ffi_source)
            with tempfile.TemporaryDirectory(dir=folder) as tmp:
                srcs = [os.path.join(tmp, f"rollout{'' if i == 0 else f'.{i}'}.c")
                        for i in range(len(units))]
                for src, text in zip(srcs, units):
                    with open(src, "w") as fh:
                        fh.write(text)
                objs = [src[:-2] + ".o" for src in srcs]
                with concurrent.futures.ThreadPoolExecutor(len(units)) as pool:
                    list(pool.map(lambda so: _run([cc, *CFLAGS, "-c", so[0], "-o", so[1]]),
                                  zip(srcs, objs)))
                # -z defs: a symbol left undefined is a link error, not a library that fails to load
                _run([_cxx() or cc, "-shared", "-pthread", "-Wl,-z,defs", *objs, wrapper, "-o",
                      os.path.join(tmp, "rollout.so"), "-lm"])
                for src in srcs:  # beside the library, to read
                    os.replace(src, lib[:-3] + os.path.basename(src)[len("rollout"):])
                os.replace(os.path.join(tmp, "rollout.so"), lib)  # whole or absent
        spent = time.perf_counter() - t0
        return _load_library(key, handlers), spent


def library_key(target: str) -> str:
    """The key of the built library that defines FFI ``target`` (a name that
    :func:`build_library` returned)."""
    return target.rsplit("_", 1)[1]


def load_library(key: str, handlers: tuple) -> Optional[tuple]:
    """The FFI target names of ``handlers`` in the library built earlier under
    ``key`` (:func:`library_key`), loaded and registered; None when the kernel
    folder no longer holds it."""
    with _LOCK:
        if key in _LOADED:
            return _LOADED[key]
        if not os.path.exists(os.path.join(cache_dir(), f"rollout-{key}.so")):
            return None
        try:
            return _load_library(key, handlers)
        except Unsupported:
            return None


def _load_library(key: str, handlers: tuple) -> tuple:
    """Load and register the kernel folder's library ``key`` (the caller holds _LOCK)."""
    lib = os.path.join(cache_dir(), f"rollout-{key}.so")
    try:
        handle = ctypes.CDLL(lib)
    except OSError as err:  # not a library this process can load: build it again next time
        os.remove(lib)
        raise Unsupported(f"{lib}: {err}") from None
    _LIBS.append(handle)
    names = tuple(f"jdvs_{h}_{key}" for h in handlers)
    for h, name in zip(handlers, names):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(handle, h)), platform="cpu")
    _LOADED[key] = names
    return names


# ---------------------------------------------------------------------------
# The rollout through the kernel.

@dataclasses.dataclass(frozen=True)
class Program:
    """A built kernel and how to pack its inputs and unpack its outputs."""
    target: str
    totals_tree: object     # treedef of the running totals (Totals)
    totals_leaves: tuple    # (shape, dtype) per Totals leaf
    sample_leaves: tuple    # (shape, dtype) per trace-sample leaf
    sample_tree: object
    varying: tuple          # the member-data elements the kernel reads (the others are literals)
    n_sample: int
    blocks: int
    lanes: int
    compile_s: float
    equations: int


def _count_equations(jaxpr) -> int:
    n = 0
    for e in jaxpr.eqns:
        n += 1
        for v in e.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    n += _count_equations(getattr(inner, "jaxpr", inner))
    return n


def lanes_for(members: int) -> int:
    """Members per SIMD group for a batch: 1 below 4 members (no lane idles),
    4 below 16, else 8 (two AVX2 registers per value: more independent work
    per instruction)."""
    return 1 if members < 4 else (4 if members < 16 else 8)


def program(plant, model, camera, params, scenario, settings, realism,
            lanes: Optional[int] = None, shared: Optional[dict] = None) -> Program:
    """Trace one member's step (member 0 of the batched arguments), emit it and
    build the kernel for ``lanes`` members per group (default
    :func:`lanes_for` the batch). Member data that every member shares enters
    as literals (:func:`shared_values` of these rows, or ``shared``: values
    that a larger batch, of which these rows are members, shares), so the
    kernel is specific to it. Raises :class:`Unsupported` where it cannot: also for an error the
    emitter or the build did not foresee, so that callers keep the XLA path."""
    try:
        return _program(plant, model, camera, params, scenario, settings, realism, lanes, shared)
    except Unsupported:
        raise
    except Exception as err:
        raise Unsupported(f"{type(err).__name__}: {err}") from err


def _carry_slots(leaves, mem_min: int = MEM_MIN):
    """Where the carry's leaves live: small ones element by element in S (and
    N, the next carry), large ones (the DFC ring buffer) in memory, ``B[j]``,
    updated in place. Returns the step's input slots, jd_init's and jd_step's
    output slots, each leaf's first S slot (None in memory), the number of S
    slots and the (size, dtype) of each in-memory leaf."""
    state_in, init_out, step_out, first, mems = [], [], [], [], []
    n_state = 0
    for x in leaves:
        n, dt = int(np.prod(x.shape, dtype=int)), np.dtype(x.dtype)
        if n > mem_min:
            name = f"B{len(mems)}"
            mems.append((n, dt))
            mem = Mem(name, tuple(x.shape), dt, [0])
            state_in += [mem] + [None] * (n - 1)
            step_out += [mem] + [None] * (n - 1)
            init_out += [Mem(name, tuple(x.shape), dt, [0])] + [None] * (n - 1)
            first.append(None)
            continue
        state_in += [(f"S[{n_state + i}]", dt) for i in range(n)]
        init_out += [f"S[{n_state + i}]" for i in range(n)]
        step_out += [f"N[{n_state + i}]" for i in range(n)]
        first.append(n_state)
        n_state += n
    return state_in, init_out, step_out, first, n_state, mems


@dataclasses.dataclass(frozen=True)
class Traced:
    """One member's loop traced for emission: ``first(member) -> (carry at t =
    0, blank sample)`` and ``step(carry, member) -> (carry, sample)`` as
    functions and as closed jaxprs, with the slots their flat elements take in
    the C functions (:func:`function_source`): ``member_in`` (``M[j]`` or a
    literal), ``state_in`` / ``init_out`` / ``step_out`` (:func:`_carry_slots`)."""
    member: tuple           # (plant, model, camera, params, scenario, realism) of member 0
    first: Callable
    step: Callable
    carry0: object          # shapes of the carry and of a sample
    sample0: object
    closed_init: object
    closed: object
    varying: tuple          # the member-data elements the kernel reads (the others are literals)
    member_in: list
    state_in: list
    init_out: list
    step_out: list
    s_start: list           # each carry leaf's first S slot (None in memory)
    n_state: int
    mems: list
    lanes: int
    blocks: int


def trace(plant, model, camera, params, scenario, settings, realism, lanes: Optional[int] = None,
          shared: Optional[dict] = None, mem_min: int = MEM_MIN) -> Traced:
    """Trace member 0 of the batched arguments (:class:`Traced`); member data
    in ``shared`` (default :func:`shared_values`) enters as literals, and a
    carry leaf of more than ``mem_min`` elements is kept in memory."""
    # sim imports nothing of this module; imported here, so that jdvs.kernel loads without it
    from jdvs import sim

    members = int(jax.tree.leaves(plant)[0].shape[0])
    lanes = lanes_for(members) if lanes is None else int(lanes)
    one = lambda x: jax.tree.map(lambda y: y[0], x)
    member = (one(plant), model, camera, one(params), one(scenario), one(realism))

    def first(member):
        pl, mo, ca, pr, sc, rl = member
        loop = sim.make_loop(pl, mo, ca, pr, sc, settings, rl)
        c0 = sim.initial_state(loop)
        return c0, sim.blank_sample(c0)

    carry0, sample0 = jax.eval_shape(first, member)

    def step(state, member):
        pl, mo, ca, pr, sc, rl = member
        loop = sim.make_loop(pl, mo, ca, pr, sc, settings, rl)
        return sim.loop_step(loop, state)

    closed_init = jax.make_jaxpr(lambda m: first(m)[0])(member)
    closed = jax.make_jaxpr(step)(carry0, member)
    m_leaves = jax.tree.leaves(member)
    n_member = sum(map(_size, m_leaves))
    fixed = shared_values(plant, model, camera, params, scenario, realism) if shared is None \
        else shared
    varying = tuple(i for i in range(n_member) if i not in fixed)
    slot = {i: j for j, i in enumerate(varying)}
    member_in = [Lit(np.asarray(fixed[i]).astype(dt)[()]) if i in fixed else (f"M[{slot[i]}]", dt)
                 for i, dt in enumerate(_element_dtypes(m_leaves))]
    state_in, init_out, step_out, s_start, n_state, mems = _carry_slots(jax.tree.leaves(carry0),
                                                                         mem_min)
    return Traced(member=member, first=first, step=step, carry0=carry0, sample0=sample0,
                  closed_init=closed_init, closed=closed, varying=varying, member_in=member_in,
                  state_in=state_in, init_out=init_out, step_out=step_out, s_start=s_start,
                  n_state=n_state, mems=mems, lanes=lanes,
                  blocks=settings.steps // settings.record_every)


def _size(x) -> int:
    return int(np.prod(x.shape, dtype=int))


def _element_dtypes(leaves) -> list:
    """The dtype of each flat element of ``leaves``, in order."""
    return [x.dtype for x in leaves for _ in range(_size(x))]


def _leaf_shapes(leaves) -> tuple:
    return tuple((tuple(x.shape), x.dtype) for x in leaves)


def totals_slots(t: Traced) -> list:
    """The S slots of the running totals' elements, in the order of their leaves."""
    index = jax.tree.unflatten(jax.tree.structure(t.carry0), list(range(len(t.s_start))))
    st_leaves = jax.tree.leaves(t.carry0)
    return [t.s_start[leaf] + i for leaf in jax.tree.leaves(index.totals)
            for i in range(_size(st_leaves[leaf]))]


def step_sources(t: Traced) -> tuple[str, str]:
    """The C of ``jd_init`` and of ``jd_step`` for ``t``."""
    n_sample = sum(map(_size, jax.tree.leaves(t.sample0)))
    init = function_source("jd_init", t.closed_init, t.member_in, t.init_out, t.lanes)
    body = function_source("jd_step", t.closed, t.state_in + t.member_in,
                           t.step_out + [f"P[{i}]" for i in range(n_sample)], t.lanes)
    return init, body


def _program(plant, model, camera, params, scenario, settings, realism, lanes, shared) -> Program:
    members = int(jax.tree.leaves(plant)[0].shape[0])
    lanes = lanes_for(members) if lanes is None else int(lanes)
    if shared is None:
        shared = shared_values(plant, model, camera, params, scenario, realism)
    index = _index_path((plant, model, camera, params, scenario, realism), settings, lanes, shared)
    prog = _indexed(index)
    if prog is not None:
        return prog
    t = trace(plant, model, camera, params, scenario, settings, realism, lanes, shared)
    smp_leaves, smp_tree = jax.tree.flatten(t.sample0)
    n_sample = sum(map(_size, smp_leaves))
    tot_leaves, tot_tree = jax.tree.flatten(t.carry0.totals)
    n_tot = len(tot_leaves)
    alloc = "\n".join(f"    B[{j}] = aligned_alloc(64, ({n} * sizeof({_vtype(dt)}) + 63) / 64 * 64);"
                      f" if (!B[{j}]) failed = 1;" for j, (n, dt) in enumerate(t.mems))
    init, body = step_sources(t)
    driver = _DRIVER % dict(
        ns=t.n_state, nm=max(len(t.varying), 1), np=n_sample, nb=len(t.mems), blocks=t.blocks,
        rec=settings.record_every, alloc=alloc,
        store_totals=_stores(_leaf_shapes(tot_leaves), totals_slots(t), "S", "b"),
        store_sample=_stores(_leaf_shapes(smp_leaves), list(range(n_sample)), "P",
                             f"b * {t.blocks} + k", first=n_tot))
    # one unit: a function of another unit takes the block's arrays by address, and the
    # step's loop then ran 8-19 % slower (jd_step or jd_init apart, same process, alternated)
    source = _PRELUDE % dict(lanes=t.lanes) + init + body + driver
    target, spent = build(source)
    prog = Program(target=target, totals_tree=tot_tree, totals_leaves=_leaf_shapes(tot_leaves),
                   sample_leaves=_leaf_shapes(smp_leaves), sample_tree=smp_tree, varying=t.varying,
                   n_sample=n_sample, blocks=t.blocks, lanes=t.lanes, compile_s=spent,
                   equations=_count_equations(t.closed.jaxpr))
    _write_index(index, prog)
    return prog


# A program's index entry: a later process that asks for the same kernel (same
# jdvs code, jax, toolchain, settings, member-data layout, shared values and
# lanes) loads the built library without tracing the step and emitting C again,
# as an exported XLA program skips its trace (jdvs.cpu.guarded_jit).

def _index_path(member_data, settings, lanes: int, shared: dict) -> Optional[str]:
    """The index entry of the kernel for these inputs: a file in the kernel
    folder named by a hash of everything its C source is a function of; None
    where part of that is an object known only by its address (a user's law
    function in the settings): two processes could give two such objects the
    same name."""
    from jdvs.provenance import code_version

    layout = (str(jax.tree.structure(member_data)),
              [(tuple(np.shape(x)), str(getattr(x, "dtype", None) or np.asarray(x).dtype))
               for x in jax.tree.leaves(member_data)])
    what = repr((code_version(), jax.__version__, _toolchain(), settings, layout, lanes, MEM_MIN,
                 sorted(shared.items())))
    if " at 0x" in what:
        return None
    return os.path.join(cache_dir(), f"program-{hashlib.sha256(what.encode()).hexdigest()[:24]}.pkl")


def _indexed(path: Optional[str]) -> Optional[Program]:
    """The Program of index entry ``path`` with its library loaded; None when
    there is no entry, it cannot be read, or its library is gone."""
    if path is None:
        return None
    try:
        with open(path, "rb") as fh:
            entry = dict(pickle.load(fh))
        library = entry.pop("library")
        fields = {f.name for f in dataclasses.fields(Program)} - {"target", "compile_s"}
        if set(entry) != fields:
            return None
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError, KeyError,
            TypeError, ValueError):  # unreadable or not an entry: trace and build as without one
        return None
    names = load_library(library, ("jd_handler",))
    return None if names is None else Program(target=names[0], compile_s=0.0, **entry)


def _write_index(path: Optional[str], prog: Program) -> None:
    """Write ``prog``'s index entry (atomically); a folder it cannot write only
    costs the next process a trace."""
    from jdvs.files import atomic_write

    if path is None:
        return
    entry = {f.name: getattr(prog, f.name) for f in dataclasses.fields(prog)
             if f.name not in ("target", "compile_s")}
    try:
        atomic_write(path, pickle.dumps(dict(entry, library=library_key(prog.target))))
    except OSError:
        pass


def shared_values(plant, model, camera, params, scenario, realism) -> dict:
    """{member-data position: value} for the member data that the kernel
    writes into its code: the model and camera whole, and of the batched
    leaves only the elements that are 0 in every member, bit for bit (a -0.0
    beside a +0.0 is not shared), and no random key: the terms switched off,
    the zero entries of the kinematics and of a path's unused harmonics,
    which fold whole terms away. Gains, speeds, link lengths and seeds stay
    member data (a 1 too: a speed of 1 rad/s is a speed), so that one kernel
    serves a second sweep or ``jdvs.simulate`` call that changes only them,
    as the XLA program does, instead of a build per value."""
    fixed, k = {}, 0
    for part, batched in ((plant, True), (model, False), (camera, False), (params, True),
                          (scenario, True), (realism, True)):
        for leaf in jax.tree.leaves(part):
            x = np.ascontiguousarray(leaf)
            rows = x.reshape((x.shape[0], -1)) if batched else x.reshape((1, -1))
            bits = rows.view(np.dtype(f"V{rows.dtype.itemsize}"))  # bit patterns: -0.0 != +0.0
            same = np.all(bits == bits[:1], axis=0)
            if batched:
                same &= np.issubdtype(rows.dtype, np.floating) & (rows[0] == 0)
            for j in range(rows.shape[1]):
                if same[j]:
                    fixed[k + j] = rows[0, j]
            k += rows.shape[1]
    return fixed


def _pack(leaves, members: int):
    return [jnp.reshape(x, (members, -1)).astype(jnp.float64) for x in leaves]


def member_data(prog: Program, plant, model, camera, params, scenario, realism):
    """The kernel's input: the member data that ``prog`` reads (the elements
    that the batch does not share), (members, elements) float64."""
    members = jax.tree.leaves(plant)[0].shape[0]
    bcast = lambda x: jax.tree.map(lambda y: jnp.broadcast_to(y, (members,) + jnp.shape(y)), x)
    member = (plant, bcast(model), bcast(camera), params, scenario, realism)
    if not prog.varying:  # every member the same: nothing to read
        return jnp.zeros((members, 1), jnp.float64)
    flat_in = jnp.concatenate(_pack(jax.tree.leaves(member), members), axis=1)
    return flat_in[:, np.asarray(prog.varying)]


def rollout_of(prog: Program, flat_in, threads: int = 1):
    """The rollouts of the members whose :func:`member_data` is ``flat_in``:
    one call of the kernel, a Rollout with the members on the leading axis."""
    from jdvs.loop_types import Rollout

    members = flat_in.shape[0]
    # one output per leaf, in its dtype: nothing to slice or convert on this side
    totals_out = [jax.ShapeDtypeStruct((members,) + shape, dt) for shape, dt in prog.totals_leaves]
    trace_out = [jax.ShapeDtypeStruct((members, prog.blocks) + shape, dt)
                 for shape, dt in prog.sample_leaves]
    outs = jax.ffi.ffi_call(prog.target, totals_out + trace_out, vmap_method="broadcast_all")(
        flat_in, threads=np.int64(threads))
    n_tot = len(prog.totals_leaves)
    totals = jax.tree.unflatten(prog.totals_tree, outs[:n_tot])
    trace = jax.tree.unflatten(prog.sample_tree, outs[n_tot:])
    return Rollout(trace=trace, totals=totals)


def rollout(prog: Program, plant, model, camera, params, scenario, settings, realism,
            threads: int = 1):
    """``jax.vmap(sim.rollout)`` over the members (leading axis of plant,
    params, scenario and realism) through the kernel ``prog``: a Rollout
    with the members on the leading axis. Traceable (call it under jit)."""
    return rollout_of(prog, member_data(prog, plant, model, camera, params, scenario, realism),
                      threads)


def rollout_and_metrics(prog: Program, plant, model, camera, params, scenario, settings,
                        realism, periods_for_residual: int, threads: int = 1):
    """(Rollout, Metrics) per member, as :func:`jdvs.runner.batched_rollout`'s
    program returns them, with the rollout through the kernel."""
    from jdvs import metrics as met

    out = rollout(prog, plant, model, camera, params, scenario, settings, realism, threads)
    metrics = jax.vmap(lambda o, period: met.compute_metrics(o, period, periods_for_residual))(
        out, scenario.path.period)
    return out, metrics


def unavailable_reason() -> Optional[str]:
    """Why the kernel cannot be built here (no C or C++ compiler), or None."""
    if compiler() is None:
        return "no C compiler (set CC, or install gcc or clang)"
    if _cxx() is None:
        return "no C++ compiler for the jax.ffi handler (set CXX)"
    return None


def batched_rollout(settings, periods_for_residual: int, threads: int = 1, built: Optional[list] = None,
                    shared: Optional[dict] = None):
    """The kernel's counterpart of :func:`jdvs.runner.batched_rollout`: a
    function of (plant, model, camera, params, scenario, realism), members on
    the leading axis of all but model and camera (concrete arrays), that
    returns (Rollout, Metrics); and a list (``built``, if given) that grows
    by one per program built. A call builds (or reuses, in this process) the
    kernel for the member data that its rows share, so every chunk of a sweep
    is run by a kernel that is right for it; with ``shared`` (what the whole
    sweep's members share, :func:`shared_values`) every chunk of a size
    shares one kernel. The kernels are kept for the process: a later sweep
    with the same settings and shared data reuses them (and grows ``built``
    by none), as a jitted XLA program is reused. Raises :class:`Unsupported`
    where the kernel cannot be built."""
    built = [] if built is None else built

    def run(plant, model, camera, params, scenario, realism):
        here = shared if shared is not None else shared_values(plant, model, camera, params,
                                                                scenario, realism)
        members = int(jax.tree.leaves(plant)[0].shape[0])
        tree = (plant, model, camera, params, scenario, realism)
        layout = (str(jax.tree.structure(tree)),
                  [(tuple(np.shape(x)), str(getattr(x, "dtype", None) or np.asarray(x).dtype))
                   for x in jax.tree.leaves(tree)])
        digest = hashlib.sha256(repr((sorted(here.items()), members, layout)).encode()).hexdigest()
        key = (settings, periods_for_residual, threads, digest)
        with _LOCK:
            fn = _PROGRAMS.get(key)
        if fn is None:
            prog = program(plant, model, camera, params, scenario, settings, realism, shared=here)
            fn = jax.jit(lambda *a: rollout_and_metrics(
                prog, a[0], a[1], a[2], a[3], a[4], settings, a[5], periods_for_residual, threads))
            with _LOCK:
                _PROGRAMS[key] = fn
            built.append(prog)
        return fn(plant, model, camera, params, scenario, realism)

    return run, built
