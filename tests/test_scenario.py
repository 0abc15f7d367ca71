"""The driving scenario: operator state machine, metrics, corner counting,
configuration checks, and the online loop end to end on a small track.

The end-to-end run (module fixture, float32 like the experiment) is the
scenario's own code path on the 3 x 3 m "small" layout with PCA to 32
dimensions: teacher laps -> frozen PCA -> demonstration of six corners ->
release -> one lap with learning off, which must need no intervention.
"""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.distance import pdist

from jlearn.learners.lwpr import fused
from jlearn.protocols import drive as scenario
from jlearn.protocols.drive import DriveConfig, Phase
from jlearn.report.drive import metrics
from jlearn.worlds import gist
from jlearn.worlds.drive import operator, track
from jlearn.worlds.drive.operator import AUTONOMOUS as A
from jlearn.worlds.drive.operator import CORRECTION as C
from jlearn.worlds.drive.operator import MANUAL as M

# --------------------------------------------------------------------------
# Operator
# --------------------------------------------------------------------------


def _run_operator(cfg, ct, demo_done, ready, dt=1.0, half=0.25, released=False):
    st = operator.init(released)
    modes, counts = [], []
    step = jax.jit(lambda s, c, d, r: operator.step(cfg, s, cross_track=c, half_lane=half,
                                                     dt=dt, demo_done=d, is_ready=r))
    for c, d, r in zip(ct, demo_done, ready):
        st = step(st, c, d, r)
        modes.append(int(st.mode))
        counts.append(int(st.interventions))
    return modes, counts


def _ref_operator(ct, demo_done, ready, thr, n_corr, released=False):
    """Plain-Python operator: counts the frames spent in a correction."""
    mode = A if released else M
    spent, count, modes = 0, 0, []
    for c, d, r in zip(ct, demo_done, ready):
        if not released:
            if d and r:
                released, mode = True, A
            else:
                mode = M
        if released:
            if mode == A and abs(c) > thr:
                mode, spent, count = C, 1, count + 1
            elif mode == C:
                if spent >= n_corr and abs(c) <= thr:
                    mode = A
                else:
                    spent += 1
        modes.append(mode)
    return modes, count


def test_operator_hand_checked_sequence():
    cfg = operator.OperatorConfig(takeover_frac=0.6, correction_s=3.0)
    thr_out = 0.2  # > 0.6 * 0.25 = 0.15
    ct = [0, 0, 0, 0, 0, thr_out, 0, 0, 0, 0, thr_out, thr_out, thr_out, thr_out, 0, 0]
    demo = [0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]
    ready = [1, 1, 0, 1, 1, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1, 1]
    modes, counts = _run_operator(cfg, ct, demo, ready)
    # frame 2: demo over but not ready -> manual; 3: released; 5: out -> correction
    # for 3 frames (5, 6, 7), back at 8 (readiness gates only the release); 10: out
    # again, 3 frames, then still out at
    # 13 -> the correction goes on; in lane at 14 -> autonomous.
    assert modes == [M, M, M, A, A, C, C, C, A, A, C, C, C, C, A, A]
    assert counts[-1] == 2 and counts[5] == 1 and counts[4] == 0


def test_operator_matches_reference_on_random_streams():
    rng = np.random.default_rng(3)
    cfg = operator.OperatorConfig(takeover_frac=0.6, correction_s=0.1)
    dt = 1 / 30
    n_corr = operator.correction_frames(cfg, dt)
    assert n_corr == 3
    for trial in range(3):
        T = 120
        ct = rng.normal(0, 0.12, T)
        demo = np.arange(T) > 10
        ready = rng.random(T) > 0.2
        modes, counts = _run_operator(cfg, ct, demo, ready, dt=dt, released=trial == 2)
        ref, n = _ref_operator(ct, demo, ready, 0.6 * 0.25, n_corr, released=trial == 2)
        assert modes == ref
        assert counts[-1] == n
        assert n == metrics.count_interventions(modes)


def test_readiness_and_init():
    cfg = operator.OperatorConfig(w_cut=0.1, conf_max=0.5)
    assert bool(operator.ready(cfg, 0.2, 0.1))
    assert not bool(operator.ready(cfg, 0.05, 0.1))
    assert not bool(operator.ready(cfg, 0.2, 1e20))
    assert int(operator.init(True).mode) == A and int(operator.init(False).mode) == M


# --------------------------------------------------------------------------
# Metrics (hand-computed)
# --------------------------------------------------------------------------


