"""jlearn.codegen.scalarize: a function evaluated element by element equals the function
vmapped over the lanes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.codegen import scalarize as sc

L = 5  # lanes


def _objects(a):
    """(L, *shape) lanes -> object array of shape with (L,) elements."""
    a = jnp.asarray(a)
    return sc.elements(a.shape[1:], lambda idx: a[(slice(None),) + idx])


def _lanes(obj, dtype):
    """Inverse of _objects (constants broadcast)."""
    return np.stack([np.asarray(sc.lanes(e, L, dtype)) for e in obj.flat], -1).reshape(
        (L,) + obj.shape) if obj.size else np.zeros((L,) + obj.shape, dtype)


def _mixed(A, v, m):
    """Structural and elementwise primitives of small-array code."""
    B = jnp.concatenate([A, A[:, :1] * 2.0], axis=1)  # slice, concatenate
    s = jnp.sum(B * v[:, None], axis=1)  # broadcast, reduce_sum
    t = jnp.where(m, jnp.exp(-s), jnp.sqrt(jnp.abs(s)) + 1.0)  # select_n, exp, sqrt, abs
    c = jnp.cumsum(v)
    idx = jnp.argmax(v)
    top = jnp.max(jnp.stack([v, 2.0 * v]), axis=0)  # stack, reduce_max
    return t, c, idx, top, jnp.clip(v, -0.5, 0.5) ** 2, jnp.eye(3)[0] * v.T.reshape(3)


def test_evaluate_equals_vmap():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(L, 3, 2))
    v = rng.normal(size=(L, 3))
    m = rng.random((L, 3)) < 0.5
    want = jax.vmap(_mixed)(A, v, m)
    specs = tuple(jax.ShapeDtypeStruct(a.shape[1:], a.dtype) for a in (A, v, m))
    got = sc.call(_mixed, specs, _objects(A), _objects(v), _objects(m))
    for g, w in zip(got, want):
        np.testing.assert_allclose(_lanes(g, w.dtype), np.asarray(w), rtol=1e-14, atol=0)


def _scanned(v, P):
    """lax.scan over P's rows, forward with stacked outputs and reversed (as
    rule.slope's recursion)."""
    c, ys = jax.lax.scan(lambda c, p: (c * 0.5 + jnp.sum(p * v), c - p), 1.0, P)
    g, _ = jax.lax.scan(lambda g, p: (g + p * (1.0 - jnp.sum(p * g)), None), v, P,
                        reverse=True, unroll=2)
    return c, ys, g


def test_scan_is_unrolled():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(L, 3))
    P = rng.normal(size=(L, 4, 3))
    want = jax.vmap(_scanned)(v, P)
    specs = tuple(jax.ShapeDtypeStruct(a.shape[1:], a.dtype) for a in (v, P))
    got = sc.call(_scanned, specs, _objects(v), _objects(P))
    for g, w in zip(got, want):
        np.testing.assert_allclose(_lanes(g, w.dtype), np.asarray(w), rtol=1e-14, atol=1e-15)


def test_constants_fold_and_unused_lazies_stay_unloaded():
    loads = []

    def lazy(i):
        return sc.Lazy(lambda: loads.append(i) or jnp.full((L,), float(i)))

    x = sc.elements((3,), lambda idx: lazy(idx[0]))
    y = sc.call(lambda x: (x[1] * 2.0 + jnp.float64(1.0), x[2], jnp.ones(2) * 3.0),
                (jax.ShapeDtypeStruct((3,), jnp.float64),), x)
    np.testing.assert_allclose(np.asarray(sc.force(y[0][()])), 3.0)
    assert loads == [1]  # element 0 is never read; element 2 is passed through unloaded
    assert y[1][()] is x[2]  # an output equal to an input element is that element
    assert all(sc.is_const(e) for e in y[2].flat)  # constants folded at trace time


def test_unhandled_primitive_is_named():
    with pytest.raises(NotImplementedError, match="sort"):
        sc.call(jnp.sort, (jax.ShapeDtypeStruct((3,), jnp.float64),),
                _objects(np.zeros((L, 3))))
