"""jlearn.reach: the reaching protocol against references and its own invariants.

lm, naive and integrated (hybrid) are checked movement by movement against
an independent float64 NumPy implementation of the protocol
(tests/reach_reference.py: closed-form planar kinematics, the reference
LWPR, the same random draws). Probe counts, joint wrapping and the
no-Jacobian fallback are checked on the movement trace of jlearn's own
step; in float64 a run equals its run_batch lane. Configs are small so that
compiles stay short.
"""

import dataclasses
import functools
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reach_reference as ref
from jlearn import reach, runner
from jlearn.learners import learner
from jlearn.learners import lwpr
from jlearn.protocols import reach as protocol
from jlearn.runner import runs as run_mod
from jlearn.worlds import arm as arm_lib

planar_fk = ref.planar_fk


def _looped(cfg):
    """The protocol of cfg as a run in its own loop executes it (its own program)."""
    return protocol.Reach(cfg, runner.execution("loop"))


def reference_lm(cfg, key, sigma, targets):
    return ref.run(cfg, key, sigma, targets)


TINY = dict(n_per_cluster=3, max_moves=40, lwpr=dict(max_rfs=48))


@pytest.fixture(scope="module")
def cfg_lm():
    return reach.ReachConfig(method="lm", **TINY)


@pytest.fixture(scope="module")
def lm_result(cfg_lm):
    return reach.run(cfg_lm, jax.random.PRNGKey(3), 0.03)