def test_metric_functions_hand_computed():
    assert metrics.count_interventions([M, M, A, A, C, C, A, C, A]) == 2
    assert metrics.count_interventions([C, C, A], prev_mode=A) == 1
    assert metrics.count_interventions([C, C, A]) == 0
    assert metrics.autonomy_pct(2, 60.0) == pytest.approx(80.0)
    assert metrics.autonomy_pct(0, 10.0) == pytest.approx(100.0)
    assert math.isnan(metrics.autonomy_pct(0, 0.0))
    prog = np.arange(26) * 0.1  # 0 .. 2.5 laps
    mode = np.full(26, A)
    mode[15] = C  # in lap [1, 2)
    assert metrics.clean_laps(prog, mode) == 1
    assert metrics.clean_laps(prog, np.full(26, A)) == 2
    assert metrics.clean_laps(prog, np.full(26, A), start=6) == 1  # from 0.6: [0.6, 1.6) only
    m, r, x = metrics.cross_track_stats([0.1, -0.2, 0.3], 0.5, select=[True, True, False])
    assert (m, r, x) == pytest.approx((0.3, math.sqrt(0.1), 0.4))
    assert metrics.steering_rms([0.1, 0.5, 0.0], [0.0, 0.2, 0.9], [1, 1, 0]) == \
        pytest.approx(math.sqrt(0.05))
    assert metrics.release_index([0, 0, 1, 1]) == 2 and metrics.release_index([0, 0]) == 2


def test_phase_metrics_hand_computed():
    rec = dict(
        mode=np.array([M, M, M, M, A, A, C, C, A, A]),
        released=np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1], bool),
        cross_track=np.array([0, 0, 0, 0, 0.05, -0.1, 0.2, 0.1, 0.0, 0.05]),
        progress=np.arange(10) * 0.25,
        corners=np.array([0, 0, 1, 1, 2, 2, 3, 3, 4, 4]),
        u_teacher=np.zeros(10), u_pred=np.full(10, 0.1),
        pred_valid=np.array([0, 0, 0, 1, 1, 1, 1, 1, 1, 1], bool),
        n_rfs=np.array([1, 2, 3, 3, 3, 3, 4, 4, 4, 4]),
    )
    row = metrics.phase_metrics(rec, dt=0.5, lane_width=0.5, name="p")
    assert row["demo_s"] == pytest.approx(2.0)
    assert row["demo_corners"] == 2
    assert row["demo_laps"] == pytest.approx(1.0)
    assert row["auto_s"] == pytest.approx(3.0)
    assert row["laps"] == pytest.approx(1.25)
    assert row["interventions"] == 1
    assert row["interventions_per_lap"] == pytest.approx(0.8)
    assert row["autonomy_pct"] == pytest.approx(100 * (1 - 6.0 / 3.0))
    assert row["clean_laps"] == 0  # [1, 2) has the correction
    assert row["corr_pct"] == pytest.approx(100 * 2 / 6)
    # autonomous frames after release: 4, 5, 8, 9 -> |ct| / 0.5 = 0.1, 0.2, 0, 0.1
    assert row["ct_mean_lw"] == pytest.approx(0.1)
    assert row["ct_rms_lw"] == pytest.approx(math.sqrt((0.01 + 0.04 + 0.01) / 4))
    assert row["ct_max_lw"] == pytest.approx(0.2)
    assert row["steer_rms"] == pytest.approx(0.1)
    assert row["n_rfs"] == 4
    md = metrics.to_markdown([row])
    assert md.count("\n") == 3 and "| p |" in md
    assert metrics.to_csv([row]).splitlines()[0].startswith("phase,seed,demo_s")


# --------------------------------------------------------------------------
# Corners and PCA facts
# --------------------------------------------------------------------------


def _bare_world(name="small"):
    trk = track.build(track.layouts[name])
    meta = track.GroundMeta(jnp.asarray(200.0), (jnp.asarray(0.0), jnp.asarray(0.0)),
                            jnp.asarray(0.0))
    return scenario.World(jnp.zeros((4, 4)), meta, trk, jnp.asarray(scenario.corner_ends(trk)))


def test_corner_ends_closed_form():
    w = _bare_world("small")  # S R S R S R S R: corners end at (k + 1) (1 + pi / 4)
    ends = np.asarray(w.corner_end)
    got = ends[~np.isnan(ends)]
    L = float(w.trk.length)
    want = np.array([(k + 1) * (1 + math.pi / 4) for k in range(4)]) % L
    np.testing.assert_allclose(np.sort(got), np.sort(want), atol=2 * L / 2048)


