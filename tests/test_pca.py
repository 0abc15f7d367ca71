"""PCA against closed forms: covariance eigen-decomposition, orthonormality, round trips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.worlds import pca

N, D = 60, 7


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    scales = np.array([5.0, 3.0, 2.0, 1.0, 0.5, 0.2, 0.05])
    rot, _ = np.linalg.qr(rng.normal(size=(D, D)))
    return rng.normal(size=(N, D)) * scales @ rot.T + rng.normal(size=D) * 4


def test_matches_covariance_eigendecomposition(data):
    k = 4
    p = pca.fit(jnp.asarray(data), k)
    evals, evecs = np.linalg.eigh(np.cov(data, rowvar=False))  # ascending
    evals, evecs = evals[::-1], evecs[:, ::-1]
    np.testing.assert_allclose(p.mean, data.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(p.variances, evals[:k], rtol=1e-10)
    c = np.asarray(p.components)
    assert c.shape == (k, D)
    np.testing.assert_allclose(c @ c.T, np.eye(k), atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(c * evecs[:, :k].T, axis=1)), 1.0, atol=1e-10)
    # sign convention: largest-magnitude entry positive
    assert np.all(c[np.arange(k), np.argmax(np.abs(c), axis=1)] > 0)


def test_round_trip_full_rank(data):
    p = pca.fit(jnp.asarray(data), D)
    for x in data[:5]:
        z = pca.project(p, jnp.asarray(x))
        np.testing.assert_allclose(pca.reconstruct(p, z), x, rtol=1e-10, atol=1e-10)
    # projected training data are decorrelated with the component variances
    z = (data - data.mean(axis=0)) @ np.asarray(p.components).T
    np.testing.assert_allclose(np.cov(z, rowvar=False), np.diag(p.variances), atol=1e-10)


def test_truncated_residual_is_dropped_variance(data):
    """sum_n ||x_n - x_hat_n||^2 = (N - 1) * sum of the dropped eigenvalues."""
    k = 3
    p = pca.fit(jnp.asarray(data), k)
    rec = jax.vmap(lambda x: pca.reconstruct(p, pca.project(p, x)))(jnp.asarray(data))
    evals = np.sort(np.linalg.eigvalsh(np.cov(data, rowvar=False)))[::-1]
    np.testing.assert_allclose(np.sum((data - np.asarray(rec)) ** 2), (N - 1) * evals[k:].sum(), rtol=1e-10)


def test_mask_equals_subset(data):
    mask = np.arange(N) % 3 != 0
    a = pca.fit(jnp.asarray(data), 3, mask=jnp.asarray(mask))
    b = pca.fit(jnp.asarray(data[mask]), 3)
    for u, v in zip(a, b):
        np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-12)


def test_jit_and_vmap(data):
    eager = pca.fit(jnp.asarray(data), 3)
    jitted = jax.jit(pca.fit, static_argnums=1)(jnp.asarray(data), 3)
    for u, v in zip(eager, jitted):
        np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-12)
    zs = jax.jit(jax.vmap(pca.project, in_axes=(None, 0)))(eager, jnp.asarray(data))
    loop = np.stack([np.asarray(pca.project(eager, jnp.asarray(x))) for x in data[:4]])
    np.testing.assert_allclose(zs[:4], loop, rtol=1e-10, atol=1e-12)
    xs = jax.vmap(pca.reconstruct, in_axes=(None, 0))(eager, zs)
    np.testing.assert_allclose(xs[1], pca.reconstruct(eager, zs[1]), rtol=1e-10)


def test_float32(data):
    with jax.enable_x64(False):
        p = pca.fit(jnp.asarray(data, jnp.float32), 3)
        assert p.components.dtype == jnp.float32
    evals = np.sort(np.linalg.eigvalsh(np.cov(data, rowvar=False)))[::-1]
    np.testing.assert_allclose(p.variances, evals[:3], rtol=1e-4)


@pytest.mark.parametrize("k", [0, D + 1, 2.0, True])
def test_bad_k_raises(data, k):
    with pytest.raises(ValueError, match="k="):
        pca.fit(jnp.asarray(data), k)


def test_bad_shapes_raise(data):
    with pytest.raises(ValueError, match="N, D"):
        pca.fit(jnp.asarray(data[0]), 1)
    with pytest.raises(ValueError, match="mask"):
        pca.fit(jnp.asarray(data), 2, mask=jnp.ones(N + 1, bool))
