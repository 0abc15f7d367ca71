"""The scenario over drawn worlds (world="random") and through the learner interface.

A small configuration (3 x 3-tile worlds at 40 px per metre, a 64 x 64 camera and Gist,
PCA 8, phases of a fraction of a lap) keeps the compiles and frames few. The drawn worlds
run vmapped over the stacked worlds; a seed's world and its results must not depend on
the batch it runs in: seed 1 alone equals lane 1 of seeds 0-2 (its world exactly, its
decisions exactly, its floats to rounding: the compiled program differs with the batch).
"""

import dataclasses
import math

import jax
import numpy as np
import pytest

from jlearn.learners import learner, lwpr, mlp
from jlearn.protocols import drive as scenario
from jlearn.protocols.drive import DriveConfig, Phase
from jlearn.report.drive import metrics
from jlearn.worlds import gist
from jlearn.worlds.drive import camera, worlds
from jlearn.worlds.drive.operator import AUTONOMOUS as A
from jlearn.worlds.drive.operator import MANUAL as M

RANGES = worlds.WorldRanges(world="random", max_grid=3, tiles=(8, 9), corners=(4, 6),
                            straight_tiles=(0, 1), lane_width=(0.45, 0.5), px_per_m=40.0,
                            margin=1.0)
SMALL_VIEW = dict(camera=camera.CameraConfig(size=64),
                  gist=gist.GistConfig(image_size=64, pad=16, channel_sigma=6.0))
PHASES = (Phase("cw", laps=0.25, demo_corners=1),
          Phase("markers", laps=0.1, direction="ccw", learn=False, markers="b"),
          Phase("road", laps=0.1, learn=False, layout="notch"))
CFG = DriveConfig(layout="small", pca_dim=8, px_per_m=40.0, pca_laps=0.3, chunk=30,
                  lwpr=dataclasses.replace(scenario.drive_lwpr(8), max_proj=4), world=RANGES,
                  phases=PHASES, **SMALL_VIEW)
KEY = jax.random.PRNGKey(5)


@pytest.fixture(scope="module")
def runs():
    with jax.enable_x64(False):
        three = scenario.run_experiment(CFG, seeds=3, key=KEY, log=None)
        one = scenario.run_experiment(CFG, seeds=1, key=KEY, log=None, first_seed=1)
    return three, one


@pytest.mark.slow
def test_seed_is_the_same_at_any_batch_size(runs):
    three, one = runs
    assert one["seed_ids"] == [1] and three["seed_ids"] == [0, 1, 2]
    assert one["world_facts"][0] == three["world_facts"][1]
    for ph in CFG.phases:
        for k in ("mode", "corners", "released"):
            np.testing.assert_array_equal(one["records"][ph.name][k][0],
                                          three["records"][ph.name][k][1], err_msg=f"{ph.name}/{k}")
        for k in ("x", "y", "cross_track", "u_teacher", "u_pred"):
            np.testing.assert_allclose(one["records"][ph.name][k][0],
                                       three["records"][ph.name][k][1], rtol=0, atol=2e-3,
                                       err_msg=f"{ph.name}/{k}")
    rows3 = {(r["phase"], r["seed"]): r for r in three["rows"]}
    for r in one["rows"]:
        assert r["seed"] == 1
        ref = rows3[(r["phase"], 1)]
        for k, _ in metrics.COLUMNS[2:]:
            a, b = float(r[k]), float(ref[k])
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b, rel=1e-3, abs=1e-4), \
                (r["phase"], k)


@pytest.mark.slow
def test_each_seed_drives_its_own_drawn_world(runs):
    three, _ = runs
    facts = three["world_facts"]
    # each lane drives on its seed's track (the teacher's frames stay in its lane) and
    # the lane widths are the drawn ones
    for i, f in enumerate(facts):
        assert f["seed"] == i
        spec = worlds.draw(RANGES, i)
        assert f["tiles"] == len(spec.layout.tiles) and f["lane_width"] == spec.layout.lane_width
        assert three["lane_widths"]["cw"][i] == pytest.approx(spec.layout.lane_width)
        assert three["lane_widths"]["road"][i] == pytest.approx(
            worlds.changed(spec, RANGES, "road").layout.lane_width)
        cw = three["records"]["cw"]
        manual = cw["mode"][i] == M
        assert manual[:30].all()
        assert np.abs(cw["cross_track"][i][manual]).max() < f["lane_width"] / 2
    # the seeds' worlds differ (not one world shared)
    x = three["records"]["cw"]["x"]
    assert not np.allclose(x[0], x[1]) and not np.allclose(x[1], x[2])
    frames = scenario.phase_frames(CFG)
    assert frames == {k: v["mode"].shape[1] for k, v in three["records"].items()}


@pytest.mark.slow
def test_demonstration_then_release_and_claims(runs):
    three, _ = runs
    cw = three["records"]["cw"]
    for i in range(3):
        r = metrics.release_index(cw["released"][i])
        assert np.all(cw["mode"][i, :r] != A)
        assert np.all(cw["trained"][i] == (cw["mode"][i] != A))
    assert not three["records"]["road"]["trained"].any()
    keys = [c["key"] for c in three["claims"]]
    assert keys == ["cw", "markers", "road", "road_cut"]  # no ccw phase; road_cut against cw
    for c in three["claims"]:
        assert c["n"] == 3 and 0.0 <= c["rate"] <= 1.0


