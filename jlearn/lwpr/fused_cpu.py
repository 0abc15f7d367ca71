"""The fused fit's CPU kernel: the rule written out as C++, run through XLA's FFI.

The design of the GPU kernel (`jlearn.lwpr.fused`) on one CPU thread: the
rule's functions for one RF (`rule.activation`, `rule.participates`,
`rule.learn`, `rule.new_rf`, `rule.prune_first`, `rule.needs_rf`,
`rule.prunes`) are traced and written out element by element as C++
statements (`jlearn.cgen`), and a loop written here runs them: for each lane
(a (model, output) submodel) and sample, pass 1 visits every slot
(activation, the running two most active, the first free slot, the list of
participating slots), pass 2 learns in the listed slots, then step 4 adds an
RF in the first free slot or prunes, as `engine._update_sub` does. Lanes run
one after another. The source is built once per config and float dtype and
kept (`cgen.build`); XLA calls it as an FFI custom call (`jax.ffi.ffi_call`),
inside jit, scan and vmap like any other operation.

Stores: a lane's slots are rows of floats (the GPU kernel's `fused.Layout`),
with `active` (slots,) and the int fields (slots, 2) beside them.
"""

from __future__ import annotations

import ctypes
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

from jlearn import cgen
from jlearn import scalarize as sc
from jlearn.lwpr import fused, rule
from jlearn.lwpr.config import LWPRConfig
from jlearn.lwpr.rule import RFState

_TARGETS: dict[str, str] = {}  # library path -> registered FFI target name
_LIBS: list = []  # the loaded libraries, kept loaded

