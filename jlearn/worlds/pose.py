"""Orientation maths on SO(3): rotation vectors, angles, the log map's Jacobian.

A rotation vector r = theta * u (unit axis u, angle theta in [0, pi]) is the
3-D orientation parameterisation that a measured pose carries (arm.pose).
`exp` (Rodrigues) and `log` (through the unit quaternion, Shepperd's
branch choice) are stable near theta = 0 and theta = pi, and accurate to
float64 rounding. Pure jnp, one rotation per call; callers vmap.
"""

from __future__ import annotations

import jax.numpy as jnp


def hat(v: jnp.ndarray) -> jnp.ndarray:
    """The skew matrix [v]x (3, 3): hat(v) @ w == cross(v, w)."""
    v = jnp.asarray(v)
    z = jnp.zeros_like(v[0])
    return jnp.stack([
        jnp.stack([z, -v[2], v[1]]),
        jnp.stack([v[2], z, -v[0]]),
        jnp.stack([-v[1], v[0], z]),
    ])


def _small(t2, dtype):
    """Below this squared angle the closed forms are replaced by their series."""
    return t2 < jnp.asarray(1e-8 if jnp.finfo(dtype).bits == 64 else 1e-4, dtype)


def exp(r: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix of the rotation vector r (Rodrigues).

    R = I + sinc(t) K + (1/2) sinc(t/2)^2 K^2, K = [r]x, t = |r|; the second
    coefficient equals (1 - cos t) / t^2 without its cancellation near 0.
    """
    r = jnp.asarray(r)
    dt = r.dtype
    t2 = r @ r
    small = _small(t2, dt)
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    h = jnp.where(small, 1.0 - t2 / 24.0, jnp.sin(t / 2) / (t / 2))
    b = 0.5 * h * h
    K = hat(r)
    return jnp.eye(3, dtype=dt) + a * K + b * (K @ K)


def quaternion(R: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion (w, x, y, z) of R with w >= 0 (Shepperd: the largest of
    w, |x|, |y|, |z| is taken from the diagonal, the others from sums of the
    off-diagonal pairs, so no branch divides by a small number)."""
    R = jnp.asarray(R)
    dt = R.dtype
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    tr = r00 + r11 + r22
    tiny = jnp.asarray(jnp.finfo(dt).tiny, dt)
    # 4 * (w^2, x^2, y^2, z^2), each from the diagonal
    diag = jnp.stack([1 + tr, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22])
    d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    s01, s02, s12 = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    # row k: 4 * q_k * (w, x, y, z)
    prods = jnp.stack([
        jnp.stack([diag[0], d21, d02, d10]),
        jnp.stack([d21, diag[1], s01, s02]),
        jnp.stack([d02, s01, diag[2], s12]),
        jnp.stack([d10, s02, s12, diag[3]]),
    ])
    k = jnp.argmax(diag)
    row = prods[k]
    qk = 0.5 * jnp.sqrt(jnp.maximum(diag[k], tiny))
    quat = row / (4 * qk)
    quat = jnp.where(quat[0] < 0, -quat, quat)
    return quat / jnp.linalg.norm(quat)


def log(R: jnp.ndarray) -> jnp.ndarray:
    """Rotation vector r (|r| in [0, pi]) with exp(r) == R.

    From the quaternion (w, v), w >= 0: r = 2 atan2(|v|, w) v / |v|, whose
    factor tends to 2 / w (1 - |v|^2 / (3 w^2)) as |v| -> 0. At exactly pi
    the sign of r is a matter of rounding (both signs are the same rotation).
    """
    quat = quaternion(R)
    w, v = quat[0], quat[1:]
    s2 = v @ v
    small = _small(s2, v.dtype)
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    f = jnp.where(small, 2.0 / w * (1.0 - s2 / (3.0 * w * w)), 2.0 * jnp.arctan2(s, w) / s)
    return f * v


def angle(R: jnp.ndarray) -> jnp.ndarray:
    """Rotation angle of R in [0, pi]: 2 atan2(|v|, w) of its quaternion."""
    quat = quaternion(R)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(quat[1:]), quat[0])


def relative_angle(Ra: jnp.ndarray, Rb: jnp.ndarray) -> jnp.ndarray:
    """Angle of the rotation that takes orientation Ra to Rb: angle(Ra^T Rb)."""
    return angle(jnp.asarray(Ra).T @ jnp.asarray(Rb))


def log_jacobian(r: jnp.ndarray) -> jnp.ndarray:
    """d log(exp(w) exp(r)) / d w at w = 0 (3, 3): the inverse left Jacobian of SO(3).

    A small rotation w applied on the left (in the fixed frame: an angular
    velocity times dt) changes the rotation vector by log_jacobian(r) @ w:
    J^-1 = I - K/2 + c K^2, K = [r]x, c = (1 - (t/2) cot(t/2)) / t^2
    (series 1/12 + t^2/720 + t^4/30240 near 0; finite, 1/pi^2, at pi).
    """
    r = jnp.asarray(r)
    dt = r.dtype
    t2 = r @ r
    small = t2 < jnp.asarray(1e-4 if jnp.finfo(dt).bits == 64 else 1e-2, dt)
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    half = t / 2
    c_big = (1.0 - half * jnp.cos(half) / jnp.sin(half)) / jnp.where(small, 1.0, t2)
    c = jnp.where(small, 1.0 / 12 + t2 / 720 + t2 * t2 / 30240, c_big)
    K = hat(r)
    return jnp.eye(3, dtype=dt) - 0.5 * K + c * (K @ K)
