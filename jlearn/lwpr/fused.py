"""A fused `fit`: the whole stream learned in one kernel, one lane per submodel.

`lwpr.fit` runs the rule as XLA operations, tens per sample, each reading
and writing the slots (under vmap on a GPU, the batch's). Here one kernel
learns the whole stream: every (model, output) submodel is a lane, and per
sample
- pass 1 visits every slot: its activation (step 2), the running two most
  active and first free slot, and a list of the slots that take part;
- pass 2 learns in the listed slots only (step 3, `rule.learn`);
- step 4 adds an RF in the first free slot or prunes, as
  `engine._update_sub` does.
The arithmetic is the rule's own: `rule.activation`, `rule.learn`,
`rule.new_rf` and `rule.prune_first` are traced for one RF and evaluated
element by element; only the bookkeeping (top two, first free slot, lists,
counters) is written here. Two kernels of this design:
- on a GPU, Pallas (Triton): a block's lanes run side by side, a thread each
  (and S slots of a lane in threads of their own in pass 1), the rule on
  lane vectors (`jlearn.scalarize`);
- on a CPU, C++ (`fused_cpu`: the rule written out as C++ statements by
  `jlearn.cgen`, built once per config, called through XLA's FFI), the
  lanes spread over XLA's CPU threads.

GPU stores: each lane's slots are rows of floats (lanes, slots, row), c and D
first, so that a slot's components lie together (a learned slot is a few
memory sectors); `active` is (slots, lanes), so that pass 1 reads it
coalesced. Components are loaded where the rule first reads them and
stored only where it changed them.

Results equal `lwpr.fit`'s up to rounding (the same operations; XLA, Triton
and the C++ compiler may contract or order them differently). Runs one
model; batch with ``jax.vmap`` (the batch becomes the kernel's lanes). The
Pallas kernel also runs interpreted (``interpret=True``, any backend: a
check, slow).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from jlearn import scalarize as sc
from jlearn.lwpr import engine, rule
from jlearn.lwpr.config import LWPRConfig
from jlearn.lwpr.engine import LWPRState
from jlearn.lwpr.rule import RFState

INTS = ("trustworthy", "n_reg")  # per slot, beside `active` (a store of its own)
FIRST = ("c", "D")  # the activation's fields lead each slot's row
ROW_ALIGN = 8  # float rows padded to whole 32-byte sectors (float32)


@functools.lru_cache(maxsize=None)
def layout(cfg: LWPRConfig, dt_name: str) -> "Layout":
    """The Layout of cfg's slots in float dtype dt_name (one per config)."""
    return Layout(cfg, np.dtype(dt_name))


