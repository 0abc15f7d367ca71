"""The fused kernels: a stream (`fit`) or one sample (`update`) learned in one
kernel call, one lane per submodel.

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
element by element; the bookkeeping (the two most active, the first free
slot, what step 4 does) is `jlearn.learners.lwpr.slots`', as the engine's; only the
lists of participating slots and the counters are written here. Two
kernels of this design:
- on a GPU, Pallas (Triton): a block's lanes run side by side, a thread each
  (and S slots of a lane in threads of their own in pass 1), the rule on
  lane vectors (`jlearn.codegen.scalarize`);
- on a CPU, C++ (`fused_cpu`: the rule written out as C++ statements by
  `jlearn.codegen.cgen`, built once per config, called through XLA's FFI), the
  lanes spread over XLA's CPU threads.

GPU stores: each lane's slots are rows of floats (lanes, slots, row), c and D
first, so that a slot's components lie together (a learned slot is a few
memory sectors); `active` is (slots, lanes), so that pass 1 reads it
coalesced. Components are loaded where the rule first reads them and
stored only where it changed them.

One sample at a time (as a reaching movement learns), `update` runs the same
kernel on a `KState`: the model kept in the kernels' layout between calls
(`to_kstate` / `from_kstate` convert once), so that a call converts nothing;
on a CPU the C++ kernel updates it in place. `predict` and `jacobian` read a
KState too.

Results equal `lwpr.fit`'s up to rounding (the same operations; XLA, Triton
and the C++ compiler may contract or order them differently). Runs one
model; batch with ``jax.vmap`` (the batch becomes the kernel's lanes). The
Pallas kernel also runs interpreted (``interpret=True``, any backend: a
check, slow).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from jlearn.codegen import scalarize as sc
from jlearn.learners.lwpr import engine, rule, slots
from jlearn.learners.lwpr.config import LWPRConfig
from jlearn.learners.lwpr.engine import LWPRState
from jlearn.learners.lwpr.rule import RFState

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
               pred_ref, list_ref):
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
            ovf, povf, pru, _, _ = counts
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
                v, count = carry
                k = j * S + srow
                valid = k < K  # the stores have slots up to a multiple of S
                _, _, active, _, w = activation(k, None)
                part = rule.participates(lay.blank._replace(active=active & valid), w)
                part = part & ok[None, :]
                # Slots past max_rfs: never the top two, never free.
                v = slots.visit(v, k, jnp.where(valid, w, -jnp.inf), active | ~valid)
                store(list_ref.at[base + count, lane2], k, mask=part)
                return v, count + part.astype(jnp.int32)

            def listed(j, acc):
                """Pass 2: step 3 in the j-th listed slot of each row's list;
                projection overflows, num and den (step 3c) summed."""
                povf, num, den = acc
                part = j < count
                # A row past its list points at a slot of its own residue (where no
                # other row writes), so that no two rows' accesses share an address.
                k = jnp.where(part, load(list_ref.at[base + j, lane2], mask=part, other=0),
                              srow)
                c, D, active, dx, w = activation(k, part)
                rf = slot_fields(lane2, k, part, (1,))._replace(c=c, D=D, active=one(active))
                new, dn, dd, p_ovf = sc.call(*fns["learn"], rf, one(w), one(part), dx, xn, yn)
                store_fields(new, lane2, k, part, old=rf)
                return (povf + sc.lanes(p_ovf[()], SB, np.int32),
                        num + jnp.where(part, sc.lanes(dn[()], SB, dt), 0.0),
                        den + jnp.where(part, sc.lanes(dd[()], SB, dt), 0.0))

            zi = jnp.zeros(SB, jnp.int32)
            rows, count = jax.lax.fori_loop(0, J, visit, (slots.first(K, SB, dt), zi))
            zf = jnp.zeros(SB, dt)
            povfs, nums, dens = jax.lax.fori_loop(0, jnp.max(count), listed, (zi, zf, zf))
            v = slots.merge(rows, K)  # the S rows' visits
            povf = povf + jnp.sum(povfs, axis=0, dtype=jnp.int32)

            # Step 4: an RF in the first free slot, or a prune.
            s4 = slots.step4(cfg, v, K, ok)
            ovf = ovf + s4.overflow.astype(jnp.int32)
            xn1 = sc.elements((n,), lambda idx: xn_ref[idx[0], t, :])
            yn1 = sc.elements((), lambda idx: yn_ref[t, :])
            near = slot_fields(lane, v.i1, None, ())
            new = sc.call(*fns["new_rf"], near, sc.elements((), lambda idx: v.w1), xn1, yn1)
            first = sc.call(*fns["prune_first"], near.D, slot_fields(lane, v.i2, None, ()).D)
            first = sc.lanes(first[()], BM, bool)
            victim = jnp.where(first, v.i1, v.i2)
            store_fields(new, lane, jnp.minimum(v.free, K - 1), s4.add)
            store(act_ref.at[victim, lane], jnp.zeros((BM,), jnp.int32), mask=s4.prune)
            return (ovf, povf, pru + s4.prune.astype(jnp.int32), jnp.sum(nums, axis=0),
                    jnp.sum(dens, axis=0))

        zi = jnp.zeros((BM,), jnp.int32)
        zf = jnp.zeros((BM,), dt)
        ovf, povf, pru, num, den = jax.lax.fori_loop(0, T, step, (zi, zi, zi, zf, zf))
        cnt_ref[0, :] = ovf
        cnt_ref[1, :] = povf
        cnt_ref[2, :] = pru
        pred_ref[0, :] = num  # step 3c's sums of the last sample
        pred_ref[1, :] = den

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
    O, K = cfg.n_out, cfg.max_rfs
    L = -(-(B * O) // block) * block
    if slots is None:
        slots = auto_slots(L)
    KP = -(-K // slots) * slots
    fl, act, ints = _to_lanes(lay, rfs, L, KP)
    fl, act, ints, cnt, _ = _pallas_lanes(cfg, lay, block, slots, interpret, fl, act, ints,
                                          *_stream_lanes(L, xn, yn, ok, O))
    return _from_lanes(lay, fl, act, ints, B, O, K), cnt[:, :B * O].reshape(3, B, O)


def _stream_lanes(L: int, xn, yn, ok, O: int):
    """Streams xn (B, T, n), yn (B, T, O), ok (B, T) as the kernel's lanes:
    (n, T, L), (T, L), (T, L) int32, lane b O + o, lanes past B O zero."""
    B, T, n = xn.shape
    pad = lambda a: jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, L - B * O)])  # noqa: E731
    xl = jnp.broadcast_to(jnp.transpose(xn, (2, 1, 0))[..., None], (n, T, B, O))
    xl = pad(xl.reshape(n, T, B * O))
    yl = pad(jnp.transpose(yn, (1, 0, 2)).reshape(T, B * O))
    okl = pad(jnp.broadcast_to(ok.T[..., None], (T, B, O)).reshape(T, B * O).astype(jnp.int32))
    return xl, yl, okl


def _pallas_lanes(cfg: LWPRConfig, lay: Layout, block: int, slots: int, interpret: bool, fl,
                  act, ints, xl, yl, okl):
    """The Pallas kernel on lanes: slots fl (L, KP, row), act (KP, L), ints
    (L, KP, 2) (L a multiple of block, KP of slots) and streams (`_stream_lanes`).
    Returns (fl, act, ints, counts (3, L), num and den of the last sample (2, L))."""
    n, T, L = xl.shape
    KP = act.shape[0]

    def minor(*shape):  # lanes last
        return pl.BlockSpec(shape + (block,), lambda i: (0,) * len(shape) + (i,))

    def major(*shape):  # lanes first
        return pl.BlockSpec((block,) + shape, lambda i: (i,) + (0,) * len(shape))

    params = None if interpret else plt.CompilerParams(num_warps=max(1, block * slots // 32),
                                                       num_stages=1)
    fl, act, ints, cnt, pred, _ = pl.pallas_call(
        _kernel(cfg, np.dtype(fl.dtype).name, T, block, slots),
        out_shape=(jax.ShapeDtypeStruct(fl.shape, fl.dtype),
                   jax.ShapeDtypeStruct(act.shape, jnp.int32),
                   jax.ShapeDtypeStruct(ints.shape, jnp.int32),
                   jax.ShapeDtypeStruct((3, L), jnp.int32),
                   jax.ShapeDtypeStruct((2, L), fl.dtype),
                   jax.ShapeDtypeStruct((KP, L), jnp.int32)),
        grid=(L // block,),
        in_specs=[minor(n, T), minor(T), minor(T), major(KP, lay.row), minor(KP),
                  major(KP, 2)],
        out_specs=(major(KP, lay.row), minor(KP), major(KP, 2), minor(3), minor(2), minor(KP)),
        input_output_aliases={3: 0, 4: 1, 5: 2},
        interpret=interpret,
        compiler_params=params,
        name="lwpr_fused_fit",
    )(xl, yl, okl, fl, act, ints)
    return fl, act, ints, cnt, pred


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
        from jlearn.learners.lwpr import fused_cpu

        rfs, cnt = fused_cpu.run(cfg, lay, rfs, xn, yn, ok)
    else:
        rfs, cnt = _pallas(cfg, lay, block, slots, kernel == "interpret", rfs, xn, yn, ok)
    n_ok = jnp.sum(ok.astype(jnp.int32), axis=1, dtype=jnp.int32)
    n_overflow, n_proj_overflow, n_pruned, n_skipped, n_updates = counters
    return rfs, (n_overflow + cnt[0], n_proj_overflow + cnt[1], n_pruned + cnt[2],
                 n_skipped + (jnp.int32(T) - n_ok), n_updates + n_ok)


def _one_call(fn):
    """fn (arrays with a leading axis of models) with a batching rule: a vmap
    folds its axis into the models' (a batch of batches is one kernel call)."""
    run = jax.custom_batching.custom_vmap(fn)

    @run.def_vmap
    def _nested(axis_size, in_batched, *args):
        args = engine._broadcast(axis_size, in_batched, args)
        merged = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), args)
        out = run(*merged)
        out = jax.tree_util.tree_map(lambda a: a.reshape((axis_size, -1) + a.shape[1:]), out)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run


