"""Which slots: the bookkeeping of an update around the rule, once for every executor.

Per sample and submodel, every slot is visited (doc, step 2): `visit` keeps
the running two most active RFs (the first of equal maxima, as argmax) and
the first free slot; `merge` combines such partial results of any disjoint
sets of slots (the smaller slot first among equal activations), so that
`of_slots` gives the whole model's at once. The slots that take part in step
3 are those of `rule.participates`. `step4` then decides what step 4 does:
an RF added in the first free slot, an overflow, or a prune. The engine
(`of_slots`, `step4` on arrays over the slots), the Pallas kernel (`visit`
and `merge` on lane vectors) and the C++ kernel (`visit` and `step4` traced
and written out) all call these.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jlearn.learners.lwpr import rule


class Visit(NamedTuple):
    """The two most active slots so far and the first free one (K: none)."""

    i1: jax.Array  # int32
    w1: jax.Array
    i2: jax.Array  # int32
    w2: jax.Array
    free: jax.Array  # int32


def first(K: int, shape, dt) -> Visit:
    """Before any slot: no RF (activations -inf), no free slot."""
    zi = jnp.zeros(shape, jnp.int32)
    ninf = jnp.full(shape, -jnp.inf, dt)
    return Visit(zi, ninf, zi, ninf, jnp.full(shape, K, jnp.int32))


def visit(v: Visit, k, w, active) -> Visit:
    """v after slot k (activation w; active: it holds an RF), slots visited
    in increasing order."""
    better = w > v.w1  # the first of equal maxima stays (argmax)
    second = ~better & (w > v.w2)
    return Visit(
        i1=jnp.where(better, k, v.i1),
        w1=jnp.where(better, w, v.w1),
        i2=jnp.where(better, v.i1, jnp.where(second, k, v.i2)),
        w2=jnp.where(better, v.w1, jnp.where(second, w, v.w2)),
        free=jnp.where(~active, jnp.minimum(v.free, k), v.free),
    )


def merge(parts: Visit, K: int) -> Visit:
    """The Visit of the union of disjoint slot sets, from theirs (leading axis
    of parts), the smaller slot first among equal activations."""
    w1 = jnp.max(parts.w1, axis=0)
    i1 = jnp.min(jnp.where(parts.w1 == w1[None], parts.i1, K), axis=0)
    star = parts.i1 == i1[None]  # the part that holds i1: its second competes
    wc = jnp.where(star, parts.w2, parts.w1)
    ic = jnp.where(star, parts.i2, parts.i1)
    w2 = jnp.max(wc, axis=0)
    i2 = jnp.min(jnp.where(wc == w2[None], ic, K), axis=0)
    return Visit(i1, w1, i2, w2, jnp.min(parts.free, axis=0))


def of_slots(w, active) -> Visit:
    """The Visit of all K slots (w, active (K,)) at once."""
    K = w.shape[0]
    ks = jnp.arange(K, dtype=jnp.int32)
    one = Visit(ks, w, ks, jnp.full_like(w, -jnp.inf), jnp.where(active, K, ks))
    return merge(one, K)


class Step4(NamedTuple):
    """What step 4 does with a sample (doc, step 4)."""

    add: jax.Array  # an RF in the first free slot
    overflow: jax.Array  # an RF wanted, no free slot
    prune: jax.Array  # one of the two most active RFs removed
    w2: jax.Array  # the second largest activation, >= 0


def step4(cfg, v: Visit, K: int, ok) -> Step4:
    """Step 4 after the visit v of a sample (ok false: skipped, nothing)."""
    need = rule.needs_rf(cfg, v.w1) & ok
    has_free = v.free < K
    w2 = jnp.maximum(v.w2, 0.0)
    return Step4(need & has_free, need & ~has_free, ~need & rule.prunes(cfg, w2) & ok, w2)
