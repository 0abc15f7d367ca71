"""Locally Weighted Projection Regression as pure, jittable state transforms.

Implements docs/lwpr-algorithm.md (Vijayakumar, D'Souza & Schaal 2005, as
the C/MATLAB library 1.2.x computes it). `config` holds the algorithm's
parameters, `rule` the math of one RF and one sample, `engine` how a model
executes it (`Execution`: chunks, widths, batch pools; a per-call argument,
never saved), `io` save / load. This module is the public API: it checks
its arguments (types, exact shapes, a state's config, value ranges) and
raises a ValueError naming the bad argument before anything is traced.

All functions handle ONE model; batch with ``jax.vmap`` over states. A
sample with a non-finite entry, or one beyond the range whose squares stay
finite (`engine.sample_ok`), is skipped as a whole (all outputs).
"""

from __future__ import annotations

import jax
import numpy as np

from jlearn.learners.lwpr import engine
from jlearn.learners.lwpr.config import KERNELS, PRUNE_RULES, LWPRConfig
from jlearn.learners.lwpr.engine import BATCH_POOLS, Execution, LWPRState, num_rfs
from jlearn.learners.lwpr.io import load, save
from jlearn.learners.lwpr.rule import RFState

__all__ = [
    "LWPRConfig",
    "LWPRState",
    "RFState",
    "Execution",
    "init",
    "update",
    "predict",
    "jacobian",
    "activations",
    "log_activations",
    "num_rfs",
    "fit",
    "save",
    "load",
    "KERNELS",
    "PRUNE_RULES",
    "BATCH_POOLS",
]


# --------------------------------------------------------------------------
# Argument checks (Python, on static shapes and concrete values)
# --------------------------------------------------------------------------


def _check_cfg(fn, cfg):
    if not isinstance(cfg, LWPRConfig):
        raise TypeError(f"lwpr.{fn}: cfg must be an LWPRConfig, got {type(cfg).__name__}")


def _check_state(fn, cfg, state):
    """state is an LWPRState made for cfg: its config (where it carries one)
    equals cfg and every array has the shape cfg gives it."""
    if not isinstance(state, LWPRState):
        raise TypeError(f"lwpr.{fn}: state must be an LWPRState, got {type(state).__name__}")
    if state.config is not None and state.config != cfg:
        diff = ", ".join(f"{f}={getattr(state.config, f)!r} (cfg: {getattr(cfg, f)!r})"
                         for f in state.config.differences(cfg))
        raise ValueError(f"lwpr.{fn}: state was made for another LWPRConfig: {diff}")
    if not isinstance(state.rfs, RFState):
        raise TypeError(f"lwpr.{fn}: state.rfs must be an RFState, got "
                        f"{type(state.rfs).__name__}")
    want = engine.state_shapes(cfg)
    got = {f"rfs.{k}": np.shape(v) for k, v in state.rfs._asdict().items()}
    got.update({k: np.shape(getattr(state, k)) for k in LWPRState._fields[1:-1]})
    for k, shape in want.items():
        if tuple(got[k]) != shape:
            raise ValueError(
                f"lwpr.{fn}: state.{k} has shape {tuple(got[k])}, expected {shape} for "
                f"n_out={cfg.n_out}, max_rfs={cfg.max_rfs}, n_in={cfg.n_in}, "
                f"max_proj={cfg.n_proj}, diag_only={cfg.diag_only}")


def _check_shape(fn, name, a, shape, what):
    got = np.shape(a)
    if tuple(got) != tuple(shape):
        raise ValueError(f"lwpr.{fn}: {name} has shape {tuple(got)}, expected "
                         f"{tuple(shape)} ({what})")


def _check_stream(fn, cfg, X, Y):
    sx, sy = np.shape(X), np.shape(Y)
    if len(sx) != 2 or sx[1] != cfg.n_in:
        raise ValueError(f"lwpr.{fn}: X has shape {tuple(sx)}, expected (T, {cfg.n_in}) "
                         f"(T samples of n_in={cfg.n_in})")
    if len(sy) != 2 or sy[1] != cfg.n_out or sy[0] != sx[0]:
        raise ValueError(f"lwpr.{fn}: Y has shape {tuple(sy)}, expected ({sx[0]}, {cfg.n_out}) "
                         f"(one row of n_out={cfg.n_out} per row of X)")


def _concrete(v):
    """v as a NumPy value, or None where it is traced."""
    if isinstance(v, jax.core.Tracer):
        return None
    return np.asarray(v)