def test_lm_matches_numpy_reference(cfg_lm, lm_result):
    ref = reference_lm(cfg_lm, jax.random.PRNGKey(3), 0.03, lm_result.targets)
    np.testing.assert_array_equal(np.asarray(lm_result.moves), ref["moves"])
    np.testing.assert_array_equal(np.asarray(lm_result.reached), ref["reached"])
    np.testing.assert_allclose(np.asarray(lm_result.error), ref["error"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(lm_result.true_error), ref["true_error"], rtol=0, atol=1e-9)


# -- protocol v2: the learning methods movement by movement -----------------------

LEARN = dict(n_per_cluster=3, max_moves=30, lwpr=dict(max_rfs=48))
KEY_REF = jax.random.PRNGKey(3)
SIGMA_REF = 0.03


@functools.lru_cache(maxsize=None)
def _run(cfg, seed):
    return reach.run(cfg, jax.random.PRNGKey(seed), SIGMA_REF)


@functools.lru_cache(maxsize=None)
def _ref(cfg, seed):
    return ref.run(cfg, jax.random.PRNGKey(seed), SIGMA_REF, np.asarray(_run(cfg, seed).targets))


@pytest.mark.parametrize("method, jk", [
    ("naive", "hybrid"), ("integrated", "hybrid"),
    pytest.param("integrated", "hybrid_once", marks=pytest.mark.slow)])
def test_learning_methods_match_numpy_reference(method, jk):
    cfg = reach.ReachConfig(method=method, jacobian=jk, **LEARN)
    r, want = _run(cfg, 3), _ref(cfg, 3)
    np.testing.assert_array_equal(np.asarray(r.moves), want["moves"])
    np.testing.assert_array_equal(np.asarray(r.reached), want["reached"])
    np.testing.assert_array_equal(np.asarray(r.n_rfs), want["n_rfs"])
    # Movements agree exactly; positions to rounding of the two LWPRs (float64),
    # carried through model predictions, Jacobians and LM steps.
    np.testing.assert_allclose(np.asarray(r.error), want["error"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(r.true_error), want["true_error"], rtol=0, atol=1e-5)
    assert r.error.dtype == jnp.float64


def _phases(trace):
    """Reference trace -> init / probe / trial per movement."""
    return ["trial" if p in ("accept", "reject") else p for p, _ in trace]


def _trace(cfg, key, sigma):
    """jlearn's own movement trace: (target, phase, last accepted q, its cost,
    q0, J) before each movement."""
    p = _looped(cfg)
    step = jax.jit(p.step)
    s = jax.jit(p.init)(key, sigma)
    out = []
    while int(s.t) < cfg.n_targets:
        out.append((int(s.t), int(s.phase), np.asarray(s.lms.q), float(s.lms.cost), np.asarray(s.q0),
                    np.asarray(s.J)))
        s = step(s)
    return out


TRACE_KEY = 5


@pytest.fixture(scope="module")
def hybrid_trace():
    """integrated (hybrid) without an initial set: the first targets have no model."""
    cfg = reach.ReachConfig(method="integrated", n_init=0, n_per_cluster=2, max_moves=30,
                            lwpr=dict(max_rfs=32))
    return cfg, _trace(cfg, jax.random.PRNGKey(TRACE_KEY), SIGMA_REF)


def _labels(tr, n):
    """Per target: init / probe / accept / reject of each movement (a trial is
    accepted when the next movement of the target starts from a lower cost)."""
    TRIAL = n + 1
    out = {}
    for i, (t, p, _, cost, *_) in enumerate(tr):
        if p == TRIAL:
            nxt = tr[i + 1] if i + 1 < len(tr) and tr[i + 1][0] == t else None
            lab = "end" if nxt is None else ("accept" if nxt[3] < cost else "reject")
        else:
            lab = "init" if p == 0 else "probe"
        out.setdefault(t, []).append(lab)
    return out


def test_hybrid_after_its_switch_costs_what_lm_would(hybrid_trace):
    """From a target's first rejected trial on, every accepted trial is
    followed by a fresh FD estimate (n probes at the new configuration) and
    a rejected one by a trial, as in lm."""
    cfg, tr = hybrid_trace
    n = 3
    switched = 0
    for t, lab in _labels(tr, n).items():
        if "reject" not in lab:
            continue
        switched += 1
        after = lab[lab.index("reject"):]
        trials = ("accept", "reject", "end")
        for i, x in enumerate(after[:-1]):
            if x == "accept" or i == 0:  # a fresh estimate: n probes, then a trial
                assert after[i + 1:i + 1 + n] == ["probe"] * len(after[i + 1:i + 1 + n]), (t, lab)
                assert i + 1 + n >= len(after) or after[i + 1 + n] in trials, (t, lab)
            elif x == "reject":  # the same estimate again
                assert after[i + 1] in trials, (t, lab)
        if after[-1] != "probe":  # lm's cost: n probes per estimate, one movement per trial
            est = 1 + after[:-1].count("accept")
            assert after.count("probe") == n * est, (t, lab)
    assert switched >= 1, _labels(tr, n)


def test_no_jacobian_takes_probes_not_a_zero_step(hybrid_trace):
    cfg, tr = hybrid_trace
    n, TRIAL = 3, 4
    # target 0: the model is empty, so INIT is followed by n probes, then a trial
    assert [p for _, p, *_ in tr[:n + 2]] == [0, 1, 2, 3, TRIAL]
    # that trial steps with the FD estimate, not with the zero Jacobian of no model
    J = tr[n + 1][5]
    assert np.all(np.abs(J).sum(axis=0) > 0.1), J
    np.testing.assert_array_equal(tr[0][5], 0.0)
    # phases equal the reference's, movement for movement
    key = jax.random.PRNGKey(TRACE_KEY)
    targets = np.asarray(reach.make_targets(cfg, jax.random.fold_in(key, 1))[0])
    want = ref.run(cfg, key, SIGMA_REF, targets)
    got = [["init" if p == 0 else "trial" if p == TRIAL else "probe" for tt, p, *_ in tr if tt == t]
           for t in range(cfg.n_targets)]
    assert got == [_phases(w) for w in want["trace"]]


def test_every_joint_stays_in_minus_pi_pi_under_wrap_all(hybrid_trace):
    cfg, tr = hybrid_trace
    assert cfg.wrap == "all" and cfg.arm_model().wraps == (True, True, True)
    qs = np.stack([e[2] for e in tr])
    q0s = np.stack([e[4] for e in tr])
    for q in (qs, q0s):
        assert np.all(q > -np.pi) and np.all(q <= np.pi)
    w = ref.wrap(np.array([3 * np.pi, -np.pi, 7.0, -7.0]), "all")
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w, [np.pi, np.pi, 7.0 - 2 * np.pi, -7.0 + 2 * np.pi], atol=1e-12)


@pytest.mark.slow
def test_loop_lanes_equal_single_runs_and_vmap_lanes():
    """lanes="loop" and "vmap" both give each lane the run `run` gives: movement for
    movement, and floats up to the rounding of differently compiled programs."""
    cfg = reach.ReachConfig(method="integrated", **LEARN)
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
    loop = reach.run_batch(cfg, keys, (SIGMA_REF,), chunk=40, lanes="loop")
    vm = reach.run_batch(cfg, keys, (SIGMA_REF,), chunk=40, lanes="vmap")
    for j, seed in enumerate((3, 4)):
        single = _run(cfg, seed)
        for name, a, lane, other in zip(reach.ReachResult._fields, single, loop, vm):
            a = np.asarray(a)
            for b in (lane[0, j], other[0, j]):
                if np.issubdtype(a.dtype, np.floating):
                    np.testing.assert_allclose(b, a, rtol=0, atol=1e-6, err_msg=name)
                else:
                    np.testing.assert_array_equal(b, a, err_msg=name)


def test_lanes_value_is_checked_before_compiling():
    cfg = reach.ReachConfig(method="naive", **LEARN)
    with pytest.raises(ValueError, match="lanes='lockstep'"):
        reach.run_batch(cfg, jax.random.split(jax.random.PRNGKey(0), 2), (0.01,), lanes="lockstep")


def test_run_equals_its_batch_lane_in_float64():
    cfg = reach.ReachConfig(method="integrated", **LEARN)
    keys = jnp.stack([jax.random.PRNGKey(3), jax.random.PRNGKey(4)])
    b = reach.run_batch(cfg, keys, (SIGMA_REF,), chunk=50)
    calls = []
    bp = reach.run_batch(cfg, keys, (SIGMA_REF,), chunk=7, progress=lambda d, t: calls.append(d))
    assert len(calls) >= 2
    for j, seed in enumerate((3, 4)):
        single = _run(cfg, seed)
        for name, a, lane in zip(reach.ReachResult._fields, single, b):
            a, lane = np.asarray(a), lane[0, j]
            if np.issubdtype(a.dtype, np.floating):  # the two programs round differently
                np.testing.assert_allclose(a, lane, rtol=0, atol=1e-6, err_msg=name)
            else:  # movement for movement
                np.testing.assert_array_equal(a, lane, err_msg=name)
    for a, c in zip(b, bp):  # with progress and another chunking: the same arrays
        np.testing.assert_array_equal(a, c)


@pytest.mark.slow
def test_precision_decides_the_dtype_whatever_the_x64_flag():
    cfg = reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=8, precision="float32")
    assert cfg.arm_model().dtype == "float32" and cfg.dtype == jnp.float32
    r = reach.run(cfg, jax.random.PRNGKey(0), 0.03)
    assert r.error.dtype == jnp.float32
    c64 = dataclasses.replace(cfg, precision="float64")
    with jax.enable_x64(False):
        r64 = reach.run(c64, jax.random.PRNGKey(0), 0.03)
        b64 = reach.run_batch(c64, jax.random.split(jax.random.PRNGKey(0), 2), (0.03,))
    assert c64.arm_model().dtype == "float64"
    assert r64.error.dtype == jnp.float64 and b64.error.dtype == np.float64
    assert dataclasses.asdict(cfg)["precision"] == "float32"


