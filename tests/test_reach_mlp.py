"""The reaching protocol with learner=mlp: the online network through the learner interface.

A small batch runs, its arrays pass the app's checks (jlearn.results.check_reach), the
network's size and overflow are its window's, it learns (late visits of a cluster need fewer
movements than the first), and the integrated method's ascent lands on the w_cut level set of
the network's readiness. Configs are small so that compiles stay short.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reach_reference as ref
from jlearn import reach, results
from jlearn.learners import learner, mlp
from jlearn.protocols import reach as protocol

KEYS = jax.random.split(jax.random.PRNGKey(42), 2)
SIGMAS = (0.03,)
WINDOW = 64
SMALL = dict(learner="mlp", method="naive", n_per_cluster=6, max_moves=30,
             cluster_angles=(100.0, 190.0), mlp=dict(window=WINDOW))


@pytest.fixture(scope="module")
def naive_mlp():
    cfg = reach.ReachConfig(**SMALL)
    return cfg, reach.run_batch(cfg, KEYS, SIGMAS)


def test_config_nests_the_experiments_mlp():
    cfg = reach.ReachConfig(**SMALL)
    m = cfg.mlp
    assert isinstance(m, mlp.MLPConfig) and (m.n_in, m.n_out, m.window) == (2, 3, WINDOW)
    assert m == dataclasses.replace(reach.experiment_mlp(3), window=WINDOW)
    assert cfg.learner_config() is cfg.mlp
    lw = reach.ReachConfig().learner_config()
    assert isinstance(lw, learner.LWPRLearner) and lw.config == reach.ReachConfig().lwpr
    assert lw.cutoff == reach.ReachConfig().cutoff and lw.execution is None
    assert hash(cfg) != hash(reach.ReachConfig(**{**SMALL, "mlp": dict(window=2 * WINDOW)}))


def test_mlp_batch_passes_the_apps_checks_and_counts_its_window(naive_mlp):
    cfg, r = naive_mlp
    S, R, T = len(SIGMAS), KEYS.shape[0], cfg.n_targets
    arrays = {k: np.asarray(v) for k, v in r._asdict().items()}
    expect = {"S": S, "R": R, "T": T, "max_moves": cfg.max_moves, "tol": cfg.tol}
    assert results.check_reach(arrays, expect) == []
    # every movement trains the network: updates = initial set + movements so far
    np.testing.assert_array_equal(r.n_updates, cfg.n_init + np.cumsum(r.moves, axis=-1))
    # size: samples in the window; overflow: samples evicted once it is full
    np.testing.assert_array_equal(r.n_rfs, np.minimum(r.n_updates, WINDOW))
    np.testing.assert_array_equal(r.n_overflow, np.maximum(r.n_updates[..., -1] - WINDOW, 0))
    assert np.all(r.n_overflow > 0)  # the window did fill: eviction is exercised


def test_mlp_learns_inverse_kinematics_online(naive_mlp):
    """Late visits of a cluster need fewer movements than the first ones, and fewer than
    lm's four per LM iteration."""
    cfg, r = naive_mlp
    per_visit = r.moves[0].reshape(len(KEYS), cfg.n_per_cluster, cfg.n_clusters).mean(axis=(0, 2))
    first, last = per_visit[:2].mean(), per_visit[-2:].mean()
    assert last < first and last < 8, per_visit
    assert r.reached.mean() > 0.9


@functools.lru_cache(maxsize=None)
def _fitted(lc):
    """The network after 40 samples around the initial box (closed-form kinematics)."""
    rng = np.random.default_rng(0)
    Q = np.asarray(reach.ReachConfig().init_center) + 0.1 * rng.uniform(-1, 1, (40, 3))
    X = np.stack([ref.planar_fk(q) for q in Q])
    fit = jax.jit(learner.fit, static_argnums=0)
    state, _ = fit(lc, learner.init(lc, jax.random.PRNGKey(0)), jnp.asarray(X), jnp.asarray(Q))
    return state, X


def test_ascent_reaches_the_w_cut_level_set_of_the_networks_readiness():
    cfg = reach.ReachConfig(learner="mlp", method="integrated")
    lc = cfg.learner_config()
    state, X = _fitted(lc)
    f = lambda x: float(learner.log_readiness(lc, state, jnp.asarray(x)))
    L = np.log(cfg.w_cut)
    asc = jax.jit(functools.partial(protocol.ascend, cfg, lc))
    for xd in ([-4.0, 2.0], [5.0, -3.0], X.mean(0) + [3.0, 0.0]):
        xt = np.asarray(asc(state, jnp.asarray(xd)))
        assert f(xd) < L
        assert L <= f(xt) <= L + 0.05, (xd, f(xt))
        # it stops at the level set's distance from the nearest stored sample
        d = np.min(np.linalg.norm(X - xt, axis=1))
        r_cut = lc.radius * lc.norm_in * np.sqrt(-2 * L)
        assert r_cut * 0.97 <= d <= r_cut * 1.0001, (d, r_cut)
    inside = X[0]
    np.testing.assert_array_equal(np.asarray(asc(state, jnp.asarray(inside))), inside)
    # an empty window: nowhere to go, x_d is returned unchanged
    empty = learner.init(lc, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(asc(empty, jnp.asarray([1.0, 2.0]))), [1.0, 2.0])


def test_model_jacobian_of_the_network_inverts_its_ik_jacobian():
    """J = pinv(G), G = dq/dx of the network by autodiff (against central differences)."""
    cfg = reach.ReachConfig(learner="mlp", method="integrated", jacobian="model")
    lc = cfg.learner_config()
    state, X = _fitted(lc)
    x = jnp.asarray(X[3])
    J = np.asarray(protocol.model_jacobian(lc, state, x))
    h = 1e-5
    G = np.stack([(np.asarray(learner.predict(lc, state, x + h * e)[0])
                   - np.asarray(learner.predict(lc, state, x - h * e)[0])) / (2 * h)
                  for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(J, np.linalg.pinv(G), rtol=1e-5, atol=1e-7)
    assert bool(protocol.has_jacobian(lc, cfg.cutoff, state, x))
    assert not bool(protocol.has_jacobian(lc, cfg.cutoff, state, x + 10.0))