@functools.lru_cache(maxsize=None)
def _batched(cfg: LWPRConfig, kernel: str, block: int, slots):
    """`_fit_many` as one kernel call for any vmap of it (`_one_call`)."""
    return _one_call(functools.partial(_fit_many, cfg, kernel, block, slots))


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
    from jlearn.learners import lwpr

    lwpr._check_cfg("fused.fit", cfg)
    lwpr._check_state("fused.fit", cfg, state)
    lwpr._check_stream("fused.fit", cfg, X, Y)
    kernel, block, slots = _kernel_choice("fit", cfg, block, slots, interpret)
    lead = lambda a: jnp.asarray(a)[None]  # noqa: E731
    rfs, counters = _batched(cfg, kernel, block, slots)(
        jax.tree_util.tree_map(lead, state.rfs), tuple(map(lead, state.counters)),
        lead(X), lead(Y))
    first = lambda a: a[0]  # noqa: E731
    return LWPRState(jax.tree_util.tree_map(first, rfs), *map(first, counters),
                     config=state.config)


# Inputs the C++ kernel takes with a diagonal metric. The rule's sums over the inputs are
# written out term by term, so the source grows with n_in (32 inputs: 0.75 MB of C++, seconds
# to build; 256: 5.7 MB, 85 s), and the scalar code loses to XLA's vectorised slots as inputs
# grow: on the driving model (benchmarks/drive_frame.py, one core, float32, 200 slots) an
# update took 0.032 / 0.084 / 1.99 ms at 32 / 64 / 256 inputs against XLA's 0.21 / 0.29 /
# 0.84 ms. A full metric's products over more than rule.SMALL inputs are XLA's (dot_general),
# which no kernel writes out.
CPU_MAX_IN = 64


