"""The pose experiment on a user's MJCF arm (tests/data/arm6.xml: 6 hinge joints, other link
lengths and axes than the packaged arms, its site "pen"): the values PoseConfig derives from
the arm against hand computations from the file, overrides, clear errors, a run of it, and
the command line."""

import math
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn import app
from jlearn import reach_pose as rp
from jlearn.protocols import pose as pose_task
from jlearn.worlds import arm as arm_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM6 = os.path.join(ROOT, "tests", "data", "arm6.xml")
# arm6.xml by hand: links 0.25 + 0.18 + 0.22 + 0.12 + 0.08 (joints 5 and 6 share an anchor);
# kuka_lwr: d1 + d3 + d5 + d7 + tool = 0.31 + 0.40 + 0.39 + 0.078 + 0.10
SCALE = 0.85 / 1.278
HOME = (0.2, 0.6, -0.9, 0.3, 0.4, 0.5)
RANGES = ((-2.0, 2.0), (-1.8, 1.8), (-2.2, 2.2), (-2.5, 2.5), (-2.5, 2.5), (-2.0, 2.0))


def _variant(tmp_path, name, edit):
    """arm6.xml with the text edit(src) in tmp_path/name."""
    with open(ARM6) as f:
        src = edit(f.read())
    p = tmp_path / name
    p.write_text(src)
    return str(p)


def test_values_derived_from_the_arm():
    cfg = rp.PoseConfig(arm=ARM6, tip_site="pen")
    a = cfg.arm_model()
    assert (a.n_joints, a.tip_site) == (6, "pen")
    assert tuple(zip(a.lower, a.upper)) == RANGES  # the joint ranges of the MJCF
    assert cfg.init_center == HOME  # its home keyframe
    assert cfg.workspace_scale() == pytest.approx(SCALE, rel=1e-12)
    assert cfg.tol == pytest.approx(0.025 * SCALE, rel=1e-12)
    assert cfg.rot_scale == pytest.approx(0.5 * SCALE, rel=1e-12)
    assert cfg.oracle_damping == pytest.approx(0.05 * SCALE, rel=1e-12)
    np.testing.assert_allclose(cfg.noise_levels(), np.asarray([0.0007, 0.004, 0.008]) * SCALE,
                               rtol=1e-12)
    assert cfg.cluster_angles == (-90.0, -35.0, 35.0, 90.0)  # joint 1's range has room
    assert set(cfg.derived()) == {"init_center", "tol", "rot_scale", "oracle_damping",
                                  "cluster_angles"}
    assert cfg.lwpr.n_in == 6 and cfg.lwpr.n_out == 6


def test_kuka_derives_the_study_values_exactly():
    cfg = rp.PoseConfig()
    assert cfg.init_center == (0.0, 0.7, 0.0, 1.3, 0.0, 1.0, 0.0)
    assert (cfg.tol, cfg.rot_scale, cfg.oracle_damping) == (0.025, 0.5, 0.05)
    assert cfg.cluster_angles == (-90.0, -35.0, 35.0, 90.0)
    assert cfg.noise_levels() == (0.0007, 0.004, 0.008)


def test_without_a_keyframe_the_middle_of_the_ranges_and_clusters_fit_joint_1(tmp_path):
    path = _variant(tmp_path, "arm6_nokey.xml", lambda s: re.sub(
        r"<keyframe>.*</keyframe>", "", s.replace('range="-2.0 2.0"/>\n      <geom fromto="0 0 0 0 0 0.25"',
                                                   'range="-0.6 1.0"/>\n      <geom fromto="0 0 0 0 0 0.25"'),
        flags=re.S))
    cfg = rp.PoseConfig(arm=path, tip_site="pen")
    assert cfg.init_center == (0.2, 0.0, 0.0, 0.0, 0.0, 0.0)  # joint 1 in (-0.6, 1.0)
    room = 0.8 - cfg.cluster_halfwidth  # joint 1 from 0.2 to its nearer limit, less a point's spread
    want = tuple(v * room / math.radians(90.0) for v in (-90.0, -35.0, 35.0, 90.0))
    np.testing.assert_allclose(cfg.cluster_angles, want, rtol=1e-12)
    with cfg.precision_scope():
        _, q, _ = rp.make_targets(cfg, jax.random.PRNGKey(0), rp.reference_orientation(cfg))
    j1 = np.asarray(q)[:, 0]
    assert not np.any((j1 == -0.6) | (j1 == 1.0))  # no target clipped to joint 1's limits
    assert len(np.unique(np.round(j1[:4], 1))) == 4  # four distinct clusters


