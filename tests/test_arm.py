"""jlearn.worlds.arm against closed-form planar kinematics (float64 NumPy references)."""

import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.worlds import arm as A

LINKS = np.array([3.0, 2.5, 2.0])


def planar_fk(q, links):
    """Closed form: x = sum_i l_i (cos, sin)(q_1 + ... + q_i)."""
    c = np.cumsum(np.asarray(q, np.float64), axis=-1)
    return np.stack([(links * np.cos(c)).sum(-1), (links * np.sin(c)).sum(-1)], -1)


def planar_jac(q, links):
    c = np.cumsum(np.asarray(q, np.float64))
    n = len(links)
    J = np.zeros((2, n))
    for j in range(n):
        J[0, j] = -(links[j:] * np.sin(c[j:])).sum()
        J[1, j] = (links[j:] * np.cos(c[j:])).sum()
    return J


@pytest.fixture(scope="module")
def arm():
    return A.load("planar3")


@pytest.fixture(scope="module")
def qs():
    return np.random.default_rng(0).uniform(-4.0, 4.0, size=(16, 3))


def test_static_properties(arm):
    assert A.n_joints(arm) == arm.n_joints == 3
    assert isinstance(A.reach_radius(arm), float)
    assert A.reach_radius(arm) == pytest.approx(7.5, abs=1e-12)
    assert arm.wraps == (True, True, True)  # wrap="all": every joint continuous
    assert A.load("planar3", wrap="first").wraps == (True, False, False)
    assert "planar3" in A.packaged_models()
    # hashable by content: usable in a static config
    assert A.load("planar3") == arm and hash(A.load("planar3")) == hash(arm)
    assert A.load("planar3", limits=2.6) != arm
    assert A.load("planar3", wrap="first") != arm


def test_fk_float64_matches_closed_form(arm, qs):
    x = jax.vmap(A.fk, (None, 0))(arm, jnp.asarray(qs))
    assert x.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(x), planar_fk(qs, LINKS), rtol=0, atol=1e-12)


def test_fk_float32_matches_closed_form(qs):
    with jax.enable_x64(False):
        a32 = A.load("planar3")
        assert a32.dtype == "float32"
        q32 = jnp.asarray(qs, jnp.float32)
        x = jax.vmap(A.fk, (None, 0))(a32, q32)
        assert x.dtype == jnp.float32
        ref = planar_fk(np.asarray(q32, np.float64), LINKS)
        np.testing.assert_allclose(np.asarray(x, np.float64), ref, rtol=0, atol=1e-5)


def test_vmap_equals_loop_and_static_arm(arm, qs):
    batched = np.asarray(jax.vmap(A.fk, (None, 0))(arm, jnp.asarray(qs)))
    looped = np.stack([np.asarray(A.fk(arm, jnp.asarray(q))) for q in qs[:4]])
    np.testing.assert_allclose(batched[:4], looped, rtol=0, atol=1e-12)
    static = jax.jit(A.fk, static_argnums=0)(arm, jnp.asarray(qs[0]))  # Arm is hashable
    np.testing.assert_allclose(np.asarray(static), looped[0], rtol=0, atol=1e-12)


def test_jacobian_matches_central_differences_and_closed_form(arm, qs):
    Js = np.asarray(jax.vmap(A.jacobian, (None, 0))(arm, jnp.asarray(qs[:6])))
    assert Js.shape == (6, 2, 3)
    h = 1e-6
    for q, J in zip(qs[:6], Js):
        fd = np.stack([(planar_fk(q + h * e, LINKS) - planar_fk(q - h * e, LINKS)) / (2 * h)
                       for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8)
        np.testing.assert_allclose(J, planar_jac(q, LINKS), rtol=0, atol=1e-12)
    # central differences of the MJX forward kinematics itself
    q = jnp.asarray(qs[0])
    fd = jnp.stack([(A.fk(arm, q + h * e) - A.fk(arm, q - h * e)) / (2 * h) for e in jnp.eye(3)], 1)
    np.testing.assert_allclose(Js[0], np.asarray(fd), rtol=0, atol=1e-8)


def test_wrap_all_joints(arm):
    qs = np.random.default_rng(0).uniform(-12, 12, (64, 3))
    qs[0] = [math.pi, -math.pi, 3 * math.pi]
    w = np.asarray(jax.vmap(A.wrap, (None, 0))(arm, jnp.asarray(qs)))
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(qs), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(qs), atol=1e-12)
    np.testing.assert_allclose(w[0], [math.pi, math.pi, math.pi], atol=1e-12)
    # wrapping does not move the tip
    np.testing.assert_allclose(planar_fk(w, LINKS), planar_fk(qs, LINKS), atol=1e-9)