def too_wide(cfg: LWPRConfig, kernel: str | None = None) -> str | None:
    """Why the kernel ("cpu", "gpu" or "interpret"; None: the default backend's) cannot
    take cfg's axes (one line), or None where it can: the kernels unroll inputs and
    projections up to rule.SMALL; the C++ one also inputs up to CPU_MAX_IN with diag_only."""
    kernel = jax.default_backend() if kernel is None else kernel
    wide_ok = kernel == "cpu" and cfg.diag_only and cfg.n_in <= CPU_MAX_IN
    if cfg.n_proj <= rule.SMALL and (cfg.n_in <= rule.SMALL or wide_ok):
        return None
    return (f"n_in={cfg.n_in}, max_proj={cfg.n_proj}, diag_only={cfg.diag_only}: the kernels "
            f"unroll the rule's small axes, up to {rule.SMALL} (the C++ kernel: inputs up to "
            f"{CPU_MAX_IN} with diag_only)")


def _kernel_choice(fn: str, cfg: LWPRConfig, block, slots, interpret: bool):
    """(kernel, block, slots) for a call of fused.<fn>, checked: kernel "cpu"
    (C++), "gpu" (Pallas Triton) or "interpret"; a ValueError names what the
    kernels cannot run."""
    backend = jax.default_backend()
    kernel = "interpret" if interpret else backend
    why = too_wide(cfg, kernel)
    if why is not None:
        raise ValueError(f"lwpr.fused.{fn}: {why}; use lwpr.{fn}")
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1 or (
            block & (block - 1)):
        raise ValueError(f"lwpr.fused.{fn}: block={block!r} must be a power of two")
    if slots is not None and (isinstance(slots, bool) or not isinstance(
            slots, (int, np.integer)) or slots < 1 or (slots & (slots - 1))):
        raise ValueError(f"lwpr.fused.{fn}: slots={slots!r} must be a power of two")
    if kernel not in ("cpu", "gpu", "interpret"):
        raise ValueError(
            f"lwpr.fused.{fn} compiles for a GPU (Pallas Triton) or a CPU (C++); the backend is "
            f"{backend!r}: pass interpret=True to run the Pallas kernel interpreted (slow)")
    if kernel == "gpu":
        if block * (slots or 1) < 32:
            raise ValueError(f"lwpr.fused.{fn}: block * slots = {block * (slots or 1)} must be "
                             f">= 32 on a GPU (a warp of threads)")
    if kernel == "cpu":
        return kernel, 1, None  # the GPU kernel's; not part of the CPU kernel's cache key
    return kernel, int(block), None if slots is None else int(slots)


