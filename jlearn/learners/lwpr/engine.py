"""The LWPR engine: how a model executes the rule (`jlearn.learners.lwpr.rule`).

Which slots learn a sample (the participating ones, gathered `learn_chunk`
at a time in as many rounds as needed, the first round sized to them), at
which projection width (the smallest compiled width that covers the RFs in
use), in which store (one array per field, or packed into two arrays for
the carry of `fit`), and how a vmapped batch shares its rounds (joined into
one pool, or each model on its own rounds). None of it changes a result:
every path computes the rule's arithmetic on the rows that need it. The
knobs are an `Execution`, passed per call, never part of the model config
or a saved model.

All functions handle ONE model; batch with ``jax.vmap`` over states.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jlearn.learners.lwpr import rule, slots
from jlearn.learners.lwpr.config import LWPRConfig
from jlearn.learners.lwpr.rule import RFState
from jlearn.learners.pytrees import register_state

BATCH_POOLS = ("auto", "joined", "separate")  # how a vmapped batch gathers its RFs


@dataclasses.dataclass(frozen=True)
class Execution:
    """How a model executes (static, hashable; results do not depend on it).

    ``learn_chunk``: the participating RFs of a sample are gathered and
    learned this many slots at a time (as many rounds as needed), instead of
    computing all max_rfs slots; 0 computes every slot in one pass (faster
    where most RFs take part: wide, overlapping RFs). ``chunk_buckets``: how
    many sizes the first round is compiled for (learn_chunk halved
    chunk_buckets - 1 times: 8 and 16 by default); it takes the smallest that
    holds the participating RFs. ``proj_buckets``: how many projection widths
    (geometric, from a fresh RF's plus one up to max_proj) update, predict
    and Jacobian are compiled for; each call computes the smallest that
    covers the projections in use (1: always all max_proj columns).
    ``batch_pool``: under vmap, "joined" makes the B models share the rounds
    (B * learn_chunk slots a round, from any of them), "separate" gives each
    model its own rounds, sized for the batch's busiest model; "auto" takes
    "joined" on the CPU and "separate" on other backends (on an H200 the
    joined pool measured 2.3x slower at B = 32768).

    ``fused``: for `jlearn.learners.learner.LWPRLearner`, whose model is then kept as
    an `lwpr.fused.KState` and learned one sample per call by the fused
    kernel (`fused.update`, equal up to rounding) where the backend has one;
    the lwpr functions on an LWPRState do not read it.
    """

    learn_chunk: int = 16
    chunk_buckets: int = 2
    proj_buckets: int = 4
    batch_pool: str = "auto"
    fused: bool = False

    def __post_init__(self):
        def bad(field, value, why):
            raise ValueError(f"Execution.{field}={value!r}: {why}")

        for f, lo in (("learn_chunk", 0), ("chunk_buckets", 1), ("proj_buckets", 1)):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                bad(f, v, f"must be an int >= {lo}")
            object.__setattr__(self, f, int(v))
        if self.batch_pool not in BATCH_POOLS:
            bad("batch_pool", self.batch_pool, f"must be one of {BATCH_POOLS}")
        if not isinstance(self.fused, bool):
            bad("fused", self.fused, "must be a bool")


def execution(ex) -> Execution:
    """ex, or the defaults (`Execution()`, whose "auto" pool resolves per
    backend when traced) for None; anything else is a TypeError."""
    if ex is None:
        return Execution()
    if not isinstance(ex, Execution):
        raise TypeError(f"execution must be a jlearn.learners.lwpr.Execution or None, got {ex!r}")
    return ex


# --------------------------------------------------------------------------
# The model state
# --------------------------------------------------------------------------


class LWPRState(NamedTuple):
    """One LWPR model: the RF slots plus counters. ``config`` is the
    LWPRConfig the state was made for, carried as static pytree metadata (not
    a leaf), so that a call with another config is rejected before tracing;
    None (a state assembled by hand) skips that check."""

    rfs: RFState
    n_overflow: jax.Array  # (n_out,) RFs not created: capacity full
    n_proj_overflow: jax.Array  # (n_out,) projection adds refused by max_proj
    n_pruned: jax.Array  # (n_out,) RFs removed by pruning
    n_skipped: jax.Array  # () samples ignored (non-finite or out of range)
    n_updates: jax.Array  # () samples learned
    config: LWPRConfig | None = None

    @property
    def counters(self) -> tuple:
        return (self.n_overflow, self.n_proj_overflow, self.n_pruned, self.n_skipped,
                self.n_updates)


register_state(LWPRState)


def init(cfg: LWPRConfig) -> LWPRState:
    """An empty model: every slot inactive, counters zero."""
    blank = rule.blank_rf(cfg, rule.fdtype())
    K, O = cfg.max_rfs, cfg.n_out
    rfs = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (O, K) + a.shape).copy(), blank
    )
    zi = jnp.zeros((O,), jnp.int32)
    return LWPRState(rfs, zi, zi, zi, jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32),
                     config=cfg)


@functools.lru_cache(maxsize=None)
def state_shapes(cfg: LWPRConfig) -> dict:
    """{"rfs.<field>" or counter name: shape} of a state made for cfg."""
    st = jax.eval_shape(lambda: init(cfg))
    out = {f"rfs.{k}": tuple(v.shape) for k, v in st.rfs._asdict().items()}
    out.update({k: tuple(getattr(st, k).shape) for k in LWPRState._fields[1:-1]})
    return out


def num_rfs(state: LWPRState) -> jax.Array:
    """(n_out,) number of active RFs per output."""
    return jnp.sum(state.rfs.active, axis=-1).astype(jnp.int32)


# --------------------------------------------------------------------------
# Projection widths
# --------------------------------------------------------------------------


# Projection widths: the columns past every RF's n_reg hold nothing that an
# update, prediction or Jacobian reads or changes, so the kernels run on the
# first k columns only, for the smallest compiled k that covers the RFs in
# use. Results equal those on all columns: the sums over columns add the
# same terms in the same order (for max_proj > 8, whose sums over all columns
# are reduction kernels, up to rounding).

_PROJ_VEC = ("U", "P", "SXresYres", "SSXres")  # (..., R, N)
_PROJ_SCAL = ("SSs2", "SSYres", "beta", "H", "rr", "sum_w", "sum_e_cv2", "n_data", "omega", "s")


def _widths(cfg: LWPRConfig, ex: "Execution") -> tuple:
    """Compiled projection widths, ascending, the last n_proj: proj_buckets
    geometric steps from init_n_reg + 1 (a fresh RF and the column it may add)."""
    R, nb = cfg.n_proj, ex.proj_buckets
    lo = min(R, cfg.init_n_reg + 1)
    if nb <= 1 or lo >= R:
        return (R,)
    return tuple(sorted({int(round(lo * (R / lo) ** (i / (nb - 1)))) for i in range(nb)}))


def _cols(rf: RFState, k: int) -> RFState:
    """The first k projection columns of every slot (any leading axes)."""
    return rf._replace(**{f: getattr(rf, f)[..., :k, :] for f in _PROJ_VEC},
                       **{f: getattr(rf, f)[..., :k] for f in _PROJ_SCAL})


def _uncols(full: RFState, sub: RFState) -> RFState:
    """full with its first k columns (k: sub's width) and other fields from sub."""
    k = sub.U.shape[-2]
    return sub._replace(**{f: getattr(full, f).at[..., :k, :].set(getattr(sub, f))
                           for f in _PROJ_VEC},
                        **{f: getattr(full, f).at[..., :k].set(getattr(sub, f))
                           for f in _PROJ_SCAL})


@jax.custom_batching.custom_vmap
def _lanes_max(i):
    """i; under vmap the max over the lanes, unbatched, so that a
    `lax.switch` on it stays one branch for all lanes (a batched index would
    run every branch)."""
    return i


@_lanes_max.def_vmap
def _lanes_max_rule(axis_size, in_batched, i):
    del axis_size
    # The max goes through _lanes_max again, so that an enclosing vmap
    # takes the max over its lanes too.
    return (_lanes_max(jnp.max(i, axis=0)) if in_batched[0] else i), False


def _width_switch(cfg: LWPRConfig, ex: "Execution", need, fn, *args):
    """fn(k, *args) for the smallest width k of `_widths` with k >= need
    (traced int; the largest width if none), through `lax.switch`."""
    ws = _widths(cfg, ex)
    if len(ws) == 1:
        return fn(ws[0], *args)
    idx = jnp.minimum(jnp.searchsorted(jnp.asarray(ws), need), len(ws) - 1)
    return jax.lax.switch(_lanes_max(idx), [functools.partial(fn, k) for k in ws], *args)


def _learn(cfg: LWPRConfig, ex, rows, blank: RFState, w, part, dx, xn, yn, keep=True):
    """`rule.learn` on the projection columns the participating RFs use
    (n_reg + 1: room for an added one), through `_width_switch`. rows: the
    slots as an RFState or packed (`_Packed`); they come back in that kind.
    Packed rows stay packed through the switch, since each operand of a
    branch is materialized as its own buffer."""
    R = cfg.n_proj
    need = jnp.max(jnp.where(part, _view(blank, rows).n_reg, 0)) + 1

    def at(k, rows, blank, w, part, dx):
        rf = _view(blank, rows)
        if k == R:
            sub, num, den, povf = rule.learn(cfg, rf, blank, w, part, dx, xn, yn, keep)
        else:
            sub, num, den, povf = rule.learn(cfg, _cols(rf, k), _cols(blank, k), w, part, dx,
                                             xn, yn, keep)
            sub = _uncols(rf, sub)
        return _like(rows, sub), num, den, povf

    return _width_switch(cfg, ex, need, at, rows, blank, w, part, dx)


# Packed slots: every float field of a slot in one row, the int/bool fields in
# another, so that gathering, scattering or carrying the slots is one array
# operation instead of one per field.


def _pack(rfs: RFState, lead: int):
    """RFState with `lead` leading axes -> (floats (..., F), ints (..., 3))."""
    shape = rfs.active.shape[:lead]
    fl = [a.reshape(shape + (-1,)) for a in rfs if jnp.issubdtype(a.dtype, jnp.floating)]
    ints = jnp.stack([rfs.active.astype(jnp.int32), rfs.trustworthy.astype(jnp.int32),
                      rfs.n_reg], axis=-1)
    return jnp.concatenate(fl, axis=-1), ints


def _unpack(blank: RFState, fl, ints):
    """Inverse of `_pack`; `blank` (one slot) gives the field shapes."""
    shape = ints.shape[:-1]
    out, off = {}, 0
    for name, a in zip(RFState._fields, blank):
        if jnp.issubdtype(a.dtype, jnp.floating):
            size = int(np.prod(a.shape, dtype=np.int64))
            out[name] = fl[..., off:off + size].reshape(shape + a.shape)
            off += size
    out["active"] = ints[..., 0] > 0
    out["trustworthy"] = ints[..., 1] > 0
    out["n_reg"] = ints[..., 2]
    return RFState(**out)


class _Packed(NamedTuple):
    """The slots of a submodel as two arrays (`_pack`): the carry of `fit`."""

    fl: jax.Array
    ints: jax.Array


# Slot access for either store: an RFState (one array per field; `update`,
# which then touches only the rows it changes) or _Packed (`fit`, where two
# carried arrays beat one per field).


def _view(blank, store) -> RFState:
    return store if isinstance(store, RFState) else _unpack(blank, *store)


def _rows(store, idx):
    """Rows idx (clipped into range), in the kind of store."""
    return jax.tree_util.tree_map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), store)