class Layout:
    """Where each float component of a slot lies in its row of the float
    store: c and D first (the activation reads them for every slot), the
    others in RFState order; rows padded to ROW_ALIGN components."""

    def __init__(self, cfg: LWPRConfig, dt):
        with jax.ensure_compile_time_eval():
            self.blank = rule.blank_rf(cfg, dt)
        self.offset, self.shape, off = {}, {}, 0
        names = FIRST + tuple(k for k in RFState._fields if k not in FIRST)
        for name in names:
            a = getattr(self.blank, name)
            if name in INTS or name == "active":
                continue
            self.offset[name], self.shape[name] = off, a.shape
            off += int(np.prod(a.shape, dtype=np.int64))
        self.n_float = off
        self.row = -(-off // ROW_ALIGN) * ROW_ALIGN

    def index(self, name, idx) -> int:
        """Component idx of field name: its place in the row."""
        return self.offset[name] + int(np.ravel_multi_index(idx, self.shape[name])
                                       if self.shape[name] else 0)

    def elements(self, lead, active, int_at, float_at) -> RFState:
        """A slot's fields as object arrays of elements (leading axes lead),
        each made by a call: active() the active flag, int_at(j, dtype) int
        field INTS[j], float_at(col) the float component at row place col."""
        out = {"active": sc.elements(lead, lambda idx: active())}
        for j, name in enumerate(INTS):
            dt = getattr(self.blank, name).dtype
            out[name] = sc.elements(lead, lambda idx, j=j, dt=dt: int_at(j, dt))
        for name in self.offset:
            out[name] = sc.elements(lead + self.shape[name], lambda idx, name=name: float_at(
                self.index(name, idx[len(lead):])))
        return RFState(**out)

    def stores(self, rf: RFState, lead=(), old: RFState | None = None):
        """(kind, place, element, dtype) for each component of rf (leading
        axes lead) to store: kind "active", "int" (place j of INTS) or "float"
        (place: row column). With old (the elements the rule was given), only
        the components the rule changed."""
        for name in RFState._fields:
            arr = getattr(rf, name)
            dt = getattr(self.blank, name).dtype
            for idx in np.ndindex(arr.shape):
                if old is not None and arr[idx] is getattr(old, name)[idx]:
                    continue  # the rule left it unchanged
                if name == "active":
                    yield "active", None, arr[idx], dt
                elif name in INTS:
                    yield "int", INTS.index(name), arr[idx], dt
                else:
                    yield "float", self.index(name, idx[len(lead):]), arr[idx], dt


# --------------------------------------------------------------------------
# The rule, traced for one RF
# --------------------------------------------------------------------------


def _spec(a, lead=()):
    a = jnp.asarray(a)
    return jax.ShapeDtypeStruct(tuple(lead) + a.shape, a.dtype)


@functools.lru_cache(maxsize=None)
def _rule_fns(cfg: LWPRConfig, dt_name: str):
    """The rule's functions used per slot, each with the argument specs it
    is traced on: activation and learn for one RF (a leading axis of 1, as
    the rule takes RFs), new_rf and prune_first for one slot."""
    dt = np.dtype(dt_name)
    blank = layout(cfg, dt_name).blank
    with jax.ensure_compile_time_eval():  # constants, also when called under a trace
        blank1 = jax.tree_util.tree_map(lambda a: a[None], blank)
    rf1 = jax.tree_util.tree_map(lambda a: _spec(a, (1,)), blank)
    rf0 = jax.tree_util.tree_map(_spec, blank)
    x = jax.ShapeDtypeStruct((cfg.n_in,), dt)
    f1 = jax.ShapeDtypeStruct((1,), dt)
    b1 = jax.ShapeDtypeStruct((1,), bool)
    f0 = jax.ShapeDtypeStruct((), dt)

    def activation(c, D, active, xn):
        return rule.activation(cfg, blank1._replace(c=c, D=D, active=active), xn)

    def learn(rf, w, part, dx, xn, yn):
        return rule.learn(cfg, rf, blank1, w, part, dx, xn, yn, keep=False)

    def new_rf(near, w1, xn, yn):
        return rule.new_rf(cfg, blank, near, w1, xn, yn)

    def prune_first(D1, D2):
        return rule.prune_first(cfg, D1, D2)

    return dict(
        activation=(activation, (rf1.c, rf1.D, b1, x)),
        learn=(learn, (rf1, f1, b1, jax.ShapeDtypeStruct((1, cfg.n_in), dt), x, f0)),
        new_rf=(new_rf, (rf0, f0, x, f0)),
        prune_first=(prune_first, (rf0.D, rf0.D)),
    )


# --------------------------------------------------------------------------
# The kernel
# --------------------------------------------------------------------------


def _kernel(cfg: LWPRConfig, dt_name: str, T: int, BM: int, S: int):
    """The kernel body for a block of BM lanes and a stream of T samples.

    Per sample, pass 1 visits every slot, S at a time (slots S j + s side by
    side in threads of their own): activation, the running two most active
    and first free slot, and a list of the participating slots per visit
    row s. Pass 2 learns in the listed slots (the busiest row's list length
    rounds). Then step 4."""
    fns = _rule_fns(cfg, dt_name)
    dt = np.dtype(dt_name)
    lay = layout(cfg, dt_name)
    K, n = cfg.max_rfs, cfg.n_in
    J = -(-K // S)  # visits per row
    load, store = plt.load, plt.store
    SB = (S, BM)

    def kernel(xn_ref, yn_ref, ok_ref, fl_in, act_in, int_in, fl_ref, act_ref, int_ref, cnt_ref,
               list_ref):
        del fl_in, act_in, int_in  # the same buffers as fl_ref, act_ref, int_ref (aliased)
        lane = jnp.arange(BM, dtype=jnp.int32)
        lane2 = jax.lax.broadcasted_iota(jnp.int32, SB, 1)
        srow = jax.lax.broadcasted_iota(jnp.int32, SB, 0)
        base = srow * J  # row s's list starts here

        def slot_fields(lanes, k, mask, lead):
            """An RFState of Lazy elements (leading axes `lead`) for slots k
            of lanes: each component loaded (where mask) on first use."""
            def get(ref, idx, other):
                return ref[idx] if mask is None else load(ref.at[idx], mask=mask, other=other)

            return lay.elements(
                lead,
                active=lambda: sc.Lazy(lambda: get(act_ref, (k, lanes), 0) != 0),
                int_at=lambda j, dt: sc.Lazy(lambda: (lambda v: v != 0 if dt == bool else v)(
                    get(int_ref, (lanes, k, j), 0))),
                float_at=lambda col: sc.Lazy(lambda: get(fl_ref, (lanes, k, col), 0.0)))

        def store_fields(rf, lanes, k, mask, old=None):
            """Every component of rf stored in slots k of lanes where mask;
            with `old` (rf's inputs, a leading axis of one RF), only the
            components that are not old's."""
            for kind, place, e, dt in lay.stores(rf, (1,) if old is not None else (), old):
                val = sc.lanes(e, mask.shape, dt)
                if kind == "active":
                    store(act_ref.at[k, lanes], val.astype(jnp.int32), mask=mask)
                elif kind == "int":
                    store(int_ref.at[lanes, k, place], val.astype(jnp.int32), mask=mask)
                else:
                    store(fl_ref.at[lanes, k, place], val, mask=mask)

        def one(v):
            return sc.elements((1,), lambda idx: v)

        def step(t, counts):
            ovf, povf, pru = counts
            xn = sc.elements((n,), lambda idx: jnp.broadcast_to(xn_ref[idx[0], t, :], SB))
            yn = sc.elements((), lambda idx: jnp.broadcast_to(yn_ref[t, :], SB))
            ok = ok_ref[t, :] != 0

            def activation(k, mask):
                c = sc.elements((1, n), lambda idx: sc.Lazy(lambda col=lay.index("c", idx[1:]): (
                    fl_ref[lane2, k, col] if mask is None else
                    load(fl_ref.at[lane2, k, col], mask=mask, other=0.0))))
                D = sc.elements((1,) + lay.shape["D"], lambda idx: sc.Lazy(
                    lambda col=lay.index("D", idx[1:]): (
                        fl_ref[lane2, k, col] if mask is None else
                        load(fl_ref.at[lane2, k, col], mask=mask, other=0.0))))
                active = act_ref[k, lane2] != 0 if mask is None else mask
                dx, w = sc.call(*fns["activation"], c, D, one(active), xn)
                return c, D, active, dx, sc.lanes(w[0], SB, dt)

            def visit(j, carry):
                """Pass 1 for slots S j + s of every lane of the block."""
                i1, w1, i2, w2, free, count = carry
                k = j * S + srow
                valid = k < K  # the stores have slots up to a multiple of S
                _, _, active, _, w = activation(k, None)
                part = active & valid & (w > rule.W_UPDATE) & ok[None, :]  # rule.participates
                w = jnp.where(valid, w, -jnp.inf)  # slots past max_rfs: never the top two
                better = w > w1  # the first of equal maxima stays (argmax)
                second = ~better & (w > w2)
                i2 = jnp.where(better, i1, jnp.where(second, k, i2))
                w2 = jnp.where(better, w1, jnp.where(second, w, w2))
                i1 = jnp.where(better, k, i1)
                w1 = jnp.where(better, w, w1)
                free = jnp.where(valid & ~active & (free == K), k, free)
                store(list_ref.at[base + count, lane2], k, mask=part)
                return i1, w1, i2, w2, free, count + part.astype(jnp.int32)

            def listed(j, povf):
                """Pass 2: step 3 in the j-th listed slot of each row's list."""
                part = j < count
                # A row past its list points at a slot of its own residue (where no
                # other row writes), so that no two rows' accesses share an address.
                k = jnp.where(part, load(list_ref.at[base + j, lane2], mask=part, other=0),
                              srow)
                c, D, active, dx, w = activation(k, part)
                rf = slot_fields(lane2, k, part, (1,))._replace(c=c, D=D, active=one(active))
                new, _, _, p_ovf = sc.call(*fns["learn"], rf, one(w), one(part), dx, xn, yn)
                store_fields(new, lane2, k, part, old=rf)
                return povf + sc.lanes(p_ovf[()], SB, np.int32)

            zi = jnp.zeros(SB, jnp.int32)
            ninf = jnp.full(SB, -jnp.inf, dt)
            i1s, w1s, i2s, w2s, frees, count = jax.lax.fori_loop(
                0, J, visit, (zi, ninf, zi, ninf, jnp.full(SB, K, jnp.int32), zi))
            povfs = jax.lax.fori_loop(0, jnp.max(count), listed, zi)
            # The S rows' two most active merged, the smaller slot first among equals.
            w1 = jnp.max(w1s, axis=0)
            i1 = jnp.min(jnp.where(w1s == w1[None], i1s, K), axis=0)
            star = i1s == i1[None]  # the row that holds i1: its second competes
            wc = jnp.where(star, w2s, w1s)
            ic = jnp.where(star, i2s, i1s)
            w2 = jnp.max(wc, axis=0)
            i2 = jnp.min(jnp.where(wc == w2[None], ic, K), axis=0)
            w2 = jnp.maximum(w2, 0.0)
            free = jnp.min(frees, axis=0)
            povf = povf + jnp.sum(povfs, axis=0, dtype=jnp.int32)

            # Step 4 (engine._update_sub): an RF in the first free slot, or a prune.
            need = rule.needs_rf(cfg, w1) & ok
            has_free = free < K
            add = need & has_free
            ovf = ovf + (need & ~has_free).astype(jnp.int32)
            xn1 = sc.elements((n,), lambda idx: xn_ref[idx[0], t, :])
            yn1 = sc.elements((), lambda idx: yn_ref[t, :])
            near = slot_fields(lane, i1, None, ())
            new = sc.call(*fns["new_rf"], near, sc.elements((), lambda idx: w1), xn1, yn1)
            first = sc.call(*fns["prune_first"], near.D, slot_fields(lane, i2, None, ()).D)
            first = sc.lanes(first[()], BM, bool)
            prune = ~need & rule.prunes(cfg, w2) & ok
            victim = jnp.where(first, i1, i2)
            store_fields(new, lane, jnp.minimum(free, K - 1), add)
            store(act_ref.at[victim, lane], jnp.zeros((BM,), jnp.int32), mask=prune)
            return ovf, povf, pru + prune.astype(jnp.int32)

        zi = jnp.zeros((BM,), jnp.int32)
        ovf, povf, pru = jax.lax.fori_loop(0, T, step, (zi, zi, zi))
        cnt_ref[0, :] = ovf
        cnt_ref[1, :] = povf
        cnt_ref[2, :] = pru

    return kernel


# --------------------------------------------------------------------------
# Lanes: the batch's submodels side by side
# --------------------------------------------------------------------------


def _to_lanes(lay: Layout, rfs: RFState, L: int, KP: int):
    """Slots (B, O, K, ...) -> floats (L, KP, row), active (KP, L), ints
    (L, KP, 2); lane b*O + o, lanes past B*O and slots past K empty."""
    B, O, K = rfs.active.shape
    fl = jnp.concatenate([getattr(rfs, k).reshape(B, O, K, -1) for k in lay.offset], axis=-1)
    fl = jnp.pad(fl.reshape(B * O, K, lay.n_float),
                 ((0, L - B * O), (0, KP - K), (0, lay.row - lay.n_float)))
    act = jnp.pad(rfs.active.reshape(B * O, K).T.astype(jnp.int32),
                  ((0, KP - K), (0, L - B * O)))
    ints = jnp.stack([rfs.trustworthy.astype(jnp.int32), rfs.n_reg.astype(jnp.int32)], -1)
    ints = jnp.pad(ints.reshape(B * O, K, 2), ((0, L - B * O), (0, KP - K), (0, 0)))
    return fl, act, ints


def _from_lanes(lay: Layout, fl, act, ints, B: int, O: int, K: int) -> RFState:
    fl = fl[:B * O, :K, :lay.n_float].reshape(B, O, K, lay.n_float)
    ints = ints[:B * O, :K].reshape(B, O, K, 2)
    out = {k: fl[..., o:o + int(np.prod(lay.shape[k], dtype=np.int64))].reshape(
        (B, O, K) + lay.shape[k]) for k, o in lay.offset.items()}
    out["active"] = act[:K, :B * O].T.reshape(B, O, K) != 0
    out["trustworthy"] = ints[..., 0] != 0
    out["n_reg"] = ints[..., 1]
    return RFState(**out)


def auto_slots(lanes: int) -> int:
    """Slots visited side by side for a batch of this many lanes: enough
    threads for a GPU at small batches (32768 // lanes, a power of two, at
    most 4). On an H200 (cross, block 32): 4 at 1024 and 8192 lanes, 1 at
    32768 measured fastest (benchmarks/lwpr_throughput.py, part f)."""
    s = max(1, 32768 // max(1, lanes))
    return min(4, 1 << (s.bit_length() - 1))


def _pallas(cfg: LWPRConfig, lay: Layout, block: int, slots, interpret: bool, rfs, xn, yn, ok):
    """The Pallas kernel on B models' slots rfs and their normalised streams
    xn (B, T, n), yn (B, T, O), ok (B, T). Returns (rfs, counts (3, B, O))."""
    B, T = xn.shape[:2]
    O, n, K = cfg.n_out, cfg.n_in, cfg.max_rfs
    L = -(-(B * O) // block) * block
    pad = lambda a: jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, L - B * O)])  # noqa: E731
    xl = jnp.broadcast_to(jnp.transpose(xn, (2, 1, 0))[..., None], (n, T, B, O))
    xl = pad(xl.reshape(n, T, B * O))
    yl = pad(jnp.transpose(yn, (1, 0, 2)).reshape(T, B * O))
    okl = pad(jnp.broadcast_to(ok.T[..., None], (T, B, O)).reshape(T, B * O).astype(jnp.int32))
    if slots is None:
        slots = auto_slots(L)
    KP = -(-K // slots) * slots
    fl, act, ints = _to_lanes(lay, rfs, L, KP)

    def minor(*shape):  # lanes last
        return pl.BlockSpec(shape + (block,), lambda i: (0,) * len(shape) + (i,))

    def major(*shape):  # lanes first
        return pl.BlockSpec((block,) + shape, lambda i: (i,) + (0,) * len(shape))

    params = None if interpret else plt.CompilerParams(num_warps=max(1, block * slots // 32),
                                                       num_stages=1)
    fl, act, ints, cnt, _ = pl.pallas_call(
        _kernel(cfg, np.dtype(xn.dtype).name, T, block, slots),
        out_shape=(jax.ShapeDtypeStruct(fl.shape, fl.dtype),
                   jax.ShapeDtypeStruct(act.shape, jnp.int32),
                   jax.ShapeDtypeStruct(ints.shape, jnp.int32),
                   jax.ShapeDtypeStruct((3, L), jnp.int32),
                   jax.ShapeDtypeStruct((KP, L), jnp.int32)),
        grid=(L // block,),
        in_specs=[minor(n, T), minor(T), minor(T), major(KP, lay.row), minor(KP),
                  major(KP, 2)],
        out_specs=(major(KP, lay.row), minor(KP), major(KP, 2), minor(3), minor(KP)),
        input_output_aliases={3: 0, 4: 1, 5: 2},
        interpret=interpret,
        compiler_params=params,
        name="lwpr_fused_fit",
    )(xl, yl, okl, fl, act, ints)
    return _from_lanes(lay, fl, act, ints, B, O, K), cnt[:, :B * O].reshape(3, B, O)


def _fit_many(cfg: LWPRConfig, kernel: str, block: int, slots, rfs, counters, X, Y):
    """`fit` of B models (leading axis of every argument) in one kernel call:
    kernel "cpu" (C++, `fused_cpu`), "gpu" (Pallas Triton) or "interpret"
    (the Pallas kernel interpreted)."""
    dt = rule.fdtype()
    T = X.shape[1]
    X = jnp.asarray(X, dt)
    Y = jnp.asarray(Y, dt)
    norm_in, norm_out = engine._consts(cfg)
    ok = jax.vmap(jax.vmap(engine.sample_ok))(X / norm_in, Y / norm_out)  # (B, T)
    xn = jnp.where(ok[..., None], X, 0.0) / norm_in
    yn = jnp.where(ok[..., None], Y, 0.0) / norm_out
    lay = layout(cfg, np.dtype(dt).name)
    if kernel == "cpu":
        from jlearn.lwpr import fused_cpu

        rfs, cnt = fused_cpu.run(cfg, lay, rfs, xn, yn, ok)
    else:
        rfs, cnt = _pallas(cfg, lay, block, slots, kernel == "interpret", rfs, xn, yn, ok)
    n_ok = jnp.sum(ok.astype(jnp.int32), axis=1, dtype=jnp.int32)
    n_overflow, n_proj_overflow, n_pruned, n_skipped, n_updates = counters
    return rfs, (n_overflow + cnt[0], n_proj_overflow + cnt[1], n_pruned + cnt[2],
                 n_skipped + (jnp.int32(T) - n_ok), n_updates + n_ok)


@functools.lru_cache(maxsize=None)
def _batched(cfg: LWPRConfig, kernel: str, block: int, slots):
    """`_fit_many` with a batching rule: a vmap folds its axis into the
    models' (a batch of batches is one kernel call)."""

    @jax.custom_batching.custom_vmap
    def run(rfs, counters, X, Y):
        return _fit_many(cfg, kernel, block, slots, rfs, counters, X, Y)

    @run.def_vmap
    def _nested(axis_size, in_batched, *args):
        args = engine._broadcast(axis_size, in_batched, args)
        merged = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), args)
        out = run(*merged)
        out = jax.tree_util.tree_map(lambda a: a.reshape((axis_size, -1) + a.shape[1:]), out)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run


def fit(cfg: LWPRConfig, state: LWPRState, X, Y, *, block: int = 32, slots: int | None = None,
        interpret: bool = False) -> LWPRState:
    """`lwpr.fit` (a stream X (T, n_in), Y (T, n_out) learned in order) as one
    kernel; under vmap one kernel for the whole batch. block: lanes (models
    times outputs) per kernel program, a power of two; slots: how many of a
    lane's slots pass 1 visits side by side (a power of two; None:
    `auto_slots`); a program runs block * slots threads, at least a warp
    (32) on a GPU. interpret: run the Pallas kernel interpreted (any backend;
    a check). On a CPU (without interpret) the kernel is C++ (`fused_cpu`,
    built on first use; block and slots do not apply); other backends need
    interpret."""
    from jlearn import lwpr

    lwpr._check_cfg("fused.fit", cfg)
    lwpr._check_state("fused.fit", cfg, state)
    lwpr._check_stream("fused.fit", cfg, X, Y)
    if max(cfg.n_in, cfg.n_proj) > rule.SMALL:
        raise ValueError(
            f"lwpr.fused.fit: n_in={cfg.n_in}, max_proj={cfg.n_proj}: the kernel unrolls the "
            f"rule's small axes, up to {rule.SMALL}; use lwpr.fit")
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1 or (
            block & (block - 1)):
        raise ValueError(f"lwpr.fused.fit: block={block!r} must be a power of two")
    if slots is not None and (isinstance(slots, bool) or not isinstance(
            slots, (int, np.integer)) or slots < 1 or (slots & (slots - 1))):
        raise ValueError(f"lwpr.fused.fit: slots={slots!r} must be a power of two")
    backend = jax.default_backend()
    kernel = "interpret" if interpret else backend
    if kernel not in ("cpu", "gpu", "interpret"):
        raise ValueError(
            f"lwpr.fused.fit compiles for a GPU (Pallas Triton) or a CPU (C++); the backend is "
            f"{backend!r}: pass interpret=True to run the Pallas kernel interpreted (slow)")
    if kernel == "gpu":
        if block * (slots or 1) < 32:
            raise ValueError(f"lwpr.fused.fit: block * slots = {block * (slots or 1)} must be "
                             f">= 32 on a GPU (a warp of threads)")
    if kernel == "cpu":
        block, slots = 1, None  # the GPU kernel's; not part of the CPU kernel's cache key
    lead = lambda a: jnp.asarray(a)[None]  # noqa: E731
    rfs, counters = _batched(cfg, kernel, int(block), None if slots is None else int(slots))(
        jax.tree_util.tree_map(lead, state.rfs), tuple(map(lead, state.counters)),
        lead(X), lead(Y))
    first = lambda a: a[0]  # noqa: E731
    return LWPRState(jax.tree_util.tree_map(first, rfs), *map(first, counters),
                     config=state.config)