# --------------------------------------------------------------------------
# One sample at a time: the state kept in the kernel's layout
# --------------------------------------------------------------------------


class KState(NamedTuple):
    """One LWPR model in the kernels' own layout, kept so between per-sample
    calls (`update`, `predict`, `jacobian`) so that no call converts it:
    a slot's floats are a row (`Layout`), the int fields beside them, the
    counters one array. `to_kstate` / `from_kstate` convert from and to an
    `LWPRState` (what `lwpr.save` writes). ``config`` is static metadata, as
    in LWPRState. Batch with ``jax.vmap`` (leading axes on every array)."""

    fl: jax.Array  # (n_out, max_rfs, row) float: a slot's float components
    act: jax.Array  # (n_out, max_rfs) int32: a slot holds an RF
    ints: jax.Array  # (n_out, max_rfs, 2) int32: trustworthy, n_reg
    counts: jax.Array  # (3 n_out + 2,) int32: n_overflow, n_proj_overflow, n_pruned, n_skipped, n_updates
    config: LWPRConfig | None = None

    @property
    def counters(self) -> tuple:
        """LWPRState's counters (n_overflow, n_proj_overflow, n_pruned,
        n_skipped, n_updates)."""
        O = self.act.shape[-2]
        c = self.counts
        return (c[..., :O], c[..., O:2 * O], c[..., 2 * O:3 * O], c[..., 3 * O], c[..., 3 * O + 1])


