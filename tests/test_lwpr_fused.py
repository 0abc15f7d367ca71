"""The fused fit kernels (jlearn.learners.lwpr.fused) against lwpr.fit on the CPU.

lwpr.fit matches the float64 reference library (test_lwpr.py); here the fused
kernels in float64, the C++ one ("cpu") and the Pallas one interpreted
("interpret"), must give lwpr.fit's state field for field: the same RFs in
the same slots, the same counters, floats equal to rounding.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.learners import datasets as ds
from jlearn.learners import lwpr
from jlearn.learners.lwpr import fused

CROSS = dict(n_in=2, init_D=25.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=True,
             meta_rate=250.0)
# Pruning under the bisquare kernel with the diagonal metric (doc, step 4).
PRUNE = dict(n_in=2, init_D=20.0, init_alpha=250.0, w_gen=0.2, diag_only=True, meta=True,
             kernel="bisquare", w_prune=0.5)
# Three outputs with normalisation.
MAP3 = dict(n_in=2, n_out=3, init_D=100.0, init_alpha=50.0, diag_only=True,
            norm_in=(2.0, 0.5), norm_out=(2.0, 2.0, 1.0))
# A wide RF on anisotropic inputs: PLS adds projections, max_proj = 2 refuses the third.
PROJ = dict(n_in=4, init_D=0.1, init_alpha=50.0, diag_only=False, max_proj=2)
# More inputs than rule.SMALL with the diagonal metric (the C++ kernel's sums written out).
WIDE = dict(n_in=12, init_D=0.5, init_alpha=50.0, w_gen=0.2, diag_only=True, max_proj=4)

fit_j = jax.jit(lwpr.fit, static_argnums=0)


@functools.partial(jax.jit, static_argnums=(0, 4, 5, 6))
def fused_j(cfg, state, X, Y, kernel="interpret", block=8, slots=None):
    return fused.fit(cfg, state, X, Y, block=block, slots=slots, interpret=kernel == "interpret")


ON_CPU = pytest.mark.skipif(jax.default_backend() != "cpu",
                            reason="the C++ kernel is the CPU backend's")


def slow(*args):
    return pytest.param(*args, marks=pytest.mark.slow)


def cpu(*args):
    return pytest.param(*args, marks=ON_CPU)


def gpu(*args):
    return pytest.param(*args, marks=pytest.mark.skipif(
        jax.default_backend() != "gpu", reason="the compiled Pallas kernel is a GPU's"))


def _stream(kind, rng, n):
    if kind == "wide":
        X = rng.uniform(-1, 1, (n, 12)) * np.linspace(1.0, 0.2, 12)
        return X, (np.sin(2 * X[:, 0]) + X[:, 1] * X[:, 2])[:, None]
    if kind == "map3":
        X, Y = ds.map_2d_3d(rng, n)
        return X * np.array([2.0, 0.5]), Y
    if kind == "proj":
        X = rng.uniform(-1, 1, (n, 4)) * np.array([1.0, 0.5, 0.25, 0.1])
        return X, (X.sum(axis=1) + 0.001 * rng.standard_normal(n))[:, None]
    return ds.cross_2d(rng, n)


def assert_same_state(got, want, tol=1e-10):
    """got equals want: bool/int fields and counters exactly, floats to tol
    (normwise relative, per field)."""
    for name, a, b in zip(lwpr.RFState._fields, got.rfs, want.rfs):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape, name
        if a.dtype.kind in "bi":
            np.testing.assert_array_equal(a, b, err_msg=name)
        elif b.size:
            scale = max(float(np.max(np.abs(b))), 1e-300)
            assert float(np.max(np.abs(a - b))) / scale < tol, name
    for a, b in zip(got.counters, want.counters):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("kind, kw, n, max_rfs, kernel", [
    cpu("cross", CROSS, 300, 12, "cpu"),
    cpu("cross", PRUNE, 300, 24, "cpu"),
    cpu("map3", MAP3, 300, 16, "cpu"),
    cpu("proj", PROJ, 800, 8, "cpu"),
    ("cross", CROSS, 300, 12, "interpret"),
    slow("cross", PRUNE, 300, 24, "interpret"),
    slow("map3", MAP3, 300, 16, "interpret"),
    slow("proj", PROJ, 800, 8, "interpret"),
])
def test_fused_fit_equals_fit(kind, kw, n, max_rfs, kernel):
    """From an empty model over a stream that adds RFs (and, per config,
    prunes, overflows the slots or refuses projections), then on from the
    trained state."""
    cfg = lwpr.LWPRConfig(max_rfs=max_rfs, **kw)
    rng = np.random.default_rng(7)
    X, Y = map(jnp.asarray, _stream(kind, rng, n))
    want = fit_j(cfg, lwpr.init(cfg), X, Y)
    got = fused_j(cfg, lwpr.init(cfg), X, Y, kernel)
    assert_same_state(got, want)
    X2, Y2 = map(jnp.asarray, _stream(kind, rng, n))
    want = fit_j(cfg, want, X2, Y2)
    assert_same_state(fused_j(cfg, got, X2, Y2, kernel), want)
    if kw is PRUNE:
        assert int(want.n_pruned[0]) > 0
    if kw is PROJ:
        assert int(jnp.max(jnp.where(want.rfs.active, want.rfs.n_reg, 0))) == 2
        assert int(want.n_proj_overflow[0]) > 0
    if kw is CROSS:
        assert int(want.n_overflow[0]) > 0  # 12 slots are too few: overflow counted


def _small():
    return lwpr.LWPRConfig(max_rfs=10, **CROSS)


@functools.lru_cache(maxsize=None)
def _batch():
    """Four models on streams of their own, and their separate fits."""
    cfg = _small()
    rng = np.random.default_rng(3)
    streams = [_stream("cross", rng, 80) for _ in range(4)]
    X = jnp.asarray(np.stack([s[0] for s in streams]))
    Y = jnp.asarray(np.stack([s[1] for s in streams]))
    st0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (4,) + a.shape), lwpr.init(cfg))
    want = jax.vmap(lambda s, x, y: fit_j(cfg, s, x, y))(st0, X, Y)
    return cfg, st0, X, Y, want


@pytest.mark.parametrize("kernel, slots", [cpu("cpu", None), ("interpret", 1),
                                           slow("interpret", 4)])
def test_vmap_is_one_call_equal_to_separate_fits(kernel, slots):
    """A batch equals each model's own fit (the Pallas kernel's slots visited
    1 or 4 at a time: 10 slots, the last visit padded)."""
    cfg, st0, X, Y, want = _batch()
    got = jax.jit(jax.vmap(lambda s, x, y: fused.fit(
        cfg, s, x, y, block=4, slots=slots, interpret=kernel == "interpret")))(st0, X, Y)
    assert_same_state(got, want)


@pytest.mark.parametrize("kernel", [cpu("cpu"), slow("interpret")])
def test_nested_vmap_is_one_call(kernel):
    cfg, st0, X, Y, want = _batch()
    split = lambda a: a.reshape((2, 2) + a.shape[1:])  # noqa: E731
    nested = jax.jit(jax.vmap(jax.vmap(lambda s, x, y: fused.fit(
        cfg, s, x, y, block=4, interpret=kernel == "interpret"))))(
        *jax.tree_util.tree_map(split, (st0, X, Y)))
    assert_same_state(jax.tree_util.tree_map(lambda a: a.reshape((4,) + a.shape[2:]), nested),
                      want)


@pytest.mark.parametrize("kernel", [cpu("cpu"), slow("interpret")])
def test_skipped_samples_count_and_change_nothing(kernel):
    cfg = _small()
    X, Y = map(np.array, _stream("cross", np.random.default_rng(5), 60))
    X[10, 0] = np.nan
    Y[20, 0] = 1e100
    X, Y = jnp.asarray(X), jnp.asarray(Y)
    want = fit_j(cfg, lwpr.init(cfg), X, Y)
    got = fused_j(cfg, lwpr.init(cfg), X, Y, kernel)
    assert int(got.n_skipped) == 2 and int(got.n_updates) == 58
    assert_same_state(got, want)


@ON_CPU
def test_cpu_kernel_in_scan_equals_one_call():
    """Calls inside lax.scan, a chunk of the stream each, continue one
    another: the state after them is that of one call over the stream."""
    cfg = _small()
    X, Y = map(jnp.asarray, _stream("cross", np.random.default_rng(9), 120))
    whole = fused_j(cfg, lwpr.init(cfg), X, Y, "cpu")
    chunks = jax.jit(lambda s, X, Y: jax.lax.scan(
        lambda s, xy: (fused.fit(cfg, s, *xy), None), s,
        (X.reshape(4, 30, 2), Y.reshape(4, 30, 1)))[0])(lwpr.init(cfg), X, Y)
    assert_same_state(chunks, whole, tol=1e-300)  # bit for bit


def test_bad_arguments_named_before_compile():
    cfg = _small()
    st = lwpr.init(cfg)
    X, Y = jnp.zeros((5, 2)), jnp.zeros((5, 1))
    with pytest.raises(ValueError, match="block=12"):
        fused.fit(cfg, st, X, Y, block=12, interpret=True)
    with pytest.raises(ValueError, match="slots=3"):
        fused.fit(cfg, st, X, Y, slots=3, interpret=True)
    with pytest.raises(ValueError, match=r"X has shape \(2, 5\)"):
        fused.fit(cfg, st, X.T, Y, interpret=True)
    other = lwpr.LWPRConfig(max_rfs=10, **dict(CROSS, w_gen=0.3))
    with pytest.raises(ValueError):
        fused.fit(other, st, X, Y, interpret=True)
    wide = lwpr.LWPRConfig(n_in=9, max_rfs=4)
    with pytest.raises(ValueError, match="n_in=9"):
        fused.fit(wide, lwpr.init(wide), jnp.zeros((5, 9)), Y, interpret=True)


def test_too_wide_names_what_each_kernel_takes():
    """The kernels take inputs and projections up to rule.SMALL; the C++ one also up to
    CPU_MAX_IN inputs with the diagonal metric (the full one's products are XLA's)."""
    def cfg(n, diag=True, proj=4):
        return lwpr.LWPRConfig(n_in=n, max_rfs=4, diag_only=diag, max_proj=proj)

    for kernel in ("cpu", "gpu", "interpret"):
        assert fused.too_wide(cfg(8, diag=False), kernel) is None
    assert fused.too_wide(cfg(fused.CPU_MAX_IN), "cpu") is None
    assert "n_in=65" in fused.too_wide(cfg(fused.CPU_MAX_IN + 1), "cpu")
    assert "diag_only=False" in fused.too_wide(cfg(9, diag=False), "cpu")
    assert "max_proj=9" in fused.too_wide(cfg(12, proj=9), "cpu")
    for kernel in ("gpu", "interpret"):
        assert "n_in=9" in fused.too_wide(cfg(9), kernel)
    if jax.default_backend() == "cpu":
        assert fused.unavailable(cfg(32)) in (None, fused.unavailable(cfg(4)))
        with pytest.raises(ValueError, match="n_in=65"):
            fused.update(cfg(65), fused.to_kstate(cfg(65), lwpr.init(cfg(65))),
                         jnp.zeros(65), jnp.zeros(1))


def test_auto_slots():
    assert [fused.auto_slots(n) for n in (1, 1024, 8192, 16384, 32768, 10 ** 6)] == [
        4, 4, 4, 2, 1, 1]


@pytest.mark.skipif(jax.default_backend() not in ("cpu", "gpu"),
                    reason="compiled kernels: C++ on a CPU, Triton on a GPU")
@pytest.mark.parametrize("kind, kw, max_rfs", [("cross", CROSS, 24), slow("cross", PRUNE, 24),
                                               slow("map3", MAP3, 16), slow("proj", PROJ, 8)])
def test_compiled_kernel_equals_fit_in_float32(kind, kw, max_rfs):
    """The backend's compiled kernel in float32, 64 models of 400 samples each
    from empty: the same RFs in the same slots and counters as lwpr.fit in
    float32, and floats about as close to lwpr.fit in float64 as lwpr.fit's
    own float32 ones (root mean square over the batch within 8x: float32
    rounding, which these streams amplify to ~1e-3 in U, whichever code
    rounds; the two differ in the order of some sums and in exp)."""
    rng = np.random.default_rng(1)
    streams = [_stream(kind, rng, 400) for _ in range(64)]
    X = np.stack([s[0] for s in streams])
    Y = np.stack([s[1] for s in streams])
    fit_b = lambda cfg: jax.jit(jax.vmap(lambda s, x, y: lwpr.fit(cfg, s, x, y)))  # noqa: E731
    batch = lambda st: jax.tree_util.tree_map(  # noqa: E731
        lambda a: jnp.broadcast_to(a, (64,) + a.shape), st)
    cfg = lwpr.LWPRConfig(max_rfs=max_rfs, **kw)
    exact = fit_b(cfg)(batch(lwpr.init(cfg)), jnp.asarray(X), jnp.asarray(Y))
    with jax.enable_x64(False):
        cfg = lwpr.LWPRConfig(max_rfs=max_rfs, **kw)
        X, Y = jnp.asarray(X, jnp.float32), jnp.asarray(Y, jnp.float32)
        st0 = batch(lwpr.init(cfg))
        want = fit_b(cfg)(st0, X, Y)
        got = jax.jit(jax.vmap(lambda s, x, y: fused.fit(cfg, s, x, y)))(st0, X, Y)
    def rms(a, b=0.0):
        return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))

    for name, g, w, e in zip(lwpr.RFState._fields, got.rfs, want.rfs, exact.rfs):
        g, w, e = np.asarray(g), np.asarray(w), np.asarray(e)
        if w.dtype.kind in "bi":
            np.testing.assert_array_equal(g, w, err_msg=name)
        elif w.size:
            assert rms(g, e) <= 8 * rms(w, e) + 1e-6 * rms(e), name
    for a, b in zip(got.counters, want.counters):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --------------------------------------------------------------------------
# One sample at a time: fused.KState, fused.update / predict / jacobian
# --------------------------------------------------------------------------


def _block(kernel):
    return 32 if kernel == "gpu" else 4  # a warp of threads on a GPU


def _scan_update(cfg, kernel):
    """jit(lax.scan of one update per sample): lwpr.update (kernel "xla") or
    fused.update on a KState; returns (state, y_preds)."""
    if kernel == "xla":
        return jax.jit(lambda s, X, Y: jax.lax.scan(
            lambda s, xy: lwpr.update(cfg, s, *xy), s, (X, Y)))
    return jax.jit(lambda s, X, Y: jax.lax.scan(
        lambda s, xy: fused.update(cfg, s, *xy, block=_block(kernel),
                                   interpret=kernel == "interpret"), s, (X, Y)))


def test_kstate_round_trip_is_exact():
    cfg = lwpr.LWPRConfig(max_rfs=16, **MAP3)
    X, Y = map(jnp.asarray, _stream("map3", np.random.default_rng(2), 100))
    st = fit_j(cfg, lwpr.init(cfg), X, Y)
    ks = fused.to_kstate(cfg, st)
    assert ks.fl.shape == (3, 16, fused.layout(cfg, "float64").row)
    assert_same_state(fused.from_kstate(cfg, ks), st, tol=1e-300)


@pytest.mark.parametrize("kind, kw, n, max_rfs, kernel", [
    cpu("cross", CROSS, 300, 12, "cpu"),
    cpu("cross", PRUNE, 300, 24, "cpu"),
    cpu("map3", MAP3, 300, 16, "cpu"),
    cpu("proj", PROJ, 800, 8, "cpu"),
    cpu("wide", WIDE, 300, 16, "cpu"),
    ("map3", MAP3, 60, 8, "interpret"),
    slow("cross", PRUNE, 300, 24, "interpret"),
    gpu("cross", PRUNE, 300, 24, "gpu"),
    gpu("map3", MAP3, 300, 16, "gpu"),
])
def test_update_in_scan_equals_update(kind, kw, n, max_rfs, kernel):
    """fused.update once per sample inside lax.scan, from an empty model and
    on from the trained one: the state and every y_pred of lwpr.update's
    (float64, to rounding), the state that of lwpr.fit."""
    cfg = lwpr.LWPRConfig(max_rfs=max_rfs, **kw)
    rng = np.random.default_rng(7)
    ref, got = _scan_update(cfg, "xla"), _scan_update(cfg, kernel)
    want, ks = lwpr.init(cfg), fused.to_kstate(cfg, lwpr.init(cfg))
    for _ in range(2):
        X, Y = map(jnp.asarray, _stream(kind, rng, n))
        st = want
        want, y_want = ref(want, X, Y)
        ks, y_got = got(ks, X, Y)
        assert isinstance(ks, fused.KState)
        assert_same_state(fused.from_kstate(cfg, ks), want)
        assert_same_state(fused.from_kstate(cfg, ks), fit_j(cfg, st, X, Y))
        np.testing.assert_allclose(np.asarray(y_got), np.asarray(y_want), rtol=1e-10,
                                   atol=1e-12)
    assert float(jnp.max(jnp.abs(y_want))) > 0  # trustworthy RFs predicted
    if kw is PRUNE and kernel in ("cpu", "gpu"):
        assert int(want.n_pruned[0]) > 0


@pytest.mark.parametrize("kernel", [cpu("cpu"), slow("interpret"), gpu("gpu")])
def test_update_vmap_equals_separate_updates(kernel):
    """Four models, each its own stream, one vmapped update per sample (one
    kernel call for the batch) in lax.scan, and nested vmap: each model's own
    updates."""
    cfg, st0, X, Y, want = _batch()
    ks0 = jax.vmap(lambda s: fused.to_kstate(cfg, s))(st0)

    def run(ks, X, Y):  # X (4, T, n): a sample of every model per step
        step = jax.vmap(lambda s, x, y: fused.update(cfg, s, x, y, block=_block(kernel),
                                                     interpret=kernel == "interpret"))
        return jax.lax.scan(lambda s, xy: step(s, *xy), ks,
                            (jnp.swapaxes(X, 0, 1), jnp.swapaxes(Y, 0, 1)))

    ks, y_pred = jax.jit(run)(ks0, X, Y)
    assert_same_state(jax.vmap(lambda k: fused.from_kstate(cfg, k))(ks), want)
    ref = jax.vmap(lambda s, X, Y: _scan_update(cfg, "xla")(s, X, Y)[1])(st0, X, Y)
    np.testing.assert_allclose(np.asarray(jnp.swapaxes(y_pred, 0, 1)), np.asarray(ref),
                               rtol=1e-10, atol=1e-12)
    split = lambda a: a.reshape((2, 2) + a.shape[1:])  # noqa: E731
    nested = jax.jit(jax.vmap(jax.vmap(lambda s, x, y: fused.update(
        cfg, s, x, y, block=_block(kernel), interpret=kernel == "interpret")[0])))(
        *jax.tree_util.tree_map(split, (ks0, X[:, 0], Y[:, 0])))
    one = jax.vmap(lambda s, x, y: lwpr.update(cfg, s, x, y)[0])(st0, X[:, 0], Y[:, 0])
    assert_same_state(jax.vmap(lambda k: fused.from_kstate(cfg, k))(
        jax.tree_util.tree_map(lambda a: a.reshape((4,) + a.shape[2:]), nested)), one)


@ON_CPU
def test_update_skips_a_bad_sample():
    cfg = _small()
    X, Y = map(jnp.asarray, _stream("cross", np.random.default_rng(5), 40))
    st = fit_j(cfg, lwpr.init(cfg), X, Y)
    ks = fused.to_kstate(cfg, st)
    for x, y in ((jnp.array([np.nan, 0.0]), Y[0]), (X[0], jnp.array([1e100]))):
        ks2, y_pred = jax.jit(lambda s, x, y: fused.update(cfg, s, x, y))(ks, x, y)
        assert float(y_pred[0]) == 0.0
        got = fused.from_kstate(cfg, ks2)
        assert int(got.n_skipped) == 1 and int(got.n_updates) == 40
        assert_same_state(got._replace(n_skipped=st.n_skipped), st, tol=1e-300)


def test_predict_and_jacobian_equal_lwpr():
    cfg = lwpr.LWPRConfig(max_rfs=16, **MAP3)
    X, Y = map(jnp.asarray, _stream("map3", np.random.default_rng(4), 300))
    st = fit_j(cfg, lwpr.init(cfg), X, Y)
    ks = fused.to_kstate(cfg, st)
    xs = X[:5]
    for fn in ("predict", "jacobian"):
        got = jax.jit(jax.vmap(lambda x, fn=fn: getattr(fused, fn)(cfg, ks, x)))(xs)
        want = jax.jit(jax.vmap(lambda x, fn=fn: getattr(lwpr, fn)(cfg, st, x)))(xs)
        np.testing.assert_allclose(np.asarray(got[0]), np.asarray(want[0]), rtol=1e-12,
                                   atol=1e-14)
        # The confidence is the root of a difference that cancels to rounding
        # (1e-17 here: 3e-9 after the root).
        np.testing.assert_allclose(np.asarray(got[1]), np.asarray(want[1]), rtol=1e-10,
                                   atol=1e-14 if fn == "jacobian" else 1e-7)


def test_activations_on_the_rows_equal_lwpr():
    """fused.activations / log_activations read c and D off the rows: lwpr's values on the
    same model (every slot, trusted only or not) and the same gradient in x."""
    cfg = lwpr.LWPRConfig(max_rfs=16, **MAP3)
    X, Y = map(jnp.asarray, _stream("map3", np.random.default_rng(6), 30))
    st = fit_j(cfg, lwpr.init(cfg), X, Y)
    ks = fused.to_kstate(cfg, st)
    assert int(jnp.sum(st.rfs.active)) > 3 and bool(jnp.any(st.rfs.active & ~st.rfs.trustworthy))
    for fn in ("activations", "log_activations"):
        for trusted in (False, True):
            got = jax.jit(jax.vmap(lambda x: getattr(fused, fn)(cfg, ks, x, trusted)))(X[:5])
            want = jax.jit(jax.vmap(lambda x: getattr(lwpr, fn)(cfg, st, x, trusted)))(X[:5])
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    g = jax.jit(jax.grad(lambda x: jnp.max(fused.log_activations(cfg, ks, x, True))))(X[0])
    w = jax.jit(jax.grad(lambda x: jnp.max(lwpr.log_activations(cfg, st, x, True))))(X[0])
    np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_kstate_bad_arguments_named():
    cfg = _small()
    ks = fused.to_kstate(cfg, lwpr.init(cfg))
    with pytest.raises(TypeError, match="fused.KState"):
        fused.update(cfg, lwpr.init(cfg), jnp.zeros(2), jnp.zeros(1))
    with pytest.raises(ValueError, match=r"x has shape \(3,\)"):
        fused.update(cfg, ks, jnp.zeros(3), jnp.zeros(1))
    other = lwpr.LWPRConfig(max_rfs=10, **dict(CROSS, w_gen=0.3))
    with pytest.raises(ValueError, match="w_gen"):
        fused.update(other, ks, jnp.zeros(2), jnp.zeros(1))
    with pytest.raises(ValueError, match="block=3"):
        fused.update(cfg, ks, jnp.zeros(2), jnp.zeros(1), block=3, interpret=True)


TRACES = []


def _kept_update(cfg, ks, x, y):
    """One fused update, counted when traced (for the kept-program test)."""
    TRACES.append(1)
    return fused.update(cfg, ks, x, y)


KEPT = textwrap.dedent("""
    import sys, jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import tests.test_lwpr_fused as t
    from jlearn.learners import lwpr
    from jlearn.learners.lwpr import fused
    from jlearn.runner import programs
    cfg = t._small()
    ks = fused.to_kstate(cfg, lwpr.init(cfg))
    f = programs.jit(t._kept_update, static_argnums=0)
    ks, y = f(cfg, ks, np.array([0.1, 0.2]), np.array([0.3]))
    ks, y = f(cfg, ks, np.array([0.1, 0.25]), np.array([0.4]))
    print("traces", len(t.TRACES), "y", *np.asarray(y).tolist())
""")


@ON_CPU
def test_a_kept_program_with_the_cpu_kernel_loads_in_a_new_process(tmp_path):
    """jlearn.runner.programs keeps a program that calls the C++ kernel; a new process
    registers the built kernels and loads it without tracing (not compiling it
    again), with the same result."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")

    def run():
        r = subprocess.run([sys.executable, "-c", KEPT, str(tmp_path)], cwd=root, env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        return [ln for ln in r.stdout.splitlines() if ln.startswith("traces")][0].split()

    made, loaded = run(), run()
    assert made[1] == "1" and loaded[1] == "0", (made, loaded)
    assert made[3:] == loaded[3:]