def test_corners_done_counts_crossings():
    w = _bare_world("chapter")
    L = float(w.trk.length)
    ends = np.asarray(w.corner_end)
    ends = ends[~np.isnan(ends)]
    f = jax.jit(lambda s0, p: scenario.corners_done(w, s0, p))
    for s0 in (0.0, 3.7, 17.9):
        ps = np.linspace(0.0, 2.3 * L, 400)
        # reference: count corner ends passed on a fine walk from s0
        fine = np.linspace(0.0, ps[-1], 200001)
        pos = s0 + fine
        crossed = np.zeros_like(fine)
        for e in ends:
            k = np.floor((pos - e) / L)  # number of times e (mod L) lies in (s0, pos]
            k0 = np.floor((s0 - e) / L)
            crossed += k - k0
        ref = np.interp(ps, fine, crossed)
        got = np.array([int(f(s0, p)) for p in ps])
        np.testing.assert_array_equal(got, np.floor(ref + 1e-9).astype(int))


def test_median_sq_dist_matches_scipy():
    Z = np.random.default_rng(0).normal(size=(101, 7))
    assert scenario.median_sq_dist(Z) == pytest.approx(np.median(pdist(Z, "sqeuclidean")))


# --------------------------------------------------------------------------
# Bad configuration
# --------------------------------------------------------------------------


