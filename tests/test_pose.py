"""jlearn.worlds.pose against scipy.spatial.transform.Rotation (float64) and finite differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jlearn.worlds import pose as P


def _rotvecs():
    """Random rotation vectors plus the hard cases: tiny, zero, near and at pi."""
    rng = np.random.default_rng(0)
    u = rng.normal(size=(40, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    angles = np.concatenate([
        rng.uniform(0, math.pi, 16),
        [0.0, 1e-12, 1e-9, 1e-6, 1e-4, 3e-3, 0.1, 1.0],
        math.pi - np.array([1e-3, 1e-5, 1e-7, 1e-9, 1e-12, 0.0]),
        rng.uniform(0, math.pi, 10),
    ])
    return u * angles[:, None]


ROTVECS = _rotvecs()
MODES = [pytest.param(jax.jit, id="jit"), pytest.param(lambda f: f, id="eager")]


def _same_rotation_vector(r, ref):
    """Equal, or both of angle ~pi and opposite (the same rotation)."""
    t = np.linalg.norm(ref)
    if math.pi - t < 1e-6:
        return min(np.abs(r - ref).max(), np.abs(r + ref).max())
    return np.abs(r - ref).max()


@pytest.mark.parametrize("mode", MODES)
def test_exp_matches_scipy(mode):
    exp = mode(P.exp)
    for r in ROTVECS:
        np.testing.assert_allclose(np.asarray(exp(jnp.asarray(r))),
                                   Rotation.from_rotvec(r).as_matrix(), rtol=0, atol=2e-15)


@pytest.mark.parametrize("mode", MODES)
def test_log_matches_scipy_and_inverts_exp(mode):
    log = mode(P.log)
    for r in ROTVECS:
        R = Rotation.from_rotvec(r).as_matrix()
        got = np.asarray(log(jnp.asarray(R)))
        ref = Rotation.from_matrix(R).as_rotvec()
        assert _same_rotation_vector(got, ref) < 1e-13, (r, got, ref)
        # relative accuracy near 0, where atol would hide an error
        if 0 < np.linalg.norm(r) < 1e-3:
            np.testing.assert_allclose(got, r, rtol=1e-9)
        np.testing.assert_allclose(np.asarray(P.exp(jnp.asarray(got))), R, atol=2e-15)
    # log of a matrix with rounding noise stays accurate
    R = Rotation.from_rotvec([0.3, -2.0, 1.1]).as_matrix() + 1e-14
    np.testing.assert_allclose(np.asarray(log(jnp.asarray(R))), [0.3, -2.0, 1.1], atol=1e-13)


def test_angle_and_relative_angle_match_scipy():
    Ra = Rotation.random(20, random_state=2)
    Rb = Rotation.random(20, random_state=3)
    got = np.asarray(jax.vmap(P.relative_angle)(jnp.asarray(Ra.as_matrix()), jnp.asarray(Rb.as_matrix())))
    ref = (Ra.inv() * Rb).magnitude()
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)
    for r in ROTVECS:
        a = float(P.angle(jnp.asarray(Rotation.from_rotvec(r).as_matrix())))
        np.testing.assert_allclose(a, np.linalg.norm(r), rtol=1e-9, atol=1e-14)
    assert float(P.relative_angle(jnp.eye(3), jnp.eye(3))) == 0.0


def test_vmap_equals_loop():
    Rs = jnp.asarray(Rotation.from_rotvec(ROTVECS).as_matrix())
    batched = np.asarray(jax.vmap(P.log)(Rs))
    looped = np.stack([np.asarray(P.log(R)) for R in Rs])
    np.testing.assert_allclose(batched, looped, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(jax.vmap(P.exp)(jnp.asarray(ROTVECS))),
                               np.asarray(Rs), rtol=0, atol=2e-15)


def test_log_jacobian_matches_central_differences():
    h = 1e-6
    for r in list(ROTVECS[::3]) + [np.zeros(3), np.array([1e-5, 0, 2e-5]), np.array([0.0, 0.0, 3.0])]:
        R = Rotation.from_rotvec(r).as_matrix()
        J = np.asarray(P.log_jacobian(jnp.asarray(r)))
        if np.linalg.norm(r) > math.pi - 1e-3:
            continue  # the log map is discontinuous at pi
        fd = np.stack([
            (Rotation.from_matrix(Rotation.from_rotvec(h * e).as_matrix() @ R).as_rotvec()
             - Rotation.from_matrix(Rotation.from_rotvec(-h * e).as_matrix() @ R).as_rotvec()) / (2 * h)
            for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-7)
    # J^-1 at r is the inverse of the closed-form left Jacobian
    r = np.array([0.4, -1.2, 0.9])
    t, K = np.linalg.norm(r), np.asarray(P.hat(jnp.asarray(r)))
    Jl = np.eye(3) + (1 - math.cos(t)) / t**2 * K + (t - math.sin(t)) / t**3 * K @ K
    np.testing.assert_allclose(np.asarray(P.log_jacobian(jnp.asarray(r))) @ Jl, np.eye(3), atol=1e-14)


def test_log_jacobian_series_joins_closed_form():
    u = np.array([0.48, -0.6, 0.64])
    for t in (0.5e-2, 0.99e-2, 1.01e-2, 2e-2):
        r = t * u
        K = np.asarray(P.hat(jnp.asarray(r)))
        c = 1 / t**2 - (1 + math.cos(t)) / (2 * t * math.sin(t))
        ref = np.eye(3) - 0.5 * K + c * K @ K
        np.testing.assert_allclose(np.asarray(P.log_jacobian(jnp.asarray(r))), ref, rtol=0, atol=1e-12)


def test_gradients_are_finite_at_zero_and_identity():
    g = jax.grad(lambda r: P.exp(r)[0, 1])(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(g), [0.0, 0.0, -1.0], atol=1e-15)  # d R01 / d r_z = -1
    g = jax.jacfwd(P.log)(jnp.eye(3))
    assert np.all(np.isfinite(np.asarray(g)))


def test_float32():
    with jax.enable_x64(False):
        r = jnp.asarray([0.3, -1.0, 2.0], jnp.float32)
        R = P.exp(r)
        assert R.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(P.log(R)), np.asarray(r), atol=2e-6)
        np.testing.assert_allclose(np.asarray(P.log(P.exp(jnp.asarray([1e-4, 0, 0], jnp.float32)))),
                                   [1e-4, 0, 0], rtol=1e-3)