def test_derived_values_are_overridable():
    cfg = rp.PoseConfig(arm=ARM6, tip_site="pen", tol=0.01, init_center=(0.0,) * 6,
                        cluster_angles=(-20.0, 20.0))
    assert (cfg.tol, cfg.init_center, cfg.cluster_angles) == (0.01, (0.0,) * 6, (-20.0, 20.0))
    assert set(cfg.derived()) == {"rot_scale", "oracle_damping"}


def test_bad_arms_name_the_value(tmp_path):
    with pytest.raises(ValueError, match=r"PoseConfig.arm=.*tip_site='nib'.*no site named 'nib'"):
        rp.PoseConfig(arm=ARM6, tip_site="nib")
    slide = _variant(tmp_path, "arm6_slide.xml", lambda s: s.replace(
        '<joint name="j4" axis="0 0 1"', '<joint name="j4" type="slide" axis="0 0 1"'))
    with pytest.raises(ValueError, match="joint 'j4' is .*SLIDE, only hinge joints"):
        rp.PoseConfig(arm=slide, tip_site="pen")
    five = _variant(tmp_path, "arm6_five.xml", lambda s: s.replace(
        '<joint name="j6" axis="1 0 0" range="-2.0 2.0"/>', '').replace(
        'qpos="0.2 0.6 -0.9 0.3 0.4 0.5"', 'qpos="0.2 0.6 -0.9 0.3 0.4"'))
    with pytest.raises(ValueError, match="PoseConfig.arm=.*has 5 joints"):
        rp.PoseConfig(arm=five, tip_site="pen")


def test_app_prints_each_derived_value_with_its_key(capsys):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=app.CONFIG_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["experiment=reach_pose", f"arm.name={ARM6}",
                                           "arm.tip_site=pen", "experiment.tol=0.02"])
    pcfg = app.experiment_config(cfg)
    app.derive_pose_values(cfg, pcfg)
    np.testing.assert_allclose(list(cfg.noise.levels), pcfg.noise_levels())
    out = capsys.readouterr()
    text = out.out + out.err
    for key in ("experiment.init_center=[0.2, 0.6, -0.9, 0.3, 0.4, 0.5]", "experiment.rot_scale=",
                "experiment.oracle_damping=", "experiment.cluster_angles=", "noise.levels=[0.0004656"):
        assert key in text, text
    assert "experiment.tol=" not in text  # given, not derived
    assert pcfg.tol == 0.02


def test_a_run_of_the_user_arm():
    """lm on arm6 (no learner, one small program): per-target accounting, the desired poses
    are the arm's poses of their configurations, which lie in the joint ranges, and the
    oracle with the true Jacobian reaches them."""
    cfg = rp.PoseConfig(method="lm", arm=ARM6, tip_site="pen", cluster_angles=(-35.0, 35.0),
                        n_per_cluster=1, max_moves=20, n_init=4, oracle_iterations=30)
    r = rp.run(cfg, jax.random.PRNGKey(0), cfg.noise_levels()[1])
    n = 6
    moves, probes = np.asarray(r.moves), np.asarray(r.probes)
    assert np.all(moves <= cfg.max_moves) and np.all(probes % n == 0)
    assert np.all(probes <= moves) and np.all(moves - probes >= 1)  # probes and trials
    lo, hi = np.asarray(RANGES).T
    q_t = np.asarray(r.q_targets)
    assert np.all((q_t >= lo) & (q_t <= hi))
    with cfg.precision_scope():
        ref = rp.reference_orientation(cfg)
        poses = jax.vmap(lambda q: arm_lib.pose(cfg.arm_model(), q, ref, cfg.rot_scale))(jnp.asarray(q_t))
    np.testing.assert_allclose(np.asarray(r.targets), np.asarray(poses), atol=1e-12)
    assert bool(np.all(np.asarray(r.oracle_reached)))
    assert pose_task.N_IN == np.asarray(r.targets).shape[-1]


@pytest.mark.slow  # a jlearn process that compiles the arm's programs: minutes on 2 cores
def test_the_command_line_runs_a_user_arm(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    r = subprocess.run(
        [sys.executable, "-m", "jlearn", "experiment=reach_pose", f"arm.name={ARM6}",
         "arm.tip_site=pen", "method=lm", "experiment.runs=2", "experiment.n_per_cluster=1",
         "experiment.cluster_angles=[-35,35]", "experiment.max_moves=15", "experiment.n_init=4",
         "experiment.oracle_iterations=10", "report.enabled=false", f"out={tmp_path}"],
        capture_output=True, text=True, timeout=1800, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "derived" in r.stdout + r.stderr and "experiment.init_center=" in r.stdout + r.stderr
    assert list(tmp_path.rglob("results.npz"))