engine.register_state(KState)


def to_kstate(cfg: LWPRConfig, state: LWPRState) -> KState:
    """state (made for cfg) in the kernels' layout (exact: the same numbers moved)."""
    from jlearn.learners import lwpr

    lwpr._check_cfg("fused.to_kstate", cfg)
    lwpr._check_state("fused.to_kstate", cfg, state)
    O, K = state.rfs.active.shape[-2:]
    dt = state.rfs.c.dtype
    lay = layout(cfg, np.dtype(dt).name)
    fl, act, ints = _to_lanes(lay, jax.tree_util.tree_map(lambda a: a[None], state.rfs), O, K)
    counts = jnp.concatenate([jnp.ravel(jnp.asarray(c, jnp.int32)) for c in state.counters])
    return KState(fl, act.T, ints, counts, config=state.config)


def from_kstate(cfg: LWPRConfig, ks: KState) -> LWPRState:
    """The LWPRState of ks (exact), e.g. for `lwpr.save` or the lwpr functions."""
    _check_kstate("from_kstate", cfg, ks)
    O, K = ks.act.shape
    lay = layout(cfg, np.dtype(ks.fl.dtype).name)
    rfs = _from_lanes(lay, ks.fl, ks.act.T, ks.ints, 1, O, K)
    return LWPRState(jax.tree_util.tree_map(lambda a: a[0], rfs), *ks.counters,
                     config=ks.config)


def _check_kstate(fn: str, cfg: LWPRConfig, ks) -> None:
    if not isinstance(ks, KState):
        raise TypeError(f"lwpr.fused.{fn}: state must be a fused.KState (fused.to_kstate), got "
                        f"{type(ks).__name__}")
    if ks.config is not None and ks.config != cfg:
        diff = ", ".join(f"{f}={getattr(ks.config, f)!r} (cfg: {getattr(cfg, f)!r})"
                         for f in ks.config.differences(cfg))
        raise ValueError(f"lwpr.fused.{fn}: state was made for another LWPRConfig: {diff}")
    O, K = cfg.n_out, cfg.max_rfs
    want = {"fl": (O, K, layout(cfg, np.dtype(ks.fl.dtype).name).row), "act": (O, K),
            "ints": (O, K, 2), "counts": (3 * O + 2,)}
    for name, shape in want.items():
        got = tuple(np.shape(getattr(ks, name)))
        if got != shape:
            raise ValueError(f"lwpr.fused.{fn}: state.{name} has shape {got}, expected {shape} "
                             f"for n_out={O}, max_rfs={K}")