def test_wrap_first_joint1_and_unlimited_others():
    arm = A.load("planar3", wrap="first")
    q1 = np.array([math.pi, -math.pi, 3 * math.pi, -3 * math.pi + 0.1, 0.5, 7.0, -7.0, 1e-9])
    qs = np.stack([q1, np.linspace(-9, 9, len(q1)), np.linspace(9, -9, len(q1))], 1)
    w = np.asarray(jax.vmap(A.wrap, (None, 0))(arm, jnp.asarray(qs)))
    assert np.all(w[:, 0] > -math.pi) and np.all(w[:, 0] <= math.pi)
    # same angle modulo 2 pi
    np.testing.assert_allclose(np.cos(w[:, 0]), np.cos(q1), atol=1e-12)
    np.testing.assert_allclose(np.sin(w[:, 0]), np.sin(q1), atol=1e-12)
    np.testing.assert_allclose(w[[0, 1, 4, 7], 0], [math.pi, math.pi, 0.5, 1e-9], atol=1e-12)
    np.testing.assert_array_equal(w[:, 1:], qs[:, 1:])  # joints 2-3 unlimited: untouched
    # wrapping joint 1 does not move the tip
    np.testing.assert_allclose(planar_fk(w, LINKS), planar_fk(qs, LINKS), atol=1e-9)


def test_wrap_with_limits_clips_joints_2_on():
    a = A.load("planar3", limits=2.6)
    assert a.lower == (-math.inf, -2.6, -2.6) and a.upper == (math.inf, 2.6, 2.6)
    q = jnp.array([4.0, 3.0, -3.0])
    np.testing.assert_allclose(np.asarray(A.wrap(a, q)), [4.0 - 2 * math.pi, 2.6, -2.6], atol=1e-12)
    inside = jnp.array([0.1, 2.5, -2.5])
    np.testing.assert_array_equal(np.asarray(A.wrap(a, inside)), np.asarray(inside))


def test_measure_noise_statistics_keys_and_traced_sigma(arm):
    q = jnp.array([0.3, 0.9, 0.9])
    x = planar_fk(np.asarray(q), LINKS)
    n = 4000
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    keys = keys.at[1].set(keys[0])  # a repeated key
    traces = []

    @jax.jit
    def draw(keys, sigma):
        traces.append(1)
        return jax.vmap(A.measure, (None, None, 0, None))(arm, q, keys, sigma)

    for sigma in (0.03, 0.06):
        m = np.asarray(draw(keys, sigma))
        assert m.shape == (n, 2)
        np.testing.assert_allclose(m.mean(0), x, atol=4 * sigma / math.sqrt(n))
        np.testing.assert_allclose(m.std(0), sigma, rtol=0.05)
        assert abs(np.corrcoef(m.T)[0, 1]) < 4 / math.sqrt(n)
        np.testing.assert_array_equal(m[0], m[1])  # same key, same draw
        assert np.all(np.abs(m[0] - m[2]) > 0)  # another key, another draw
    a, b = np.asarray(draw(keys, 0.03)), np.asarray(draw(keys, 0.06))
    np.testing.assert_allclose(b - x, 2 * (a - x), atol=1e-12)  # same keys, scaled noise
    np.testing.assert_allclose(np.asarray(draw(keys, 0.0)), np.broadcast_to(x, (n, 2)), atol=1e-12)
    assert len(traces) == 1  # a new sigma does not recompile
    # the unbatched call gives the same draw as its lane
    np.testing.assert_allclose(np.asarray(A.measure(arm, q, keys[5], 0.03)), a[5], atol=1e-12)
    # the noise model alone, on a known tip position, is the same draw
    np.testing.assert_allclose(np.asarray(A.add_noise(jnp.asarray(x), keys[5], 0.03)), a[5], atol=1e-12)