def test_nested_lwpr_config_fills_in_the_task_sizes():
    d = reach.ReachConfig()
    assert isinstance(d.lwpr, lwpr.LWPRConfig) and (d.lwpr.n_in, d.lwpr.n_out) == (2, 3)
    c = reach.ReachConfig(lwpr=dict(init_D=200.0))
    assert c.lwpr == dataclasses.replace(d.lwpr, init_D=200.0) and hash(c) != hash(d)
    # an LWPRConfig of other sizes gets the task's n_in and n_out
    c2 = reach.ReachConfig(lwpr=lwpr.LWPRConfig(n_in=5, n_out=1, init_D=200.0, w_gen=0.2, init_alpha=50.0,
                                                 norm_in=15.0))
    assert (c2.lwpr.n_in, c2.lwpr.n_out) == (2, 3)
    a = dataclasses.asdict(d)
    assert a["lwpr"]["init_D"] == 400.0 and a["wrap"] == "all" and a["precision"] == "float64"
    assert reach.ReachConfig(**{**a, "lwpr": a["lwpr"]}) == d  # round trip through a dict


def test_lm_reference_with_levenberg_damping_and_zero_noise():
    cfg = reach.ReachConfig(method="lm", damping="levenberg", n_per_cluster=1, max_moves=30)
    r = reach.run(cfg, jax.random.PRNGKey(5), 0.0)
    ref = reference_lm(cfg, jax.random.PRNGKey(5), 0.0, r.targets)
    np.testing.assert_array_equal(np.asarray(r.moves), ref["moves"])
    np.testing.assert_allclose(np.asarray(r.error), ref["error"], rtol=0, atol=1e-9)
    # no noise: measured and true errors coincide
    np.testing.assert_allclose(np.asarray(r.error), np.asarray(r.true_error), rtol=0, atol=1e-12)


