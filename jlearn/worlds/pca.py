"""Principal component analysis: a basis fitted once, then frozen.

The driving experiment reduces 2048 Gist features to k = 256 (or 32)
dimensions with a basis computed from the Gist vectors of demonstrated laps
(drive-design.md, "Perception: visual Gist"; chapter section 3.2). Pure
functions over a NamedTuple; ``project`` and ``reconstruct`` take ONE vector
(vmap over frames).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["PCA", "fit", "project", "reconstruct"]

# Products in full float32 precision (a GPU's default is TF32, 10 mantissa bits).
HIGHEST = jax.lax.Precision.HIGHEST


class PCA(NamedTuple):
    """mean (D,), components (k, D) orthonormal rows, variances (k,) descending."""

    mean: jax.Array
    components: jax.Array
    variances: jax.Array


def fit(X, k: int, mask=None) -> PCA:
    """Fit the k leading principal components of the rows of X (N, D).

    Centred data Xc = X - mean; thin SVD Xc = U S V^T; components = first k
    rows of V^T, variances = S^2 / (N - 1) (the sample covariance's
    eigenvalues, descending). Each component's sign is fixed so that its
    largest-magnitude entry is positive. mask (N,) bool selects the rows
    that count (fixed shapes: a buffer partly filled); N is then the number
    of selected rows. k is static (jit with static_argnums=1).
    """
    X = jnp.asarray(X)
    if X.ndim != 2:
        raise ValueError(f"pca.fit: X must be (N, D), got shape {X.shape}")
    n, d = X.shape
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= min(n, d):
        raise ValueError(f"pca.fit: k={k!r} must be an int in [1, min(N, D) = {min(n, d)}]")
    if n < 2:
        raise ValueError(f"pca.fit: need N >= 2 rows, got N={n}")
    X = X.astype(X.dtype if jnp.issubdtype(X.dtype, jnp.floating) else jnp.float32)
    if mask is None:
        w = jnp.ones((n,), X.dtype)
    else:
        mask = jnp.asarray(mask)
        if mask.shape != (n,):
            raise ValueError(f"pca.fit: mask shape {mask.shape} != (N,) = ({n},)")
        w = jnp.where(mask, 1.0, 0.0).astype(X.dtype)
    count = jnp.sum(w)
    mean = jnp.matmul(w, X, precision=HIGHEST) / count
    xc = jnp.where(w[:, None] > 0, X - mean, 0.0)
    _, s, vt = jnp.linalg.svd(xc, full_matrices=False)
    comps = vt[:k]
    pivot = jnp.take_along_axis(comps, jnp.argmax(jnp.abs(comps), axis=1)[:, None], axis=1)
    comps = jnp.where(pivot < 0, -comps, comps)
    return PCA(mean=mean, components=comps, variances=s[:k] ** 2 / (count - 1.0))


def project(p: PCA, x):
    """z = components (x - mean): (D,) -> (k,)."""
    return jnp.matmul(p.components, x - p.mean, precision=HIGHEST)


def reconstruct(p: PCA, z):
    """x_hat = mean + components^T z: (k,) -> (D,)."""
    return p.mean + jnp.matmul(z, p.components, precision=HIGHEST)