@pytest.mark.parametrize("make, field", [
    (lambda: DriveConfig(pca_dim=0), "pca_dim"),
    (lambda: DriveConfig(pca_dim=4096), "pca_dim"),
    (lambda: DriveConfig(layout="moon"), "layout"),
    (lambda: DriveConfig(w_ref=1.5), "w_ref"),
    (lambda: DriveConfig(lwpr=dataclasses.replace(scenario.drive_lwpr(), max_rfs=0)), "max_rfs"),
    (lambda: DriveConfig(pca_dim=4), "max_proj"),
    (lambda: DriveConfig(lwpr="wide"), "lwpr"),
    (lambda: DriveConfig(phases=()), "phases"),
    (lambda: DriveConfig(phases=(Phase("a", 1.0), Phase("a", 2.0))), "phases"),
    (lambda: DriveConfig(chunk=0), "chunk"),
    (lambda: DriveConfig(teacher=scenario.teacher.TeacherConfig(dt=0.1)), "teacher"),
    (lambda: Phase("p", laps=0.0), "laps"),
    (lambda: Phase("p", laps=1.0, direction="up"), "direction"),
    (lambda: Phase("p", laps=1.0, demo_corners=-1), "demo_corners"),
    (lambda: Phase("p", laps=1.0, layout="moon"), "layout"),
    (lambda: Phase("p", laps=1.0, markers="z"), "markers"),
    (lambda: Phase("p", laps=1.0, place="there"), "place"),
    (lambda: operator.OperatorConfig(takeover_frac=0.0), "takeover_frac"),
    (lambda: operator.OperatorConfig(correction_s=-1.0), "correction_s"),
])
def test_bad_config_raises(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_lwpr_is_nested_and_sized_by_pca_dim():
    d = DriveConfig()
    assert d.pca_dim == 32 and (d.lwpr.n_in, d.lwpr.n_out) == (32, 1)
    c = DriveConfig.chapter()
    assert c.pca_dim == 256 and c.lwpr.n_in == 256 and c.lwpr.max_rfs == d.lwpr.max_rfs
    # n_in / n_out given otherwise are set from the task
    odd = DriveConfig(pca_dim=16, lwpr=dataclasses.replace(scenario.drive_lwpr(), n_out=3))
    assert (odd.lwpr.n_in, odd.lwpr.n_out) == (16, 1)
    assert d.lwpr == scenario.drive_lwpr() and hash(d) == hash(DriveConfig())


def test_bad_seed_count_raises():
    with pytest.raises(ValueError, match="seeds"):
        scenario.run_scenario(DriveConfig(), seeds=0)


# --------------------------------------------------------------------------
# The online loop end to end (float32, small track)
# --------------------------------------------------------------------------

# every pixel's Gist (sample_steps None), whose numbers SMALL_ROWS_LWPR holds
SMALL = DriveConfig(
    layout="small", gist=gist.GistConfig(),
    phases=(Phase("demo", laps=2.5, demo_corners=6), Phase("alone", laps=1.2, learn=False)),
)


@pytest.fixture(scope="module")
def small_run():
    """SMALL through lwpr's XLA path (fused=False), whose numbers SMALL_ROWS_LWPR holds."""
    with jax.enable_x64(False):
        res = scenario.run_scenario(SMALL, key=jax.random.PRNGKey(1), fused=False)
    return res


def test_policy_drives_a_lap_alone_after_demonstration(small_run):
    demo = {k: v[0] for k, v in small_run["phases"]["demo"].items()}
    alone = {k: v[0] for k, v in small_run["phases"]["alone"].items()}
    r = metrics.release_index(demo["released"])
    assert r < demo["mode"].size, "the system never became ready to take over"
    assert demo["corners"][r] >= 6
    assert np.all(demo["mode"][:r] == M)
    # learning off, the learnt policy alone: a whole lap, no intervention
    assert np.all(alone["mode"] == A)
    assert alone["progress"][-1] >= 1.0
    half = float(small_run["worlds"]["alone"].trk.half_width)
    assert np.max(np.abs(alone["cross_track"])) < SMALL.operator.takeover_frac * half
    row = metrics.phase_metrics(alone, dt=SMALL.dt, lane_width=2 * half)
    assert row["clean_laps"] >= 1 and row["interventions"] == 0


def test_phase_frames_and_tables_of_a_run(small_run):
    """The shapes the outside checks against, and the metric rows, from the run's records."""
    frames = scenario.phase_frames(SMALL)
    assert frames == {k: v["mode"].shape[1] for k, v in small_run["phases"].items()}
    widths = scenario.lane_widths(SMALL, small_run["worlds"])
    rows = scenario.phase_tables(SMALL, small_run["phases"], widths)
    assert [r["phase"] for r in rows] == ["demo", "alone"]
    alone = {k: v[0] for k, v in small_run["phases"]["alone"].items()}
    ref = metrics.phase_metrics(alone, dt=SMALL.dt, lane_width=widths["alone"], name="alone",
                                seed=0)
    for k in ("laps", "interventions", "ct_max_lw", "n_rfs"):
        assert rows[1][k] == ref[k], k
    means = scenario.mean_rows(rows, SMALL)
    assert means[1]["seed"] == "mean" and means[1]["laps"] == pytest.approx(rows[1]["laps"])


def test_training_only_while_manual(small_run):
    demo = small_run["phases"]["demo"]
    alone = small_run["phases"]["alone"]
    np.testing.assert_array_equal(demo["trained"], demo["mode"] != A)
    assert not alone["trained"].any()
    assert int(small_run["learner_state"].n_updates) == int(demo["trained"].sum())


# The metric rows of small_run as the scenario gave them before it called the learner
# interface (lwpr.predict / activations / update directly): learner="lwpr" on the chapter's
# world must give the same numbers. (phase, demo_s, demo_corners, interventions, clean_laps,
# ct_mean_lw, ct_max_lw, steer_rms, n_rfs)
SMALL_ROWS_LWPR = [
    ["demo", 17.3, 6, 0, 1, 0.046084439109099096, 0.08421921730041504, 0.07321483347669756, 6],
    ["alone", 0.0, 0, 0, 1, 0.04592070994846937, 0.08696813136339188, 0.06603868394932513, 6],
]


def test_learner_interface_keeps_the_lwpr_numbers(small_run):
    assert isinstance(small_run["learner_cfg"], scenario._learner.LWPRLearner)
    rows = scenario.phase_tables(SMALL, small_run["phases"],
                                 scenario.lane_widths(SMALL, small_run["worlds"]))
    keys = ("demo_s", "demo_corners", "interventions", "clean_laps", "ct_mean_lw", "ct_max_lw",
            "steer_rms", "n_rfs")
    got = [[r["phase"]] + [r[k] for k in keys] for r in rows]
    for g, want in zip(got, SMALL_ROWS_LWPR):
        assert g[0] == want[0] and g[2:5] == want[2:5] and g[-1] == want[-1], (g, want)
        # float32 means over a run: another CPU's vector code rounds them otherwise (1.3e-5
        # relative on one AMD EPYC, the counts above unchanged)
        np.testing.assert_allclose(g[1:2] + g[5:8], want[1:2] + want[5:8], rtol=1e-4, atol=0)


def test_fused_run_agrees_with_the_xla_run(small_run):
    """SMALL with LWPR through the fused kernel (the scenario's default, the C++ kernel on a
    CPU): the same decisions as through lwpr's XLA path (small_run) and the same model size,
    its predictions and path equal up to float32 rounding that the closed loop carries on
    (1e-5 here)."""
    with jax.enable_x64(False):
        res = scenario.run_scenario(SMALL, key=jax.random.PRNGKey(1))
    lc = res["learner_cfg"]
    assert lc.execution == scenario.LWPR_EXECUTION
    if jax.default_backend() == "cpu" and fused.unavailable(lc.config) is None:
        assert isinstance(res["learner_state"], fused.KState) and res["lwpr_path"] == "fused"
    assert small_run["lwpr_path"] == "xla"
    for ph in ("demo", "alone"):
        got, want = res["phases"][ph], small_run["phases"][ph]
        assert abs(metrics.release_index(got["released"][0]) -
                   metrics.release_index(want["released"][0])) <= 3, ph
        same = got["mode"] == want["mode"]
        assert same.mean() >= 0.99, ph
        assert metrics.count_interventions(got["mode"][0]) == \
            metrics.count_interventions(want["mode"][0]), ph
        np.testing.assert_array_equal(got["n_rfs"][:, -1], want["n_rfs"][:, -1])
        for k, tol in (("u_pred", 1e-3), ("x", 1e-3), ("y", 1e-3)):
            np.testing.assert_allclose(got[k][same], want[k][same], rtol=0, atol=tol,
                                       err_msg=f"{ph}: {k}")
        assert np.any(got["u_pred"] != 0)
    trained = int(res["phases"]["demo"]["trained"].sum())
    assert int(res["learner_state"].counters[4]) == trained > 0  # n_updates


def test_pca_facts(small_run):
    info = small_run["info"]
    lcfg = small_run["lwpr_cfg"]
    # a point at the median distance activates an RF with w = w_ref
    assert math.exp(-0.5 * info["init_D"] * info["d2_med"]) == pytest.approx(SMALL.w_ref)
    assert lcfg.norm_in == pytest.approx(info["norm_in"]) and lcfg.n_in == 32


def _close(a, b, what):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=2e-4, atol=2e-4,
                               err_msg=what)