def test_lm_costs_four_movements_per_iteration_and_does_not_learn(cfg_lm, lm_result):
    moves = np.asarray(lm_result.moves)
    assert np.all(lm_result.reached)
    # 3 probes + 1 trial per LM iteration: a reached target costs 4k (+ rejected trials)
    assert np.all(moves >= 4)
    assert 8 <= moves.mean() <= 30
    assert np.all(np.asarray(lm_result.n_updates) == 0) and np.all(np.asarray(lm_result.n_rfs) == 0)
    assert int(lm_result.n_overflow) == 0


def test_same_key_same_result(cfg_lm, lm_result):
    again = reach.run(cfg_lm, jax.random.PRNGKey(3), 0.03)
    for a, b in zip(lm_result, again):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _jit_vs_eager(cfg, n_steps):
    p = _looped(cfg)
    s = jax.jit(p.init)(jax.random.PRNGKey(11), 0.03)
    step = jax.jit(p.step)
    sj = se = s
    for _ in range(n_steps):
        sj = step(sj)
        with jax.disable_jit():
            se = p.step(se)
    assert int(sj.m) == n_steps - cfg.n_init  # initial-set movements are not counted
    for a, b in zip(jax.tree.leaves(sj), jax.tree.leaves(se)):
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-9, atol=1e-12)


@pytest.mark.slow  # op-by-op MJX kinematics: over a minute on 2 cores
def test_jit_equals_eager_lm():
    """Movements (probes, trial, MJX kinematics) jitted and op by op."""
    _jit_vs_eager(reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=5, n_init=1), 5)


@pytest.mark.slow
def test_jit_equals_eager_integrated():
    """Ascent, LWPR update, model Jacobian and LM, jitted and op by op."""
    _jit_vs_eager(reach.ReachConfig(method="integrated", n_per_cluster=1, max_moves=5, lwpr=dict(max_rfs=8), n_init=3), 5)


def test_targets_follow_the_protocol():
    cfg = reach.ReachConfig(n_per_cluster=40)
    targets, cluster = reach.make_targets(cfg, jax.random.PRNGKey(0))
    targets, cluster = np.asarray(targets), np.asarray(cluster)
    assert targets.shape == (160, 2) and cluster.shape == (160,)
    np.testing.assert_array_equal(cluster[:8], [0, 1, 2, 3, 0, 1, 2, 3])  # interleaved visits
    for c, ang in enumerate(cfg.cluster_angles):
        pts = targets[cluster == c]
        centre = pts.mean(0)
        # a disc of radius 0.6 around a centre at radius 4..6, angle +-10 deg
        assert np.max(np.linalg.norm(pts[:, None] - pts[None], axis=-1)) <= 2 * cfg.disc_radius + 1e-12
        assert 4.0 - 0.3 <= np.linalg.norm(centre) <= 6.0 + 0.3
        d = np.rad2deg(np.arctan2(centre[1], centre[0])) - ang
        assert abs((d + 180) % 360 - 180) <= 10 + 6
    assert np.all(np.linalg.norm(targets, axis=1) <= 6.6 + 1e-12)


def test_common_random_numbers_across_sigma_and_method():
    """Same seed: same initial set and targets; noise = sigma * the same draws."""
    cfg_lm = reach.ReachConfig(method="lm", **TINY)
    key = jax.random.PRNGKey(7)

    @jax.jit
    def start(sigma):  # draws + the uncounted initial-set movements
        p = _looped(cfg_lm)
        s = p.init(key, sigma)
        return jax.lax.fori_loop(0, cfg_lm.n_init, lambda i, s: p.step(s), s)

    s0, s1, s2 = (start(s) for s in (0.0, 0.02, 0.05))
    assert int(s0.m) == 0 and int(s0.phase) == 1 and int(s0.t) == 0
    e1 = np.asarray(s1.lms.r - s0.lms.r)
    e2 = np.asarray(s2.lms.r - s0.lms.r)
    assert np.linalg.norm(e1) > 0
    np.testing.assert_allclose(e2, e1 * 2.5, rtol=1e-10, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(s0.targets), np.asarray(s2.targets))
    # the shortcut measurement equals arm.measure (one MJX pass per movement)
    a = cfg_lm.arm_model()
    q = jnp.array([0.3, -1.2, 2.0])
    k = jax.random.PRNGKey(1)
    np.testing.assert_array_equal(np.asarray(arm_lib.add_noise(arm_lib.fk(a, q), k, 0.03)),
                                  np.asarray(arm_lib.measure(a, q, k, 0.03)))


