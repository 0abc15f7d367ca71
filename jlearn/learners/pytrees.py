"""Pytree registration shared by the learners' states."""

from __future__ import annotations

import jax


def register_state(cls):
    """Register a NamedTuple state whose last field is ``config`` as a pytree with the
    config as static metadata (not a leaf): a call with another config is then told apart
    before tracing, and the config never enters jit's arguments."""
    jax.tree_util.register_pytree_with_keys(
        cls,
        lambda s: (tuple((jax.tree_util.GetAttrKey(k), getattr(s, k))
                         for k in cls._fields[:-1]), s.config),
        lambda cfg, children: cls(*children, config=cfg),
        flatten_func=lambda s: (tuple(s[:-1]), s.config),
    )
    return cls
