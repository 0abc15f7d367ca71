"""A traced function evaluated element by element, one lane vector per element.

`call(fn, *args)` runs fn on arguments whose arrays are NumPy object arrays:
each element is either a NumPy scalar (a constant) or a jax array of shape
(L,) holding that element's value in L independent lanes (say, L models).
fn is traced once on the arrays' shapes and dtypes and its jaxpr evaluated
with the array axes unrolled: structural primitives (slice, reshape,
broadcast, concatenate, transpose, ...) move elements, elementwise ones
apply to each element's lanes, reductions over the small axes add elements
in order, scans run their body once per step. The result is, lane by lane, what fn computes, written as
operations on lane vectors only: the form a GPU kernel that runs one model
per thread executes (Pallas Triton has no slicing of register arrays).
Constant elements are folded when traced; an element may also be a `Lazy`
(a load done where the element is first used, so that elements fn never
reads are never loaded, and an output equal to an input element is the
same object and need not be stored).

An element may also be a `Symbolic`: a value of another program being
written (`jlearn.codegen.cgen`: C code), to which every operation on it is handed.

Only the primitives of small elementwise code are handled (those of
`jlearn.learners.lwpr.rule` for axes up to `rule.SMALL`); another raises
NotImplementedError naming it.
"""

from __future__ import annotations

import abc
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore


class Lazy:
    """An element computed on first use (`force`), then kept."""

    __slots__ = ("_fn", "_value")

    def __init__(self, fn):
        self._fn = fn
        self._value = None

    def force(self):
        if self._value is None:
            self._value = self._fn()
        return self._value


class Symbolic(abc.ABC):
    """An element that is a value of another program (`jlearn.codegen.cgen.Sym`)."""

    __slots__ = ()

    @abc.abstractmethod
    def apply(self, prim, params, elems, in_dtypes, out_dtype):
        """prim on elems (this one among them) written in the program; its
        result, another element."""

    @abc.abstractmethod
    def astype(self, dtype):
        """This element converted to dtype."""


def force(e):
    """The value of an element (a Lazy loaded)."""
    return e.force() if isinstance(e, Lazy) else e


def is_const(e) -> bool:
    return isinstance(e, (np.generic, bool, int, float))


def constants(a) -> np.ndarray:
    """A NumPy (or concrete jax) array as an object array of NumPy scalars."""
    a = np.asarray(a)
    out = np.empty(a.shape, object)
    for idx in np.ndindex(a.shape):
        out[idx] = a[idx]
    return out


def elements(shape, fn) -> np.ndarray:
    """An object array of `shape` whose element idx is fn(idx)."""
    out = np.empty(shape, object)
    for idx in np.ndindex(shape):
        out[idx] = fn(idx)
    return out


def lanes(e, shape, dtype):
    """Element e as lanes of this shape (an int: a vector of that many), a
    constant or a smaller lane array broadcast."""
    e = force(e)
    shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
    if is_const(e):
        return jnp.full(shape, np.asarray(e, dtype), dtype)
    return e if e.shape == shape else jnp.broadcast_to(e, shape)


# --------------------------------------------------------------------------
# Primitives
# --------------------------------------------------------------------------

_ELEMENTWISE = frozenset("""
add sub mul div rem pow max min neg sign floor ceil round is_finite exp exp2 log log1p expm1
tanh logistic sin cos tan atan2 sqrt rsqrt cbrt abs square integer_pow and or not xor eq ne
lt le gt ge select_n convert_element_type clamp nextafter erf erf_inv copy copy_p
reduce_precision stop_gradient
""".split())

_FOLDS = {
    "reduce_sum": jax.lax.add_p,
    "reduce_prod": jax.lax.mul_p,
    "reduce_max": jax.lax.max_p,
    "reduce_min": jax.lax.min_p,
    "reduce_and": jax.lax.and_p,
    "reduce_or": jax.lax.or_p,
}

_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr",
          "core_call": "call_jaxpr", "custom_jvp_call": "call_jaxpr",
          "custom_vjp_call": "call_jaxpr", "custom_vjp_call_jaxpr": "fun_jaxpr",
          "remat": "jaxpr", "checkpoint": "jaxpr"}


