"""Tests of jlearn.learners.lwpr against the float64 NumPy reference (tests/lwpr_reference.py),
finite differences and the figures of docs/lwpr-algorithm.md."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import sys
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.learners import datasets as ds
from jlearn.learners import lwpr
from jlearn.learners.lwpr import engine

sys.path.insert(0, os.path.dirname(__file__))
from lwpr_reference import RefLWPR  # noqa: E402

# ---------------------------------------------------------------------------
# Shared compiled functions (one compile per config and shape for the module)
# ---------------------------------------------------------------------------

fit_j = jax.jit(lwpr.fit, static_argnums=0, static_argnames="execution")
update_j = jax.jit(lwpr.update, static_argnums=0, static_argnames="execution")


@functools.partial(jax.jit, static_argnums=(0, 4))
def stream_j(cfg, state, X, Y, ex=None):
    """fit that also returns the y_pred of every update."""

    def step(st, xy):
        return lwpr.update(cfg, st, xy[0], xy[1], execution=ex)

    return jax.lax.scan(step, state, (X, Y))


def stream_chunks(cfg, state, X, Y):
    """stream_j over a long stream in chunks of STREAM samples (shared compile)."""
    assert X.shape[0] % STREAM == 0
    for i in range(0, X.shape[0], STREAM):
        state, _ = stream_j(cfg, state, X[i:i + STREAM], Y[i:i + STREAM])
    return state


@functools.partial(jax.jit, static_argnums=0)
def _probe_chunk(cfg, state, X):
    y, c = jax.vmap(lambda x: lwpr.predict(cfg, state, x))(X)
    yj, J = jax.vmap(lambda x: lwpr.jacobian(cfg, state, x))(X)
    return y, c, yj, J


CHUNK = 64


def probe_j(cfg, state, X):
    """Predictions, confidences, Jacobian-path predictions and Jacobians at the
    rows of X, in fixed-size chunks (one compile per config)."""
    X = np.asarray(X)
    n = X.shape[0]
    pad = (-n) % CHUNK
    Xp = np.concatenate([X, np.repeat(X[:1], pad, axis=0)]) if pad else X
    outs = [_probe_chunk(cfg, state, jnp.asarray(Xp[i:i + CHUNK], state.rfs.c.dtype))
            for i in range(0, Xp.shape[0], CHUNK)]
    return tuple(np.concatenate([np.asarray(o[k]) for o in outs])[:n] for k in range(4))


def rel(a, b):
    """Normwise relative difference max|a - b| / max|b|."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# ---------------------------------------------------------------------------
# Reference cases: short streams of the doc's demos
# ---------------------------------------------------------------------------

CROSS_FULL = dict(n_in=2, init_D=25.0, init_alpha=250.0, w_gen=0.2, diag_only=False,
                  meta=True, meta_rate=250.0)
HALF = 250  # points per short demo; 2 epochs = one stream of STREAM samples
STREAM = 2 * HALF
N4D, SCALE4D = 800, np.array([1.0, 0.5, 0.25, 0.1])
CROSS_DIAG = dict(n_in=2, init_D=50.0, init_alpha=250.0, w_gen=0.2, diag_only=True)
D25 = dict(n_in=25, init_D=0.25, init_alpha=250.0, w_gen=0.2, w_prune=0.7,
           diag_only=False, meta=True)


def _case(name):
    """(kwargs, training stream X, Y, test inputs) of a named case."""
    rng = np.random.default_rng(zlib.crc32(name.removesuffix("_cap").encode()))
    if name == "1d":
        kw = dict(n_in=1, init_D=20.0, init_alpha=40.0, penalty=1e-4, diag_only=True)
        X, Y = ds.sine_1d(rng, HALF)
        Xt = rng.uniform(0.0, 10.0, (40, 1))
        ep = 2
    elif name == "cross_full_meta":
        kw = CROSS_FULL
        X, Y = ds.cross_2d(rng, HALF)
        Xt = rng.uniform(-1, 1, (40, 2))
        ep = 2
    elif name in ("cross_diag_meta_bisquare_prune", "cross_prune_wider"):
        kw = dict(CROSS_DIAG, meta=True, kernel="bisquare", init_D=20.0, w_prune=0.5)
        if name == "cross_diag_meta_bisquare_prune":
            kw = dict(kw, prune_rule="narrower")
        X, Y = ds.cross_2d(rng, HALF)
        Xt = rng.uniform(-1, 1, (40, 2))
        ep = 2
    elif name == "map3_norm":
        kw = dict(n_in=2, n_out=3, init_D=100.0, init_alpha=50.0, diag_only=True,
                  norm_in=(2.0, 0.5), norm_out=(2.0, 2.0, 1.0))
        X, Y = ds.map_2d_3d(rng, HALF)
        X = X * np.array([2.0, 0.5])
        Xt = rng.uniform(-1, 1, (40, 2)) * np.array([2.0, 0.5])
        ep = 2
    elif name == "25d":
        kw = D25
        X, Y, A = ds.cross_25d(rng, HALF)
        Xt = rng.uniform(-1, 1, (40, 2)) @ A.T
        ep = 2
    elif name in ("4d_proj", "4d_proj_cap"):
        # A wide RF on anisotropic inputs: PLS adds a third projection, which
        # max_proj = 2 refuses (and counts) in the _cap case.
        kw = dict(n_in=4, init_D=0.1, init_alpha=50.0, diag_only=False)
        if name == "4d_proj_cap":
            kw = dict(kw, max_proj=2)
        X = rng.uniform(-1, 1, (N4D, 4)) * SCALE4D
        Y = (X.sum(axis=1) + 0.001 * rng.standard_normal(N4D))[:, None]
        Xt = rng.uniform(-1, 1, (40, 4)) * SCALE4D
        ep = 1
    else:
        raise KeyError(name)
    Xs, Ys = ds.epochs(rng, X, Y, ep)
    return kw, Xs, Ys, Xt


@functools.lru_cache(maxsize=None)
def _run_case(name, max_rfs=64):
    """Run the reference and jlearn on the same stream (cached per module)."""
    kw, Xs, Ys, Xt = _case(name)
    ref = RefLWPR(**kw)
    ref_pred = np.stack([ref.update(x, y) for x, y in zip(Xs, Ys)])
    cfg = lwpr.LWPRConfig(max_rfs=max_rfs, **kw)
    st, pred = stream_j(cfg, lwpr.init(cfg), Xs, Ys)
    return cfg, ref, ref_pred, st, np.asarray(pred), Xt