_DRIVER = r"""
namespace {
constexpr int K = @K@, N = @N@, O = @O@, ROW = @ROW@;
typedef @REAL@ real;

@FUNCTIONS@

// One lane's stream: X (T, N) and Y (stride O) normalised, ok per sample.
void fit_lane(int64_t T, const real* xn, const real* yn, const int32_t* ok, real* fl,
              int32_t* act, int32_t* ints, int32_t* cnt) {
  real w[K];
  real dx[K * N];
  int list[K];
  int32_t ovf = 0, povf = 0, pru = 0;
  for (int64_t t = 0; t < T; ++t) {
    if (!ok[t]) continue;  // a skipped sample changes nothing
    const real* x = xn + t * N;
    const real y = yn[t * O];
    // Pass 1 (step 2): activations, the two most active (the first of equal
    // maxima, as argmax), the first free slot, the participating slots.
    int i1 = 0, i2 = 0, slot = K, count = 0;
    real w1 = -std::numeric_limits<real>::infinity(), w2 = w1;
    for (int k = 0; k < K; ++k) {
      const real* row = fl + k * ROW;
      if (act[k]) {
        activation_on(row, x, dx + k * N, w + k);
      } else {
        activation_off(row, x, dx + k * N, w + k);
      }
      const real wk = w[k];
      if (wk > w1) {
        i2 = i1; w2 = w1; i1 = k; w1 = wk;
      } else if (wk > w2) {
        i2 = k; w2 = wk;
      }
      if (!act[k] && slot == K) slot = k;
      bool part;
      participates(act[k] != 0, wk, &part);
      if (part) list[count++] = k;
    }
    // Pass 2 (step 3): learn in the participating slots.
    for (int j = 0; j < count; ++j) {
      const int k = list[j];
      int32_t p = 0;
      learn(fl + k * ROW, ints + 2 * k, act + k, w[k], dx + k * N, x, y, &p);
      povf += p;
    }
    // Step 4: an RF in the first free slot, or a prune.
    w2 = jl_max(w2, real(0));
    bool need, prune;
    decide(w1, w2, &need, &prune);
    if (need) {
      if (slot < K) {
        new_rf(fl + i1 * ROW, ints + 2 * i1, act + i1, w1, x, y, fl + slot * ROW,
               ints + 2 * slot, act + slot);
      } else {
        ++ovf;
      }
    } else if (prune) {
      bool first;
      prune_first(fl + i1 * ROW, fl + i2 * ROW, &first);
      act[first ? i1 : i2] = 0;
      ++pru;
    }
  }
  cnt[0] = ovf;
  cnt[1] = povf;
  cnt[2] = pru;
}
}  // namespace

#include <atomic>
#include <cstring>
#include <memory>
#include <thread>
#include "xla/ffi/api/ffi.h"
namespace ffi = xla::ffi;

// xn (B, T, N), yn (B, T, O), ok (B, T); slots per lane l = b O + o: floats
// (L, K, ROW), active (L, K), ints (L, K, 2); counters (L, 3). Lanes are
// independent: chunks of them run on XLA's intra-op threads, the calling
// thread taking chunks too (so that nothing waits on a busy pool).
static ffi::Error fit_impl(ffi::ThreadPool pool, ffi::Buffer<ffi::@FFI@> xn,
                           ffi::Buffer<ffi::@FFI@> yn, ffi::Buffer<ffi::S32> ok,
                           ffi::Buffer<ffi::@FFI@> fl, ffi::Buffer<ffi::S32> act,
                           ffi::Buffer<ffi::S32> ints, ffi::ResultBuffer<ffi::@FFI@> fl_out,
                           ffi::ResultBuffer<ffi::S32> act_out,
                           ffi::ResultBuffer<ffi::S32> ints_out,
                           ffi::ResultBuffer<ffi::S32> cnt) {
  const auto d = xn.dimensions();
  if (d.size() != 3 || d[2] != N || fl.element_count() != d[0] * O * K * ROW) {
    return ffi::Error::InvalidArgument("jlearn lwpr fused fit: unexpected shapes");
  }
  const int64_t B = d[0], T = d[1], L = B * O;
  std::memcpy(fl_out->typed_data(), fl.typed_data(), fl.size_bytes());
  std::memcpy(act_out->typed_data(), act.typed_data(), act.size_bytes());
  std::memcpy(ints_out->typed_data(), ints.typed_data(), ints.size_bytes());
  const real* X = xn.typed_data();
  const real* Y = yn.typed_data();
  const int32_t* OK = ok.typed_data();
  real* FL = fl_out->typed_data();
  int32_t* ACT = act_out->typed_data();
  int32_t* INT = ints_out->typed_data();
  int32_t* CNT = cnt->typed_data();
  auto lanes = [=](int64_t lo, int64_t hi) {
    for (int64_t l = lo; l < hi; ++l) {
      const int64_t b = l / O, o = l % O;
      fit_lane(T, X + b * T * N, Y + b * T * O + o, OK + b * T, FL + l * K * ROW, ACT + l * K,
               INT + l * K * 2, CNT + l * 3);
    }
  };
  const int64_t threads = pool.num_threads();
  if (threads <= 1 || L < 2) {
    lanes(0, L);
    return ffi::Error::Success();
  }
  struct Work {
    std::atomic<int64_t> next{0}, done{0};
  };
  const int64_t chunk = std::max<int64_t>(1, L / (4 * threads));
  const int64_t chunks = (L + chunk - 1) / chunk;
  auto work = std::make_shared<Work>();
  auto take = [=]() {  // claims chunks until none is left
    for (int64_t c; (c = work->next.fetch_add(1)) < chunks;) {
      lanes(c * chunk, std::min(L, (c + 1) * chunk));
      work->done.fetch_add(1);
    }
  };
  for (int64_t i = 0; i < std::min(threads, chunks) - 1; ++i) pool.Schedule([take] { take(); });
  take();
  while (work->done.load() < chunks) std::this_thread::yield();  // chunks others claimed
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    jlearn_lwpr_fit, fit_impl,
    ffi::Ffi::Bind()
        .Ctx<ffi::ThreadPool>()
        .Arg<ffi::Buffer<ffi::@FFI@>>().Arg<ffi::Buffer<ffi::@FFI@>>()
        .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::@FFI@>>()
        .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::S32>>()
        .Ret<ffi::Buffer<ffi::@FFI@>>().Ret<ffi::Buffer<ffi::S32>>()
        .Ret<ffi::Buffer<ffi::S32>>().Ret<ffi::Buffer<ffi::S32>>());
"""