@pytest.mark.slow
def test_jit_step_equals_eager_step(small_run):
    """Eager `frame` (op by op) reproduces the jitted scan's first frame of the
    demonstration (manual: every stage runs, the LWPR update too). The autonomous
    path is checked against the scan in the vmap test below."""
    per, lcfg = small_run["perception"], small_run["learner_cfg"]
    with jax.enable_x64(False):
        for name, n in (("demo", 1),):
            ph = {p.name: p for p in SMALL.phases}[name]
            world = small_run["worlds"][name]
            c = small_run["starts"][name]
            args = (jnp.asarray(ph.demo_corners, jnp.int32), jnp.asarray(ph.learn))
            for t in range(n):
                c, r = scenario.frame(SMALL, lcfg, world, per, c, *args)
                for k in r:
                    _close(r[k], small_run["phases"][name][k][0, t], f"{name} frame {t}: {k}")
    assert bool(small_run["phases"]["demo"]["trained"][0, 0])


@pytest.mark.slow
def test_vmapped_frames_equal_separate_frames(small_run):
    """One vmapped frame over two cars (the starts of both phases, with their
    own phase flags) equals each car's frame in its own jitted scan."""
    per, lcfg = small_run["perception"], small_run["learner_cfg"]
    names = ("demo", "alone")
    ph = {p.name: p for p in SMALL.phases}
    with jax.enable_x64(False):
        both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]),
                                      *(small_run["starts"][n] for n in names))
        demo = jnp.asarray([ph[n].demo_corners for n in names], jnp.int32)
        learn = jnp.asarray([ph[n].learn for n in names])
        world = small_run["worlds"]["demo"]
        f = functools.partial(scenario.frame, SMALL, lcfg)
        _, rb = jax.jit(jax.vmap(f, in_axes=(None, None, 0, 0, 0)))(world, per, both, demo, learn)
    for i, n in enumerate(names):
        for k in rb:
            _close(rb[k][i], small_run["phases"][n][k][0, 0], f"{n}: {k}")


@pytest.mark.slow
def test_seed_batch_equals_single_run():
    """run_scenario with 2 seeds (vmapped) gives seed 0 the frames of a 1-seed run."""
    cfg = DriveConfig(layout="small", pca_dim=8,
                      lwpr=dataclasses.replace(scenario.drive_lwpr(8), max_proj=4), pca_laps=0.5,
                           phases=(Phase("cw", laps=0.5, demo_corners=1),
                                   Phase("ccw", laps=0.3, direction="ccw")))
    with jax.enable_x64(False):
        one = scenario.run_scenario(cfg, key=jax.random.PRNGKey(4), seeds=1)
        two = scenario.run_scenario(cfg, key=jax.random.PRNGKey(4), seeds=2)
    n = 60  # early frames: later ones may part by float rounding amplified by the loop
    for ph in ("cw", "ccw"):
        for k in ("x", "y", "u_teacher", "u_pred", "mode"):
            _close(two["phases"][ph][k][0, :n], one["phases"][ph][k][0, :n], f"{ph}: {k}")
    assert not np.allclose(two["phases"]["cw"]["x"][0], two["phases"]["cw"]["x"][1])