REF_CASES = ["1d", "cross_full_meta", "cross_diag_meta_bisquare_prune", "cross_prune_wider",
             "map3_norm", "25d",
             "4d_proj", "4d_proj_cap"]


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in ("25d", "4d_proj") else n
                                  for n in REF_CASES])
def test_matches_reference(name):
    cfg, ref, ref_pred, st, pred, Xt = _run_case(name)
    np.testing.assert_array_equal(np.asarray(lwpr.num_rfs(st)), ref.num_rfs())
    assert int(lwpr.num_rfs(st).min()) > 0
    np.testing.assert_array_equal(np.asarray(st.n_pruned), ref.n_pruned)
    np.testing.assert_array_equal(np.asarray(st.n_proj_overflow), ref.n_proj_overflow)
    assert rel(pred, ref_pred) < 1e-8
    y, c, yj, J = probe_j(cfg, st, jnp.asarray(Xt))
    ry = np.stack([ref.predict(x)[0] for x in Xt])
    rc = np.stack([ref.predict(x)[1] for x in Xt])
    rJ = np.stack([ref.jacobian(x)[1] for x in Xt])
    assert rel(y, ry) < 1e-8
    assert rel(yj, ry) < 1e-8
    assert rel(J, rJ) < 1e-8
    finite = rc < 1e19
    np.testing.assert_array_equal(np.asarray(c) < 1e19, finite)
    # conf = sqrt(|sum w sigma2 + sum w yhat^2 - (sum w yhat) y|) / sum w cancels
    # digits (a variance from raw second moments): 1e-6 rather than 1e-8.
    assert rel(np.asarray(c)[finite], rc[finite]) < 1e-6
    # Number of projections per RF, as a multiset (slot order may differ).
    for o in range(cfg.n_out):
        nr = np.sort(np.asarray(st.rfs.n_reg[o])[np.asarray(st.rfs.active[o])])
        np.testing.assert_array_equal(nr, np.sort([len(r.proj) for r in ref.subs[o]]))


def test_cases_exercise_their_features():
    """The reference cases reach pruning, projection adding and its cap."""
    narrower = _run_case("cross_diag_meta_bisquare_prune")[3]
    wider = _run_case("cross_prune_wider")[3]
    assert int(narrower.n_pruned[0]) > 0 and int(wider.n_pruned[0]) > 0
    assert _tree_rel(narrower.rfs, wider.rfs) > 1e-3  # the rules remove other RFs
    st = _run_case("4d_proj")[3]
    assert int(jnp.max(jnp.where(st.rfs.active, st.rfs.n_reg, 0))) == 3
    assert int(st.n_proj_overflow[0]) == 0
    st = _run_case("4d_proj_cap")[3]
    assert int(jnp.max(jnp.where(st.rfs.active, st.rfs.n_reg, 0))) == 2
    assert int(st.n_proj_overflow[0]) > 0


@pytest.mark.parametrize("name", ["cross_full_meta", "map3_norm", "4d_proj"])
def test_jacobian_central_differences(name):
    cfg, _, _, st, _, Xt = _run_case(name)
    X = np.asarray(Xt[:8])
    n = cfg.n_in
    h = 1e-6 * np.asarray(cfg.norm_in_vector())
    shifts = np.concatenate([X[:, None, :] + np.diag(h)[None], X[:, None, :] - np.diag(h)[None]],
                            axis=1).reshape(-1, n)
    yy, _, _, _ = probe_j(cfg, st, jnp.asarray(np.concatenate([X, shifts[: 8 * n * 2]])))
    yy = np.asarray(yy)[8:].reshape(8, 2, n, cfg.n_out)
    fd = (yy[:, 0] - yy[:, 1]) / (2 * h[None, :, None])  # (8, n_in, n_out)
    _, _, _, J = probe_j(cfg, st, jnp.asarray(X))
    assert rel(np.asarray(J), np.swapaxes(fd, 1, 2)) < 1e-6
    assert np.max(np.abs(np.asarray(J))) > 1e-3


# ---------------------------------------------------------------------------
# The doc's figures
# ---------------------------------------------------------------------------


def _cross_stream(seed):
    rng = np.random.default_rng(seed)
    X, Y = ds.cross_2d(rng, 500)
    return ds.epochs(rng, X, Y, 20)


@functools.lru_cache(maxsize=None)
def _cross_fit(seed=0):
    cfg = lwpr.LWPRConfig(max_rfs=64, **CROSS_FULL)
    Xs, Ys = _cross_stream(seed)
    return cfg, stream_chunks(cfg, lwpr.init(cfg), Xs, Ys)


def test_cross_figure():
    cfg, st = _cross_fit()
    G, T = ds.cross_grid()
    y, _, _, _ = probe_j(cfg, st, jnp.asarray(G))
    nm = ds.nmse(y, T)[0]
    k = int(lwpr.num_rfs(st)[0])
    assert nm <= 0.05, nm
    assert 30 <= k <= 60, k
    assert int(st.n_overflow[0]) == 0 and int(st.n_skipped) == 0
    assert int(st.n_updates) == 10000


@pytest.mark.slow
def test_float32_cross_close_to_float64():
    cfg, st64 = _cross_fit()
    G, _ = ds.cross_grid()
    y64 = np.asarray(probe_j(cfg, st64, jnp.asarray(G))[0])
    Xs, Ys = _cross_stream(0)
    with jax.enable_x64(False):
        st32 = stream_chunks(cfg, lwpr.init(cfg), Xs.astype(np.float32),
                             Ys.astype(np.float32))
        assert st32.rfs.M.dtype == jnp.float32
        y32 = np.asarray(probe_j(cfg, st32, jnp.asarray(G, jnp.float32))[0])
        n32 = int(lwpr.num_rfs(st32)[0])
    assert y32.dtype == np.float32
    assert abs(n32 - int(lwpr.num_rfs(st64)[0])) <= 2
    err = np.sqrt(np.mean((y32 - y64) ** 2)) / np.sqrt(np.mean(y64 ** 2))
    assert err < 1e-3, err