def _check_cutoff(fn, cutoff):
    if np.ndim(cutoff) != 0:
        raise ValueError(f"lwpr.{fn}: cutoff must be a scalar, got shape {np.shape(cutoff)}")
    c = _concrete(cutoff)
    if c is not None and not (np.isfinite(c) and 0.0 <= float(c) < 1.0):
        raise ValueError(f"lwpr.{fn}: cutoff={float(c)!r} must lie in [0, 1) "
                         "(an activation threshold; the reference uses 0.001)")


def _check_flag(fn, name, v):
    if np.ndim(v) != 0:
        raise ValueError(f"lwpr.{fn}: {name} must be a scalar bool, got shape {np.shape(v)}")


# --------------------------------------------------------------------------
# The API
# --------------------------------------------------------------------------


def init(cfg: LWPRConfig) -> LWPRState:
    """An empty model for cfg: every slot inactive, counters zero."""
    _check_cfg("init", cfg)
    return engine.init(cfg)


def update(cfg: LWPRConfig, state: LWPRState, x, y, *, execution: Execution | None = None):
    """Learn one sample (x (n_in,), y (n_out,)); returns (state, y_pred).

    y_pred is the prediction made during the update by the trustworthy
    participating RFs (doc, step 3c), in output units; 0 where none. A
    skipped sample leaves the model untouched, is counted in ``n_skipped``
    and returns y_pred = 0. ``execution``: how to run it (None: the
    backend's defaults)."""
    _check_cfg("update", cfg)
    ex = engine.execution(execution)
    _check_state("update", cfg, state)
    _check_shape("update", "x", x, (cfg.n_in,), f"one input of n_in={cfg.n_in}")
    _check_shape("update", "y", y, (cfg.n_out,), f"one output of n_out={cfg.n_out}")
    return engine.update(cfg, ex, state, x, y)


def fit(cfg: LWPRConfig, state: LWPRState, X, Y, *,
        execution: Execution | None = None) -> LWPRState:
    """Learn a stream X (T, n_in), Y (T, n_out) in order (lax.scan); the same
    result as calling `update` on each sample."""
    _check_cfg("fit", cfg)
    ex = engine.execution(execution)
    _check_state("fit", cfg, state)
    _check_stream("fit", cfg, X, Y)
    return engine.fit(cfg, ex, state, X, Y)


def predict(cfg: LWPRConfig, state: LWPRState, x, cutoff=0.001, *,
            execution: Execution | None = None):
    """Prediction y (n_out,) and confidence bound conf (n_out,) at x (n_in,).

    Over trustworthy RFs with w > cutoff (in [0, 1)); y = 0 and conf = 1e20
    for an output with no such RF (doc, "Prediction")."""
    _check_cfg("predict", cfg)
    ex = engine.execution(execution)
    _check_state("predict", cfg, state)
    _check_shape("predict", "x", x, (cfg.n_in,), f"one input of n_in={cfg.n_in}")
    _check_cutoff("predict", cutoff)
    return engine.predict(cfg, ex, state, x, cutoff)


def jacobian(cfg: LWPRConfig, state: LWPRState, x, cutoff=0.001, *,
             execution: Execution | None = None):
    """Prediction y (n_out,) and analytic Jacobian J = dy/dx (n_out, n_in) at
    x (n_in,), in un-normalised units (doc, "Jacobian dy/dx")."""
    _check_cfg("jacobian", cfg)
    ex = engine.execution(execution)
    _check_state("jacobian", cfg, state)
    _check_shape("jacobian", "x", x, (cfg.n_in,), f"one input of n_in={cfg.n_in}")
    _check_cutoff("jacobian", cutoff)
    return engine.jacobian(cfg, ex, state, x, cutoff)


def activations(cfg: LWPRConfig, state: LWPRState, x, trusted_only=False):
    """RF activations w (n_out, max_rfs) at x (n_in,); 0 for inactive slots
    (and for untrustworthy RFs if trusted_only)."""
    _check_cfg("activations", cfg)
    _check_state("activations", cfg, state)
    _check_shape("activations", "x", x, (cfg.n_in,), f"one input of n_in={cfg.n_in}")
    _check_flag("activations", "trusted_only", trusted_only)
    return engine.activations(cfg, state, x, trusted_only)


def log_activations(cfg: LWPRConfig, state: LWPRState, x, trusted_only=False):
    """log w (n_out, max_rfs) at x (n_in,) computed from q (finite and
    differentiable far from every RF for the gaussian kernel); -inf where
    excluded."""
    _check_cfg("log_activations", cfg)
    _check_state("log_activations", cfg, state)
    _check_shape("log_activations", "x", x, (cfg.n_in,), f"one input of n_in={cfg.n_in}")
    _check_flag("log_activations", "trusted_only", trusted_only)
    return engine.log_activations(cfg, state, x, trusted_only)

