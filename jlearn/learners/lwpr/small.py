"""Sums, maxima and products over the rule's small axes, unrolled.

The LWPR rule (`jlearn.learners.lwpr.rule`) reduces over axes of a few entries (inputs,
projections); summed by unrolled adds, such a reduction stays inside one
elementwise fusion (a separate reduction kernel per sum costs more than the
arithmetic at these sizes), and the fused kernels (`jlearn.codegen.scalarize`) see
them element by element. Axes above SMALL are reduced by XLA.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SMALL = 8  # axes up to this size are reduced by unrolled adds
# Products over larger axes in full float32 precision (a GPU's default is TF32).
HIGHEST = jax.lax.Precision.HIGHEST


def rsum(x, axis=-1, keepdims=False):
    """Sum over one axis. Small axes are summed by unrolled adds, which keeps
    the work inside one elementwise fusion (a separate reduction kernel per
    sum costs more than the arithmetic at these sizes)."""
    n = x.shape[axis]
    if n > SMALL:
        return jnp.sum(x, axis=axis, keepdims=keepdims)
    out = jax.lax.index_in_dim(x, 0, axis, keepdims=keepdims)
    for i in range(1, n):
        out = out + jax.lax.index_in_dim(x, i, axis, keepdims=keepdims)
    return out


def rmax(x, axis=-1):
    """Max over one axis, unrolled for small axes (see rsum)."""
    n = x.shape[axis]
    if n > SMALL:
        return jnp.max(x, axis=axis)
    out = jax.lax.index_in_dim(x, 0, axis, keepdims=False)
    for i in range(1, n):
        out = jnp.maximum(out, jax.lax.index_in_dim(x, i, axis, keepdims=False))
    return out


def matvec(A, v):
    """(K, N, N) @ (K, N) -> (K, N)."""
    if A.shape[-1] > SMALL:
        return jnp.einsum("kij,kj->ki", A, v, precision=HIGHEST)
    return rsum(A * v[:, None, :], axis=-1)


def diag(A):
    """Diagonals (K, N) of (K, N, N) matrices, without a gather."""
    eye = jnp.eye(A.shape[-1], dtype=bool)
    return rsum(jnp.where(eye, A, 0.0))


def unroll(R):
    """lax.scan's unroll for a recursion over R projections: whole up to SMALL."""
    return True if R <= SMALL else 1


def pick(a, idx):
    """a[k, idx[k]] for a (K, R), by a one-hot sum (no gather)."""
    R = a.shape[-1]
    oh = jnp.arange(R)[None, :] == idx[:, None]
    return rsum(jnp.where(oh, a, 0.0))