TWO_LINK = """
<mujoco model="two">
  <compiler angle="radian"/>
  <worldbody>
    <body name="a" pos="0.5 0 0">
      <joint name="shoulder" type="hinge" axis="0 0 1"/>
      <geom type="capsule" fromto="0 0 0 1.0 0 0" size="0.05" contype="0" conaffinity="0"/>
      <body name="b" pos="1.0 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" limited="true" range="-1 1.5"/>
        <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.05" contype="0" conaffinity="0"/>
        <site name="hand" pos="0.5 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_other_mjcf_through_same_loader(tmp_path):
    p = tmp_path / "two.xml"
    p.write_text(TWO_LINK)
    a = A.load(str(p), tip_site="hand")
    assert A.n_joints(a) == 2 and a.joint_names == ("shoulder", "elbow")
    assert A.reach_radius(a) == pytest.approx(1.5, abs=1e-12)
    qs = np.random.default_rng(1).uniform(-1, 1, size=(3, 2))
    x = np.stack([np.asarray(A.fk(a, jnp.asarray(q))) for q in qs])
    np.testing.assert_allclose(x, planar_fk(qs, np.array([1.0, 0.5])) + [0.5, 0.0], atol=1e-12)
    J = np.asarray(A.jacobian(a, jnp.asarray(qs[0])))
    np.testing.assert_allclose(J, planar_jac(qs[0], np.array([1.0, 0.5])), atol=1e-12)
    # the MJCF's own range clips the elbow; limits overrides it
    np.testing.assert_allclose(np.asarray(A.wrap(a, jnp.array([0.0, 2.0]))), [0.0, 1.5])
    b = A.load(p, tip_site="hand", limits=0.5)
    np.testing.assert_allclose(np.asarray(A.wrap(b, jnp.array([0.0, 2.0]))), [0.0, 0.5])


def test_bad_models_raise_naming_the_problem(tmp_path):
    p = tmp_path / "two.xml"
    p.write_text(TWO_LINK)
    with pytest.raises(ValueError, match="tip"):
        A.load(str(p))  # default site "tip" is missing
    with pytest.raises(ValueError, match="'gripper'"):
        A.load("planar3", tip_site="gripper")
    slide = tmp_path / "slide.xml"
    slide.write_text(TWO_LINK.replace('name="elbow" type="hinge"', 'name="elbow" type="slide"'))
    with pytest.raises(ValueError, match="'elbow'.*SLIDE|SLIDE.*'elbow'"):
        A.load(str(slide), tip_site="hand")
    with pytest.raises(ValueError, match="no_such_arm"):
        A.load("no_such_arm")
    for bad in (-1.0, 0.0, float("nan"), float("inf"), "2.6"):
        with pytest.raises(ValueError, match="limits"):
            A.load("planar3", limits=bad)
    with pytest.raises(ValueError, match="wrap.*'some'"):
        A.load("planar3", wrap="some")


def test_joint_off_the_tip_chain_has_zero_jacobian_column(tmp_path):
    branch = TWO_LINK.replace(
        '<body name="b" pos="1.0 0 0">',
        '<body name="side" pos="0.2 0 0"><joint name="other" type="hinge" axis="0 0 1"/>'
        '<geom type="sphere" size="0.05" contype="0" conaffinity="0"/></body>'
        '<body name="b" pos="1.0 0 0">',
    )
    p = tmp_path / "branch.xml"
    p.write_text(branch)
    a = A.load(p, tip_site="hand")
    assert a.joint_names == ("shoulder", "other", "elbow")
    assert a.on_chain == (True, False, True)
    assert A.reach_radius(a) == pytest.approx(1.5, abs=1e-12)
    q = np.array([0.4, 1.0, -0.7])
    J = np.asarray(A.jacobian(a, jnp.asarray(q)))
    ref = planar_jac(q[[0, 2]], np.array([1.0, 0.5]))
    np.testing.assert_allclose(J[:, [0, 2]], ref, atol=1e-12)
    np.testing.assert_array_equal(J[:, 1], 0.0)


# ---------------------------------------------------------------------------
# kuka_lwr: the 7-DoF arm, against a closed-form DH chain in float64 NumPy

KUKA_D = np.array([0.31, 0.0, 0.40, 0.0, 0.39, 0.0, 0.078])
KUKA_ALPHA = np.array([-1, 1, -1, 1, -1, 1, 0]) * (math.pi / 2)
KUKA_LIMITS = np.radians([170, 120, 170, 120, 170, 120, 170])
TOOL = 0.10
ROT_SCALE = 0.2  # metres per radian in the pose tests


def dh_chain(q, d=KUKA_D, tool=TOOL):
    """Standard DH, a_i = 0: T = prod_i Rz(q_i) Tz(d_i) Rx(alpha_i), then Tz(tool). -> (p, R)."""
    T = np.eye(4)
    for qi, di, ai in zip(q, d, KUKA_ALPHA):
        c, s, ca, sa = math.cos(qi), math.sin(qi), math.cos(ai), math.sin(ai)
        T = T @ np.array([[c, -s * ca, s * sa, 0.0],
                          [s, c * ca, -c * sa, 0.0],
                          [0.0, sa, ca, di],
                          [0.0, 0.0, 0.0, 1.0]])
    T = T @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, tool], [0, 0, 0, 1.0]])
    return T[:3, 3], T[:3, :3]


def dh_pose(q, ref_R, s, **kw):
    from scipy.spatial.transform import Rotation
    p, R = dh_chain(q, **kw)
    return np.concatenate([p, s * Rotation.from_matrix(ref_R.T @ R).as_rotvec()])


@pytest.fixture(scope="module")
def kuka():
    return A.load("kuka_lwr")


@pytest.fixture(scope="module")
def ref_R():
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()


H_FD = 1e-6
N_BASE = 6


@pytest.fixture(scope="module")
def kuka_eval(kuka, ref_R):
    """One compiled program for the kuka tests: kinematics, pose and pose Jacobian
    over a batch of random configurations and their +-h probes."""
    rng = np.random.default_rng(3)
    q = rng.uniform(-0.95 * KUKA_LIMITS, 0.95 * KUKA_LIMITS, (N_BASE, 7))
    probes = np.concatenate([q[:, None, None, :] + sgn * H_FD * np.eye(7)[None, None]
                             for sgn in (1.0, -1.0)], axis=1)  # (N, 2, 7, 7)
    qs = np.concatenate([q, probes.reshape(-1, 7)])

    @jax.jit
    @jax.vmap
    def evaluate(q):
        k = A.kinematics(kuka, q)
        return k, A.pose(kuka, q, ref_R, ROT_SCALE), A.pose_jacobian(kuka, q, ref_R, ROT_SCALE)

    k, x, J = jax.tree.map(np.asarray, evaluate(jnp.asarray(qs)))
    return {"q": q, "k": k, "x": x, "J": J}


def test_kuka_static_properties(kuka):
    assert A.n_joints(kuka) == 7 and "kuka_lwr" in A.packaged_models()
    assert kuka.tip_site == "tool"  # the default site of a model without a "tip"
    assert kuka.joint_names == tuple(f"joint{i}" for i in range(1, 8))
    assert kuka.wraps == (False,) * 7  # every joint limited by the MJCF
    np.testing.assert_allclose(kuka.upper, KUKA_LIMITS, rtol=1e-12)
    np.testing.assert_allclose(kuka.lower, -KUKA_LIMITS, rtol=1e-12)
    assert A.reach_radius(kuka) == pytest.approx(KUKA_D.sum() + TOOL, abs=1e-12)
    assert A.load("kuka_lwr", tip_site="flange").tip_site == "flange"
    assert A.load("planar3").tip_site == "tip"


def test_kuka_fk_matches_dh_chain(kuka_eval, ref_R):
    k, x = kuka_eval["k"], kuka_eval["x"]
    for i, q in enumerate(kuka_eval["q"]):
        p, R = dh_chain(q)
        np.testing.assert_allclose(k.pos[i], p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(k.rot[i], R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x[i], dh_pose(q, ref_R, ROT_SCALE), rtol=0, atol=1e-12)
    # the zero pose: straight up, tool frame = world frame
    p0, R0 = dh_chain(np.zeros(7))
    np.testing.assert_allclose(p0, [0, 0, 1.278], atol=1e-15)
    np.testing.assert_allclose(R0, np.eye(3), atol=1e-15)


def test_kuka_jacobians_match_central_differences(kuka_eval, ref_R):
    k, x, J = kuka_eval["k"], kuka_eval["x"], kuka_eval["J"]
    n = N_BASE
    xp = x[n:].reshape(n, 2, 7, 6)
    Rp = k.rot[n:].reshape(n, 2, 7, 3, 3)
    for i, q in enumerate(kuka_eval["q"]):
        # pose rows (position and scaled rotation vector) against the MJX pose
        fd = (xp[i, 0] - xp[i, 1]).T / (2 * H_FD)  # (6, 7)
        np.testing.assert_allclose(J[i], fd, rtol=0, atol=1e-7)
        # and against the NumPy DH pose, independent of MJX
        fd_dh = np.stack([(dh_pose(q + H_FD * e, ref_R, ROT_SCALE) - dh_pose(q - H_FD * e, ref_R, ROT_SCALE))
                          / (2 * H_FD) for e in np.eye(7)], axis=1)
        np.testing.assert_allclose(J[i], fd_dh, rtol=0, atol=1e-7)
        # angular-velocity rows: [w]x = dR/dq_j R^T
        for j in range(7):
            W = (Rp[i, 0, j] - Rp[i, 1, j]) @ k.rot[i].T / (2 * H_FD)
            np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], k.jac_rot[i][:, j], atol=1e-8)
        np.testing.assert_allclose(k.jac_pos[i], J[i][:3], rtol=0, atol=0)


def test_kuka_jit_vmap_equal_plain(kuka, kuka_eval, ref_R):
    q = jnp.asarray(kuka_eval["q"][1])
    plain = A.pose(kuka, q, ref_R, ROT_SCALE)  # unbatched
    np.testing.assert_allclose(np.asarray(plain), kuka_eval["x"][1], rtol=0, atol=1e-14)


def test_kuka_joint_limits_clip_to_mjcf_range(kuka, tmp_path):
    lim = KUKA_LIMITS
    q = np.array([3.5, -2.5, -4.0, 2.2, 0.3, -0.1, 10.0])
    np.testing.assert_allclose(np.asarray(A.wrap(kuka, jnp.asarray(q))),
                               [lim[0], -lim[1], -lim[2], lim[3], 0.3, -0.1, lim[6]], atol=1e-15)
    inside = jnp.asarray(0.99 * lim * np.array([1, -1, 1, -1, 1, -1, 1]))
    np.testing.assert_array_equal(np.asarray(A.wrap(kuka, inside)), np.asarray(inside))
    # limits overrides the MJCF ranges of joints 2..; joint 1 keeps its own
    b = A.load("kuka_lwr", limits=1.0)
    assert b.upper == (pytest.approx(lim[0]),) + (1.0,) * 6
    # an unlimited joint in a 7-DoF MJCF is continuous (wrapped)
    src = A._read_source("kuka_lwr").replace('<joint name="joint7" class="j1357"/>',
                                             '<joint name="joint7" class="j1357" limited="false"/>')
    assert src != A._read_source("kuka_lwr")
    p = tmp_path / "kuka_free7.xml"
    p.write_text(src)
    c = A.load(p)
    assert c.wraps == (False,) * 6 + (True,)
    w = np.asarray(A.wrap(c, jnp.asarray(q)))
    np.testing.assert_allclose(w[6], 10.0 - 4 * math.pi, atol=1e-12)


def _traced_kinematics():
    """The arm as a traced argument (not compiled in): one program for every
    arm of one structure, whatever its tool offset or link lengths."""
    return jax.jit(lambda arm, qs: jax.lax.map(lambda q: A.kinematics(arm, q), qs))


@pytest.mark.slow
def test_tool_offset_and_link_lengths_move_the_site(kuka, kuka_eval):
    long_tool = A.load("kuka_lwr", tool_offset=0.25)
    assert long_tool != kuka and hash(long_tool) != hash(kuka)
    assert A.load("kuka_lwr", tool_offset=0.10) == kuka  # the MJCF's own offset
    assert A.load("kuka_lwr", tool_offset=(0.0, 0.0, 0.25)) == long_tool  # the same geometry
    assert A.reach_radius(long_tool) == pytest.approx(KUKA_D.sum() + 0.25, abs=1e-12)
    longer_links = A.load("kuka_lwr", link_lengths={"link4": 0.45, "flange": 0.1})
    assert A.reach_radius(longer_links) == pytest.approx(KUKA_D.sum() + 0.072 + TOOL, abs=1e-12)
    q = kuka_eval["q"]
    run = _traced_kinematics()
    cases = [(kuka, {}), (long_tool, {"tool": 0.25}),
             (longer_links, {"d": KUKA_D + [0, 0, 0.05, 0, 0, 0, 0.022]}),
             (A.select(True, long_tool, kuka), {"tool": 0.25}),
             (A.select(False, long_tool, kuka), {})]
    for c, (arm, kw) in enumerate(cases):
        k = run(arm, jnp.asarray(q))
        for i in range(len(q)):
            p, R = dh_chain(q[i], **kw)
            np.testing.assert_allclose(np.asarray(k.pos[i]), p, rtol=0, atol=1e-12)
            np.testing.assert_allclose(np.asarray(k.rot[i]), R, rtol=0, atol=1e-12)
        if c == 2:
            assert run._cache_size() == 1  # one compile for the three loaded arms
    # the traced arm gives what the compiled-in arm gives
    k = run(kuka, jnp.asarray(q))
    np.testing.assert_allclose(np.asarray(k.jac_pos), kuka_eval["k"].jac_pos[:len(q)], atol=1e-14)
    np.testing.assert_allclose(np.asarray(k.jac_rot), kuka_eval["k"].jac_rot[:len(q)], atol=1e-14)
    # the tool moves along the flange z: p(0.25) - p(0.10) = 0.15 * R[:, 2]
    kb = run(long_tool, jnp.asarray(q))
    np.testing.assert_allclose(np.asarray(kb.pos) - kuka_eval["k"].pos[:len(q)],
                               0.15 * kuka_eval["k"].rot[:len(q), :, 2], atol=1e-12)


def test_select_needs_arms_of_one_structure(kuka):
    with pytest.raises(ValueError, match="select"):
        A.select(True, kuka, A.load("planar3"))


@pytest.mark.slow
def test_measure_pose_noise(kuka, ref_R):
    from scipy.spatial.transform import Rotation
    q = jnp.asarray([0.3, 0.5, -0.2, -1.0, 0.4, 0.7, -0.3])
    p, R = dh_chain(np.asarray(q))
    n = 4000
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    keys = keys.at[1].set(keys[0])
    sp, sr = 0.002, 0.01
    m = np.asarray(jax.vmap(A.measure_pose, (None, None, 0, None, None, None, None))(
        kuka, q, keys, sp, sr, ref_R, ROT_SCALE))
    assert m.shape == (n, 6)
    np.testing.assert_allclose(m.mean(0)[:3], p, atol=4 * sp / math.sqrt(n))
    np.testing.assert_allclose(m[:, :3].std(0), sp, rtol=0.05)
    np.testing.assert_array_equal(m[0], m[1])  # same key, same draw
    # orientation noise: the measured orientation is exp(sigma_r n) R, n ~ N(0, I3)
    Rm = np.stack([ref_R @ Rotation.from_rotvec(v / ROT_SCALE).as_matrix() for v in m[:, 3:]])
    turn = Rotation.from_matrix(Rm @ R.T).as_rotvec()
    np.testing.assert_allclose(turn.mean(0), 0.0, atol=4 * sr / math.sqrt(n))
    np.testing.assert_allclose(turn.std(0), sr, rtol=0.05)
    assert abs(np.corrcoef(np.c_[m[:, :3], turn].T)[0, 3]) < 4 / math.sqrt(n)  # independent
    # the pose error of a measurement: position and angle, each its own scale
    dp, ang = jax.vmap(A.pose_error, (0, None, None))(jnp.asarray(m), jnp.asarray(dh_pose(np.asarray(q), ref_R, ROT_SCALE)), ROT_SCALE)
    np.testing.assert_allclose(np.asarray(dp), np.linalg.norm(m[:, :3] - p, axis=1), atol=1e-15)
    np.testing.assert_allclose(np.asarray(ang), np.linalg.norm(turn, axis=1), atol=1e-12)
    np.testing.assert_allclose(np.mean(np.asarray(ang)), sr * math.sqrt(8 / math.pi), rtol=0.05)


def test_pose_error_closed_form(ref_R):
    from scipy.spatial.transform import Rotation
    s = 0.5
    Ra = Rotation.from_rotvec([0.2, 0.1, -0.4]).as_matrix()
    turn = Rotation.from_rotvec([0.0, 2.9, 0.0]).as_matrix()  # a large turn: angle 2.9, not |r_a - r_b|
    Rb = turn @ Ra
    xa = np.r_[0.1, 0.2, 0.3, s * Rotation.from_matrix(ref_R.T @ Ra).as_rotvec()]
    xb = np.r_[0.13, 0.24, 0.3, s * Rotation.from_matrix(ref_R.T @ Rb).as_rotvec()]
    dp, ang = A.pose_error(jnp.asarray(xa), jnp.asarray(xb), s)
    assert float(dp) == pytest.approx(0.05, abs=1e-15)
    assert float(ang) == pytest.approx(2.9, abs=1e-12)
    np.testing.assert_allclose(np.asarray(A.orientation_of(jnp.asarray(xb), ref_R, s)), Rb, atol=1e-14)


def test_kuka_bad_inputs_raise_naming_the_value(kuka, tmp_path):
    with pytest.raises(ValueError, match=r"shape \(7,\).*\(3,\)"):
        A.position(kuka, jnp.zeros(3))
    with pytest.raises(ValueError, match="ref_R"):
        A.pose(kuka, jnp.zeros(7), jnp.eye(4), 0.1)
    with pytest.raises(ValueError, match="rot_scale"):
        A.pose(kuka, jnp.zeros(7), jnp.eye(3), jnp.ones(2))
    for bad in (float("nan"), "0.1", (0.1, 0.2), True):
        with pytest.raises(ValueError, match="tool_offset"):
            A.load("kuka_lwr", tool_offset=bad)
    with pytest.raises(ValueError, match="'link9'"):
        A.load("kuka_lwr", link_lengths={"link9": 0.4})
    with pytest.raises(ValueError, match="link_lengths.*'link4'.*-0.4"):
        A.load("kuka_lwr", link_lengths={"link4": -0.4})
    with pytest.raises(ValueError, match="'link3'.*zero offset"):
        A.load("kuka_lwr", link_lengths={"link3": 0.1})  # link3 sits at its parent's origin
    camera = tmp_path / "kuka_camera.xml"
    camera.write_text(A._read_source("kuka_lwr").replace('name="tool"', 'name="camera"'))
    with pytest.raises(ValueError, match="'tip' or 'tool'"):
        A.load(camera)
    assert A.load(camera, tip_site="camera").tip_site == "camera"
    with pytest.raises(ValueError, match="pose 6-vectors"):
        A.pose_error(jnp.zeros(3), jnp.zeros(6), 0.1)


def test_importing_arm_drops_only_the_missing_warp_lines():
    """`from jlearn import arm` prints nothing of MJX's "no Warp installed" lines; another
    Warp failure would still show."""
    lines = ("Failed to import warp: No module named 'warp'\n"
             "Failed to import mujoco_warp: No module named 'warp'\n"
             "Failed to import warp: CUDA driver error\n")
    kept = [ln for ln in lines.splitlines(True) if not A._NO_WARP.fullmatch(ln.strip())]
    assert kept == ["Failed to import warp: CUDA driver error\n"]
    root = os.path.dirname(os.path.dirname(os.path.abspath(A.__file__)))
    r = subprocess.run([sys.executable, "-c", "from jlearn import arm; print('imported')"],
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": root})
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout == "imported\n" and "Failed to import" not in r.stderr
