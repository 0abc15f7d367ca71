"""Learners as one interface: a static config plus pure functions of a state.

A learner is a frozen, hashable config (pass it as a static jit argument)
and eight pure functions over a state pytree (docs/learners.md):

    init(cfg, key) -> state
    update(cfg, state, x, y) -> (state, y_pred)    one sample; y_pred before it
    predict(cfg, state, x) -> (y, confidence)      (n_out,), (n_out,)
    jacobian(cfg, state, x) -> (y, J)              J = dy/dx (n_out, n_in)
    readiness(cfg, state, x) -> () in [0, 1]       "does the model predict here"
    log_readiness(cfg, state, x) -> ()             its log, differentiable in x
    size(cfg, state) -> () int32                   RFs, stored samples, ...
    overflow(cfg, state) -> () int32               what capacity turned away

The functions of this module dispatch on the config's type, so a protocol
calls ``learner.update(cfg, ...)`` whatever the learner. Every function
handles one model; batch with ``jax.vmap`` over states (and keys for init).

Learners: `LWPRLearner` (jlearn.learners.lwpr, unchanged) and `jlearn.learners.mlp.MLPConfig`
(an online optax network). `register` adds another.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from jlearn.learners import lwpr, mlp
from jlearn.learners.lwpr import fused

__all__ = ["Learner", "LWPRLearner", "register", "implementation", "init", "update", "predict",
           "jacobian", "readiness", "log_readiness", "size", "overflow", "fit"]


class Learner(NamedTuple):
    """The functions of one learner (signatures in the module docstring)."""

    init: Callable
    update: Callable
    predict: Callable
    jacobian: Callable
    readiness: Callable
    log_readiness: Callable
    size: Callable
    overflow: Callable


_REGISTRY: dict[type, Learner] = {}


def register(config_type: type, impl: Learner) -> None:
    """Make ``config_type`` a learner: the interface's functions called with a
    config of this type call ``impl``'s."""
    if not isinstance(config_type, type):
        raise TypeError(f"register: config_type={config_type!r} must be a class")
    if not isinstance(impl, Learner):
        raise TypeError(f"register: impl={impl!r} must be a learner.Learner")
    try:
        hash(config_type)
    except TypeError:
        raise TypeError(f"register: {config_type.__name__} must be hashable") from None
    _REGISTRY[config_type] = impl


def implementation(cfg) -> Learner:
    """The functions of the learner that ``cfg`` configures."""
    impl = _REGISTRY.get(type(cfg))
    if impl is None:
        names = ", ".join(sorted(t.__name__ for t in _REGISTRY))
        raise TypeError(f"no learner is registered for a config of type {type(cfg).__name__} "
                        f"({cfg!r}); registered: {names}")
    return impl


def init(cfg, key):
    """A fresh model; ``key`` seeds whatever the learner draws (LWPR: nothing)."""
    return implementation(cfg).init(cfg, key)


def update(cfg, state, x, y):
    """Learn one sample x (n_in,), y (n_out,); returns (state, y_pred), y_pred
    (n_out,) the model's prediction of y before this sample."""
    return implementation(cfg).update(cfg, state, x, y)


def predict(cfg, state, x):
    """(y (n_out,), confidence (n_out,)) at x; confidence is a spread in
    output units, larger where the model knows less."""
    return implementation(cfg).predict(cfg, state, x)


def jacobian(cfg, state, x):
    """(y (n_out,), J (n_out, n_in)) with J = dy/dx of ``predict``'s y."""
    return implementation(cfg).jacobian(cfg, state, x)


def readiness(cfg, state, x):
    """Scalar in [0, 1]: how much the model predicts at x (compared against a
    threshold such as reach's w_cut; 0 where it has nothing)."""
    return implementation(cfg).readiness(cfg, state, x)


def log_readiness(cfg, state, x):
    """log of `readiness` (-inf where it is 0), finite and differentiable in x
    wherever the model has anything: the quantity an ascent in input space
    climbs."""
    return implementation(cfg).log_readiness(cfg, state, x)


def size(cfg, state):
    """The model's size (int32 scalar): LWPR's RFs over all outputs, the
    network's stored samples."""
    return implementation(cfg).size(cfg, state)


def overflow(cfg, state):
    """What the model's fixed capacity turned away (int32 scalar): LWPR's RFs
    not created, the network's samples evicted from its window."""
    return implementation(cfg).overflow(cfg, state)


def fit(cfg, state, X, Y):
    """`update` over a stream X (T, n_in), Y (T, n_out) in order (lax.scan);
    returns (state, Y_pred (T, n_out)), each row predicted before its sample."""
    impl = implementation(cfg)
    for name, a, n in (("X", X, cfg.n_in), ("Y", Y, cfg.n_out)):
        if jnp.ndim(a) != 2 or jnp.shape(a)[1] != n:
            raise ValueError(f"learner.fit: {name} has shape {jnp.shape(a)}, expected (T, {n}) "
                             f"(one row per sample, n_{'in' if name == 'X' else 'out'}={n})")
    if jnp.shape(X)[0] != jnp.shape(Y)[0]:
        raise ValueError(f"learner.fit: X has {jnp.shape(X)[0]} rows and Y {jnp.shape(Y)[0]}; "
                         "one row each per sample")

    def step(s, xy):
        return impl.update(cfg, s, xy[0], xy[1])

    return jax.lax.scan(step, state, (X, Y))


