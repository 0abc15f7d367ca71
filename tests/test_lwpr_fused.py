"""The fused fit kernels (jlearn.lwpr.fused) against lwpr.fit on the CPU.

lwpr.fit matches the float64 reference library (test_lwpr.py); here the fused
kernels in float64, the C++ one ("cpu") and the Pallas one interpreted
("interpret"), must give lwpr.fit's state field for field: the same RFs in
the same slots, the same counters, floats equal to rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn import datasets as ds
from jlearn import lwpr
from jlearn.lwpr import fused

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


def _stream(kind, rng, n):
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