# -- learning methods ---------------------------------------------------------

SMALL = dict(n_per_cluster=6, max_moves=30, lwpr=dict(max_rfs=48))
KEYS = jax.random.split(jax.random.PRNGKey(42), 3)
SIGMAS = (0.005, 0.03)


@pytest.fixture(scope="module", params=[("naive", "hybrid"), ("integrated", "hybrid")],
                ids=["naive", "integrated"])
def learnt(request):
    method, jk = request.param
    cfg = reach.ReachConfig(method=method, jacobian=jk, **SMALL)
    # lockstep lanes on lwpr's XLA path: the program the golden file was recorded with
    return cfg, reach.run_batch(cfg, KEYS, SIGMAS, lanes="vmap", fused=False)


def test_batch_shapes_and_invariants(learnt):
    cfg, r = learnt
    S, R, T = len(SIGMAS), KEYS.shape[0], cfg.n_targets
    assert r.moves.shape == (S, R, T) and r.moves.dtype == np.int32
    assert r.targets.shape == (S, R, T, 2) and r.cluster.shape == (S, R, T)
    assert r.n_overflow.shape == (S, R)
    assert np.all((r.moves >= 1) & (r.moves <= cfg.max_moves))
    np.testing.assert_array_equal(r.reached, r.error <= cfg.tol)
    assert np.all(r.moves[~r.reached] == cfg.max_moves)
    # every movement trains LWPR: updates = initial set + movements so far
    np.testing.assert_array_equal(r.n_updates, cfg.n_init + np.cumsum(r.moves, axis=-1))
    assert np.all(np.diff(r.n_rfs, axis=-1) >= 0) and np.all(r.n_rfs <= 3 * cfg.lwpr.max_rfs)
    assert np.all(r.n_rfs[..., 0] >= 3)
    # measured vs noise-free error: differ by the noise only
    for i, s in enumerate(SIGMAS):
        assert np.all(np.abs(r.error[i] - r.true_error[i]) <= 6 * s * np.sqrt(2))
    # same targets for every sigma of a seed (common random numbers)
    np.testing.assert_array_equal(r.targets[0], r.targets[1])


GOLDEN = os.path.join(os.path.dirname(__file__), "data", "reach_lwpr_golden.npz")


@pytest.mark.skipif(jax.default_backend() != "cpu",
                    reason="recorded on the CPU backend: a GPU's float64 rounds otherwise (its own "
                    "sin, cos and exp, other orders of sums), which these exploring runs carry "
                    "into other movement counts (8 of the 144 on an H200)")
def test_lwpr_through_the_learner_interface_keeps_its_numbers(learnt):
    """The protocol calls jlearn.learners.learner only; with learner=lwpr every array of these runs
    equals the one recorded from the protocol that called jlearn.learners.lwpr directly
    (tests/data/reach_lwpr_golden.npz, this config, keys and sigmas)."""
    cfg, r = learnt
    assert cfg.learner == "lwpr"
    want = np.load(GOLDEN)
    for name in reach.ReachResult._fields:
        got, ref = np.asarray(getattr(r, name)), want[f"{cfg.method}/{name}"]
        if got.dtype.kind != "f":  # every movement count, reach flag, update and RF count
            np.testing.assert_array_equal(got, ref, err_msg=name)
        elif cfg.method == "naive":
            np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12, err_msg=name)
        else:
            # Another CPU's vector code rounds the integrated method's ascent otherwise,
            # which lands on other points of the same level set: on one AMD EPYC the final
            # errors differed by up to 3.3e-3 dm, every count above unchanged.
            np.testing.assert_allclose(got, ref, rtol=0, atol=5e-3, err_msg=name)


def test_learning_methods_need_fewer_moves_on_late_visits(learnt):
    cfg, r = learnt
    per_visit = r.moves.reshape(r.moves.shape[:2] + (cfg.n_per_cluster, cfg.n_clusters)).mean(axis=(1, 3))
    first, last = per_visit[:, :2].mean(1), per_visit[:, -2:].mean(1)
    assert np.all(last < first), (first, last)
    assert np.all(last < 8), last