# --------------------------------------------------------------------------
# LWPR
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LWPRLearner:
    """LWPR as a learner: ``config`` (the algorithm), ``cutoff`` (the
    prediction and Jacobian cutoff of lwpr.predict / lwpr.jacobian) and
    ``execution`` (None: the library's default; else passed as
    ``execution=`` to lwpr.update, predict and jacobian). With
    ``execution.fused`` the model is kept as an `lwpr.fused.KState` and
    learned by the fused kernel one sample at a time (`fused.update`; equal
    to lwpr.update up to rounding), where the backend has it
    (`fused.unavailable`: else lwpr's XLA path, with one line on stderr
    saying why). `init` decides; the other functions follow the state they
    are given."""

    config: lwpr.LWPRConfig
    cutoff: float = 0.001
    execution: lwpr.Execution | None = None

    def __post_init__(self):
        if not isinstance(self.config, lwpr.LWPRConfig):
            raise ValueError(f"LWPRLearner.config={self.config!r}: must be an lwpr.LWPRConfig")
        try:
            c = float(self.cutoff)
        except (TypeError, ValueError):
            raise ValueError(f"LWPRLearner.cutoff={self.cutoff!r}: must be a real number") from None
        if not 0.0 <= c < 1.0:
            raise ValueError(f"LWPRLearner.cutoff={self.cutoff!r}: must lie in [0, 1)")
        object.__setattr__(self, "cutoff", c)
        if self.execution is not None and not isinstance(self.execution, lwpr.Execution):
            raise ValueError(f"LWPRLearner.execution={self.execution!r}: must be an "
                             "lwpr.Execution or None")

    @property
    def n_in(self) -> int:
        return self.config.n_in

    @property
    def n_out(self) -> int:
        return self.config.n_out

    @property
    def norm_in(self):
        return self.config.norm_in

    @property
    def norm_out(self):
        return self.config.norm_out


def _exe(cfg: LWPRLearner) -> dict:
    return {} if cfg.execution is None else {"execution": cfg.execution}


@functools.lru_cache(maxsize=None)
def _say(line: str) -> None:
    """line on stderr, once per process."""
    print(line, file=sys.stderr, flush=True)


def _lwpr_init(cfg: LWPRLearner, key):
    state = lwpr.init(cfg.config)
    if cfg.execution is None or not cfg.execution.fused:
        return state
    why = fused.unavailable(cfg.config)
    if why is not None:
        _say(f"jlearn: an LWPR learner with Execution(fused=True) learns through lwpr's XLA "
             f"path: {why}")
        return state
    return fused.to_kstate(cfg.config, state)


def _lwpr_update(cfg: LWPRLearner, state, x, y):
    if isinstance(state, fused.KState):
        return fused.update(cfg.config, state, x, y)
    return lwpr.update(cfg.config, state, x, y, **_exe(cfg))


def _lwpr_predict(cfg: LWPRLearner, state, x):
    if isinstance(state, fused.KState):
        return fused.predict(cfg.config, state, x, cfg.cutoff)
    return lwpr.predict(cfg.config, state, x, cfg.cutoff, **_exe(cfg))


def _lwpr_jacobian(cfg: LWPRLearner, state, x):
    if isinstance(state, fused.KState):
        return fused.jacobian(cfg.config, state, x, cfg.cutoff)
    return lwpr.jacobian(cfg.config, state, x, cfg.cutoff, **_exe(cfg))


def _lwpr_readiness(cfg: LWPRLearner, state, x):
    """min over outputs of the largest trustworthy RF activation at x (reach
    eq. 7); 0 where an output has no trustworthy RF."""
    lib = fused if isinstance(state, fused.KState) else lwpr
    w = lib.activations(cfg.config, state, x, trusted_only=True)
    return jnp.min(jnp.max(w, axis=-1))


def _lwpr_log_readiness(cfg: LWPRLearner, state, x):
    """min over outputs of max over trustworthy RFs of log w, from the
    kernel's exponent (finite far from every RF for the gaussian kernel)."""
    lib = fused if isinstance(state, fused.KState) else lwpr
    logw = lib.log_activations(cfg.config, state, x, trusted_only=True)
    return jnp.min(jnp.max(logw, axis=-1))


def _lwpr_size(cfg: LWPRLearner, state):
    if isinstance(state, fused.KState):
        return jnp.sum(state.act).astype(jnp.int32)
    return jnp.sum(lwpr.num_rfs(state)).astype(jnp.int32)


def _lwpr_overflow(cfg: LWPRLearner, state):
    n_overflow = state.counters[0]
    return jnp.sum(n_overflow).astype(jnp.int32)


register(LWPRLearner, Learner(_lwpr_init, _lwpr_update, _lwpr_predict, _lwpr_jacobian,
                              _lwpr_readiness, _lwpr_log_readiness, _lwpr_size, _lwpr_overflow))

register(mlp.MLPConfig, Learner(mlp.init, mlp.update, mlp.predict, mlp.jacobian, mlp.readiness,
                                mlp.log_readiness, lambda cfg, state: mlp.size(state, cfg),
                                lambda cfg, state: mlp.overflow(state, cfg)))
