"""A small multilayer perceptron trained online with optax, as a learner.

One sample at a time: ``update`` writes the sample into a fixed-shape
replay ring buffer (the window) and takes ``steps_per_sample`` optimizer
steps, each on a minibatch drawn uniformly from the stored samples. An
ensemble of ``ensemble`` networks (own initial weights, own minibatches)
learns side by side; the prediction is the ensemble mean, the confidence
its standard deviation. The Jacobian is ``jax.jacfwd`` of the mean.

Readiness ("does the model predict here", docs/learners.md): a Gaussian of
width ``radius`` around every stored sample, the largest at x,

    readiness(x) = exp(-d(x)^2 / (2 radius^2)),  d(x) = min_i |x/norm_in - X_i|,

so it is what LWPR's activation would be with one fresh RF (D = 1/radius^2)
at each sample of the window. It falls as x moves away from the data, rises
as samples arrive near x, and falls where the window has evicted them.

Randomness: the key given to ``init`` (folded with ``seed``) is kept in the
state; the minibatches of the n-th sample come from ``fold_in(key, n)``, so
a run is a pure function of the key and the data. Float dtype follows
``jax_enable_x64``. All functions handle ONE model; batch with ``jax.vmap``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jlearn.learners.pytrees import register_state

__all__ = ["MLPConfig", "MLPState", "init", "update", "predict", "jacobian",
           "readiness", "log_readiness", "size", "overflow"]

ACTIVATIONS = {"tanh": jnp.tanh, "relu": jax.nn.relu, "gelu": jax.nn.gelu,
               "silu": jax.nn.silu, "softplus": jax.nn.softplus}
OPTIMIZERS = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd,
              "rmsprop": optax.rmsprop, "adabelief": optax.adabelief}


def _scale(v, n, field):
    """Scalar or length-n vector of positive finite numbers -> float or tuple."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"MLPConfig.{field}={v!r}: must be a scalar or a vector of numbers") from None
    if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != n):
        raise ValueError(f"MLPConfig.{field}={v!r}: must be a scalar or a vector of length {n}")
    if not np.all(np.isfinite(a)) or not np.all(a > 0):
        raise ValueError(f"MLPConfig.{field}={v!r}: entries must be finite and > 0")
    return float(a) if a.ndim == 0 else tuple(float(e) for e in a)


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """Static configuration of an online MLP learner (hashable).

    ``hidden``: widths of the hidden layers; ``activation``: one of
    ACTIVATIONS; ``optimizer``/``learning_rate``: an optax optimizer of
    OPTIMIZERS and its rate; ``steps_per_sample``: optimizer steps per
    ``update``; ``window``: replay samples kept (the oldest is overwritten);
    ``batch``: minibatch size drawn from the window (with replacement);
    ``ensemble``: networks trained side by side (1: confidence is 0);
    ``norm_in``/``norm_out``: input/output scales, scalar or vector, as
    LWPR's (the networks see x / norm_in and fit y / norm_out);
    ``radius``: the readiness width in normalised input units (0.05 is the
    width of a fresh LWPR RF with init_D = 400); ``seed``: folded into the
    key given to ``init``, to vary the networks' draws with the data fixed.
    """

    n_in: int
    n_out: int = 1
    hidden: tuple = (64, 64)
    activation: str = "tanh"
    optimizer: str = "adam"
    learning_rate: float = 3e-3
    steps_per_sample: int = 4
    window: int = 1024
    batch: int = 32
    ensemble: int = 4
    norm_in: float | tuple = 1.0
    norm_out: float | tuple = 1.0
    radius: float = 0.05
    seed: int = 0

    def __post_init__(self):
        def bad(field, why):
            raise ValueError(f"MLPConfig.{field}={getattr(self, field)!r}: {why}")

        def pos_int(field):
            v = getattr(self, field)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v < 2**31:
                bad(field, "must be an int in [1, 2**31) (sizes and counts are int32)")
            object.__setattr__(self, field, int(v))

        for f in ("n_in", "n_out", "steps_per_sample", "window", "batch", "ensemble"):
            pos_int(f)
        h = self.hidden
        if isinstance(h, (int, np.integer)) and not isinstance(h, bool):
            h = (h,)
        try:
            h = tuple(h)
        except TypeError:
            bad("hidden", "must be a sequence of ints >= 1")
        if any(isinstance(w, bool) or not isinstance(w, (int, np.integer)) or not 1 <= w < 2**31
               for w in h):
            bad("hidden", "must be a sequence of ints in [1, 2**31)")
        object.__setattr__(self, "hidden", tuple(int(w) for w in h))
        if self.activation not in ACTIVATIONS:
            bad("activation", f"must be one of {tuple(ACTIVATIONS)}")
        if self.optimizer not in OPTIMIZERS:
            bad("optimizer", f"must be one of {tuple(OPTIMIZERS)}")
        for f in ("learning_rate", "radius"):
            try:
                v = float(getattr(self, f))
            except (TypeError, ValueError):
                bad(f, "must be a real number")
            if not (np.isfinite(v) and v > 0):
                bad(f, "must be finite and > 0")
            object.__setattr__(self, f, v)
        s = self.seed
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= s < 2**31:
            bad("seed", "must be an int in [0, 2**31)")
        object.__setattr__(self, "seed", int(s))
        object.__setattr__(self, "norm_in", _scale(self.norm_in, self.n_in, "norm_in"))
        object.__setattr__(self, "norm_out", _scale(self.norm_out, self.n_out, "norm_out"))

    def norm_in_vector(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.norm_in, np.float64), (self.n_in,)).copy()

    def norm_out_vector(self) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.norm_out, np.float64), (self.n_out,)).copy()


