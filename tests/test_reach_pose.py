"""jlearn.reach_pose: the pose protocol's draws, accounting, hardware change and oracle.

References: the arm's own kinematics (jlearn.worlds.arm, itself tested against a DH chain), a
tool offset moved by hand along the flange axis, the movement accounting of the planar
protocol (one movement per probe, trial or initial guess; every movement one learner
update). Configs are tiny (4 targets); the 7-DoF programs still take a minute or more to
compile on 2 cores, so everything that compiles the arm is in the slow suite (the runs share
one compiled config); the default suite checks the config errors.
"""


import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jlearn import reach_pose as rp
from jlearn import runner
from jlearn.protocols import pose as pose_task
from jlearn.protocols.reach import Reach
from jlearn.runner import runs as run_mod
from jlearn.worlds import arm as A

TINY = dict(cluster_angles=(-35.0, 35.0), n_per_cluster=2, max_moves=30, n_init=10,
            oracle_iterations=20, lwpr=dict(max_rfs=32))
CHANGE = dict(change_at=2, change="tool", change_value=0.2)


@pytest.mark.parametrize("field, value, match", [
    ("method", "fancy", "PoseConfig.method='fancy'"),
    ("jacobian", "exact", "PoseConfig.jacobian='exact'"),
    ("tol", 0.0, "PoseConfig.tol=0.0"),
    ("tol_angle", float("nan"), "PoseConfig.tol_angle=nan"),
    ("rot_scale", -1.0, "PoseConfig.rot_scale=-1.0"),
    ("max_moves", 0, "PoseConfig.max_moves=0"),
    ("init_center", (0.0, 0.1), "PoseConfig.init_center"),
    ("change", "elbow", "PoseConfig.change='elbow'"),
    ("change_at", 3, "PoseConfig.change_at=3"),  # a change_at without a change
    ("cluster_angles", (), "PoseConfig.cluster_angles"),
])
def test_config_errors_name_the_bad_value(field, value, match):
    with pytest.raises(ValueError, match=match.replace("(", r"\(").replace("[", r"\[")):
        rp.PoseConfig(**{**TINY, field: value})


def test_config_errors_change_beyond_the_run_and_lwpr_shape():
    with pytest.raises(ValueError, match="PoseConfig.change_at=4"):
        rp.PoseConfig(**TINY, change_at=4, change="tool")  # 4 targets: 0..3
    with pytest.raises(ValueError, match="PoseConfig.lwpr.n_in=2"):
        rp.PoseConfig(**{**TINY, "lwpr": dict(max_rfs=32, n_in=2)})
    with pytest.raises(ValueError, match="PoseConfig.change_value=-0.1"):
        rp.PoseConfig(**TINY, change_at=1, change="link4", change_value=-0.1)


def test_run_rejects_bad_sigma_before_compiling():
    cfg = rp.PoseConfig(**TINY)
    with pytest.raises(ValueError, match="sigma=-0.1"):
        rp.run(cfg, jax.random.PRNGKey(0), -0.1)
    with pytest.raises(ValueError, match="chunk=0"):
        rp.run_batch(cfg, jax.random.split(jax.random.PRNGKey(0), 2), [0.004], chunk=0)


def _mj_site(q, site="tool", tool=None):
    """Position and orientation of a site from MuJoCo's C kinematics (the reference)."""
    m = mujoco.MjModel.from_xml_path(str(A.MODELS_DIR / "kuka_lwr.xml"))
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    if tool is not None:
        m.site_pos[sid] = [0.0, 0.0, tool]
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q)
    mujoco.mj_kinematics(m, d)
    return d.site_xpos[sid].copy(), d.site_xmat[sid].reshape(3, 3).copy()


def _mj_pose(q, ref_R, rot_scale):
    p, R = _mj_site(q)
    return np.concatenate([p, rot_scale * Rotation.from_matrix(ref_R.T @ R).as_rotvec()])