def _function(signature: str, prog: cgen.Program) -> str:
    return f"inline void {signature} {{\n{prog.body()}\n}}\n"


def _fields(p: cgen.Program, lay, dt, row: str, ints: str, act: str, lead=()) -> RFState:
    """An RFState of loads from one slot's float row, int row and active flag."""
    return lay.elements(
        lead, active=lambda: p.load(f"({act}[0] != 0)", bool),
        int_at=lambda j, d: p.load(f"({ints}[{j}] != 0)" if d == bool else f"{ints}[{j}]", d),
        float_at=lambda col: p.load(f"{row}[{col}]", dt))


def _store_fields(p: cgen.Program, lay, rf: RFState, row: str, ints: str, act: str,
                  lead=(), old: RFState | None = None) -> None:
    """Every component of rf stored to a slot; with `old` (the inputs), only
    those the rule changed."""
    for kind, place, e, dt in lay.stores(rf, lead, old):
        if kind == "float":
            p.store(f"{row}[{place}]", e, dt)
        else:
            p.store(f"{ints}[{place}]" if kind == "int" else f"{act}[0]", e, np.int32)


def _functions(cfg: LWPRConfig, dt_name: str) -> str:
    """The rule's functions for one slot, as C++."""
    fns = fused._rule_fns(cfg, dt_name)
    lay = fused.layout(cfg, dt_name)
    dt = np.dtype(dt_name)
    n = cfg.n_in
    out = []

    def xs(p):
        return p.loads((n,), lambda idx: f"x[{idx[0]}]", dt)

    # Step 2 for an active slot and for an empty one (the activation folds to
    # its constant there).
    for name, active in (("activation_on", True), ("activation_off", False)):
        p = cgen.Program()
        c = p.loads((1, n), lambda idx: f"row[{lay.index('c', idx[1:])}]", dt)
        D = p.loads((1,) + lay.shape["D"], lambda idx: f"row[{lay.index('D', idx[1:])}]", dt)
        dx, w = sc.call(*fns["activation"], c, D, sc.constants(np.array([active])), xs(p))
        for i in range(n):
            p.store(f"dx[{i}]", dx[0, i], dt)
        p.store("w[0]", w[0], dt)
        out.append(_function(f"{name}(const real* row, const real* x, real* dx, real* w)", p))

    spec_f = jax.ShapeDtypeStruct((), dt)
    spec_b = jax.ShapeDtypeStruct((), bool)
    blank = lay.blank

    p = cgen.Program()
    (part,) = sc.call(lambda a, w: (rule.participates(blank._replace(active=a), w),),
                      (spec_b, spec_f), p.loads((), lambda _: "active", bool),
                      p.loads((), lambda _: "w", dt))
    p.store("part[0]", part[()], bool)
    out.append(_function("participates(bool active, real w, bool* part)", p))

    # Step 3 in one participating slot, in place.
    p = cgen.Program()
    rf = _fields(p, lay, dt, "row", "ints", "act", (1,))
    new, _, _, p_ovf = sc.call(
        *fns["learn"], rf, p.loads((1,), lambda _: "w", dt), sc.constants(np.array([True])),
        p.loads((1, n), lambda idx: f"dx[{idx[1]}]", dt), xs(p), p.loads((), lambda _: "y", dt))
    _store_fields(p, lay, new, "row", "ints", "act", (1,), old=rf)
    p.store("povf[0]", p_ovf[()], np.int32)
    out.append(_function("learn(real* row, int32_t* ints, int32_t* act, real w, const real* dx, "
                         "const real* x, real y, int32_t* povf)", p))

    # Step 4: whether to add or prune, the new RF, which of the two goes.
    p = cgen.Program()
    need, prune = sc.call(lambda w1, w2: (rule.needs_rf(cfg, w1), rule.prunes(cfg, w2)),
                          (spec_f, spec_f), p.loads((), lambda _: "w1", dt),
                          p.loads((), lambda _: "w2", dt))
    p.store("need[0]", need[()], bool)
    p.store("prune[0]", prune[()], bool)
    out.append(_function("decide(real w1, real w2, bool* need, bool* prune)", p))

    p = cgen.Program()
    near = _fields(p, lay, dt, "near", "near_ints", "near_act")
    new = sc.call(*fns["new_rf"], near, p.loads((), lambda _: "w1", dt), xs(p),
                  p.loads((), lambda _: "y", dt))
    _store_fields(p, lay, new, "row", "ints", "act")
    out.append(_function("new_rf(const real* near, const int32_t* near_ints, "
                         "const int32_t* near_act, real w1, const real* x, real y, real* row, "
                         "int32_t* ints, int32_t* act)", p))

    p = cgen.Program()
    D1 = p.loads(lay.shape["D"], lambda idx: f"row1[{lay.index('D', idx)}]", dt)
    D2 = p.loads(lay.shape["D"], lambda idx: f"row2[{lay.index('D', idx)}]", dt)
    first = sc.call(*fns["prune_first"], D1, D2)
    p.store("first[0]", first[()], bool)
    out.append(_function("prune_first(const real* row1, const real* row2, bool* first)", p))
    return "\n".join(out)