@pytest.mark.slow
def test_cross_diag_figure():
    cfg = lwpr.LWPRConfig(max_rfs=96, **CROSS_DIAG)
    Xs, Ys = _cross_stream(1)
    st = fit_j(cfg, lwpr.init(cfg), Xs, Ys)
    G, T = ds.cross_grid()
    nm = ds.nmse(probe_j(cfg, st, jnp.asarray(G))[0], T)[0]
    assert nm <= 0.05, nm
    assert 35 <= int(lwpr.num_rfs(st)[0]) <= 70


@pytest.mark.slow
def test_25d_figure():
    """The doc's 25-D demo (25 epochs) over seeds 0-3, one vmapped fit, with
    the default prune rule ("wider", doc step 4): about 40 RFs, a few
    pruned, nMSE <= 0.07 (median over the seeds; the reference's figure is
    0.044; seeds and sample orders spread it over 0.03-0.12)."""
    rngs = [np.random.default_rng(seed) for seed in range(4)]
    data = [ds.cross_25d(rng) for rng in rngs]
    streams = [ds.epochs(rng, X, Y, 25) for rng, (X, Y, _) in zip(rngs, data)]
    XB, YB = (jnp.asarray(np.stack(t)) for t in zip(*streams))
    G, T = ds.cross_grid()
    GB = jnp.asarray(np.stack([G @ A.T for _, _, A in data]))
    cfg = lwpr.LWPRConfig(max_rfs=96, **D25)
    assert cfg.prune_rule == "wider"

    def one(X, Y, Gs):
        st = lwpr.fit(cfg, lwpr.init(cfg), X, Y)
        return st, jax.vmap(lambda x: lwpr.predict(cfg, st, x)[0])(Gs)

    st, P = jax.jit(jax.vmap(one))(XB, YB, GB)
    nm = np.array([ds.nmse(P[i], T)[0] for i in range(4)])
    n_rfs, n_pruned = np.asarray(st.rfs.active.sum(axis=(1, 2))), np.asarray(st.n_pruned[:, 0])
    assert np.all(np.asarray(st.n_overflow) == 0)
    assert np.median(nm) <= 0.07, nm
    assert 30 <= np.median(n_rfs) <= 50, n_rfs
    assert np.median(n_pruned) <= 20, n_pruned


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cross_full", "cross_diag", "1d"])
def test_full_demo_matches_reference(name):
    rng = np.random.default_rng(3)
    if name == "1d":
        kw = dict(n_in=1, init_D=20.0, init_alpha=40.0, penalty=1e-4, diag_only=True)
        X, Y = ds.sine_1d(rng, 500)
        Xt = np.linspace(0, 10, 50)[:, None]
    else:
        kw = CROSS_FULL if name == "cross_full" else CROSS_DIAG
        X, Y = ds.cross_2d(rng, 500)
        Xt = ds.cross_grid(0.2)[0]
    Xs, Ys = ds.epochs(rng, X, Y, 20)
    ref = RefLWPR(**kw)
    for x, y in zip(Xs, Ys):
        ref.update(x, y)
    cfg = lwpr.LWPRConfig(max_rfs=96, **kw)
    st = fit_j(cfg, lwpr.init(cfg), Xs, Ys)
    np.testing.assert_array_equal(np.asarray(lwpr.num_rfs(st)), ref.num_rfs())
    y, _, _, J = probe_j(cfg, st, jnp.asarray(Xt))
    # Over 10^4 updates the meta-learning dynamics amplify float64 round-off
    # (different but equivalent operation orders): 1.6e-8 measured on the
    # full-metric cross, against ~1e-14 on the short streams above.
    assert rel(y, np.stack([ref.predict(x)[0] for x in Xt])) < 1e-6
    assert rel(J, np.stack([ref.jacobian(x)[1] for x in Xt])) < 1e-6


@pytest.mark.slow
def test_25d_demo_matches_reference():
    rng = np.random.default_rng(4)
    X, Y, A = ds.cross_25d(rng, 500)
    Xs, Ys = ds.epochs(rng, X, Y, 3)
    ref = RefLWPR(**D25)
    for x, y in zip(Xs, Ys):
        ref.update(x, y)
    cfg = lwpr.LWPRConfig(max_rfs=96, **D25)
    st = fit_j(cfg, lwpr.init(cfg), Xs, Ys)
    np.testing.assert_array_equal(np.asarray(lwpr.num_rfs(st)), ref.num_rfs())
    Xt = ds.cross_grid(0.2)[0] @ A.T
    y, _, _, J = probe_j(cfg, st, jnp.asarray(Xt))
    assert rel(y, np.stack([ref.predict(x)[0] for x in Xt])) < 1e-8
    assert rel(J, np.stack([ref.jacobian(x)[1] for x in Xt])) < 1e-8


# ---------------------------------------------------------------------------
# Transformations: jit, vmap
# ---------------------------------------------------------------------------