class MLPState(NamedTuple):
    """One online MLP: ensemble weights, optimizer state, replay window. ``config`` is the
    MLPConfig the state was made for, carried as static pytree metadata (not a leaf), so
    that a call with another config is rejected before tracing, as LWPR's state is; None
    (a state assembled by hand) leaves only the shape check."""

    params: Any  # tuple of (W (E, a, b), c (E, b)) per layer
    opt_state: Any  # the optax state of params
    X: jax.Array  # (window, n_in) stored inputs, normalised
    Y: jax.Array  # (window, n_out) stored outputs, normalised
    count: jax.Array  # () int32: samples learned (the ring's write position mod window)
    n_skipped: jax.Array  # () int32: non-finite samples ignored
    key: jax.Array  # (2,) uint32: the run's key for minibatch draws
    config: MLPConfig | None = None


register_state(MLPState)


def _check_state(fn: str, cfg: MLPConfig, state) -> None:
    """state is an MLPState made for cfg: its config (where it carries one) equals cfg and
    its weights and window have the shapes cfg gives them."""
    if not isinstance(cfg, MLPConfig):
        raise TypeError(f"mlp.{fn}: cfg must be an MLPConfig, got {type(cfg).__name__}")
    if not isinstance(state, MLPState):
        raise TypeError(f"mlp.{fn}: state must be an MLPState, got {type(state).__name__}")
    if state.config is not None and state.config != cfg:
        diff = ", ".join(f"{f.name}={getattr(state.config, f.name)!r} (cfg: "
                         f"{getattr(cfg, f.name)!r})" for f in dataclasses.fields(cfg)
                         if getattr(state.config, f.name) != getattr(cfg, f.name))
        raise ValueError(f"mlp.{fn}: state was made for another MLPConfig: {diff}")
    sizes = (cfg.n_in,) + cfg.hidden + (cfg.n_out,)
    want = {"X": (cfg.window, cfg.n_in), "Y": (cfg.window, cfg.n_out)}
    got = {"X": np.shape(state.X), "Y": np.shape(state.Y)}
    layers = state.params if isinstance(state.params, (tuple, list)) else ()
    if len(layers) != len(sizes) - 1:
        raise ValueError(f"mlp.{fn}: state has {len(layers)} layers, expected "
                         f"{len(sizes) - 1} for hidden={cfg.hidden}")
    for i, ((W, c), a, b) in enumerate(zip(layers, sizes[:-1], sizes[1:])):
        want[f"params[{i}].W"], got[f"params[{i}].W"] = (cfg.ensemble, a, b), np.shape(W)
        want[f"params[{i}].c"], got[f"params[{i}].c"] = (cfg.ensemble, b), np.shape(c)
    for k, shape in want.items():
        if tuple(got[k]) != shape:
            raise ValueError(f"mlp.{fn}: state.{k} has shape {tuple(got[k])}, expected {shape} "
                             f"for n_in={cfg.n_in}, hidden={cfg.hidden}, n_out={cfg.n_out}, "
                             f"ensemble={cfg.ensemble}, window={cfg.window}")


