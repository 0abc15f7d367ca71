"""The learner interface: each learner against the contract, LWPR against
jlearn.learners.lwpr itself, the MLP against a float64 NumPy forward pass, closed
forms of its readiness rule and an online fit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.learners import datasets, learner, lwpr, mlp

N_IN, N_OUT = 2, 3


def _lwpr_cfg():
    return learner.LWPRLearner(lwpr.LWPRConfig(n_in=N_IN, n_out=N_OUT, max_rfs=24, init_D=25.0,
                                               w_gen=0.2, norm_in=2.0), cutoff=0.001)


def _mlp_cfg(**kw):
    base = dict(n_in=N_IN, n_out=N_OUT, hidden=(8,), ensemble=2, batch=4, window=32,
                steps_per_sample=2, learning_rate=1e-2, norm_in=2.0, radius=0.1)
    base.update(kw)
    return mlp.MLPConfig(**base)


CFGS = {"lwpr": _lwpr_cfg, "mlp": _mlp_cfg}

_fit = jax.jit(learner.fit, static_argnums=0)
_update = jax.jit(learner.update, static_argnums=0)
_predict = jax.jit(learner.predict, static_argnums=0)
_jacobian = jax.jit(learner.jacobian, static_argnums=0)
_readiness = jax.jit(learner.readiness, static_argnums=0)
_log_readiness = jax.jit(learner.log_readiness, static_argnums=0)


def _data(n, seed=0):
    X, Y = datasets.map_2d_3d(np.random.default_rng(seed), n=n, noise=0.0)
    return jnp.asarray(X), jnp.asarray(Y)


@pytest.fixture(scope="module", params=sorted(CFGS))
def trained(request):
    """(name, cfg, state after 40 samples, the samples)."""
    cfg = CFGS[request.param]()
    X, Y = _data(40)
    s, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(3)), X, Y)
    return request.param, cfg, s, (X, Y)


def _close(a, b, rtol=1e-10, atol=1e-12):
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=rtol, atol=atol)


def test_contract_shapes_and_dtypes(trained):
    _, cfg, s, (X, Y) = trained
    fdt = jnp.asarray(0.0).dtype
    sd = lambda shape, dt=fdt: jax.ShapeDtypeStruct(shape, dt)
    shape_of = lambda f, *a: jax.eval_shape(lambda *b: f(cfg, *b), *a)
    s0 = shape_of(learner.init, jax.random.PRNGKey(0))
    s1, y_pred = shape_of(learner.update, s, X[0], Y[0])
    assert jax.tree_util.tree_structure(s1) == jax.tree_util.tree_structure(s0)
    for a, b, c in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s0),
                       jax.tree_util.tree_leaves(s)):
        assert (a.shape, a.dtype) == (b.shape, b.dtype) == (c.shape, c.dtype)
    assert y_pred == sd((N_OUT,))
    assert shape_of(learner.predict, s, X[1]) == (sd((N_OUT,)), sd((N_OUT,)))
    assert shape_of(learner.jacobian, s, X[1]) == (sd((N_OUT,)), sd((N_OUT, N_IN)))
    assert shape_of(learner.readiness, s, X[1]) == sd(())
    assert shape_of(learner.log_readiness, s, X[1]) == sd(())
    assert shape_of(learner.size, s) == sd((), jnp.int32)
    assert shape_of(learner.overflow, s) == sd((), jnp.int32)
    assert int(learner.size(cfg, s)) > 0
    assert int(learner.size(cfg, learner.init(cfg, jax.random.PRNGKey(0)))) == 0
    _, conf = _predict(cfg, s, X[1] + 0.01)
    assert np.all(np.asarray(conf) >= 0)


def test_jit_equals_eager(trained):
    """The interface's functions, eager and jitted. (LWPR's own update,
    predict and Jacobian are checked so in test_lwpr.py, and the learner's
    are the same programs: test_lwpr_learner_equals_lwpr.)"""
    name, cfg, s, (X, Y) = trained
    x = X[5] + 0.02
    fns = [(learner.readiness, _readiness), (learner.log_readiness, _log_readiness)]
    if name == "mlp":
        s_e, yp_e = learner.update(cfg, s, x, Y[5])
        s_j, yp_j = _update(cfg, s, x, Y[5])
        _close((s_e, yp_e), (s_j, yp_j), rtol=1e-9, atol=1e-12)
        s = s_e
        fns += [(learner.predict, _predict), (learner.jacobian, _jacobian)]
    for eager, jitted in fns:
        _close(eager(cfg, s, x), jitted(cfg, s, x), rtol=1e-9, atol=1e-12)


def test_vmap_over_states_equals_single(trained):
    _, cfg, _, _ = trained
    B, T = 2, 40  # T as the fixture's: the single runs reuse its compiled fit
    keys = jax.random.split(jax.random.PRNGKey(7), B)
    X, Y = _data(B * T, seed=5)
    X, Y = X.reshape(B, T, N_IN), Y.reshape(B, T, N_OUT)
    init_b = jax.vmap(lambda k: learner.init(cfg, k))(keys)
    sb, ypb = jax.jit(jax.vmap(learner.fit, in_axes=(None, 0, 0, 0)), static_argnums=0)(cfg, init_b, X, Y)
    xq = X[:, 0] + 0.03
    rb = jax.vmap(learner.readiness, in_axes=(None, 0, 0))(cfg, sb, xq)
    assert np.all(np.asarray(rb) > 0)
    for i in range(B):
        s, yp = _fit(cfg, learner.init(cfg, keys[i]), X[i], Y[i])
        _close((s, yp), jax.tree_util.tree_map(lambda a: a[i], (sb, ypb)), rtol=1e-8, atol=1e-10)
        _close(_readiness(cfg, s, xq[i]), rb[i], rtol=1e-8, atol=1e-12)


def test_jacobian_matches_central_differences(trained):
    _, cfg, s, (X, _) = trained
    h = 1e-6
    for x in (X[2] + 0.01, X[9] - 0.02):
        _, J = _jacobian(cfg, s, x)
        fd = np.stack([(np.asarray(_predict(cfg, s, x + h * e)[0]) - np.asarray(_predict(cfg, s, x - h * e)[0])) / (2 * h)
                       for e in np.eye(N_IN)], axis=1)
        assert np.abs(fd).max() > 1e-3  # the model has a slope to compare
        np.testing.assert_allclose(np.asarray(J), fd, rtol=1e-5, atol=1e-6)


def test_readiness_range_log_and_gradient(trained):
    _, cfg, s, (X, _) = trained
    xs = jnp.asarray(np.random.default_rng(1).uniform(-3, 3, size=(50, N_IN)))
    r = np.asarray(jax.vmap(lambda x: _readiness(cfg, s, x))(xs))
    lr = np.asarray(jax.vmap(lambda x: _log_readiness(cfg, s, x))(xs))
    assert np.all((r >= 0) & (r <= 1)) and r.max() > 0.05
    np.testing.assert_allclose(np.exp(lr), r, rtol=1e-12, atol=1e-300)
    # d log_readiness / dx against central differences, near the data and far from it.
    g = jax.jit(jax.grad(learner.log_readiness, argnums=2), static_argnums=0)
    h = 1e-6
    for x in (X[3] + 0.05, X[3] + 2.0):
        fd = [(float(_log_readiness(cfg, s, x + h * e)) - float(_log_readiness(cfg, s, x - h * e))) / (2 * h)
              for e in np.eye(N_IN)]
        assert np.all(np.isfinite(fd)) and np.abs(fd).max() > 0
        np.testing.assert_allclose(np.asarray(g(cfg, s, x)), fd, rtol=1e-5, atol=1e-8)
    empty = learner.init(cfg, jax.random.PRNGKey(0))
    assert float(_readiness(cfg, empty, X[0])) == 0.0
    assert float(_log_readiness(cfg, empty, X[0])) == -np.inf


def test_unregistered_config_and_bad_registration():
    with pytest.raises(TypeError, match="no learner is registered for a config of type LWPRConfig"):
        learner.init(lwpr.LWPRConfig(n_in=2), jax.random.PRNGKey(0))
    with pytest.raises(TypeError, match="impl"):
        learner.register(mlp.MLPConfig, (mlp.init,))


# ---------------------------------------------------------------------------
# LWPR
# ---------------------------------------------------------------------------


def test_lwpr_learner_equals_lwpr():
    """The learner's update, predict and Jacobian trace to lwpr's own
    programs; readiness, size and overflow equal their definitions."""
    cfg = _lwpr_cfg()
    X, Y = _data(40)  # the fixture's stream: its compiled fit
    s, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(3)), X, Y)
    c = cfg.config
    x = X[4] + 0.03
    same = lambda f, g, *a: str(jax.make_jaxpr(f)(*a)) == str(jax.make_jaxpr(g)(*a))
    assert same(lambda s, x, y: learner.update(cfg, s, x, y), lambda s, x, y: lwpr.update(c, s, x, y), s, x, Y[4])
    assert same(lambda s, x: learner.predict(cfg, s, x), lambda s, x: lwpr.predict(c, s, x, cfg.cutoff), s, x)
    assert same(lambda s, x: learner.jacobian(cfg, s, x), lambda s, x: lwpr.jacobian(c, s, x, cfg.cutoff), s, x)
    assert not same(lambda s, x: learner.predict(cfg, s, x), lambda s, x: lwpr.predict(c, s, x, 0.01), s, x)
    ex = lwpr.Execution(learn_chunk=0)
    cx = learner.LWPRLearner(c, execution=ex)
    assert same(lambda s, x, y: learner.update(cx, s, x, y),
                lambda s, x, y: lwpr.update(c, s, x, y, execution=ex), s, x, Y[4])
    assert not same(lambda s, x, y: learner.update(cx, s, x, y),
                    lambda s, x, y: lwpr.update(c, s, x, y), s, x, Y[4])
    _close(learner.init(cfg, jax.random.PRNGKey(9)), lwpr.init(c), rtol=0, atol=0)
    w = np.asarray(lwpr.activations(c, s, x, trusted_only=True))
    assert w.max() > 0.01
    assert float(learner.readiness(cfg, s, x)) == w.max(axis=-1).min()
    lw = np.asarray(lwpr.log_activations(c, s, x, trusted_only=True))
    assert float(learner.log_readiness(cfg, s, x)) == lw.max(axis=-1).min()
    assert int(learner.size(cfg, s)) == int(np.sum(lwpr.num_rfs(s)))
    assert int(learner.overflow(cfg, s)) == int(np.sum(s.n_overflow))


def test_lwpr_readiness_falls_away_from_its_rf():
    """One RF per output (every sample at one point): readiness along a ray
    from the centre is the kernel exp(-D d^2 / 2), strictly falling."""
    cfg = _lwpr_cfg()
    c0 = jnp.asarray([0.3, -0.2])
    X = jnp.tile(c0, (40, 1))  # 40 samples, as the fixture's: its compiled fit
    Y = jnp.tile(jnp.asarray([1.0, 2.0, 3.0]), (40, 1))
    s, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(0)), X, Y)
    assert int(learner.size(cfg, s)) == N_OUT
    ds = np.linspace(0.0, 1.0, 11)
    u = np.array([0.6, 0.8])
    r = np.array([float(_readiness(cfg, s, c0 + d * u)) for d in ds])
    assert np.all(np.diff(r) < 0) and r[0] > 0.99
    D = np.asarray(s.rfs.D)[0, 0]  # the RF's metric (diagonal), normalised units
    ref = np.exp(-0.5 * np.array([np.sum(D * (d * u / 2.0) ** 2) for d in ds]))
    np.testing.assert_allclose(r, ref, rtol=1e-10)


def test_lwpr_learner_rejects_bad_values():
    with pytest.raises(ValueError, match="LWPRLearner.config=3"):
        learner.LWPRLearner(3)
    with pytest.raises(ValueError, match=r"LWPRLearner.cutoff=1.5"):
        learner.LWPRLearner(lwpr.LWPRConfig(n_in=2), cutoff=1.5)
    with pytest.raises(ValueError, match="LWPRLearner.execution"):
        learner.LWPRLearner(lwpr.LWPRConfig(n_in=2), execution=[1])


# ---------------------------------------------------------------------------
# MLP
# ---------------------------------------------------------------------------


def _np_members(cfg, params, x):
    """float64 NumPy forward pass of every member at x (input units)."""
    act = {"tanh": np.tanh, "relu": lambda a: np.maximum(a, 0)}[cfg.activation]
    h = np.asarray(x, np.float64) / cfg.norm_in_vector()
    layers = [(np.asarray(W), np.asarray(c)) for W, c in params]
    h = np.broadcast_to(h, (cfg.ensemble, cfg.n_in))
    for W, c in layers[:-1]:
        h = act(np.einsum("ea,eab->eb", h, W) + c)
    W, c = layers[-1]
    return (np.einsum("ea,eab->eb", h, W) + c) * cfg.norm_out_vector()


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_mlp_predict_is_ensemble_mean_and_std(activation):
    cfg = _mlp_cfg(activation=activation, ensemble=3, norm_out=(1.0, 2.0, 0.5))
    X, Y = _data(10)
    s, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(1)), X, Y)
    x = np.array([0.2, -0.4])
    ys = _np_members(cfg, s.params, x)
    y, conf = _predict(cfg, s, x)
    np.testing.assert_allclose(np.asarray(y), ys.mean(0), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(conf), ys.std(0), rtol=1e-10, atol=1e-14)
    assert np.all(np.asarray(conf) > 0)


def test_mlp_update_returns_prediction_before_and_fills_the_ring():
    cfg = _mlp_cfg(window=4)
    X, Y = _data(6)
    s = learner.init(cfg, jax.random.PRNGKey(0))
    up = _update
    for t in range(6):
        before = _predict(cfg, s, X[t])[0]
        s, yp = up(cfg, s, X[t], Y[t])
        np.testing.assert_allclose(np.asarray(yp), np.asarray(before), rtol=1e-12, atol=1e-14)
        assert (int(learner.size(cfg, s)), int(learner.overflow(cfg, s))) == (min(t + 1, 4), max(t - 3, 0))
    # Slots hold the newest 4 samples, normalised; sample t sits in slot t mod 4.
    np.testing.assert_allclose(np.asarray(s.X), np.asarray(X[jnp.array([4, 5, 2, 3])]) / 2.0, rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(s.Y), np.asarray(Y[jnp.array([4, 5, 2, 3])]), rtol=0, atol=0)


def test_mlp_readiness_closed_form_and_monotone():
    cfg = _mlp_cfg(window=6, radius=0.1)
    up = _update
    target = np.array([0.5, 0.5])
    y = jnp.zeros(N_OUT)
    s = learner.init(cfg, jax.random.PRNGKey(0))
    # Rises as data arrive near x: samples approaching the target.
    r = []
    for d in (1.0, 0.6, 0.3, 0.15, 0.05, 0.0):
        s, _ = up(cfg, s, target + d * np.array([1.0, 0.0]), y)
        r.append(float(_readiness(cfg, s, target)))
    assert np.all(np.diff(r) > 0) and r[-1] == 1.0
    # The closed form exp(-min_i |x/norm_in - X_i|^2 / (2 r^2)).
    stored = (target + np.array([[1.0], [0.6], [0.3], [0.15], [0.05], [0.0]]) * [1.0, 0.0]) / 2.0
    for x in (target + [0.1, 0.1], target - [0.5, 0.0], np.array([-2.0, 1.0])):
        d2 = np.min(np.sum((x / 2.0 - stored) ** 2, axis=1))
        np.testing.assert_allclose(float(_readiness(cfg, s, x)), np.exp(-d2 / (2 * 0.01)), rtol=1e-12)
    # Falls as x moves away from the data (the side away from every sample).
    ds = np.linspace(0.0, 1.0, 9)
    away = [float(_readiness(cfg, s, target - d * np.array([1.0, 0.0]))) for d in ds]
    assert np.all(np.diff(away) < 0)
    # Falls where the window evicts the samples near x.
    far = np.array([-1.0, -1.0])
    for t in range(cfg.window):
        s, _ = up(cfg, s, far + 0.01 * t, y)
    assert float(_readiness(cfg, s, target)) < 1e-10


def test_mlp_run_is_a_pure_function_of_key_and_data():
    cfg = _mlp_cfg()
    X, Y = _data(40)  # the fixture's stream shape: its compiled fit
    a, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(4)), X, Y)
    b, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(4)), X, Y)
    _close(a, b, rtol=0, atol=0)
    c, _ = _fit(cfg, learner.init(cfg, jax.random.key(4)), X, Y)  # a typed key: the same draws
    _close(a, c, rtol=0, atol=0)
    d, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(5)), X, Y)
    assert not np.allclose(np.asarray(a.params[0][0]), np.asarray(d.params[0][0]))
    # seed varies the networks' draws with the key fixed.
    i0 = learner.init(cfg, jax.random.PRNGKey(4))
    i1 = learner.init(_mlp_cfg(seed=1), jax.random.PRNGKey(4))
    assert not np.allclose(np.asarray(i0.params[0][0]), np.asarray(i1.params[0][0]))
    assert not np.array_equal(np.asarray(i0.key), np.asarray(i1.key))


def test_mlp_skips_non_finite_samples():
    cfg = _mlp_cfg()
    X, Y = _data(40)
    s, _ = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(3)), X, Y)
    up = _update
    for x, y in ((X[0].at[1].set(jnp.nan), Y[0]), (X[0], Y[0].at[2].set(jnp.inf))):
        s2, yp = up(cfg, s, x, y)
        assert int(s2.n_skipped) == int(s.n_skipped) + 1
        _close(s2._replace(n_skipped=s.n_skipped), s, rtol=0, atol=0)
        assert np.all(np.asarray(yp) == 0)


def test_mlp_learns_a_2d_to_3d_map_online():
    """600 samples of datasets.map_2d_3d, one at a time: RMSE over fresh
    points below 0.05 on every output (outputs span about 3.6, 3.6, 1)."""
    cfg = mlp.MLPConfig(n_in=2, n_out=3, hidden=(32, 32), ensemble=2, batch=16, window=256,
                        steps_per_sample=4, learning_rate=1e-2)
    X, Y = _data(600, seed=11)
    s, Yp = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(0)), X, Y)
    Xt, Yt = _data(300, seed=12)
    pred = jax.vmap(lambda x: learner.predict(cfg, s, x))(Xt)[0]
    rmse = np.sqrt(np.mean((np.asarray(pred) - np.asarray(Yt)) ** 2, axis=0))
    assert np.all(rmse < 0.05), rmse
    # The online errors (prediction before each sample) fall as it learns.
    e = np.sqrt(np.mean((np.asarray(Yp) - np.asarray(Y)) ** 2, axis=1))
    assert e[-100:].mean() < 0.2 * e[:50].mean()


@pytest.mark.parametrize("field,value,match", [
    ("hidden", (8, 0), "MLPConfig.hidden"), ("activation", "sigmoidish", "MLPConfig.activation='sigmoidish'"),
    ("optimizer", "lbfgs", "MLPConfig.optimizer='lbfgs'"), ("learning_rate", -1.0, "MLPConfig.learning_rate=-1.0"),
    ("window", 0, "MLPConfig.window=0"), ("batch", 2.5, "MLPConfig.batch=2.5"),
    ("ensemble", True, "MLPConfig.ensemble=True"), ("radius", 0.0, "MLPConfig.radius=0.0"),
    ("norm_in", (1.0, 2.0, 3.0), r"MLPConfig.norm_in=\(1.0, 2.0, 3.0\)"), ("norm_out", -1.0, "MLPConfig.norm_out=-1.0"),
    ("seed", -1, "MLPConfig.seed=-1"),
    ("window", 2**31, r"MLPConfig.window=2147483648: must be an int in \[1, 2\*\*31\)"),
    ("hidden", (8, 2**31), r"MLPConfig.hidden=\(8, 2147483648\)"),
])
def test_mlp_config_rejects_bad_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        _mlp_cfg(**{field: value})


def test_mlp_init_rejects_a_bad_key():
    with pytest.raises(ValueError, match="key must be a PRNG key"):
        learner.init(_mlp_cfg(), jnp.zeros(3, jnp.uint32))


def test_mlp_rejects_misshapen_samples():
    cfg = _mlp_cfg()
    s = learner.init(cfg, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"mlp.update: x has shape \(3,\), expected \(2,\)"):
        learner.update(cfg, s, jnp.zeros(3), jnp.zeros(N_OUT))
    with pytest.raises(ValueError, match=r"mlp.update: y has shape \(2,\), expected \(3,\)"):
        learner.update(cfg, s, jnp.zeros(N_IN), jnp.zeros(2))
    with pytest.raises(ValueError, match=r"mlp.predict: x has shape \(2, 2\)"):
        learner.predict(cfg, s, jnp.zeros((2, 2)))


ON_CPU = pytest.mark.skipif(jax.default_backend() != "cpu", reason="the C++ kernel's fallback")


def test_lwpr_fused_learner_equals_lwpr_learner():
    """LWPRLearner with Execution(fused=True): its state a fused.KState, and
    every function equal to the XLA path's on the same stream (float64, to
    rounding), the log-readiness gradient included."""
    base = _lwpr_cfg()
    cfg = learner.LWPRLearner(base.config, cutoff=base.cutoff,
                              execution=lwpr.Execution(fused=True))
    if lwpr.fused.unavailable(cfg.config) is not None:
        pytest.skip(lwpr.fused.unavailable(cfg.config))
    X, Y = _data(40)
    s, yp = _fit(base, learner.init(base, jax.random.PRNGKey(3)), X, Y)
    k, yk = _fit(cfg, learner.init(cfg, jax.random.PRNGKey(3)), X, Y)
    assert isinstance(k, lwpr.fused.KState)
    _close(yk, yp)
    _close(lwpr.fused.from_kstate(cfg.config, k), s)
    x = X[4] + 0.03
    for f in (_predict, _jacobian, _readiness, _log_readiness):
        _close(f(cfg, k, x), f(base, s, x))
    grad = jax.jit(jax.grad(lambda st, x, c: learner.log_readiness(c, st, x), argnums=1),
                   static_argnums=2)
    _close(grad(k, x, cfg), grad(s, x, base))
    assert int(learner.size(cfg, k)) == int(learner.size(base, s)) > 0
    assert int(learner.overflow(cfg, k)) == int(learner.overflow(base, s))


@ON_CPU
def test_lwpr_fused_without_a_compiler_runs_the_xla_path(monkeypatch, capsys, tmp_path):
    """CXX naming no program, and no c++ on the PATH: init says why in one
    line and the learner runs lwpr's XLA path (an LWPRState)."""
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv("PATH", str(tmp_path))
    learner._say.cache_clear()
    base = _lwpr_cfg()
    cfg = learner.LWPRLearner(base.config, cutoff=base.cutoff,
                              execution=lwpr.Execution(fused=True))
    s = learner.init(cfg, jax.random.PRNGKey(0))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "XLA path" in err[0] and "no-such-compiler" in err[0], err
    assert isinstance(s, lwpr.LWPRState)
    X, Y = _data(40)
    s, _ = _fit(cfg, s, X, Y)
    want, _ = _fit(base, learner.init(base, jax.random.PRNGKey(0)), X, Y)
    _close(s, want, rtol=0, atol=0)
    monkeypatch.delenv("CXX")
    assert "no C++ compiler" in lwpr.fused.unavailable(cfg.config)