@pytest.mark.slow  # compiles the vmapped 7-DoF pose (over a minute on 2 busy cores)
@pytest.mark.parametrize("singular", [False, True])
def test_targets_are_poses_of_clipped_configurations(singular):
    cfg = rp.PoseConfig(**TINY, singular=singular)
    a = cfg.arm_model()
    _, ref_R = _mj_site(cfg.init_center)
    x, q, cluster = rp.make_targets(cfg, jax.random.PRNGKey(4), jnp.asarray(ref_R))
    x, q = np.asarray(x), np.asarray(q)
    assert x.shape == (4, 6) and q.shape == (4, 7)
    np.testing.assert_array_equal(np.asarray(cluster), [0, 1, 0, 1])  # interleaved
    assert np.all(q >= np.asarray(a.lower)) and np.all(q <= np.asarray(a.upper))
    want = np.stack([_mj_pose(qq, ref_R, cfg.rot_scale) for qq in q])
    np.testing.assert_allclose(x, want, atol=1e-9)
    # rotation vectors stay away from the pi wrap of the parameterisation
    assert np.max(np.linalg.norm(x[:, 3:], axis=1)) / cfg.rot_scale < 2.8
    # joint 1 of a point is its cluster's turn within the halfwidth
    turn = np.deg2rad(np.asarray(cfg.cluster_angles))[np.asarray(cluster)]
    assert np.all(np.abs(q[:, 0] - turn) <= cfg.cluster_halfwidth + 1e-12)
    if singular:
        assert np.all(np.abs(q[:, 5]) <= cfg.singular_angle)
    else:
        assert np.all(np.abs(q[:, 5] - cfg.init_center[5]) <= cfg.cluster_jitter + cfg.cluster_halfwidth)


@pytest.mark.slow  # compiles the kinematics of two 7-DoF arms
def test_the_arm_changes_at_target_k():
    """_site: the nominal arm before change_at, the tool at change_value along the flange z
    from it on (MuJoCo's C kinematics of the edited model as the reference)."""
    cfg = rp.PoseConfig(**TINY, **CHANGE)
    q = np.asarray([0.3, 0.7, -0.2, 1.3, 0.4, 1.0, -0.5])
    before = pose_task._site(cfg, jnp.asarray(1), jnp.asarray(q))
    after = pose_task._site(cfg, jnp.asarray(2), jnp.asarray(q))
    for k, tool in ((before, 0.10), (after, 0.20)):
        p, R = _mj_site(q, tool=tool)
        np.testing.assert_allclose(np.asarray(k.pos), p, atol=1e-12)
        np.testing.assert_allclose(np.asarray(k.rot), R, atol=1e-12)
    pf, Rf = _mj_site(q, site="flange")
    np.testing.assert_allclose(np.asarray(after.pos), pf + 0.20 * Rf[:, 2], atol=1e-12)


# --------------------------------------------------------------------------- runs (slow)


@pytest.fixture(scope="module")
def lm_change():
    cfg = rp.PoseConfig(method="lm", **TINY, **CHANGE)
    return cfg, rp.run(cfg, jax.random.PRNGKey(3), 0.004)


@pytest.mark.slow
def test_run_shapes_and_movement_accounting(lm_change):
    cfg, r = lm_change
    T, n = cfg.n_targets, 7
    assert r.moves.shape == (T,) and r.q_final.shape == (T, n) and r.targets.shape == (T, 6)
    assert r.moves.dtype == jnp.int32 and r.pos_error.dtype == jnp.float64
    moves, probes = np.asarray(r.moves), np.asarray(r.probes)
    reached = np.asarray(r.reached)
    assert np.all(moves >= 1) and np.all(moves <= cfg.max_moves) and np.all(probes <= moves)
    # lm: every LM iteration estimates J with 7 probes at the last accepted configuration
    # before its first trial; a target that ends reached ends on a trial
    trials = moves - probes
    done_probing = reached & (trials > 0)
    assert np.all(probes[done_probing] % n == 0)
    assert np.all(probes[done_probing] >= n)
    # reached is exactly the two measured tolerances
    ok = (np.asarray(r.pos_error) <= cfg.tol) & (np.asarray(r.ang_error) <= cfg.tol_angle)
    np.testing.assert_array_equal(ok, reached)
    assert np.all(np.asarray(r.n_updates) == 0) and np.all(np.asarray(r.n_rfs) == 0)