@pytest.mark.parametrize("jk", ["model"] + [pytest.param(j, marks=pytest.mark.slow) for j in ("true", "broyden")])
def test_integrated_jacobian_variants(jk):
    cfg = reach.ReachConfig(method="integrated", jacobian=jk, n_per_cluster=2, max_moves=25, lwpr=dict(max_rfs=32))
    r = reach.run(cfg, jax.random.PRNGKey(1), 0.005)
    moves = np.asarray(r.moves)
    assert np.all((moves >= 1) & (moves <= 25))
    np.testing.assert_array_equal(np.asarray(r.n_updates), cfg.n_init + np.cumsum(moves))
    assert np.all(np.isfinite(np.asarray(r.error)))
    if jk == "true":
        # the exact Jacobian removes model error from LM: every target is reached
        assert np.all(np.asarray(r.reached)), moves


def _batch_compile(msg):
    return any(f in msg for f in ("_batch_init", "_advance", "_batch_result"))


@pytest.mark.slow
def test_sigma_is_traced_no_recompile(caplog):
    cfg = reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=10)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    reach.run_batch(cfg, keys, (0.01, 0.02))

    def count(sigmas):
        caplog.clear()
        with caplog.at_level(logging.WARNING), jax.log_compiles(True):
            reach.run_batch(cfg, keys, sigmas)
        return sum(_batch_compile(rec.getMessage()) for rec in caplog.records)

    assert count((0.04, 0.06)) == 0
    assert count((0.0, 0.1)) == 0
    # the counter can fail: a new static config compiles
    cfg2 = reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=11)
    caplog.clear()
    with caplog.at_level(logging.WARNING), jax.log_compiles(True):
        reach.run_batch(cfg2, keys, (0.04, 0.06))
    assert sum(_batch_compile(rec.getMessage()) for rec in caplog.records) >= 1


def test_shared_variants_compile_one_program(caplog):
    """naive, integrated (hybrid), hybrid_once and model advance in their own loops through
    one compiled program, the variant a traced index: after the first, the others
    compile nothing; lm, broyden and true keep programs of their own."""
    small = dict(n_per_cluster=1, max_moves=6, lwpr=dict(max_rfs=16))
    cfgs = [reach.ReachConfig(method="naive", **small)] + [
        reach.ReachConfig(method="integrated", jacobian=j, **small)
        for j in ("hybrid", "hybrid_once", "model")]
    assert len({c.shared_config() for c in cfgs}) == 1
    assert [c.variant_index() for c in cfgs] == [0, 1, 2, 3]
    for c in (reach.ReachConfig(method="lm", **small),
              reach.ReachConfig(method="integrated", jacobian="broyden", **small),
              reach.ReachConfig(method="integrated", jacobian="true", **small)):
        assert c.variant_index() == -1 and c.shared_config() is c
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    counts = []
    for c in cfgs:
        caplog.clear()
        with caplog.at_level(logging.WARNING), jax.log_compiles(True):
            reach.run_batch(c, keys, (0.03,), lanes="loop")
        counts.append(sum(_batch_compile(rec.getMessage()) for rec in caplog.records))
    assert counts[0] >= 1 and counts[1:] == [0, 0, 0], counts


@pytest.mark.parametrize("jk", [pytest.param("hybrid_once", marks=pytest.mark.slow), "model"])
def test_shared_program_runs_the_variant_of_its_config(jk):
    """A run through the shared program (`run`: the variant traced) equals the run through
    the config's own program (the variant static) movement for movement, its errors up to
    the rounding of two programs (1.5e-6 dm seen after a capped target's 30 movements)."""
    cfg = reach.ReachConfig(method="integrated", jacobian=jk, **LEARN)
    with cfg.precision_scope():
        own = run_mod._run_jit(_looped(cfg), KEY_REF, SIGMA_REF)
    shared = _run(cfg, 3)
    np.testing.assert_array_equal(np.asarray(shared.moves), np.asarray(own.moves))
    np.testing.assert_allclose(np.asarray(shared.error), np.asarray(own.error), rtol=0, atol=1e-4)