def _tree_rel(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return max(rel(x, y) if np.asarray(y).dtype.kind == "f" else
               float(np.any(np.asarray(x) != np.asarray(y))) for x, y in zip(la, lb))


@pytest.mark.slow
def test_jit_equals_eager():
    cfg, _, _, st, _, Xt = _run_case("cross_full_meta")
    kw, Xs, Ys, _ = _case("cross_full_meta")
    se, sj = st, st
    for x, y in zip(Xs[:2], Ys[:2]):
        se, pe = lwpr.update(cfg, se, x, y)
        sj, pj = update_j(cfg, sj, x, y)
        assert rel(pe, pj) < 1e-12
    assert _tree_rel(se, sj) < 1e-12
    x = Xt[0]
    for f in (lwpr.predict, lwpr.jacobian):
        a = f(cfg, st, x)
        b = jax.jit(f, static_argnums=0)(cfg, st, x)
        assert _tree_rel(a, b) < 1e-12
    np.testing.assert_allclose(lwpr.activations(cfg, st, x),
                               jax.jit(lwpr.activations, static_argnums=0)(cfg, st, x),
                               rtol=1e-12)


def test_vmap_equals_separate_runs():
    cfg = lwpr.LWPRConfig(max_rfs=64, **CROSS_FULL)
    _, Xs0, _, _ = _case("cross_full_meta")
    T = Xs0.shape[0]
    streams = []
    for i in range(16):
        rng = np.random.default_rng(100 + i)
        X, Y = ds.cross_2d(rng, T // 2)
        streams.append(ds.epochs(rng, X, Y, 2))
    XB = np.stack([s[0] for s in streams])
    YB = np.stack([s[1] for s in streams])
    sb = jax.jit(jax.vmap(lambda X, Y: lwpr.fit(cfg, lwpr.init(cfg), X, Y)))(XB, YB)
    ks = []
    for i in range(16):
        si, _ = stream_j(cfg, lwpr.init(cfg), XB[i], YB[i])
        sbi = jax.tree_util.tree_map(lambda a: a[i], sb)
        assert _tree_rel(sbi, si) < 1e-9
        ks.append(int(lwpr.num_rfs(si)[0]))
    assert len(set(ks)) > 1  # the 16 models differ


@pytest.mark.parametrize("name", ["cross_full_meta", pytest.param("map3_norm", marks=pytest.mark.slow)])
def test_learn_chunk_equals_every_slot(name):
    """Gathering the participating RFs in chunks of 1 or 3 (many rounds per
    sample), with a first round sized to them (chunk_buckets) or not, gives
    the model that computing every slot gives."""
    kw, Xs, Ys, Xt = _case(name)
    Xs, Ys = Xs[:300], Ys[:300]
    cfg = lwpr.LWPRConfig(max_rfs=32, **kw)
    sd, pd = stream_j(cfg, lwpr.init(cfg), Xs, Ys, lwpr.Execution(learn_chunk=0))
    assert engine._chunks(lwpr.Execution(learn_chunk=16)) == (8, 16)
    assert engine._chunks(lwpr.Execution(learn_chunk=3, chunk_buckets=3)) == (1, 2, 3)
    for chunk, buckets in ((1, 1), (3, 3)):
        ex = lwpr.Execution(learn_chunk=chunk, chunk_buckets=buckets)
        sc, pc = stream_j(cfg, lwpr.init(cfg), Xs, Ys, ex)
        assert _tree_rel(sc, sd) < 1e-12
        assert rel(pc, pd) < 1e-12


@pytest.mark.parametrize("pool", [pytest.param(p, marks=pytest.mark.slow) for p in ("joined", "separate")])
def test_batch_pool_equals_single_runs(pool):
    """Under vmap the models' rounds differ (chunks of 3, first-round sizes
    1, 2, 3). With the batch's slots joined into one pool or each model on
    its own rounds (batch_pool), two models fitted in one vmap equal their
    single runs, and one state's update vmapped over 2 x 2 samples equals
    each sample's own update. Three outputs, so the outputs' vmap runs
    inside the samples' and the batching rules nest two and three deep."""
    kw, Xs, Ys, Xt = _case("map3_norm")
    Xs, Ys = Xs[:300], Ys[:300]
    cfg = lwpr.LWPRConfig(max_rfs=32, **kw)
    ex = lwpr.Execution(learn_chunk=3, chunk_buckets=3, batch_pool=pool)
    XB, YB = jnp.stack([Xs, Xs[::-1]]), jnp.stack([Ys, Ys[::-1]])
    single = dataclasses.replace(ex, batch_pool="auto")  # unbatched: the pool plays no part
    singles = [fit_j(cfg, lwpr.init(cfg), XB[i], YB[i], execution=single) for i in range(2)]
    sb = jax.jit(jax.vmap(lambda X, Y: lwpr.fit(cfg, lwpr.init(cfg), X, Y, execution=ex)))(XB, YB)
    for i in range(2):
        assert _tree_rel(jax.tree_util.tree_map(lambda a: a[i], sb), singles[i]) < 1e-9
    st = singles[0]
    X4, Y4 = jnp.asarray(Xs[:4]), jnp.asarray(Ys[:4])
    nested = jax.vmap(jax.vmap(lambda x, y: lwpr.update(cfg, st, x, y, execution=ex)))
    out = jax.jit(nested)(X4.reshape(2, 2, -1), Y4.reshape(2, 2, -1))
    out = jax.tree_util.tree_map(lambda a: a.reshape((4,) + a.shape[2:]), out)
    for i in range(4):
        si, yi = update_j(cfg, st, X4[i], Y4[i], execution=single)
        assert _tree_rel(jax.tree_util.tree_map(lambda a: a[i], out[0]), si) < 1e-9
        assert rel(out[1][i], yi) < 1e-9


def _growing_8d():
    """An 8-D stream on which PLS adds a projection every ~100 samples (short
    forgetting, a lax add test), so the RFs pass through every width."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (600, 8)) * 0.7 ** np.arange(8)
    Y = (X.sum(axis=1) + 0.001 * rng.standard_normal(600))[:, None]
    kw = dict(n_in=8, init_D=0.1, init_alpha=50.0, add_threshold=5.0, init_lambda=0.95,
              final_lambda=0.95, tau_lambda=0.0)
    return kw, X, Y, X[:20]


@pytest.mark.slow  # about a minute on 2 cores; the 4d_proj reference cases run the width switch by default
def test_proj_widths_equal_all_columns():
    """Computing only the projection columns in use (the default proj_buckets)
    gives the models, predictions and Jacobians that computing all max_proj
    columns gives, while the RFs grow through every width; vmapped over two
    models whose widths differ (the lanes share the widest)."""
    kw, X, Y, Xt = _growing_8d()
    # Model 0 learns the whole stream, model 1 (fewer projections) 100 samples.
    XB = jnp.stack([X, jnp.concatenate([X[:100], jnp.full_like(X[100:], jnp.nan)])])
    YB = jnp.stack([Y, Y])

    cfg = lwpr.LWPRConfig(max_rfs=8, **kw)

    def run(ex):
        def one(X, Y):
            st = lwpr.fit(cfg, lwpr.init(cfg), X, Y, execution=ex)
            ys = jax.vmap(lambda x: (
                lwpr.predict(cfg, st, x, execution=ex), lwpr.jacobian(cfg, st, x, execution=ex),
                jax.jacfwd(lambda v: lwpr.predict(cfg, st, v, execution=ex)[0])(x)))(Xt)
            return st, ys

        return jax.jit(jax.vmap(one))(XB, YB)

    full, ex = lwpr.Execution(proj_buckets=1), lwpr.Execution(proj_buckets=4)
    assert engine._widths(cfg, ex) == (3, 4, 6, 8) and engine._widths(cfg, full) == (8,)
    sf, of = run(full)
    sc, oc = run(ex)
    assert _tree_rel(sc, sf) < 1e-12
    for a, b in zip(jax.tree_util.tree_leaves(oc), jax.tree_util.tree_leaves(of)):
        assert rel(a, b) < 1e-12
    assert int(jnp.max(sf.rfs.n_reg[1])) < int(jnp.max(sf.rfs.n_reg[0])) == 8
    # predict stays differentiable through the width switch: autodiff = analytic Jacobian.
    J, J_ad = oc[1][1], oc[2]
    assert J.shape == J_ad.shape and rel(J_ad, J) < 1e-9


# ---------------------------------------------------------------------------
# Robustness: bad configs, NaN samples, capacity, masking, persistence
# ---------------------------------------------------------------------------

BAD = [
    (dict(n_in=0), "n_in"),
    (dict(n_in=2.0), "n_in"),
    (dict(n_in=2, n_out=0), "n_out"),
    (dict(n_in=2, max_rfs=0), "max_rfs"),
    (dict(n_in=2, init_D=-1.0), "init_D"),
    (dict(n_in=2, init_D=((1.0, 2.0), (2.0, 1.0)), diag_only=False), "init_D"),
    (dict(n_in=2, init_D=((1.0, 0.5), (0.0, 1.0)), diag_only=False), "init_D"),
    (dict(n_in=2, init_D=(1.0, 2.0, 3.0)), "init_D"),
    (dict(n_in=2, init_D=((2.0, 0.5), (0.5, 2.0))), "init_D"),  # diag_only needs diagonal
    (dict(n_in=2, init_alpha=(1.0, -1.0)), "init_alpha"),
    (dict(n_in=2, w_gen=0.0), "w_gen"),
    (dict(n_in=2, w_gen=1.0), "w_gen"),
    (dict(n_in=2, w_prune=0.0), "w_prune"),
    (dict(n_in=2, norm_in=(1.0, 2.0, 3.0)), "norm_in"),
    (dict(n_in=2, norm_in=0.0), "norm_in"),
    (dict(n_in=2, n_out=2, norm_out=(1.0, 2.0, 3.0)), "norm_out"),
    (dict(n_in=2, kernel="triangle"), "kernel"),
    (dict(n_in=3, max_proj=4), "max_proj"),
    (dict(n_in=3, max_proj=1), "max_proj"),
    (dict(n_in=2, init_lambda=1.5), "init_lambda"),
    (dict(n_in=2, init_S2=0.0), "init_S2"),
    (dict(n_in=2, meta="yes"), "meta"),
    (dict(n_in=2, prune_rule="larger"), "prune_rule"),
    (dict(n_in=2, tau_lambda=1.5), "tau_lambda"),
    (dict(n_in=2, penalty=-1.0), "penalty"),
    (dict(n_in=2, add_threshold=0.0), "add_threshold"),
    (dict(n_in=2, w_gen=float("nan")), "w_gen"),
    (dict(n_in=2, max_rfs=2**31), "max_rfs"),
    (dict(n_in=2**31), "n_in"),
]


@pytest.mark.parametrize("kw,field", BAD)
def test_bad_config_raises(kw, field):
    with pytest.raises(ValueError, match=field) as ei:
        lwpr.LWPRConfig(**kw)
    assert repr(kw[field])[:6] in str(ei.value) or str(kw[field])[:6] in str(ei.value)


def test_config_hashable_and_canonical():
    a = lwpr.LWPRConfig(n_in=2, init_D=[[25.0, 0.0], [0.0, 25.0]], diag_only=False,
                        norm_in=[1.0, 2.0])
    b = lwpr.LWPRConfig(n_in=2, init_D=((25.0, 0.0), (0.0, 25.0)), diag_only=False,
                        norm_in=(1.0, 2.0))
    assert a == b and hash(a) == hash(b)
    assert dataclasses.replace(a, meta=True) != a
    c = lwpr.LWPRConfig(n_in=3, init_D=(1.0, 4.0, 9.0), init_alpha=np.ones(3))
    np.testing.assert_allclose(c.init_M_matrix(), np.diag([1.0, 2.0, 3.0]))
    d = lwpr.LWPRConfig(n_in=2, init_D=((4.0, 1.0), (1.0, 3.0)), diag_only=False)
    M = d.init_M_matrix()
    np.testing.assert_allclose(M.T @ M, d.init_D_matrix(), rtol=1e-14)
    assert M[1, 0] == 0.0


@pytest.mark.parametrize("bad", ["x_nan", "y_nan", "x_inf"])
def test_non_finite_sample_skipped(bad):
    cfg, _, _, st, _, Xt = _run_case("cross_full_meta")
    x, y = np.array([0.1, -0.2]), np.array([0.5])
    if bad == "x_nan":
        x[0] = np.nan
    elif bad == "y_nan":
        y[0] = np.nan
    else:
        x[1] = np.inf
    s2, p = update_j(cfg, st, x, y)
    assert int(s2.n_skipped) == int(st.n_skipped) + 1
    assert int(s2.n_updates) == int(st.n_updates)
    np.testing.assert_array_equal(np.asarray(p), 0.0)
    for a, b in zip(jax.tree_util.tree_leaves(s2.rfs), jax.tree_util.tree_leaves(st.rfs)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    s3, _ = update_j(cfg, s2, np.array([0.1, -0.2]), np.array([0.5]))
    assert int(s3.n_updates) == int(st.n_updates) + 1
    assert np.all(np.isfinite(np.asarray(probe_j(cfg, s3, jnp.asarray(Xt))[0])))


def test_capacity_overflow_counted():
    kw = CROSS_DIAG
    rng = np.random.default_rng(5)
    X, Y = ds.cross_2d(rng, 120)
    ref = RefLWPR(max_rfs=6, **kw)
    for x, y in zip(X, Y):
        ref.update(x, y)
    cfg = lwpr.LWPRConfig(max_rfs=6, **kw)
    st = fit_j(cfg, lwpr.init(cfg), X, Y)
    assert int(lwpr.num_rfs(st)[0]) == 6
    assert int(st.n_overflow[0]) == ref.n_overflow[0] > 0
    Xt = rng.uniform(-1, 1, (20, 2))
    y, _, _, J = probe_j(cfg, st, jnp.asarray(Xt))
    assert rel(y, np.stack([ref.predict(x)[0] for x in Xt])) < 1e-8


def _poison(st):
    """Fill every inactive slot with garbage (NaN floats, large ints)."""
    act = st.rfs.active

    def p(a):
        if a.dtype == jnp.bool_:
            return a
        m = act.reshape(act.shape + (1,) * (a.ndim - act.ndim))
        bad = jnp.nan if jnp.issubdtype(a.dtype, jnp.floating) else 1
        return jnp.where(m, a, bad)

    rfs = jax.tree_util.tree_map(p, st.rfs)
    return st._replace(rfs=rfs._replace(trustworthy=jnp.where(act, rfs.trustworthy, True)))


def test_inactive_slots_contribute_nothing():
    cfg, _, _, st, _, Xt = _run_case("cross_full_meta")
    kw, Xs, Ys, _ = _case("cross_full_meta")
    assert int(lwpr.num_rfs(st)[0]) < cfg.max_rfs
    bad = _poison(st)
    a = probe_j(cfg, st, jnp.asarray(Xt))
    b = probe_j(cfg, bad, jnp.asarray(Xt))
    for u, v in zip(a, b):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    # Learn on from both; far-away samples create RFs in poisoned slots.
    Xn = np.concatenate([Xs[:STREAM - 2], np.array([[3.0, 3.0], [-3.0, 3.0]])])
    Yn = np.concatenate([Ys[:STREAM - 2], np.array([[0.0], [0.0]])])
    sa, pa = stream_j(cfg, st, Xn, Yn)
    sb, pb = stream_j(cfg, bad, Xn, Yn)
    np.testing.assert_array_equal(np.asarray(pa), np.asarray(pb))
    assert int(lwpr.num_rfs(sb)[0]) == int(lwpr.num_rfs(sa)[0]) >= int(lwpr.num_rfs(st)[0]) + 2
    act = np.asarray(sa.rfs.active)
    np.testing.assert_array_equal(act, np.asarray(sb.rfs.active))
    for u, v in zip(jax.tree_util.tree_leaves(sa.rfs), jax.tree_util.tree_leaves(sb.rfs)):
        np.testing.assert_array_equal(np.asarray(u)[act], np.asarray(v)[act])
    a = probe_j(cfg, sa, jnp.asarray(Xt))
    b = probe_j(cfg, sb, jnp.asarray(Xt))
    for u, v in zip(a, b):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_activations_and_log_activations():
    cfg, _, _, st, _, Xt = _run_case("cross_full_meta")
    x = jnp.asarray(Xt[3])
    w = np.asarray(lwpr.activations(cfg, st, x))
    lw = np.asarray(lwpr.log_activations(cfg, st, x))
    act = np.asarray(st.rfs.active)
    assert w.shape == (1, cfg.max_rfs)
    np.testing.assert_array_equal(w[~act], 0.0)
    assert np.all(np.isneginf(lw[~act]))
    np.testing.assert_allclose(np.exp(lw[act]), w[act], rtol=1e-12)
    # By hand for the most active RF: w = exp(-(x-c)^T D (x-c) / 2).
    k = int(np.argmax(w[0]))
    d = np.asarray(x) - np.asarray(st.rfs.c[0, k])
    np.testing.assert_allclose(w[0, k], np.exp(-0.5 * d @ np.asarray(st.rfs.D[0, k]) @ d),
                               rtol=1e-12)
    trusted = np.asarray(lwpr.activations(cfg, st, x, trusted_only=True))
    untrusted = act & ~np.asarray(st.rfs.trustworthy)
    np.testing.assert_array_equal(trusted[untrusted], 0.0)
    # Far from every RF: w underflows to 0 but log w stays finite and smooth.
    far = jnp.array([40.0, -35.0])
    assert np.all(np.asarray(lwpr.activations(cfg, st, far))[act] == 0.0)
    lf = np.asarray(lwpr.log_activations(cfg, st, far))
    assert np.all(np.isfinite(lf[act]))
    g = jax.grad(lambda z: jnp.sum(jnp.where(jnp.asarray(act), lwpr.log_activations(
        cfg, st, z), 0.0)))(far)
    assert np.all(np.isfinite(np.asarray(g))) and np.max(np.abs(np.asarray(g))) > 0


def test_empty_model_predicts_zero():
    cfg = lwpr.LWPRConfig(max_rfs=64, **CROSS_FULL)
    st = lwpr.init(cfg)
    y, c, yj, J = probe_j(cfg, st, jnp.zeros((2, 2)))
    np.testing.assert_array_equal(np.asarray(y), 0.0)
    np.testing.assert_array_equal(np.asarray(c), 1e20)
    np.testing.assert_array_equal(np.asarray(J), 0.0)
    assert lwpr.num_rfs(st).tolist() == [0]


def test_save_load_round_trip(tmp_path):
    cfg, _, _, st, _, Xt = _run_case("map3_norm")
    path = tmp_path / "model.npz"
    lwpr.save(path, cfg, st)
    cfg2, st2 = lwpr.load(path)
    assert cfg2 == cfg and hash(cfg2) == hash(cfg)
    la, lb = jax.tree_util.tree_leaves(st), jax.tree_util.tree_leaves(st2)
    assert len(la) == len(lb)
    for a, b in zip(la, lb):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert type(st2) is lwpr.LWPRState
    a = probe_j(cfg, st, jnp.asarray(Xt))
    b = probe_j(cfg2, st2, jnp.asarray(Xt))
    for u, v in zip(a, b):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


# ---------------------------------------------------------------------------
# Strict at the edges: shapes, a state's config, ranges, files, huge samples
# ---------------------------------------------------------------------------

SMALL_CFG = lwpr.LWPRConfig(n_in=2, n_out=1, max_rfs=4)
WIDE_CFG = lwpr.LWPRConfig(n_in=4, n_out=2, max_rfs=4)

SHAPE_CASES = [
    # (config, call, argument named, expected shape in the message)
    (WIDE_CFG, lambda c, s: lwpr.update(c, s, np.zeros((2, 2)), np.zeros(2)), "x", "(4,)"),
    (WIDE_CFG, lambda c, s: lwpr.update(c, s, np.zeros(4), np.zeros(3)), "y", "(2,)"),
    (WIDE_CFG, lambda c, s: lwpr.update(c, s, np.zeros(4), np.zeros((1, 2))), "y", "(2,)"),
    (SMALL_CFG, lambda c, s: lwpr.update(c, s, 0.5, np.zeros(1)), "x", "(2,)"),
    (SMALL_CFG, lambda c, s: lwpr.fit(c, s, np.zeros((200, 2)).T, np.zeros((200, 1))), "X",
     "(T, 2)"),
    (SMALL_CFG, lambda c, s: lwpr.fit(c, s, np.zeros((4, 3)), np.zeros((4, 1))), "X", "(T, 2)"),
    (SMALL_CFG, lambda c, s: lwpr.fit(c, s, np.zeros(8), np.zeros((4, 1))), "X", "(T, 2)"),
    (SMALL_CFG, lambda c, s: lwpr.fit(c, s, np.zeros((4, 2)), np.zeros((5, 1))), "Y", "(4, 1)"),
    (SMALL_CFG, lambda c, s: lwpr.fit(c, s, np.zeros((4, 2)), np.zeros(4)), "Y", "(4, 1)"),
    (SMALL_CFG, lambda c, s: lwpr.predict(c, s, np.zeros((1, 2))), "x", "(2,)"),
    (SMALL_CFG, lambda c, s: lwpr.jacobian(c, s, np.zeros(3)), "x", "(2,)"),
    (SMALL_CFG, lambda c, s: lwpr.activations(c, s, np.zeros((2, 1))), "x", "(2,)"),
    (SMALL_CFG, lambda c, s: lwpr.log_activations(c, s, np.zeros(1)), "x", "(2,)"),
]


@pytest.mark.parametrize("case", range(len(SHAPE_CASES)))
def test_shapes_checked_exactly(case):
    """Every array argument must have its exact shape; the message names the
    argument and the expected shape. Under jit too (raised while tracing,
    before anything compiles)."""
    cfg, call, name, shape = SHAPE_CASES[case]
    st = lwpr.init(cfg)
    with pytest.raises(ValueError, match=re.escape(f"{name} has shape") + ".*"
                       + re.escape(f"expected {shape}")):
        call(cfg, st)
    with pytest.raises(ValueError, match=f"{name} has shape"):
        jax.jit(lambda s: call(cfg, s))(st)


def test_state_of_another_config_rejected():
    """A state carries the config it was made for (static pytree metadata):
    another config with the same shapes is rejected, naming the fields; a
    state whose shapes do not fit is rejected, naming the array. Under jit,
    vmap and after save/load too."""
    st = lwpr.init(SMALL_CFG)
    x, y = np.zeros(2), np.zeros(1)
    other = dataclasses.replace(SMALL_CFG, w_gen=0.3, meta=True)
    for call in (lambda c, s: lwpr.update(c, s, x, y), lambda c, s: lwpr.predict(c, s, x),
                 lambda c, s: lwpr.fit(c, s, np.zeros((3, 2)), np.zeros((3, 1))),
                 lambda c, s: lwpr.jacobian(c, s, x), lambda c, s: lwpr.activations(c, s, x)):
        with pytest.raises(ValueError, match=r"another LWPRConfig: .*meta=False.*w_gen=0\.1"):
            call(other, st)
        with pytest.raises(ValueError, match="another LWPRConfig"):
            jax.jit(lambda s: call(other, s))(st)
    batch = jax.vmap(lambda _: lwpr.init(SMALL_CFG))(jnp.arange(2))
    with pytest.raises(ValueError, match="w_gen"):
        jax.vmap(lambda s: lwpr.update(other, s, x, y))(batch)
    bigger = dataclasses.replace(SMALL_CFG, max_rfs=8)
    with pytest.raises(ValueError, match="another LWPRConfig: max_rfs=4"):
        lwpr.update(bigger, st, x, y)
    loose = st._replace(config=None)  # a state assembled by hand: shapes are still checked
    lwpr.update(SMALL_CFG, loose, x, y)
    with pytest.raises(ValueError, match=r"state\.rfs\.active has shape \(1, 4\), expected "
                                         r"\(1, 8\) for .*max_rfs=8"):
        lwpr.update(bigger, loose, x, y)
    with pytest.raises(TypeError, match="state must be an LWPRState"):
        lwpr.predict(SMALL_CFG, tuple(st), x)
    with pytest.raises(TypeError, match="cfg must be an LWPRConfig"):
        lwpr.init({"n_in": 2})


@pytest.mark.parametrize("cutoff", [1.0, 1.5, -0.1, float("nan"), np.array([0.1, 0.2])])
def test_cutoff_range_checked(cutoff):
    st = lwpr.init(SMALL_CFG)
    for f in (lwpr.predict, lwpr.jacobian):
        with pytest.raises(ValueError, match="cutoff"):
            f(SMALL_CFG, st, np.zeros(2), cutoff)


def test_traced_cutoff_passes():
    st = lwpr.init(SMALL_CFG)
    y, c = jax.jit(lambda co: lwpr.predict(SMALL_CFG, st, jnp.zeros(2), co))(0.5)
    assert float(c[0]) == 1e20


@pytest.mark.parametrize("kw,field", [
    (dict(learn_chunk=-1), "learn_chunk"), (dict(learn_chunk=2.5), "learn_chunk"),
    (dict(proj_buckets=0), "proj_buckets"), (dict(chunk_buckets=0), "chunk_buckets"),
    (dict(batch_pool="shared"), "batch_pool"), (dict(proj_buckets=True), "proj_buckets"),
    (dict(fused=1), "fused"),
])
def test_bad_execution_raises(kw, field):
    with pytest.raises(ValueError, match=f"Execution.{field}"):
        lwpr.Execution(**kw)


def test_execution_is_not_in_the_config():
    """The speed knobs left LWPRConfig: it rejects them, its JSON has none,
    and the model's compile key is the config alone."""
    for k in ("learn_chunk", "chunk_buckets", "proj_buckets", "batch_pool"):
        with pytest.raises(TypeError, match=k):
            lwpr.LWPRConfig(n_in=2, **{k: 1})
        assert k not in SMALL_CFG.to_json()
    st = lwpr.init(SMALL_CFG)
    with pytest.raises(TypeError, match="execution must be"):
        lwpr.update(SMALL_CFG, st, np.zeros(2), np.zeros(1), execution={"learn_chunk": 0})


def test_default_prune_rule_is_wider():
    """Doc step 4: pruning removes the wider RF (smaller trace(D)) by default."""
    assert lwpr.LWPRConfig(n_in=2).prune_rule == "wider"
    assert lwpr.rule.prune_first(lwpr.LWPRConfig(n_in=2, diag_only=True),
                                 jnp.array([1.0, 1.0]), jnp.array([5.0, 5.0]))
    assert not lwpr.rule.prune_first(lwpr.LWPRConfig(n_in=2, prune_rule="narrower"),
                                     jnp.array([1.0, 1.0]), jnp.array([5.0, 5.0]))


def _huge_runs(dt):
    """A cross model learned, then a sample with y = 1e30 (and one with
    x = 1e30), then more of the stream; confidences along the way."""
    kw, Xs, Ys, Xt = _case("cross_full_meta")
    cfg = lwpr.LWPRConfig(max_rfs=16, **kw)
    X, Y = Xs[:200].astype(dt), Ys[:200].astype(dt)
    st = fit_j(cfg, lwpr.init(cfg), X[:100], Y[:100])
    st, p = update_j(cfg, st, X[0], np.array([1e30], dt))
    st, _ = update_j(cfg, st, np.array([1e30, 0.0], dt), Y[0])
    after = fit_j(cfg, st, X[100:], Y[100:])
    conf = np.stack([np.asarray(lwpr.predict(cfg, after, x)[1]) for x in Xt[:4].astype(dt)])
    return st, p, after, conf


@pytest.mark.slow
def test_huge_sample_leaves_no_nan():
    """y = 1e30 in float32 squares past the float32 range: such a sample is
    skipped (counted) instead of leaving inf/NaN statistics and a NaN
    confidence behind; in float64 it is learned and the model stays finite."""
    with jax.enable_x64(False):
        st, p, after, conf = _huge_runs(np.float32)
        assert int(st.n_skipped) == 2 and np.all(np.asarray(p) == 0.0)
        assert np.all(np.isfinite(conf))
        for leaf in jax.tree_util.tree_leaves(after.rfs):
            assert np.all(np.isfinite(np.asarray(leaf)))
    st, _, after, conf = _huge_runs(np.float64)
    assert int(st.n_skipped) == 0
    assert not np.any(np.isnan(conf))


def _rewrite(src, dst, **changes):
    """A copy of the model file src at dst with some entries replaced."""
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    with open(dst, "wb") as f:
        np.savez(f, **arrays)


def test_load_rejects_what_is_not_a_model(tmp_path):
    """Empty, truncated, foreign (.npz of other arrays, .npy, text) files and
    a stored config that is not a valid config: "not an LWPR model: PATH
    (reason)"."""
    st = lwpr.init(SMALL_CFG)
    good = tmp_path / "good.npz"
    lwpr.save(good, SMALL_CFG, st)
    data = good.read_bytes()
    cases = {"empty.npz": b"", "truncated.npz": data[: len(data) // 2],
             "head.npz": data[:100], "text.npz": b"hello\n"}
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    np.save(tmp_path / "single.npy", np.zeros(3))
    _rewrite(good, tmp_path / "badjson.npz", __config__=np.asarray("{not json"))
    _rewrite(good, tmp_path / "badfield.npz", __config__=np.asarray(
        json.dumps(dict(json.loads(SMALL_CFG.to_json()), w_gen=2.0))))
    _rewrite(good, tmp_path / "unknown.npz", __config__=np.asarray(
        json.dumps(dict(json.loads(SMALL_CFG.to_json()), colour="red"))))
    names = list(cases) + ["foreign.npz", "single.npy", "badjson.npz", "badfield.npz",
                           "unknown.npz"]
    for name in names:
        path = tmp_path / name
        with pytest.raises(ValueError, match=re.escape(f"not an LWPR model: {path} (")):
            lwpr.load(path)
    with pytest.raises(FileNotFoundError):
        lwpr.load(tmp_path / "missing.npz")


def test_load_names_the_disagreeing_field(tmp_path):
    """A stored config that disagrees with the arrays (max_rfs, n_in,
    diag_only) names the array and the config fields; an array of the wrong
    kind of dtype names it too. A file whose config still carries the
    execution knobs of older files loads."""
    st = lwpr.init(SMALL_CFG)
    good = tmp_path / "good.npz"
    lwpr.save(good, SMALL_CFG, st)
    d = json.loads(SMALL_CFG.to_json())
    for change, pattern in ((dict(max_rfs=8), r"array rfs\.\w+ has shape \(1, 4.*max_rfs=8"),
                            (dict(n_in=3, norm_in=1.0), r"array rfs\.\w+ has shape .*n_in=3"),
                            (dict(diag_only=False), r"array rfs\.M has shape .*diag_only=False")):
        path = tmp_path / "bad.npz"
        _rewrite(good, path, __config__=np.asarray(json.dumps(dict(d, **change))))
        with pytest.raises(ValueError, match=pattern):
            lwpr.load(path)
    path = tmp_path / "dtype.npz"
    _rewrite(good, path, **{"rfs.n_reg": np.zeros((1, 4), np.float64)})
    with pytest.raises(ValueError, match=r"rfs\.n_reg has dtype float64"):
        lwpr.load(path)
    for arr, value, pattern in (("rfs.c", np.nan, r"rfs\.c has non-finite values"),
                                ("rfs.D", np.inf, r"rfs\.D has non-finite values"),
                                ("n_updates", -5, r"n_updates has negative values \(min -5\)"),
                                ("rfs.n_reg", 99, r"rfs\.n_reg exceeds max_proj")):
        with np.load(good) as z:
            a = z[arr].copy()
        a.flat[0] = value
        path = tmp_path / "values.npz"
        _rewrite(good, path, **{arr: a})
        with pytest.raises(ValueError, match=pattern):
            lwpr.load(path)
    old = tmp_path / "old.npz"
    _rewrite(good, old, __config__=np.asarray(json.dumps(dict(d, learn_chunk=0,
                                                              batch_pool="auto"))))
    cfg2, st2 = lwpr.load(old)
    assert cfg2 == SMALL_CFG and st2.config == SMALL_CFG


def test_layout_rule_apart_from_engine():
    """The rule imports nothing of the engine; the public names stay where
    they were."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(lwpr.rule))
    imported = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    imported += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert imported and not any("engine" in m for m in imported), imported
    for name in ("init", "update", "predict", "jacobian", "activations", "log_activations",
                 "fit", "num_rfs", "save", "load", "LWPRConfig", "LWPRState", "RFState",
                 "Execution"):
        assert callable(getattr(lwpr, name)), name