@pytest.mark.slow
def test_recorded_true_errors_are_of_the_arm_in_place(lm_change):
    """Targets before change_at end on the nominal arm, from change_at on on the changed one
    (the true error recomputed from the final configuration on each arm)."""
    cfg, r = lm_change
    ref_R = rp.reference_orientation(cfg)
    for t in range(cfg.n_targets):
        a = cfg.changed_arm() if t >= cfg.change_at else cfg.arm_model()
        x = A.pose(a, jnp.asarray(r.q_final[t]), ref_R, cfg.rot_scale)
        dp, _ = A.pose_error(x, jnp.asarray(r.targets[t]), cfg.rot_scale)
        np.testing.assert_allclose(float(dp), float(r.true_pos_error[t]), atol=1e-12)
    # the oracle plans on the nominal arm (stopping within tolerance): after the change its
    # error on the real arm is the tool's shift, 0.10 m, give or take its own tolerance
    ope = np.asarray(r.oracle_pos_error)
    assert np.all(ope[: cfg.change_at] <= cfg.tol)
    assert np.all(np.abs(ope[cfg.change_at:] - 0.10) <= cfg.tol + 1e-9)
    assert not np.any(np.asarray(r.oracle_reached)[cfg.change_at:])


@pytest.mark.slow
def test_batch_lanes_equal_single_runs(lm_change):
    cfg, r = lm_change
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(8)])
    b = rp.run_batch(cfg, keys, [0.004, 0.0], chunk=7)
    assert b.moves.shape == (2, 2, cfg.n_targets)
    for f in ("moves", "probes", "reached", "q_final", "targets", "oracle_iters"):
        np.testing.assert_array_equal(getattr(b, f)[0, 0], np.asarray(getattr(r, f)), err_msg=f)
    np.testing.assert_allclose(b.pos_error[0, 0], np.asarray(r.pos_error), atol=1e-12)
    other = rp.run(cfg, jax.random.PRNGKey(8), 0.0)
    np.testing.assert_array_equal(b.moves[1, 1], np.asarray(other.moves))


@pytest.mark.slow
def test_learning_run_trains_on_every_movement():
    cfg = rp.PoseConfig(method="integrated", **TINY)
    r = rp.run(cfg, jax.random.PRNGKey(1), 0.004)
    moves = np.asarray(r.moves)
    np.testing.assert_array_equal(np.asarray(r.n_updates), cfg.n_init + np.cumsum(moves))
    assert np.all(np.asarray(r.n_rfs) > 0)
    assert np.all(np.isfinite(np.asarray(r.true_pos_error)))


@pytest.mark.slow
def test_naive_and_integrated_share_one_program_that_runs_each_variant():
    """Looped pose runs of naive and integrated go through one compiled program (the
    variant traced): the second compiles nothing, and each equals the run of its own
    program (the variant static) movement for movement."""
    import logging

    # max_moves of this test only: another test of the same worker must not have compiled
    # the shared program before (the first run's compile is what shows the counter works)
    cfgs = [rp.PoseConfig(method=m, **{**TINY, "max_moves": 29}) for m in ("naive", "integrated")]
    assert cfgs[0].shared_config() == cfgs[1].shared_config()
    key = jax.random.PRNGKey(4)
    messages = []

    class Catch(logging.Handler):
        def emit(self, record):
            messages.append(record.getMessage())

    h = Catch(level=logging.WARNING)
    logging.getLogger("jax").addHandler(h)
    try:
        runs = []
        for c in cfgs:
            messages.clear()
            with jax.log_compiles(True):
                runs.append(rp.run(c, key, 0.004))
            compiled = any("_run_jit" in m for m in messages)
            assert compiled == (c is cfgs[0]), (c.method, messages)
    finally:
        logging.getLogger("jax").removeHandler(h)
    for c, shared in zip(cfgs, runs):
        with c.precision_scope():
            own = run_mod._run_jit(Reach(c, runner.execution("loop")), key, 0.004)
        np.testing.assert_array_equal(np.asarray(shared.moves), np.asarray(own.moves))


@pytest.mark.slow
def test_oracle_reaches_near_singular_targets():
    """DLS with the true Jacobian reaches desired poses with joints 5 and 7 near parallel."""
    cfg = rp.PoseConfig(**{**TINY, "oracle_iterations": 60}, singular=True)
    ref_R = rp.reference_orientation(cfg)
    x, q, _ = rp.make_targets(cfg, jax.random.PRNGKey(2), ref_R)
    q_start = jnp.asarray(cfg.init_center)
    iters, reached, pe, ae = jax.jit(rp.oracle, static_argnums=0)(cfg, x, q_start, ref_R)
    assert np.all(np.abs(np.asarray(q)[:, 5]) <= cfg.singular_angle)
    assert np.all(np.asarray(reached)), (pe, ae)
    assert np.all(np.asarray(iters) < cfg.oracle_iterations)
    assert np.all(np.asarray(pe) <= cfg.tol) and np.all(np.asarray(ae) <= cfg.tol_angle)