def test_progress_callback_between_chunks():
    cfg = reach.ReachConfig(method="lm", n_per_cluster=6, max_moves=10)  # 24 targets
    calls = []
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    r = reach.run_batch(cfg, keys, (0.03,), progress=lambda d, t: calls.append((d, t)), chunk=20)
    assert calls[-1] == (24, 24)
    done = [d for d, _ in calls]
    assert done == sorted(done) and len(set(done)) == len(done)
    assert all(t == 24 for _, t in calls) and len(calls) >= 3
    assert any(0 < d < 24 for d in done)
    plain = reach.run_batch(cfg, keys, (0.03,))
    for a, b in zip(r, plain):
        np.testing.assert_array_equal(a, b)


def test_batched_programs_have_no_host_callbacks():
    """The chunk program carries no callback, so the persistent cache can keep it."""
    cfg = reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=10)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    sig = jnp.asarray([0.03])
    p = protocol.Reach(cfg, runner.execution("vmap"))
    s = run_mod._batch_init(p, keys, sig)
    text = run_mod._advance.lower(p, jnp.asarray(4, jnp.int32), s).as_text()
    assert "while" in text  # the lowering is the movement loop ...
    assert "callback" not in text.lower()  # ... with nothing calling the host


def test_bad_chunk_raises():
    cfg = reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=10)
    with pytest.raises(ValueError, match="chunk=0"):
        reach.run_batch(cfg, jax.random.split(jax.random.PRNGKey(0), 2), (0.03,), chunk=0)


# -- the initial solution of the integrated method ------------------------------

def _fitted_model(cfg):
    lc = cfg.lwpr_config()
    rng = np.random.default_rng(0)
    Q = np.asarray(cfg.init_center) + 0.1 * rng.uniform(-1, 1, (40, 3))
    X = np.stack([planar_fk(q) for q in Q])
    return lc, lwpr.fit(lc, lwpr.init(lc), jnp.asarray(X), jnp.asarray(Q)), X


def test_ascent_reaches_the_w_cut_level_set():
    cfg = reach.ReachConfig()
    lc, model, X = _fitted_model(cfg)
    f = lambda x: float(learner.log_readiness(cfg.learner_config(), model, jnp.asarray(x)))
    L = np.log(cfg.w_cut)
    asc = jax.jit(functools.partial(protocol.ascend, cfg, cfg.learner_config()))
    for xd in ([-4.0, 2.0], [5.0, -3.0], X.mean(0) + [3.0, 0.0]):
        xt = np.asarray(asc(model, jnp.asarray(xd)))
        assert f(xd) < L
        assert L <= f(xt) <= L + 0.01, (xd, f(xt))
        # it moved towards the known region
        assert np.linalg.norm(xt - X.mean(0)) < np.linalg.norm(np.asarray(xd) - X.mean(0))
    inside = X[0]
    assert f(inside) >= L
    np.testing.assert_array_equal(np.asarray(asc(model, jnp.asarray(inside))), inside)
    # no trustworthy RF: nowhere to go, x_d is returned unchanged
    empty = lwpr.init(lc)
    np.testing.assert_array_equal(np.asarray(asc(empty, jnp.asarray([1.0, 2.0]))), [1.0, 2.0])


def test_pinv_tall_matches_numpy():
    rng = np.random.default_rng(1)
    cases = [rng.normal(size=(3, 2)), np.outer(rng.normal(size=3), rng.normal(size=2)),
             np.zeros((3, 2)), 1e-3 * rng.normal(size=(3, 2))]
    pinv = jax.jit(protocol.pinv_tall)
    for G in cases:
        J = np.asarray(pinv(jnp.asarray(G)))
        np.testing.assert_allclose(J, np.linalg.pinv(G), rtol=1e-9, atol=1e-9)
    G = cases[0]
    np.testing.assert_allclose(np.asarray(pinv(jnp.asarray(G))) @ G, np.eye(2), atol=1e-12)


# -- configuration ------------------------------------------------------------

def test_config_is_hashable_and_derives_lwpr():
    cfg = reach.ReachConfig(cluster_angles=[100, 190, 280, 10], init_center=[0.3, 0.9, 0.9])
    assert isinstance(cfg.cluster_angles, tuple) and hash(cfg) == hash(reach.ReachConfig())
    assert cfg == reach.ReachConfig()
    lc = cfg.lwpr_config()
    assert (lc.n_in, lc.n_out, lc.max_rfs, lc.w_gen, lc.diag_only, lc.meta) == (2, 3, 128, 0.2, True, False)
    assert lc.init_D == 400.0 and lc.init_alpha == 50.0 and lc.norm_in == 15.0 and lc.update_D
    assert cfg.n_targets == 200
    d = reach.ReachConfig()
    assert (d.tol, d.max_moves, d.fd_h, d.lam0, d.w_cut, d.cutoff) == (0.15, 100, 0.2, 1.0, 0.2, 0.001)
    assert (d.init_center, d.init_halfwidth, d.n_init) == ((0.3, 0.9, 0.9), 0.15, 15)