def _fdtype():
    return jnp.asarray(0.0).dtype


def _optimizer(cfg: MLPConfig) -> optax.GradientTransformation:
    return OPTIMIZERS[cfg.optimizer](cfg.learning_rate)


def _raw_key(key):
    if not isinstance(key, jax.Array):
        key = jnp.asarray(key)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    if key.shape != (2,) or key.dtype != jnp.uint32:
        raise ValueError(f"mlp.init: key must be a PRNG key (jax.random.key or PRNGKey), "
                         f"got shape {key.shape} dtype {key.dtype}")
    return key


def _init_params(cfg: MLPConfig, key, dt):
    """LeCun-normal weights, zero biases, for each ensemble member."""
    sizes = (cfg.n_in,) + cfg.hidden + (cfg.n_out,)
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        k = jax.random.fold_in(key, i)
        W = jax.random.normal(k, (cfg.ensemble, a, b), dt) / jnp.sqrt(jnp.asarray(a, dt))
        layers.append((W, jnp.zeros((cfg.ensemble, b), dt)))
    return tuple(layers)


def init(cfg: MLPConfig, key) -> MLPState:
    """Fresh networks (weights from ``fold_in(key, seed)``), an empty window."""
    dt = _fdtype()
    key = jax.random.fold_in(_raw_key(key), cfg.seed)
    params = _init_params(cfg, jax.random.fold_in(key, 0), dt)
    zi = jnp.asarray(0, jnp.int32)
    return MLPState(params, _optimizer(cfg).init(params),
                    jnp.zeros((cfg.window, cfg.n_in), dt), jnp.zeros((cfg.window, cfg.n_out), dt),
                    zi, zi, jax.random.fold_in(key, 1), config=cfg)


def _forward(cfg: MLPConfig, layers, xn):
    """One network: normalised input (n_in,) -> normalised output (n_out,)."""
    act = ACTIVATIONS[cfg.activation]
    h = xn
    for W, c in layers[:-1]:
        h = act(h @ W + c)
    W, c = layers[-1]
    return h @ W + c


def _members(cfg: MLPConfig, params, xn):
    """Every member's normalised output at xn: (ensemble, n_out)."""
    return jax.vmap(lambda p: _forward(cfg, p, xn))(params)


def _norms(cfg: MLPConfig, dt):
    return jnp.asarray(cfg.norm_in_vector(), dt), jnp.asarray(cfg.norm_out_vector(), dt)


def _vector(fn: str, name: str, v, n: int, dt):
    """v as an (n,) array of dtype dt; a ValueError naming it otherwise."""
    shape = np.shape(v)
    if shape not in ((n,), (1, n)):
        raise ValueError(f"mlp.{fn}: {name} has shape {shape}, expected ({n},)")
    return jnp.asarray(v, dt).reshape((n,))


def _xn(cfg: MLPConfig, x, dt, fn="predict"):
    return _vector(fn, "x", x, cfg.n_in, dt) / _norms(cfg, dt)[0]


def _mean_out(cfg: MLPConfig, params, x):
    """Ensemble-mean prediction in output units at x (input units)."""
    dt = _fdtype()
    return jnp.mean(_members(cfg, params, _xn(cfg, x, dt)), axis=0) * _norms(cfg, dt)[1]


def predict(cfg: MLPConfig, state: MLPState, x):
    """Ensemble mean y (n_out,) and ensemble standard deviation (n_out,) at x,
    in output units."""
    _check_state("predict", cfg, state)
    dt = _fdtype()
    ys = _members(cfg, state.params, _xn(cfg, x, dt)) * _norms(cfg, dt)[1]
    return jnp.mean(ys, axis=0), jnp.std(ys, axis=0)


def jacobian(cfg: MLPConfig, state: MLPState, x):
    """Ensemble-mean prediction y (n_out,) and J = dy/dx (n_out, n_in) by
    forward-mode autodiff, in input/output units."""
    _check_state("jacobian", cfg, state)
    x = _vector("jacobian", "x", x, cfg.n_in, _fdtype())
    f = lambda x: _mean_out(cfg, state.params, x)
    return f(x), jax.jacfwd(f)(x)


