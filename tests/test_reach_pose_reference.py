"""jlearn.reach_pose and jlearn.control.ik against tests/pose_reference.py, movement for movement.

The reference is a float64 NumPy twin of the pose protocol (closed-form kinematics of the
LWR chain, scipy rotation vectors, the reference LWPR); it shares only the JAX random
draws. lm runs one program, naive the program it shares with integrated; the change of
the tool at target 2 checks the recalibration path and the oracle on the changed arm.
The reference itself is checked against finite differences and MuJoCo's C kinematics.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import pose_reference as ref
from jlearn import reach_pose as rp
from jlearn.control import ik
from jlearn.worlds import arm as A

SMALL = dict(cluster_angles=(-35.0, 35.0), n_per_cluster=2, max_moves=40, n_init=10,
             oracle_iterations=30, lwpr=dict(max_rfs=32))
KEY, SIGMA = 3, 0.004
CASES = {"lm": {}, "naive": dict(change_at=2, change="tool", change_value=0.2)}
EXACT = ("moves", "probes", "reached", "n_updates", "n_rfs", "oracle_iters", "oracle_reached")


@pytest.fixture(scope="module", params=sorted(CASES))
def runs(request):
    cfg = rp.PoseConfig(method=request.param, **SMALL, **CASES[request.param])
    key = jax.random.PRNGKey(KEY)
    return cfg, rp.run(cfg, key, SIGMA), ref.run(cfg, key, SIGMA)


def test_pose_runs_match_the_numpy_reference(runs):
    cfg, r, want = runs
    for f in EXACT:
        np.testing.assert_array_equal(np.asarray(getattr(r, f)), want[f], err_msg=f)
    # Movements agree exactly; poses to rounding (measured: 3e-14 with the learner, its
    # predictions carried through LM steps; 5e-15 without).
    for f in ("pos_error", "ang_error", "true_pos_error", "true_ang_error", "q_final", "targets",
              "q_targets", "oracle_pos_error", "oracle_ang_error"):
        np.testing.assert_allclose(np.asarray(getattr(r, f)), want[f], rtol=0, atol=1e-10,
                                   err_msg=f)
    assert r.pos_error.dtype == jnp.float64
    # the case says something: targets are reached, by LM steps and (naive) by predictions
    assert want["reached"].all() and (want["probes"] > 0).any()
    if cfg.method == "naive":
        assert (want["probes"] < want["moves"] - 1).any()  # a target started from a prediction
        assert not want["oracle_reached"][cfg.change_at:].all()  # the oracle misses the new tool


def test_reference_kinematics_match_mujoco_and_finite_differences():
    rng = np.random.default_rng(1)
    m = mujoco.MjModel.from_xml_path(str(A.MODELS_DIR / "kuka_lwr.xml"))
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
    d = mujoco.MjData(m)
    for q in rng.uniform(-ref.LIMITS, ref.LIMITS, (4, ref.N)):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        p, R, jp, jr = ref.site(q)
        np.testing.assert_allclose(p, d.site_xpos[sid], atol=1e-12)
        np.testing.assert_allclose(R, d.site_xmat[sid].reshape(3, 3), atol=1e-12)
        h = 1e-6
        for i in range(ref.N):
            e = np.eye(ref.N)[i] * h
            p1, R1, _, _ = ref.site(q + e)
            p0, R0, _, _ = ref.site(q - e)
            np.testing.assert_allclose((p1 - p0) / (2 * h), jp[:, i], atol=1e-8)
            np.testing.assert_allclose(ref.rotvec_log(R1 @ R0.T) / (2 * h), jr[:, i], atol=1e-8)


@pytest.fixture(scope="module")
def kuka():
    return A.load("kuka_lwr")


def test_dls_ik_steps_are_the_damped_least_squares_formula(kuka):
    """iterations=k is k steps of dq = J^T (J J^T + d^2 I)^-1 e with |dq| <= max_step, the
    errors those of the final configuration (one compile: damping and max_step traced)."""
    rng = np.random.default_rng(2)
    ref_R = ref.rotvec_exp([0.1, 0.4, -0.3])
    s = 0.5
    q_t = rng.uniform(-0.8 * ref.LIMITS, 0.8 * ref.LIMITS, ref.N)
    x_d = ref.pose_of(*ref.site(q_t)[:2], ref_R, s)
    solve = jax.jit(lambda q0, d, m: ik.dls_ik(kuka, q0, x_d, ref_R, s, damping=d, max_step=m,
                                               iterations=2))
    for q0, damping, max_step in ((ref.clip(q_t + rng.normal(0, 0.4, ref.N)), 0.05, 0.5),
                                  (np.zeros(ref.N), 0.2, 0.1)):
        out = solve(jnp.asarray(q0), damping, max_step)
        q = q0
        for _ in range(2):
            q_prev, q = q, ref.dls_step(q, x_d, ref_R, s, damping, max_step)
        np.testing.assert_allclose(np.asarray(out.q), q, atol=1e-12)
        dp, ang = ref.errors(ref.pose_of(*ref.site(q)[:2], ref_R, s), x_d, s)
        np.testing.assert_allclose(float(out.position_error), dp, atol=1e-12)
        np.testing.assert_allclose(float(out.angle_error), ang, atol=1e-12)
    # from far away a step moves exactly max_step
    np.testing.assert_allclose(np.linalg.norm(q - q_prev), 0.1, rtol=1e-12)


def test_near_singular_pose_is_the_pose_of_its_configuration(kuka):
    """Joint 6 within max_angle, every other joint in margin x its range; the pose that of
    q (reference kinematics); the axes of joints 5 and 7 at the angle |q6| (closed form)."""
    ref_R = np.eye(3)
    draw = jax.jit(lambda k: ik.near_singular_pose(kuka, k, ref_R, 0.5, max_angle=0.1))
    for i in range(3):
        x, q = (np.asarray(v) for v in draw(jax.random.PRNGKey(i)))
        assert abs(q[5]) <= 0.1
        assert np.all(np.abs(np.delete(q, 5)) <= 0.9 * np.delete(ref.LIMITS, 5) + 1e-12)
        np.testing.assert_allclose(x, ref.pose_of(*ref.site(q)[:2], ref_R, 0.5), atol=1e-12)
        _, R5 = _frame_before(q, 4)
        _, R7 = _frame_before(q, 6)
        cos = np.clip(R5[:, 2] @ R7[:, 2], -1, 1)
        np.testing.assert_allclose(np.arccos(cos), abs(q[5]), atol=1e-7)


def _frame_before(q, j):
    """(origin, orientation) of joint j's body before it turns (reference chain)."""
    R, p = np.eye(3), np.zeros(3)
    for i in range(j + 1):
        p = p + R @ ref.OFFSETS[i]
        if i < j:
            R = R @ ref.rotvec_exp(ref.AXES[i] * q[i])
    return p, R
