"""jlearn.control.ik: damped least squares with the true Jacobian, and near-singular targets
(kuka_lwr)."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jlearn.control import ik
from jlearn.worlds import arm as A

ROT_SCALE = 0.2
REF_R = Rotation.from_rotvec([0.1, 0.4, -0.3]).as_matrix()
N = 16


@pytest.fixture(scope="module")
def kuka():
    return A.load("kuka_lwr")


@pytest.fixture(scope="module")
def solve(kuka):
    """One compiled batch solver, shared by the tests."""
    return jax.jit(jax.vmap(lambda q0, x: ik.dls_ik(kuka, q0, x, REF_R, ROT_SCALE, iterations=ITERATIONS)))


ITERATIONS = 60


@pytest.mark.slow  # compiles the 7-DoF solver (about a minute on 2 cores)
def test_dls_ik_reaches_reachable_random_poses(kuka, solve):
    rng = np.random.default_rng(0)
    lim = np.asarray(kuka.upper)
    q_true = rng.uniform(-0.8 * lim, 0.8 * lim, (N, 7))
    targets = jax.vmap(A.pose, (None, 0, None, None))(kuka, jnp.asarray(q_true), REF_R, ROT_SCALE)
    q0 = np.clip(q_true + rng.normal(0, 0.3, q_true.shape), -lim, lim)
    r = solve(jnp.asarray(q0), targets)
    pe, ae = np.asarray(r.position_error), np.asarray(r.angle_error)
    assert np.mean((pe < 1e-6) & (ae < 1e-6)) >= 0.8, (pe, ae)
    assert np.median(pe) < 1e-12 and np.median(ae) < 1e-12, (pe, ae)
    # the reported errors are those of the returned configuration
    x = np.asarray(jax.vmap(A.pose, (None, 0, None, None))(kuka, r.q, REF_R, ROT_SCALE))
    dp, ang = jax.vmap(A.pose_error, (0, 0, None))(jnp.asarray(x), targets, ROT_SCALE)
    np.testing.assert_allclose(np.asarray(dp), pe, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ang), ae, atol=1e-9)
    assert np.all(np.abs(np.asarray(r.q)) <= lim)  # within the joint limits


def _axis_angle_5_7(model, q):
    """Angle between the world axes of joints 5 and 7, from MuJoCo's C kinematics."""
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_kinematics(model, d)
    c = np.clip(d.xaxis[4] @ d.xaxis[6], -1.0, 1.0)
    return math.acos(c)


@pytest.mark.slow  # compiles the 7-DoF solver (about a minute on 2 cores)
def test_near_singular_poses_have_small_q6(kuka, solve):
    keys = jax.random.split(jax.random.PRNGKey(5), N)
    draw = jax.jit(jax.vmap(lambda k: ik.near_singular_pose(kuka, k, REF_R, ROT_SCALE, max_angle=0.05)))
    x, q = map(np.asarray, draw(keys))
    assert x.shape == (N, 6) and q.shape == (N, 7)
    assert np.all(np.abs(q[:, 5]) <= 0.05) and np.abs(q[:, 5]).max() > 0.01
    lim = np.asarray(kuka.upper)
    assert np.all(np.abs(q) <= 0.9 * lim + 1e-12)
    assert np.abs(q[:, [0, 2, 4, 6]]).max() > 1.0  # the other joints spread over their ranges
    mj = mujoco.MjModel.from_xml_string(kuka.source)
    for qi in q:
        assert _axis_angle_5_7(mj, qi) == pytest.approx(abs(qi[5]), abs=1e-9)  # joints 5, 7 near parallel
    # the pose is that of the configuration
    np.testing.assert_allclose(x, np.asarray(jax.vmap(A.pose, (None, 0, None, None))(
        kuka, jnp.asarray(q), REF_R, ROT_SCALE)), atol=1e-14)
    # the oracle from a perturbed start: near the singularity damped steps are slow
    # (11 of these 16 within 1e-4 m and 1e-3 rad after 60 iterations)
    rng = np.random.default_rng(1)
    q0 = np.clip(q + rng.normal(0, 0.3, q.shape), -lim, lim)
    r = solve(jnp.asarray(q0), jnp.asarray(x))
    assert np.mean((np.asarray(r.position_error) < 1e-4) & (np.asarray(r.angle_error) < 1e-3)) >= 0.5


def test_bad_inputs_raise(kuka):
    with pytest.raises(ValueError, match="target.*6-vector"):
        ik.dls_ik(kuka, jnp.zeros(7), jnp.zeros(3), REF_R, ROT_SCALE)
    with pytest.raises(ValueError, match="iterations.*-1"):
        ik.dls_ik(kuka, jnp.zeros(7), jnp.zeros(6), REF_R, ROT_SCALE, iterations=-1)
    with pytest.raises(ValueError, match="joint.*7"):
        ik.near_singular_pose(kuka, jax.random.PRNGKey(0), REF_R, ROT_SCALE, joint=7)
    with pytest.raises(ValueError, match="unbounded"):
        ik.near_singular_pose(A.load("planar3", wrap="first"), jax.random.PRNGKey(0), REF_R, ROT_SCALE, joint=1)