def _bind(prim, params, elems, in_dtypes, out_dtype):
    """One elementwise primitive on one element of each operand."""
    elems = [force(e) for e in elems]
    if prim.name == "select_n" and is_const(elems[0]):
        return elems[1 + int(elems[0])]
    if all(is_const(e) for e in elems):
        with jax.ensure_compile_time_eval():
            r = prim.bind(*(np.asarray(e, dt) for e, dt in zip(elems, in_dtypes)), **params)
        return np.asarray(r, out_dtype)[()]
    for e in elems:
        if isinstance(e, Symbolic):
            return e.apply(prim, params, elems, in_dtypes, out_dtype)
    shape = jnp.broadcast_shapes(*(e.shape for e in elems if not is_const(e)))
    return prim.bind(*(lanes(e, shape, dt) for e, dt in zip(elems, in_dtypes)), **params)


def _elementwise(eqn, ins):
    out_aval = eqn.outvars[0].aval
    arrs = np.broadcast_arrays(*ins)
    in_dtypes = [v.aval.dtype for v in eqn.invars]
    return elements(out_aval.shape, lambda idx: _bind(
        eqn.primitive, eqn.params, [a[idx] for a in arrs], in_dtypes, out_aval.dtype))


def _binary(prim, a, b, dtype, out_dtype=None):
    """prim on two elements of one dtype."""
    return _bind(prim, {}, [a, b], [dtype, dtype], dtype if out_dtype is None else out_dtype)


def _select(pred, if_false, if_true, dtype):
    return _bind(jax.lax.select_n_p, {}, [pred, if_false, if_true], [np.dtype(bool), dtype, dtype],
                 dtype)


def _reduce(eqn, x):
    name, axes = eqn.primitive.name, tuple(eqn.params["axes"])
    keep = [d for d in range(x.ndim) if d not in axes]
    xt = np.transpose(x, keep + list(axes))
    out_shape = tuple(x.shape[d] for d in keep)
    red = int(np.prod([x.shape[d] for d in axes], dtype=np.int64))
    flat = xt.reshape(out_shape + (red,))
    dt = eqn.outvars[0].aval.dtype
    in_dt = eqn.invars[0].aval.dtype

    def fold(idx):
        row = flat[idx]
        acc = row[0]
        for e in row[1:]:
            acc = _binary(_FOLDS[name], acc, e, in_dt)
        acc = force(acc)
        return np.asarray(acc, dt)[()] if is_const(acc) else acc.astype(dt)

    return elements(out_shape, fold)


def _argmax(eqn, x):
    """First index of the max (argmax) or min (argmin) along one axis."""
    (axis,) = eqn.params["axes"]
    dt = np.dtype(eqn.params["index_dtype"])
    x_dt = eqn.invars[0].aval.dtype
    cmp = jax.lax.gt_p if eqn.primitive.name == "argmax" else jax.lax.lt_p
    xt = np.moveaxis(x, axis, -1)

    def pick(idx):
        row = [force(e) for e in xt[idx]]
        best, arg = row[0], np.asarray(0, dt)[()]
        for i, e in enumerate(row[1:], start=1):
            better = _binary(cmp, e, best, x_dt, np.dtype(bool))
            best = _select(better, best, e, x_dt)
            arg = _select(better, arg, np.asarray(i, dt)[()], dt)
        return arg

    return elements(xt.shape[:-1], pick)


def _cumulative(eqn, x):
    axis, rev = eqn.params["axis"], eqn.params.get("reverse", False)
    dt = eqn.invars[0].aval.dtype
    xt = np.moveaxis(x, axis, -1)
    out = np.empty(xt.shape, object)
    for idx in np.ndindex(xt.shape[:-1]):
        order = range(xt.shape[-1] - 1, -1, -1) if rev else range(xt.shape[-1])
        acc = None
        for i in order:
            e = force(xt[idx + (i,)])
            acc = e if acc is None else _binary(jax.lax.add_p, acc, e, dt)
            out[idx + (i,)] = acc
    return np.moveaxis(out, -1, axis)


def _broadcast_in_dim(eqn, x):
    shape, dims = eqn.params["shape"], eqn.params["broadcast_dimensions"]
    expanded = [1] * len(shape)
    for i, d in enumerate(dims):
        expanded[d] = x.shape[i]
    return np.broadcast_to(x.reshape(expanded), shape)


