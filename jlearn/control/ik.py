"""Damped least-squares inverse kinematics with the true Jacobian, and near-singular targets.

The oracle baseline of the pose experiment: a solver that knows the arm's
kinematics exactly (what a geometric IK solver shipped with an arm stands
for), and a way to draw desired poses near the wrist singularity of a
7-DoF arm (joint 6 near 0: the axes of joints 5 and 7 near parallel).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jlearn.worlds import arm as arm_lib
from jlearn.worlds import pose as so3


class IKResult(NamedTuple):
    q: jax.Array  # (n,) final configuration (wrapped / clipped by the arm's joint handling)
    position_error: jax.Array  # |p_d - p(q)|
    angle_error: jax.Array  # angle between the desired and the reached orientation


@functools.partial(arm_lib.arm_constant, static_argnames=("iterations",))
def dls_ik(arm: arm_lib.Arm, q0: jax.Array, target: jax.Array, ref_R: jax.Array, rot_scale,
           damping=0.05, max_step=0.5, iterations: int = 100) -> IKResult:
    """Damped least squares on the pose error from q0, a fixed number of iterations.

    target is a pose 6-vector (arm.pose with the same ref_R and rot_scale).
    Each iteration, with the exact site frame and geometric Jacobian:
      e = [p_d - p, s log(R_d R^T)]            (world-frame rotation error)
      J = [jac_pos; s jac_rot]
      dq = J^T (J J^T + damping^2 I)^-1 e,      scaled down to |dq| <= max_step
      q <- arm.wrap(q + dq)                     (joint limits clipped)
    The rotation error is the exact log of the remaining rotation, so the
    step stays right for large errors, where differences of rotation vectors
    do not. damping (length units) and max_step (radians) are traced; the
    loop length is static, so vmapped lanes do equal work.
    """
    q0 = arm_lib.wrap(arm, arm_lib.check_q(arm, q0))
    target = jnp.asarray(target, q0.dtype)
    if target.shape != (6,):
        raise ValueError(f"target must be a pose 6-vector, got shape {target.shape}")
    if not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations must be an int >= 0, got {iterations!r}")
    s = jnp.asarray(rot_scale, q0.dtype)
    R_d = arm_lib.orientation_of(target, ref_R, s)
    p_d = target[:3]
    lam2 = jnp.asarray(damping, q0.dtype) ** 2
    max_step = jnp.asarray(max_step, q0.dtype)

    eye = jnp.eye(6, dtype=q0.dtype)
    tiny = jnp.finfo(q0.dtype).tiny

    def body(i, carry):
        # one kinematics pass: the error at q, then (except on the last pass) the step
        q, _, _ = carry
        k = arm_lib.kinematics(arm, q)
        dR = R_d @ k.rot.T
        e = jnp.concatenate([p_d - k.pos, s * so3.log(dR)])
        J = jnp.concatenate([k.jac_pos, s * k.jac_rot], axis=0)
        dq = J.T @ jnp.linalg.solve(J @ J.T + lam2 * eye, e)
        dq = dq * jnp.minimum(1.0, max_step / jnp.maximum(jnp.linalg.norm(dq), tiny))
        q_next = jnp.where(i < iterations, arm_lib.wrap(arm, q + dq), q)
        return q_next, jnp.linalg.norm(e[:3]), so3.angle(dR)

    zero = jnp.zeros((), q0.dtype)
    q, pe, ae = jax.lax.fori_loop(0, iterations + 1, body, (q0, zero, zero))
    return IKResult(q, pe, ae)


@functools.partial(arm_lib.arm_constant, static_argnames=("joint",))
def near_singular_pose(arm: arm_lib.Arm, key: jax.Array, ref_R: jax.Array, rot_scale,
                       max_angle=0.1, margin=0.9, joint: int = 5):
    """A reachable desired pose near a singularity, and the configuration that gives it.

    Joint `joint` (0-based; 5 is kuka_lwr's joint 6, whose angle is the
    angle between the axes of joints 5 and 7) is drawn uniformly in
    [-max_angle, max_angle]; every other joint uniformly in `margin` times
    its range ((-pi, pi] for a continuous joint). Returns (pose (6,), q (n,)).
    """
    n = arm.n_joints
    if not isinstance(joint, int) or not 0 <= joint < n:
        raise ValueError(f"joint must be an index in [0, {n}), got {joint!r}")
    free = [name for name, w, lo, hi in zip(arm.joint_names, arm.wraps, arm.lower, arm.upper)
            if not w and not (math.isfinite(lo) and math.isfinite(hi))]
    if free:
        raise ValueError(f"near_singular_pose needs every joint bounded or continuous; unbounded: {free}")
    dt = jnp.dtype(arm.dtype)
    lo = jnp.where(jnp.asarray(arm.wraps), -jnp.pi, jnp.asarray(arm.lower, dt))
    hi = jnp.where(jnp.asarray(arm.wraps), jnp.pi, jnp.asarray(arm.upper, dt))
    m = jnp.asarray(margin, dt)
    u = jax.random.uniform(key, (n,), dt)
    q = m * (lo + u * (hi - lo)) + (1 - m) * 0.5 * (lo + hi)
    a = jnp.asarray(max_angle, dt)
    q = q.at[joint].set(a * (2 * u[joint] - 1))
    return arm_lib.pose(arm, q, ref_R, rot_scale), q