def test_bad_world_config_raises_before_running():
    with pytest.raises(ValueError, match="world"):
        worlds.WorldRanges(world="moon")
    with pytest.raises(ValueError, match="look"):
        DriveConfig(world=RANGES, phases=(Phase("p", laps=1.0, look="outdoor"),))
    with pytest.raises(ValueError, match="one of them"):
        DriveConfig(world=RANGES, phases=(Phase("p", laps=1.0, layout="notch", markers="b"),))
    with pytest.raises(ValueError, match="learner"):
        DriveConfig(learner="gp")
    with pytest.raises(ValueError, match="seeds"):
        scenario.run_scenario(CFG, seeds=0)
    with pytest.raises(ValueError, match="first_seed"):
        scenario.run_scenario(CFG, seeds=1, first_seed=-1)


def test_mlp_config_is_sized_and_scaled_from_the_data():
    d = DriveConfig(pca_dim=16, learner="mlp")
    assert (d.mlp.n_in, d.mlp.n_out) == (16, 1) and d.learner == "mlp"
    lcfg = dataclasses.replace(d.lwpr, norm_in=3.0, init_D=400.0)
    lc = scenario.learner_config(d, lcfg)
    assert isinstance(lc, mlp.MLPConfig) and lc.norm_in == 3.0
    assert lc.radius == pytest.approx(0.05)  # the width of a fresh RF of init_D 400
    ll = scenario.learner_config(DriveConfig(), lcfg)
    assert isinstance(ll, learner.LWPRLearner) and ll.config == lcfg
    assert ll.cutoff == DriveConfig().pred_cutoff


def test_lwpr_execution_fused_where_the_kernel_takes_the_model(capsys):
    """The driving LWPR learns through the fused kernel (PCA 32 on a CPU), through lwpr's
    XLA path with fused=False, and where the backend's kernel does not take the model
    (the chapter's 256 inputs)."""
    d = DriveConfig()
    lcfg = dataclasses.replace(d.lwpr, norm_in=3.0, init_D=400.0)
    fused = scenario.learner_config(d, lcfg)
    if jax.default_backend() == "cpu":
        assert fused.execution == scenario.LWPR_EXECUTION and fused.execution.fused
    assert scenario.learner_config(d, lcfg, fused=False).execution == scenario.XLA_EXECUTION
    c = DriveConfig.chapter()
    wide = scenario.learner_config(c, dataclasses.replace(c.lwpr, norm_in=3.0, init_D=400.0))
    learner._say.cache_clear()
    capsys.readouterr()
    state = learner.init(wide, jax.random.PRNGKey(0))
    err = capsys.readouterr().err.strip().splitlines()
    assert isinstance(state, lwpr.LWPRState)  # lwpr's XLA path
    assert len(err) == 1 and "XLA path" in err[0] and "n_in=256" in err[0], err
    with pytest.raises(ValueError, match="fused"):
        scenario.learner_config(d, lcfg, fused=1)
    with pytest.raises(ValueError, match="fused"):
        scenario.run_scenario(CFG, fused="xla")


@pytest.mark.slow
def test_seeds_in_lockstep_equal_seeds_in_loops_with_the_fused_kernel():
    """Two drawn worlds, LWPR through the fused kernel: the seeds vmapped (lanes="vmap",
    one kernel call for both models) make the decisions of the seeds each in its own loop,
    their floats equal to rounding."""
    with jax.enable_x64(False):
        loop = scenario.run_scenario(CFG, key=KEY, seeds=2, lanes="loop")
        vm = scenario.run_scenario(CFG, key=KEY, seeds=2, lanes="vmap")
    for ph in CFG.phases:
        a, b = vm["phases"][ph.name], loop["phases"][ph.name]
        for k in ("mode", "trained", "n_rfs"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{ph.name}/{k}")
        for k in ("x", "y", "u_pred"):
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=2e-3, err_msg=f"{ph.name}/{k}")
    assert loop["phases"]["cw"]["trained"].any()


@pytest.mark.slow
def test_the_scenario_runs_with_the_network_learner():
    """learner="mlp" on the chapter world: the network trains on manual frames only, its
    window holds exactly the trained frames, and it predicts once trained."""
    cfg = DriveConfig(layout="small", pca_dim=8, px_per_m=40.0, pca_laps=0.3, chunk=30,
                      learner="mlp", mlp=mlp.MLPConfig(n_in=8, hidden=(16,), window=256,
                                                       ensemble=2, batch=8, steps_per_sample=1),
                      phases=(Phase("cw", laps=0.4, demo_corners=1),
                              Phase("alone", laps=0.1, learn=False)), **SMALL_VIEW)
    with jax.enable_x64(False):
        res = scenario.run_scenario(cfg, key=KEY)
    cw, alone = res["phases"]["cw"], res["phases"]["alone"]
    assert isinstance(res["learner_cfg"], mlp.MLPConfig)
    np.testing.assert_array_equal(cw["trained"][0], cw["mode"][0] != A)
    n_trained = int(cw["trained"].sum())
    assert n_trained > 0 and int(cw["n_rfs"][0, -1]) == min(n_trained, 256)
    assert int(learner.size(res["learner_cfg"], res["learner_state"])) == min(n_trained, 256)
    assert not alone["trained"].any()
    assert np.all(np.isfinite(alone["u_pred"])) and np.any(alone["u_pred"] != 0)