def test_mlp_state_rejects_a_config_it_was_not_made_for():
    """The state carries its config: another activation or other layer widths are named
    at every call (a tanh state read as relu predicted 2.03 instead of 0.446)."""
    cfg = _mlp_cfg(activation="tanh")
    s = learner.init(cfg, jax.random.PRNGKey(0))
    x = jnp.zeros(N_IN)
    relu = _mlp_cfg(activation="relu")
    for call in (lambda c: learner.predict(c, s, x), lambda c: learner.jacobian(c, s, x),
                 lambda c: learner.update(c, s, x, jnp.zeros(N_OUT)),
                 lambda c: learner.readiness(c, s, x), lambda c: learner.size(c, s),
                 lambda c: learner.overflow(c, s), lambda c: _predict(c, s, x)):
        with pytest.raises(ValueError, match=r"state was made for another MLPConfig: "
                           r"activation='tanh' \(cfg: 'relu'\)"):
            call(relu)
    wide = _mlp_cfg(hidden=(8, 8))
    s2 = learner.init(wide, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"hidden=\(8, 8\) \(cfg: \(16,\)\)"):
        learner.predict(_mlp_cfg(hidden=(16,)), s2, x)
    # a state assembled by hand (no config) is checked by its shapes
    bare = s2._replace(config=None)
    with pytest.raises(ValueError, match=r"state has 3 layers, expected 2 for hidden=\(16,\)"):
        learner.predict(_mlp_cfg(hidden=(16,)), bare, x)
    with pytest.raises(ValueError, match=r"state.params\[0\].W has shape \(2, 2, 8\), expected "
                       r"\(2, 2, 16\)"):
        learner.predict(_mlp_cfg(hidden=(16, 8)), bare, x)
    np.testing.assert_allclose(learner.predict(wide, bare, x)[0], learner.predict(wide, s2, x)[0])


def test_fit_names_a_stream_of_the_wrong_shape():
    for name in sorted(CFGS):
        cfg = CFGS[name]()
        s = learner.init(cfg, jax.random.PRNGKey(0))
        X, Y = _data(5)
        with pytest.raises(ValueError, match=r"learner.fit: X has shape \(2, 5\), expected "
                           r"\(T, 2\)"):
            learner.fit(cfg, s, X.T, Y)
        with pytest.raises(ValueError, match=r"learner.fit: X has 5 rows and Y 4"):
            learner.fit(cfg, s, X, Y[:4])