def _put(store, idx, sub):
    """Rows idx set from sub (an RFState or rows in the kind of store);
    out-of-range indices are dropped."""
    put = lambda a, v: a.at[idx].set(v, mode="drop")  # noqa: E731
    return jax.tree_util.tree_map(put, store, _like(store, sub))


def _set_row(store, i, one: RFState, do):
    """Row i set from the one-slot RFState `one` where do."""
    put = lambda a, v: a.at[i].set(jnp.where(do, v, a[i]))  # noqa: E731
    if isinstance(store, RFState):
        return jax.tree_util.tree_map(put, store, one)
    return _Packed(*map(put, store, _pack(one, 0)))


def _like(store, rf):
    """rf (an RFState or rows already in the kind of store) in the kind of store."""
    return rf if isinstance(rf, type(store)) else _Packed(*_pack(rf, 1))


def _deactivate(store, mask):
    if isinstance(store, RFState):
        return store._replace(active=store.active & ~mask)
    return store._replace(ints=store.ints.at[:, 0].set(jnp.where(mask, 0, store.ints[:, 0])))


def _chunks(ex: "Execution") -> tuple:
    """Round sizes of `_learn_gathered`, ascending, the last learn_chunk:
    chunk_buckets halvings of learn_chunk (at least 1 slot)."""
    C, nb = ex.learn_chunk, ex.chunk_buckets
    return tuple(sorted({max(1, -(-C // 2 ** i)) for i in range(nb)}))


def _learn_gathered(cfg: LWPRConfig, ex, lanes: int, store, w, part, dx, xn, yn, n_size=None):
    """`_learn` on the participating slots only, for `lanes` submodels whose
    slots lie end to end (store, w, part, dx: leading axis lanes * max_rfs;
    xn (lanes, n_in), yn (lanes,)). The participating slots are gathered in
    slot order, `lanes * learn_chunk` at a time, learned, and scattered back,
    for as many rounds as it takes. Equal to `_learn` on all slots (the slots
    are independent in step 3); the cost follows the number of participating
    RFs (a handful per submodel) instead of max_rfs. The first round takes
    the smallest size of `_chunks` (times lanes) that holds them all, if one
    does, through `lax.switch`. n_size (default: the number participating,
    at least that) is what the rounds are sized for. Returns (store, num,
    den, proj_overflow), the last three per lane. Under vmap see `_pool`."""
    K = cfg.max_rfs
    N = lanes * K
    sizes = tuple(lanes * c for c in _chunks(ex))
    C = sizes[-1]
    blank = rule.blank_rf(cfg, rule.fdtype())
    n_part = jnp.sum(part.astype(jnp.int32))
    n_size = n_part if n_size is None else n_size
    rank = jnp.cumsum(part.astype(jnp.int32)) - 1
    n_round = -(-N // C)
    # order[j]: slot of the j-th participating RF; N (out of range) past the end.
    order = jnp.full((n_round * C,), N, jnp.int32).at[jnp.where(part, rank, n_round * C)].set(
        jnp.arange(N, dtype=jnp.int32), mode="drop")

    def learn_one(row, w, p, dx, x, y):
        one = jax.tree_util.tree_map(lambda a: a[None], (row, w, p, dx))
        sub, dn, dd, dp = _learn(cfg, ex, one[0], blank, *one[1:], x, y, keep=False)
        return jax.tree_util.tree_map(lambda a: a[0], sub), dn, dd, dp

    def learn_rows(c, rows, idx):
        """The first c of the gathered rows (in the kind of store) learned,
        each with its lane's sample; the others as they were (their idx are N
        when c < C: the scatters drop them). Also num, den and proj_overflow:
        their sums (one lane) or per row (several). Packed rows stay packed
        through the switch on c (see `_learn`)."""
        i = idx[:c]
        head = jax.tree_util.tree_map(lambda a: a[:c], rows)
        lane = jnp.minimum(i // K, lanes - 1) if lanes > 1 else None
        wi, dxi = _rows((w, dx), i)
        if lanes == 1:
            sub, *contrib = _learn(cfg, ex, head, blank, wi, i < N, dxi, xn[0], yn[0], keep=False)
        else:
            sub, *contrib = jax.vmap(learn_one)(head, wi, i < N, dxi, xn[lane], yn[lane])
            if c < C:
                contrib = [jnp.concatenate([a, jnp.zeros((C - c,), a.dtype)]) for a in contrib]
        if c < C:
            sub = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[c:]]), sub, rows)
        return sub, contrib

    def put(carry, idx, sub, contrib):
        """Rows scattered back; num, den, proj_overflow added (one lane) or
        set per slot (several: summed per lane at the end)."""
        store, *acc = carry
        if lanes == 1:
            acc = (a + v for a, v in zip(acc, contrib))
        else:
            acc = (a.at[idx].set(v, mode="drop") for a, v in zip(acc, contrib))
        return (_put(store, idx, sub), *acc)

    def one_round(r, carry):
        idx = jax.lax.dynamic_slice(order, (r * C,), (C,))
        return put(carry, idx, *learn_rows(C, _rows(carry[0], idx), idx))

    # The first round's gather and scatter stay outside the switch, so that
    # XLA updates the slots in place (a scatter inside a branch copies them).
    idx = order[:C]
    rows = _rows(store, idx)
    if len(sizes) == 1:
        sub, contrib = learn_rows(C, rows, idx)
    else:
        b = jnp.minimum(jnp.searchsorted(jnp.asarray(sizes), n_size), len(sizes) - 1)
        sub, contrib = jax.lax.switch(b, [functools.partial(learn_rows, c) for c in sizes],
                                      rows, idx)
    n_acc = 1 if lanes == 1 else N
    zeros = (jnp.zeros((n_acc,), w.dtype), jnp.zeros((n_acc,), w.dtype),
             jnp.zeros((n_acc,), jnp.int32))
    carry = put((store, *zeros), idx, sub, contrib)
    store, *acc = jax.lax.fori_loop(1, (n_size + C - 1) // C, one_round, carry)
    return (store, *(a.reshape(lanes, -1).sum(axis=1, dtype=a.dtype) for a in acc))


def _broadcast(axis_size, in_batched, args):
    """args with the batch axis in front (custom_vmap rules)."""
    bcast = lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)  # noqa: E731
    return jax.tree_util.tree_map(bcast, args, tuple(in_batched))


def _merge(args):
    """The two leading axes of every array made one."""
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), args)


def _split(axis_size, out):
    """Inverse of `_merge`: the leading axis back into (axis_size, -1)."""
    return jax.tree_util.tree_map(lambda a: a.reshape((axis_size, -1) + a.shape[1:]), out)


@functools.lru_cache(maxsize=None)
def _pool(cfg: LWPRConfig, ex, lanes: int = 1):
    """`_learn_gathered` for `lanes` submodels, as a function with a batching
    rule (``batch_pool``, `_joins`). Joined, a batch's submodels become one
    pool (their slots end to end): the batch gathers its participating RFs
    together, lanes * learn_chunk per round, and learns about as many rows as
    they number in all, instead of each lane learning as many as the busiest
    lane needs. Separate, each model keeps its own rounds (`_separate`)."""

    @jax.custom_batching.custom_vmap
    def learn(store, w, part, dx, xn, yn):
        return _learn_gathered(cfg, ex, lanes, store, w, part, dx, xn, yn)

    @learn.def_vmap
    def _batched(axis_size, in_batched, *args):
        args = _broadcast(axis_size, in_batched, args)
        if _joins(ex):
            out = _split(axis_size, _pool(cfg, ex, lanes * axis_size)(*_merge(args)))
        else:
            out = _separate(cfg, ex, lanes)(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return learn


@functools.lru_cache(maxsize=None)
def _separate(cfg: LWPRConfig, ex, lanes: int):
    """`_learn_gathered` mapped over a leading axis of models, each with its
    own slots and rounds, the rounds sized for the batch's busiest model
    (n_size): the first round's switch and the loop over further rounds then
    take one branch and one trip count for the whole batch. Sized per model,
    both would be batched, and a batched switch computes every branch, a
    batched loop selects every carried array (the whole store) per round. A
    further vmap folds its axis into the models'."""

    @jax.custom_batching.custom_vmap
    def learn(store, w, part, dx, xn, yn):
        n_size = jnp.max(jnp.sum(part.astype(jnp.int32), axis=-1))
        one = functools.partial(_learn_gathered, cfg, ex, lanes, n_size=n_size)
        return jax.vmap(one)(store, w, part, dx, xn, yn)

    @learn.def_vmap
    def _nested(axis_size, in_batched, *args):
        out = _split(axis_size, learn(*_merge(_broadcast(axis_size, in_batched, args))))
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return learn


def _joins(ex: "Execution") -> bool:
    """Whether a vmapped batch joins its models' slots into one pool
    (``batch_pool``; "auto": on the CPU only, decided when traced)."""
    if ex.batch_pool == "auto":
        return jax.default_backend() == "cpu"
    return ex.batch_pool == "joined"




# --------------------------------------------------------------------------
# Update
# --------------------------------------------------------------------------


def _update_sub(cfg: LWPRConfig, ex: Execution, store, blank: RFState, xn, yn, ok):
    """One sample for one submodel (doc, "update(x, y) for one submodel").

    store: the slots of the submodel (RFState or _Packed, leading axis K);
    ok false leaves them unchanged (a skipped sample). Returns (store,
    num, den, overflow, proj_overflow, pruned): num/den are sum w (yhat+beta0)
    and sum w over the trustworthy updated RFs (doc, step 3c)."""
    K = cfg.max_rfs
    rf = _view(blank, store)

    # Step 2: activations, the two most active RFs and the first free slot.
    dx, w = rule.activation(cfg, rf, xn)
    v = slots.of_slots(w, rf.active)
    part = rule.participates(rf, w) & ok

    # Step 3: learn in every participating RF.
    if 0 < ex.learn_chunk < K:
        store, num, den, proj_overflow = _pool(cfg, ex)(store, w, part, dx, xn[None], yn[None])
        num, den, proj_overflow = num[0], den[0], proj_overflow[0]
    else:
        store, num, den, proj_overflow = _learn(cfg, ex, store, blank, w, part, dx, xn, yn)

    # Step 4: add an RF in the first free slot, or prune (learning changes no
    # slot's `active`, so the visit's free slot holds).
    s4 = slots.step4(cfg, v, K, ok)
    two = _view(blank, _rows(store, jnp.stack([v.i1, v.i2])))
    near = jax.tree_util.tree_map(lambda a: a[0], two)
    store = _set_row(store, jnp.minimum(v.free, K - 1),
                     rule.new_rf(cfg, blank, near, v.w1, xn, yn), s4.add)
    victim = jnp.where(rule.prune_first(cfg, two.D[0], two.D[1]), v.i1, v.i2)
    store = _deactivate(store, s4.prune & (jnp.arange(K) == victim))
    return (store, num, den, s4.overflow.astype(jnp.int32), proj_overflow,
            s4.prune.astype(jnp.int32))


def _consts(cfg):
    dt = rule.fdtype()
    return (jnp.asarray(cfg.norm_in_vector(), dt), jnp.asarray(cfg.norm_out_vector(), dt))


def sample_ok(xn, yn):
    """Whether a normalised sample is learned: every entry finite with
    magnitude <= finfo.max ** (1/4) (1.4e9 in float32, 1.1e77 in float64), so
    that its squares and their weighted sums over the forgetting horizon
    stay finite; others are skipped (an overflow would leave NaN statistics
    behind)."""
    big = float(jnp.finfo(xn.dtype).max) ** 0.25
    fine = lambda a: jnp.all(jnp.isfinite(a) & (jnp.abs(a) <= big))  # noqa: E731
    return fine(xn) & fine(yn)


def _update_store(cfg: LWPRConfig, ex: Execution, store, counters, x, y):
    """`update` on the slots in either store (leading axes (n_out, K); (K,)
    for a one-output model) and the counters. Returns ((store, counters),
    y_pred)."""
    dt = rule.fdtype()
    x = jnp.asarray(x, dt).reshape((cfg.n_in,))
    y = jnp.asarray(y, dt).reshape((cfg.n_out,))
    norm_in, norm_out = _consts(cfg)
    ok = sample_ok(x / norm_in, y / norm_out)
    xn = jnp.where(ok, x, 0.0) / norm_in
    yn = jnp.where(ok, y, 0.0) / norm_out
    blank = rule.blank_rf(cfg, dt)
    if cfg.n_out == 1:
        # One submodel: its slots come without the output axis (`_output_axis`).
        store, *rest = _update_sub(cfg, ex, store, blank, xn, yn[0], ok)
        num, den, ovf, povf, pr = (a[None] for a in rest)
    else:
        store, num, den, ovf, povf, pr = jax.vmap(
            functools.partial(_update_sub, cfg, ex), in_axes=(0, None, None, 0, None))(
            store, blank, xn, yn, ok)
    y_pred = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0) * norm_out
    n_overflow, n_proj_overflow, n_pruned, n_skipped, n_updates = counters
    oki = ok.astype(jnp.int32)
    counters = (n_overflow + ovf, n_proj_overflow + povf, n_pruned + pr,
                n_skipped + 1 - oki, n_updates + oki)
    return (store, counters), jnp.where(ok, y_pred, 0.0)


def _output_axis(cfg: LWPRConfig, store, keep: bool):
    """A one-output model's slots (either store) without their output axis
    (keep=False) or with it again (keep=True); others as they are. `update`
    and `fit` carry them so, since a size-1 leading axis costs layout copies
    in the scan."""
    if cfg.n_out != 1:
        return store
    return jax.tree_util.tree_map(lambda a: a[None] if keep else a[0], store)


def update(cfg: LWPRConfig, ex: Execution, state: LWPRState, x, y):
    """One sample (x (n_in,), y (n_out,)) learned; returns (state, y_pred)."""
    rfs = _output_axis(cfg, state.rfs, keep=False)
    (rfs, counters), y_pred = _update_store(cfg, ex, rfs, state.counters, x, y)
    return LWPRState(_output_axis(cfg, rfs, keep=True), *counters, config=state.config), y_pred


def fit(cfg: LWPRConfig, ex: Execution, state: LWPRState, X, Y) -> LWPRState:
    """A stream X (T, n_in), Y (T, n_out) learned in order by lax.scan,
    carrying the packed slots: two buffers per step instead of one per field."""

    def step(carry, xy):
        return _update_store(cfg, ex, *carry, xy[0], xy[1])[0], None

    dt = rule.fdtype()
    X = jnp.asarray(X, dt)
    Y = jnp.asarray(Y, dt)
    packed = _output_axis(cfg, _Packed(*_pack(state.rfs, 2)), keep=False)
    (packed, counters), _ = jax.lax.scan(step, (packed, state.counters), (X, Y))
    packed = _output_axis(cfg, packed, keep=True)
    return LWPRState(_unpack(rule.blank_rf(cfg, dt), *packed), *counters, config=state.config)


# --------------------------------------------------------------------------
# Prediction, Jacobian, activations
# --------------------------------------------------------------------------


def _normalised(cfg, x):
    dt = rule.fdtype()
    norm_in, norm_out = _consts(cfg)
    return jnp.asarray(x, dt) / norm_in, norm_in, norm_out


def predict(cfg: LWPRConfig, ex: Execution, state: LWPRState, x, cutoff):
    """(y, conf) (n_out,) each, in output units: `rule.predict` per submodel,
    at the smallest width that covers the predicting RFs' projections."""
    xn, _, norm_out = _normalised(cfg, x)

    def sub(rf):
        dx, w = rule.activation(cfg, rf, xn)
        mask = rule.predicts(cfg, rf, w, cutoff)
        need = jnp.max(jnp.where(mask, rf.n_reg, 0))
        return _width_switch(cfg, ex, need, lambda k, rf, w, mask: rule.predict(
            cfg, _cols(rf, k), xn, w, mask), rf, w, mask)

    y, conf = jax.vmap(sub)(state.rfs)
    return y * norm_out, jnp.where(conf < 1e20, conf * norm_out, conf)


def jacobian(cfg: LWPRConfig, ex: Execution, state: LWPRState, x, cutoff):
    """(y (n_out,), dy/dx (n_out, n_in)) in un-normalised units:
    `rule.jacobian` per submodel, at the smallest width that covers R' of the
    predicting RFs."""
    xn, norm_in, norm_out = _normalised(cfg, x)

    def sub(rf):
        dx, w = rule.activation(cfg, rf, xn)
        mask = rule.predicts(cfg, rf, w, cutoff)
        need = jnp.max(jnp.where(mask, rf.n_reg, 0))
        return _width_switch(cfg, ex, need, lambda k, rf, dx, w, mask: rule.jacobian(
            cfg, _cols(rf, k), xn, dx, w, mask), rf, dx, w, mask)

    y, dy = jax.vmap(sub)(state.rfs)
    return y * norm_out, dy * norm_out[:, None] / norm_in[None, :]


def _q_all(cfg, state, x):
    xn, _, _ = _normalised(cfg, x)
    return jax.vmap(lambda rf: rule.quad(cfg, rf.D, xn[None, :] - rf.c))(state.rfs)


def _include(state, trusted_only):
    inc = state.rfs.active
    return jnp.where(trusted_only, inc & state.rfs.trustworthy, inc)


def activations(cfg: LWPRConfig, state: LWPRState, x, trusted_only):
    """w (n_out, max_rfs) at x; 0 where excluded."""
    q = _q_all(cfg, state, x)
    return jnp.where(_include(state, trusted_only), rule.kernel(cfg, q), 0.0)


def log_activations(cfg: LWPRConfig, state: LWPRState, x, trusted_only):
    """log w (n_out, max_rfs) from q; -inf where excluded."""
    q = _q_all(cfg, state, x)
    return jnp.where(_include(state, trusted_only), rule.log_kernel(cfg, q), -jnp.inf)