def _loss(cfg: MLPConfig, params, xb, yb):
    """Sum over members of each member's mean squared error on its own
    minibatch (xb (E, batch, n_in), yb (E, batch, n_out)), so that an
    elementwise optimizer steps every member as if alone."""
    pred = jax.vmap(lambda p, xs: jax.vmap(lambda x: _forward(cfg, p, x))(xs))(params, xb)
    return jnp.sum(jnp.mean(jnp.sum((pred - yb) ** 2, axis=-1), axis=-1))


def _train(cfg: MLPConfig, params, opt_state, X, Y, n_valid, key):
    """steps_per_sample optimizer steps on minibatches of the first n_valid
    window rows."""
    opt = _optimizer(cfg)
    grad = jax.grad(functools.partial(_loss, cfg))

    def step(carry, k):
        params, opt_state = carry
        idx = jax.random.randint(k, (cfg.ensemble, cfg.batch), 0, n_valid)
        g = grad(params, X[idx], Y[idx])
        upd, opt_state = opt.update(g, opt_state, params)
        return (optax.apply_updates(params, upd), opt_state), None

    keys = jax.random.split(key, cfg.steps_per_sample)
    (params, opt_state), _ = jax.lax.scan(step, (params, opt_state), keys)
    return params, opt_state


def update(cfg: MLPConfig, state: MLPState, x, y):
    """Learn one sample (x (n_in,), y (n_out,)); returns (state, y_pred).

    y_pred is the ensemble-mean prediction at x before the update, in output
    units. The sample is written over the oldest window row once the window
    is full. A sample with a non-finite entry leaves the model untouched, is
    counted in ``n_skipped`` and returns y_pred = 0."""
    _check_state("update", cfg, state)
    dt = _fdtype()
    norm_in, norm_out = _norms(cfg, dt)
    x = _vector("update", "x", x, cfg.n_in, dt)
    y = _vector("update", "y", y, cfg.n_out, dt)
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
    xs = jnp.where(finite, x, 0.0)
    y_pred = jnp.where(finite, _mean_out(cfg, state.params, xs), 0.0)

    slot = jnp.mod(state.count, cfg.window)
    X = state.X.at[slot].set(xs / norm_in)
    Y = state.Y.at[slot].set(jnp.where(finite, y, 0.0) / norm_out)
    n_valid = jnp.minimum(state.count + 1, cfg.window)
    key = jax.random.fold_in(state.key, state.count)
    params, opt_state = _train(cfg, state.params, state.opt_state, X, Y, n_valid, key)

    keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
    new = state._replace(params=params, opt_state=opt_state, X=X, Y=Y, count=state.count + 1)
    old = state._replace(n_skipped=state.n_skipped + 1)
    return keep(new, old), y_pred


def log_readiness(cfg: MLPConfig, state: MLPState, x):
    """log readiness = -d(x)^2 / (2 radius^2), d the distance (normalised
    input units) to the nearest stored sample; -inf with an empty window.
    Differentiable in x (the nearest sample's quadratic; a tie is measure
    zero, as LWPR's max over RFs)."""
    _check_state("log_readiness", cfg, state)
    dt = _fdtype()
    d2 = jnp.sum((_xn(cfg, x, dt, "log_readiness")[None, :] - state.X) ** 2, axis=-1)
    stored = jnp.arange(cfg.window) < jnp.minimum(state.count, cfg.window)
    logw = jnp.where(stored, -0.5 * d2 / (cfg.radius ** 2), -jnp.inf)
    return jnp.max(logw)


def readiness(cfg: MLPConfig, state: MLPState, x):
    """exp(log_readiness) in [0, 1]: 1 on a stored sample, 0 with no data."""
    return jnp.exp(log_readiness(cfg, state, x))


def size(state: MLPState, cfg: MLPConfig | None = None) -> jax.Array:
    """Samples held in the window (int32); cfg: the config the state must be made for."""
    if cfg is not None:
        _check_state("size", cfg, state)
    return jnp.minimum(state.count, state.X.shape[0]).astype(jnp.int32)


def overflow(state: MLPState, cfg: MLPConfig | None = None) -> jax.Array:
    """Samples evicted from the full window (int32); cfg: the config the state must be
    made for."""
    if cfg is not None:
        _check_state("overflow", cfg, state)
    return jnp.maximum(state.count - state.X.shape[0], 0).astype(jnp.int32)