@pytest.mark.parametrize("kw, field", [
    (dict(method="newton"), "method"),
    (dict(jacobian="exact"), "jacobian"),
    (dict(damping="marquardt"), "damping"),
    (dict(tol=0.0), "tol"),
    (dict(tol=-0.1), "tol"),
    (dict(max_moves=0), "max_moves"),
    (dict(fd_h=-0.2), "fd_h"),
    (dict(lam0=0.0), "lam0"),
    (dict(w_cut=1.5), "w_cut"),
    (dict(disc_radius=-0.6), "disc_radius"),
    (dict(cluster_radius=(4.0, 7.2)), "cluster_radius"),
    (dict(cluster_radius=(6.0, 4.0)), "cluster_radius"),
    (dict(n_per_cluster=0), "n_per_cluster"),
    (dict(init_center=(0.3, 0.9)), "init_center"),
    (dict(lwpr=dict(max_rfs=2.5)), "max_rfs"),
    (dict(lwpr=dict(n_out=2)), "lwpr.n_out"),
    (dict(lwpr=3), "lwpr"),
    (dict(precision="float16"), "precision"),
    (dict(wrap="none"), "wrap"),
    (dict(arm="no_such_arm"), "arm"),
    (dict(learner="svm"), "learner"),
    (dict(learner="mlp", mlp=dict(hidden=(0,))), "hidden"),
    (dict(mlp=dict(hidden=(16.5,))), "hidden"),
    (dict(mlp=dict(optimizer="lbfgs")), "optimizer"),
    (dict(mlp=dict(n_out=2)), "mlp.n_out"),
    (dict(mlp=dict(n_in=3)), "mlp.n_in"),
    (dict(mlp=3), "mlp"),
    (dict(cutoff=1.0), "cutoff"),
])
def test_bad_config_raises(kw, field):
    with pytest.raises(ValueError, match=field):
        reach.ReachConfig(**kw)


def test_target_outside_reach_names_the_value():
    with pytest.raises(ValueError, match=r"cluster_radius=\(4.0, 7.0\).*reach"):
        reach.ReachConfig(cluster_radius=(4.0, 7.0), disc_radius=0.6)


def test_negative_sigma_raises_before_compiling(caplog):
    cfg = reach.ReachConfig(method="lm", n_per_cluster=1, max_moves=7)
    with caplog.at_level(logging.WARNING), jax.log_compiles(True):
        with pytest.raises(ValueError, match="sigma"):
            reach.run(cfg, jax.random.PRNGKey(0), -0.01)
        with pytest.raises(ValueError, match="sigma"):
            reach.run_batch(cfg, jax.random.split(jax.random.PRNGKey(0), 2), (0.01, -0.03))
        with pytest.raises(ValueError, match="sigma"):
            reach.run_batch(cfg, jax.random.split(jax.random.PRNGKey(0), 2), (0.01, float("nan")))
    assert not any(_batch_compile(r.getMessage()) or "_run_jit" in r.getMessage() for r in caplog.records)


# -- the full protocol (long) ---------------------------------------------------

@pytest.mark.slow
def test_full_protocol_expected_shapes():
    """200 targets, 3 seeds, sigma = 0.03: lm flat near 16, learning methods fall."""
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    res = {m: reach.run_batch(reach.ReachConfig(method=m), keys, (0.03,)) for m in reach.METHODS}
    lm_moves = res["lm"].moves[0]
    assert 12 <= lm_moves.mean() <= 22
    assert abs(lm_moves[:, :100].mean() - lm_moves[:, 100:].mean()) < 3
    naive = res["naive"].moves[0]
    assert naive[:, 100:].mean() < naive[:, :20].mean()
    assert naive[:, 100:].mean() < lm_moves[:, 100:].mean()
    # integrated (hybrid) stalls on some targets of some seeds until the cap (see
    # results/reach/README.md), so its mean is not a fair summary: the typical target is.
    integ = res["integrated"].moves[0]
    assert np.median(integ[:, 100:]) <= 2
    assert np.median(integ[:, 100:]) < np.median(integ[:, :20])
