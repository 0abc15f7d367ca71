"""Demo data of the LWPR algorithm doc (docs/lwpr-algorithm.md, "Reference demos").

Pure functions of a random source: pass a ``numpy.random.Generator`` (NumPy
arrays come back, float64) or a JAX PRNG key (JAX arrays in the default
float dtype). Targets are (n, n_out) arrays.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "cross",
    "cross_2d",
    "cross_grid",
    "sine_1d",
    "sine_1d_fn",
    "embed_map",
    "cross_25d",
    "map_2d_3d",
    "map_2d_3d_fn",
    "epochs",
    "nmse",
]


def _is_np(rng) -> bool:
    return isinstance(rng, np.random.Generator)


def _xp(rng):
    if _is_np(rng):
        return np
    import jax.numpy as jnp

    return jnp


def _xp_of(a):
    if isinstance(a, (np.ndarray, np.generic, float, int)):
        return np
    import jax.numpy as jnp

    return jnp


def _split(rng, n):
    if _is_np(rng):
        return [rng] * n
    import jax

    return list(jax.random.split(rng, n))


def _uniform(rng, shape, lo, hi):
    if _is_np(rng):
        return rng.uniform(lo, hi, size=shape)
    import jax

    return jax.random.uniform(rng, shape, minval=lo, maxval=hi)


def _normal(rng, shape):
    if _is_np(rng):
        return rng.standard_normal(size=shape)
    import jax

    return jax.random.normal(rng, shape)


def _permutation(rng, n):
    if _is_np(rng):
        return rng.permutation(n)
    import jax

    return jax.random.permutation(rng, n)


def cross(X):
    """The doc's cross function max(exp(-10 x1^2), exp(-50 x2^2),
    1.25 exp(-5 (x1^2 + x2^2))) of X (n, 2) -> (n,)."""
    xp = _xp_of(X)
    x1, x2 = X[:, 0], X[:, 1]
    a = xp.exp(-10.0 * x1 * x1)
    b = xp.exp(-50.0 * x2 * x2)
    c = 1.25 * xp.exp(-5.0 * (x1 * x1 + x2 * x2))
    return xp.maximum(xp.maximum(a, b), c)


def cross_2d(rng, n=500, noise=0.1):
    """Training set of the 2-D cross demo: n points uniform on [-1, 1]^2,
    targets with N(0, noise^2) added. Returns X (n, 2), Y (n, 1)."""
    k1, k2 = _split(rng, 2)
    X = _uniform(k1, (n, 2), -1.0, 1.0)
    Y = cross(X) + noise * _normal(k2, (n,))
    return X, Y[:, None]


def cross_grid(step=0.05):
    """Test set of the cross demo: the 41 x 41 grid on [-1, 1]^2 (step 0.05),
    noiseless targets. NumPy arrays X (1681, 2), Y (1681, 1)."""
    g = np.linspace(-1.0, 1.0, int(round(2.0 / step)) + 1)
    X = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    return X, cross(X)[:, None]


def sine_1d_fn(x):
    """y = 10 sin(7.8 log(1 + x)) / (1 + 0.1 x^2) + 5 (the doc's 1-D demo)."""
    xp = _xp_of(x)
    return 10.0 * xp.sin(7.8 * xp.log1p(x)) / (1.0 + 0.1 * x * x) + 5.0


def sine_1d(rng, n=500):
    """1-D demo: x uniform on [0, 10], noise 0.1 x N(0, 1). X (n, 1), Y (n, 1)."""
    k1, k2 = _split(rng, 2)
    x = _uniform(k1, (n,), 0.0, 10.0)
    y = sine_1d_fn(x) + 0.1 * x * _normal(k2, (n,))
    return x[:, None], y[:, None]


def embed_map(rng, dim=25, k=2):
    """A random (dim, k) matrix with orthonormal columns (QR of a Gaussian)."""
    A = _normal(rng, (dim, dim))
    xp = _xp(rng)
    Q, Rm = xp.linalg.qr(A)
    Q = Q * xp.sign(xp.diagonal(Rm))[None, :]
    return Q[:, :k]


def cross_25d(rng, n=500, noise=0.1, dim=25):
    """The cross data embedded in `dim` dims by a random orthonormal map:
    returns X (n, dim), Y (n, 1) and the (dim, 2) map A (x = A x_2d)."""
    k1, k2 = _split(rng, 2)
    X2, Y = cross_2d(k1, n, noise)
    A = embed_map(k2, dim)
    return X2 @ A.T, Y, A


def map_2d_3d_fn(X):
    """A smooth 2-D -> 3-D map (a two-link arm's tip position and heading),
    X (n, 2) joint angles in [-1, 1] rad -> (n, 3)."""
    xp = _xp_of(X)
    q1, q2 = X[:, 0], X[:, 1]
    px = xp.cos(q1) + 0.8 * xp.cos(q1 + q2)
    py = xp.sin(q1) + 0.8 * xp.sin(q1 + q2)
    return xp.stack([px, py, 0.5 * (q1 + q2)], axis=-1)


def map_2d_3d(rng, n=500, noise=0.01):
    """Samples of `map_2d_3d_fn`, inputs uniform on [-1, 1]^2, Gaussian noise
    on every output. X (n, 2), Y (n, 3)."""
    k1, k2 = _split(rng, 2)
    X = _uniform(k1, (n, 2), -1.0, 1.0)
    return X, map_2d_3d_fn(X) + noise * _normal(k2, (n, 3))


def epochs(rng, X, Y, n_epochs):
    """The training stream: n_epochs passes over (X, Y), each in a fresh
    random order. Returns (n_epochs n, ...) arrays."""
    keys = _split(rng, n_epochs)
    n = X.shape[0]
    xp = _xp(rng)
    idx = xp.concatenate([_permutation(k, n) for k in keys])
    return X[idx], Y[idx]


def nmse(pred, target):
    """MSE / var(target), per output column, as NumPy float64."""
    pred = np.asarray(pred, np.float64).reshape(np.shape(target))
    target = np.asarray(target, np.float64)
    return np.mean((pred - target) ** 2, axis=0) / np.var(target, axis=0)