@functools.lru_cache(maxsize=None)
def source(cfg: LWPRConfig, dt_name: str) -> str:
    """The kernel's C++ source for cfg in float dtype dt_name."""
    lay = fused.layout(cfg, dt_name)
    subs = {"K": cfg.max_rfs, "N": cfg.n_in, "O": cfg.n_out, "ROW": lay.row,
            "REAL": cgen.ctype(dt_name), "FFI": {"float32": "F32", "float64": "F64"}[dt_name],
            "FUNCTIONS": _functions(cfg, dt_name)}
    text = _DRIVER
    for k, v in subs.items():
        text = text.replace(f"@{k}@", str(v))
    return cgen.PRELUDE + text


@functools.lru_cache(maxsize=None)
def target(cfg: LWPRConfig, dt_name: str) -> str:
    """The FFI target name of cfg's kernel (built or found, loaded, registered)."""
    path = cgen.build(source(cfg, dt_name))
    if path not in _TARGETS:
        lib = ctypes.cdll.LoadLibrary(path)
        name = "jlearn_lwpr_fit_" + os.path.basename(path).split(".")[0]
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(lib.jlearn_lwpr_fit),
                                    platform="cpu")
        _LIBS.append(lib)
        _TARGETS[path] = name
    return _TARGETS[path]


def run(cfg: LWPRConfig, lay, rfs: RFState, xn, yn, ok):
    """The stream xn (B, T, n_in), yn (B, T, n_out), ok (B, T) learned by the
    B models' slots rfs (B, n_out, K, ...). Returns (rfs, counts (3, B, O):
    overflows, projection overflows, prunes)."""
    B = xn.shape[0]
    O, K = cfg.n_out, cfg.max_rfs
    dt_name = np.dtype(xn.dtype).name
    fl, act, ints = fused._to_lanes(lay, rfs, B * O, K)
    act = act.T  # (L, K): a lane's flags together
    out = (jax.ShapeDtypeStruct(fl.shape, fl.dtype), jax.ShapeDtypeStruct(act.shape, jnp.int32),
           jax.ShapeDtypeStruct(ints.shape, jnp.int32),
           jax.ShapeDtypeStruct((B * O, 3), jnp.int32))
    fl, act, ints, cnt = jax.ffi.ffi_call(target(cfg, dt_name), out)(
        xn, yn, ok.astype(jnp.int32), fl, act, ints)
    rfs = fused._from_lanes(lay, fl, act.T, ints, B, O, K)
    return rfs, cnt.T.reshape(3, B, O)