def _update_many(cfg: LWPRConfig, kernel: str, block: int, slots, fl, act, ints, counts, x, y):
    """`update` of B models (leading axis of every argument) in one Pallas call."""
    B, O, K, row = fl.shape
    norm_in, norm_out = engine._consts(cfg)
    ok = jax.vmap(engine.sample_ok)(x / norm_in, y / norm_out)  # (B,)
    xn = jnp.where(ok[:, None], x, 0.0) / norm_in
    yn = jnp.where(ok[:, None], y, 0.0) / norm_out
    L = -(-(B * O) // block) * block
    if slots is None:
        slots = auto_slots(L)
    KP = -(-K // slots) * slots
    pad = ((0, L - B * O), (0, KP - K))
    fl_l = jnp.pad(fl.reshape(B * O, K, row), pad + ((0, 0),))
    act_l = jnp.pad(act.reshape(B * O, K), pad).T
    ints_l = jnp.pad(ints.reshape(B * O, K, 2), pad + ((0, 0),))
    fl_l, act_l, ints_l, cnt, pred = _pallas_lanes(
        cfg, layout(cfg, np.dtype(fl.dtype).name), block, slots, kernel == "interpret", fl_l,
        act_l, ints_l, *_stream_lanes(L, xn[:, None], yn[:, None], ok[:, None], O))
    cnt = cnt[:, :B * O].reshape(3, B, O)
    num, den = pred[:, :B * O].reshape(2, B, O)
    y_pred = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0) * norm_out
    oki = ok.astype(jnp.int32)
    counts = counts + jnp.concatenate([cnt[0], cnt[1], cnt[2], (1 - oki)[:, None], oki[:, None]],
                                      axis=1)
    return (fl_l[:B * O, :K].reshape(fl.shape), act_l.T[:B * O, :K].reshape(act.shape),
            ints_l[:B * O, :K].reshape(ints.shape), counts,
            jnp.where(ok[:, None], y_pred, 0.0))


@functools.lru_cache(maxsize=None)
def _update_call(cfg: LWPRConfig, kernel: str, block: int, slots):
    return _one_call(functools.partial(_update_many, cfg, kernel, block, slots))


def update(cfg: LWPRConfig, state: KState, x, y, *, block: int = 32, slots: int | None = None,
           interpret: bool = False):
    """`lwpr.update` (one sample x (n_in,), y (n_out,)) on a KState; returns
    (state, y_pred), equal to lwpr.update's up to rounding (every RF in the
    same slot). Pass 1 visits every slot, the rule learns in the
    participating ones only; on a CPU the C++ kernel updates the state in
    place where XLA can alias it (inside jit and lax.scan), on a GPU the
    Pallas kernel, block and slots as in `fit`. Under vmap one call for the
    batch."""
    from jlearn.learners import lwpr

    lwpr._check_cfg("fused.update", cfg)
    _check_kstate("update", cfg, state)
    lwpr._check_shape("fused.update", "x", x, (cfg.n_in,), f"one input of n_in={cfg.n_in}")
    lwpr._check_shape("fused.update", "y", y, (cfg.n_out,), f"one output of n_out={cfg.n_out}")
    kernel, block, slots = _kernel_choice("update", cfg, block, slots, interpret)
    dt = state.fl.dtype
    x, y = jnp.asarray(x, dt), jnp.asarray(y, dt)
    if kernel == "cpu":
        from jlearn.learners.lwpr import fused_cpu

        # Without a leading axis, which XLA would copy the state to add and remove.
        fl, act, ints, counts, y_pred = fused_cpu.update(cfg, *state[:4], x, y)
        return KState(fl, act, ints, counts, config=state.config), y_pred
    lead = lambda a: a[None]  # noqa: E731
    fl, act, ints, counts, y_pred = _update_call(cfg, kernel, block, slots)(
        *map(lead, state[:4]), lead(x), lead(y))
    return KState(fl[0], act[0], ints[0], counts[0], config=state.config), y_pred[0]


def _check_query(kind: str, cfg: LWPRConfig, state: KState, x) -> None:
    """The checks of a query at x on a KState (fused.<kind>), before anything compiles."""
    from jlearn.learners import lwpr

    lwpr._check_cfg(f"fused.{kind}", cfg)
    _check_kstate(kind, cfg, state)
    lwpr._check_shape(f"fused.{kind}", "x", x, (cfg.n_in,), f"one input of n_in={cfg.n_in}")


def _query(kind: str, cfg: LWPRConfig, state: KState, x, cutoff):
    from jlearn.learners import lwpr

    _check_query(kind, cfg, state, x)
    lwpr._check_cutoff(f"fused.{kind}", cutoff)
    if jax.default_backend() == "cpu" and too_wide(cfg, "cpu") is None:
        from jlearn.learners.lwpr import fused_cpu

        return fused_cpu.query(kind, cfg, *state[:3], jnp.asarray(x, state.fl.dtype), cutoff)
    # Elsewhere XLA's, on the fields sliced from the rows.
    return getattr(lwpr, kind)(cfg, from_kstate(cfg, state), x, cutoff)


def predict(cfg: LWPRConfig, state: KState, x, cutoff=0.001):
    """`lwpr.predict` on a KState: (y, conf) (n_out,) each, equal up to
    rounding. On a CPU the C++ kernel (the slots' terms summed in slot
    order); elsewhere lwpr.predict on the fields read from the rows."""
    return _query("predict", cfg, state, x, cutoff)


def jacobian(cfg: LWPRConfig, state: KState, x, cutoff=0.001):
    """`lwpr.jacobian` on a KState: (y (n_out,), dy/dx (n_out, n_in)), as
    `predict` computes it."""
    return _query("jacobian", cfg, state, x, cutoff)


def _q_rows(cfg: LWPRConfig, state: KState, x):
    """q = dx^T D dx (n_out, max_rfs) at x from the centres and metrics read off the rows
    (c and D lead each row: nothing else of the state is converted)."""
    lay = layout(cfg, np.dtype(state.fl.dtype).name)
    n = cfg.n_in
    oc, od = lay.offset["c"], lay.offset["D"]
    c = state.fl[..., oc:oc + n]
    D = state.fl[..., od:od + int(np.prod(lay.shape["D"]))].reshape(
        state.fl.shape[:-1] + lay.shape["D"])
    xn, _, _ = engine._normalised(cfg, jnp.asarray(x, state.fl.dtype))
    return jax.vmap(lambda D, c: rule.quad(cfg, D, xn[None, :] - c))(D, c)


def _included(state: KState, trusted_only):
    act = state.act.astype(bool)
    return jnp.where(trusted_only, act & state.ints[..., 0].astype(bool), act)


def _activation_args(kind: str, cfg: LWPRConfig, state: KState, x, trusted_only):
    """(q (n_out, max_rfs) at x, the slots included) for fused.<kind>, checked."""
    from jlearn.learners import lwpr

    _check_query(kind, cfg, state, x)
    lwpr._check_flag(f"fused.{kind}", "trusted_only", trusted_only)
    return _q_rows(cfg, state, x), _included(state, trusted_only)


def activations(cfg: LWPRConfig, state: KState, x, trusted_only=False):
    """`lwpr.activations` on a KState: w (n_out, max_rfs) at x, 0 for inactive slots (and
    untrustworthy RFs if trusted_only); the same arithmetic on the rows' c and D."""
    q, inc = _activation_args("activations", cfg, state, x, trusted_only)
    return jnp.where(inc, rule.kernel(cfg, q), 0.0)


def log_activations(cfg: LWPRConfig, state: KState, x, trusted_only=False):
    """`lwpr.log_activations` on a KState: log w (n_out, max_rfs) from q, -inf where
    excluded; differentiable in x (an ascent in input space climbs it)."""
    q, inc = _activation_args("log_activations", cfg, state, x, trusted_only)
    return jnp.where(inc, rule.log_kernel(cfg, q), -jnp.inf)


def unavailable(cfg: LWPRConfig) -> str | None:
    """Why this backend cannot run the fused kernels for cfg (one line), or
    None where it can: a CPU needs a C++ compiler (`jlearn.codegen.cgen.compiler`), a
    GPU runs Pallas, other backends have no kernel here."""
    backend = jax.default_backend()
    why = too_wide(cfg, backend)
    if why is not None and backend in ("cpu", "gpu"):
        return why
    if backend == "cpu":
        from jlearn.codegen import cgen

        try:
            cgen.compiler()
        except RuntimeError as e:
            return str(e)
        return None
    if backend == "gpu":
        return None
    return f"the backend {backend!r} has no fused kernel (a CPU with a C++ compiler, or a GPU)"