def _structural(eqn, ins):
    """Primitives that only move elements; None if eqn is not one."""
    name, p = eqn.primitive.name, eqn.params
    x = ins[0] if ins else None
    if name == "broadcast_in_dim":
        return _broadcast_in_dim(eqn, x)
    if name == "reshape":
        if p.get("dimensions") is not None:
            return None
        return x.reshape(p["new_sizes"])
    if name == "squeeze":
        return x.reshape(eqn.outvars[0].aval.shape)
    if name == "expand_dims":
        return x.reshape(eqn.outvars[0].aval.shape)
    if name == "slice":
        strides = p["strides"] or (1,) * x.ndim
        return x[tuple(slice(s, e, st) for s, e, st in
                       zip(p["start_indices"], p["limit_indices"], strides))]
    if name == "concatenate":
        return np.concatenate(ins, axis=p["dimension"])
    if name == "stack":
        return np.stack(ins, axis=p["axis"])
    if name == "transpose":
        return np.transpose(x, p["permutation"])
    if name == "rev":
        return np.flip(x, axis=tuple(p["dimensions"]))
    if name == "iota":
        aval = eqn.outvars[0].aval
        shape, dim = aval.shape, p["dimension"]
        ar = np.arange(shape[dim], dtype=aval.dtype)
        ar = ar.reshape([-1 if d == dim else 1 for d in range(len(shape))])
        return constants(np.broadcast_to(ar, shape))
    return None


def _scan(eqn, ins):
    """lax.scan unrolled: the body evaluated once per step, the carry passed
    on, the per-step outputs stacked (in step order, reversed for reverse)."""
    p = eqn.params
    closed, nc, nk, T = p["jaxpr"], p["num_consts"], p["num_carry"], p["length"]
    consts, carry, xs = ins[:nc], list(ins[nc:nc + nk]), ins[nc + nk:]
    ys = [None] * T
    for t in (range(T - 1, -1, -1) if p["reverse"] else range(T)):
        out = evaluate(closed.jaxpr, closed.consts, [*consts, *carry, *(x[t] for x in xs)])
        carry, ys[t] = out[:nk], out[nk:]
    stacked = [np.stack([y[j] for y in ys]) for j in range(len(eqn.outvars) - nk)]
    return [*carry, *stacked]


def _apply(eqn, ins):
    """The outputs (a list) of one equation on object-array operands."""
    name = eqn.primitive.name
    if name == "scan":
        return _scan(eqn, ins)
    if name in _CALLS:
        closed = eqn.params[_CALLS[name]]
        jaxpr = closed.jaxpr if hasattr(closed, "jaxpr") else closed
        consts = closed.consts if hasattr(closed, "consts") else ()
        return evaluate(jaxpr, consts, ins)
    out = _structural(eqn, ins)
    if out is None:
        if name in _ELEMENTWISE:
            out = _elementwise(eqn, ins)
        elif name in _FOLDS:
            out = _reduce(eqn, ins[0])
        elif name in ("argmax", "argmin"):
            out = _argmax(eqn, ins[0])
        elif name == "cumsum":
            out = _cumulative(eqn, ins[0])
        else:
            raise NotImplementedError(
                f"scalarize: primitive {name!r} is not handled (params {dict(eqn.params)})")
    return out if eqn.primitive.multiple_results else [out]


def evaluate(jaxpr, consts, args) -> list:
    """jaxpr's outputs (object arrays) for object-array arguments."""
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return constants(np.asarray(v.val, v.aval.dtype))
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = constants(c)
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        outs = _apply(eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs):
            if not isinstance(v, jcore.DropVar):
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


@functools.lru_cache(maxsize=256)
def _traced(fn, treedef, avals):
    spec = jax.tree_util.tree_unflatten(treedef, list(avals))
    closed = jax.make_jaxpr(fn)(*spec)
    return closed, jax.tree_util.tree_structure(jax.eval_shape(fn, *spec))


def trace(fn, *specs):
    """fn's closed jaxpr and output tree for arguments of these
    ShapeDtypeStructs (a pytree), cached by fn and shapes."""
    leaves, treedef = jax.tree_util.tree_flatten(specs)
    avals = tuple(jax.ShapeDtypeStruct(s.shape, np.dtype(s.dtype)) for s in leaves)
    return _traced(fn, treedef, avals)


def call(fn, specs, *args):
    """fn(*args) evaluated element by element. specs: the ShapeDtypeStructs
    of args (a pytree like args; fn is traced on them, once per fn and
    specs); args: the same pytree with object arrays as leaves. Returns fn's
    output pytree with object arrays as leaves."""
    closed, out_tree = trace(fn, *specs)
    leaves = jax.tree_util.tree_leaves(args, is_leaf=lambda a: isinstance(a, np.ndarray))
    outs = evaluate(closed.jaxpr, closed.consts, leaves)
    return jax.tree_util.tree_unflatten(out_tree, outs)
