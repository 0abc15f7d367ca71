"""The fused kernels on a CPU: the rule written out as C++, run through XLA's FFI.

The design of the GPU kernel (`jlearn.learners.lwpr.fused`) on one CPU thread: the
rule's functions for one RF (`rule.activation`, `rule.participates`,
`rule.learn`, `rule.new_rf`, `rule.prune_first`, `rule.predicts`, the terms
of `rule.predict` and `rule.jacobian` and their sums) and the bookkeeping of
`slots` (`visit`, `step4`) are traced and written out element by element as
C++ statements (`jlearn.codegen.cgen`), and a loop written here runs them: for each
lane (a (model, output) submodel) and sample, pass 1 visits every slot
(activation, the running two most active, the first free slot, the list of
participating slots), pass 2 learns in the listed slots, then step 4 adds an
RF in the first free slot or prunes, as `engine._update_sub` does. Lanes run
one after another. Handlers: `fit` (a stream), `update` (one raw sample per
model, in place), `predict` and `jacobian`. The source is built once per
config and float dtype and kept (`cgen.build`); XLA calls it as an FFI
custom call (`jax.ffi.ffi_call`), inside jit, scan and vmap like any other
operation.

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

from jlearn.codegen import cgen
from jlearn.codegen import scalarize as sc
from jlearn.learners.lwpr import fused, rule, slots
from jlearn.learners.lwpr.config import LWPRConfig
from jlearn.learners.lwpr.rule import RFState

_TARGETS: dict[tuple, str] = {}  # (library path, handler) -> registered FFI target name
_LIBS: list = []  # the loaded libraries, kept loaded

_DRIVER = r"""
namespace {
constexpr int K = @K@, N = @N@, O = @O@, ROW = @ROW@;
typedef @REAL@ real;
const real NORM_IN[N] = {@NORM_IN@};
const real NORM_OUT[O] = {@NORM_OUT@};
const real BIG = @BIG@;  // engine.sample_ok's bound on a normalised entry

@FUNCTIONS@

// One normalised sample learned by one lane: pass 1 (step 2: activations,
// the two most active, the first of equal maxima as argmax, the first free
// slot, the participating slots), pass 2 (step 3: learn in the participating
// slots, summing num and den, step 3c), step 4 (an RF in the first free slot,
// or a prune), as engine._update_sub does. Counters are incremented.
void update_lane(const real* x, real y, real* fl, int32_t* act, int32_t* ints, int32_t* ovf,
                 int32_t* povf, int32_t* pru, real* num, real* den) {
  real w[K];
  real dx[K * N];
  int list[K];
  int32_t i1 = 0, i2 = 0, slot = K;
  int count = 0;
  real w1 = -std::numeric_limits<real>::infinity(), w2 = w1;
  for (int k = 0; k < K; ++k) {
    const real* row = fl + k * ROW;
    if (act[k]) {
      activation_on(row, x, dx + k * N, w + k);
    } else {
      activation_off(row, x, dx + k * N, w + k);
    }
    visit(k, w[k], act[k] != 0, &i1, &w1, &i2, &w2, &slot);
    bool part;
    participates(act[k] != 0, w[k], &part);
    if (part) list[count++] = k;
  }
  real sn = 0, sd = 0;
  for (int j = 0; j < count; ++j) {
    const int k = list[j];
    int32_t p = 0;
    real a, b;
    learn(fl + k * ROW, ints + 2 * k, act + k, w[k], dx + k * N, x, y, &p, &a, &b);
    *povf += p;
    sn += a;
    sd += b;
  }
  *num = sn;
  *den = sd;
  bool add, overflow, prune;
  step4(w1, w2, slot, &add, &overflow, &prune);
  if (add) {
    new_rf(fl + i1 * ROW, ints + 2 * i1, act + i1, w1, x, y, fl + slot * ROW, ints + 2 * slot,
           act + slot);
  } else if (overflow) {
    ++*ovf;
  } else if (prune) {
    bool first;
    prune_first(fl + i1 * ROW, fl + i2 * ROW, &first);
    act[first ? i1 : i2] = 0;
    ++*pru;
  }
}

// One lane's stream: X (T, N) and Y (stride O) normalised, ok per sample.
void fit_lane(int64_t T, const real* xn, const real* yn, const int32_t* ok, real* fl,
              int32_t* act, int32_t* ints, int32_t* cnt) {
  cnt[0] = cnt[1] = cnt[2] = 0;
  real num, den;
  for (int64_t t = 0; t < T; ++t) {
    if (!ok[t]) continue;  // a skipped sample changes nothing
    update_lane(xn + t * N, yn[t * O], fl, act, ints, cnt, cnt + 1, cnt + 2, &num, &den);
  }
}

// One raw sample x (N), y (O) of one model (its O lanes): normalised, checked
// (engine.sample_ok: a skipped sample changes nothing but n_skipped), learned.
// counts: overflows (O), projection overflows (O), prunes (O), skipped, updates.
void update_model(const real* x, const real* y, real* fl, int32_t* act, int32_t* ints,
                  int32_t* counts, real* ypred) {
  real xn[N], yn[O];
  bool ok = true;
  for (int i = 0; i < N; ++i) {
    xn[i] = x[i] / NORM_IN[i];
    ok = ok && std::isfinite(xn[i]) && std::abs(xn[i]) <= BIG;
  }
  for (int o = 0; o < O; ++o) {
    yn[o] = y[o] / NORM_OUT[o];
    ok = ok && std::isfinite(yn[o]) && std::abs(yn[o]) <= BIG;
  }
  if (!ok) {
    ++counts[3 * O];
    for (int o = 0; o < O; ++o) ypred[o] = 0;
    return;
  }
  ++counts[3 * O + 1];
  for (int o = 0; o < O; ++o) {
    real num, den;
    update_lane(xn, yn[o], fl + o * K * ROW, act + o * K, ints + o * K * 2, counts + o,
                counts + O + o, counts + 2 * O + o, &num, &den);
    ypred[o] = (den > 0 ? num / den : real(0)) * NORM_OUT[o];
  }
}
// Prediction (kind 0: y, conf) or Jacobian (kind 1: y, dy/dx) of one model at
// a raw x, as engine.predict / engine.jacobian: per output, the terms of the
// slots that predict (rule.predicts) summed in slot order, the result from the
// sums, in output units. out: (O, 2) or (O, 1 + N).
template <int KIND>
void query_model(const real* x, real cutoff, const real* fl, const int32_t* act,
                 const int32_t* ints, real* out) {
  constexpr int NT = KIND == 0 ? PREDICT_TERMS : JACOBIAN_TERMS;
  real xn[N];
  for (int i = 0; i < N; ++i) xn[i] = x[i] / NORM_IN[i];
  for (int o = 0; o < O; ++o) {
    real sum[NT] = {}, t[NT], dx[N], w;
    for (int k = 0; k < K; ++k) {
      const int l = o * K + k;
      if (!act[l]) continue;  // no RF: w = 0, not > cutoff (>= 0)
      activation_on(fl + l * ROW, xn, dx, &w);
      bool pred;
      predicts(act + l, ints + 2 * l, w, cutoff, &pred);
      if (!pred) continue;
      if (KIND == 0) {
        predict_terms(fl + l * ROW, ints + 2 * l, act + l, xn, dx, w, t);
      } else {
        jacobian_terms(fl + l * ROW, ints + 2 * l, act + l, xn, dx, w, t);
      }
      for (int j = 0; j < NT; ++j) sum[j] += t[j];
    }
    real r[1 + N];
    if (KIND == 0) {
      predict_from_sums(sum, r);
      out[2 * o] = r[0] * NORM_OUT[o];
      out[2 * o + 1] = r[1] < real(1e20) ? r[1] * NORM_OUT[o] : r[1];
    } else {
      jacobian_from_sums(sum, r);
      out[(1 + N) * o] = r[0] * NORM_OUT[o];
      for (int i = 0; i < N; ++i) out[(1 + N) * o + 1 + i] = r[1 + i] * NORM_OUT[o] / NORM_IN[i];
    }
  }
}
}  // namespace

#include <atomic>
#include <cstring>
#include <memory>
#include <thread>
#include "xla/ffi/api/ffi.h"
namespace ffi = xla::ffi;

// An output's initial contents: its input's, unless XLA gave both one buffer.
static void copy_in(void* out, const void* in, size_t bytes) {
  if (out != in) std::memcpy(out, in, bytes);
}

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
  copy_in(fl_out->typed_data(), fl.typed_data(), fl.size_bytes());
  copy_in(act_out->typed_data(), act.typed_data(), act.size_bytes());
  copy_in(ints_out->typed_data(), ints.typed_data(), ints.size_bytes());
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

// One sample per model: x (B, N), y (B, O) raw; a model's slots: floats
// (O, K, ROW), active (O, K), ints (O, K, 2), counts (3 O + 2); y_pred (B, O).
// The slots are updated in place where XLA aliases them to the outputs.
static ffi::Error update_impl(ffi::Buffer<ffi::@FFI@> x, ffi::Buffer<ffi::@FFI@> y,
                              ffi::Buffer<ffi::@FFI@> fl, ffi::Buffer<ffi::S32> act,
                              ffi::Buffer<ffi::S32> ints, ffi::Buffer<ffi::S32> counts,
                              ffi::ResultBuffer<ffi::@FFI@> fl_out,
                              ffi::ResultBuffer<ffi::S32> act_out,
                              ffi::ResultBuffer<ffi::S32> ints_out,
                              ffi::ResultBuffer<ffi::S32> counts_out,
                              ffi::ResultBuffer<ffi::@FFI@> ypred) {
  const int64_t B = x.element_count() / N;
  if (fl.element_count() != B * O * K * ROW || counts.element_count() != B * (3 * O + 2)) {
    return ffi::Error::InvalidArgument("jlearn lwpr fused update: unexpected shapes");
  }
  copy_in(fl_out->typed_data(), fl.typed_data(), fl.size_bytes());
  copy_in(act_out->typed_data(), act.typed_data(), act.size_bytes());
  copy_in(ints_out->typed_data(), ints.typed_data(), ints.size_bytes());
  copy_in(counts_out->typed_data(), counts.typed_data(), counts.size_bytes());
  for (int64_t b = 0; b < B; ++b) {
    update_model(x.typed_data() + b * N, y.typed_data() + b * O,
                 fl_out->typed_data() + b * O * K * ROW, act_out->typed_data() + b * O * K,
                 ints_out->typed_data() + b * O * K * 2,
                 counts_out->typed_data() + b * (3 * O + 2), ypred->typed_data() + b * O);
  }
  return ffi::Error::Success();
}

// x (B, N), cutoff (B); a model's slots as in update; out (B, O, 2) (y, conf)
// or (B, O, 1 + N) (y, dy/dx).
template <int KIND>
static ffi::Error query_impl(ffi::Buffer<ffi::@FFI@> x, ffi::Buffer<ffi::@FFI@> cutoff,
                             ffi::Buffer<ffi::@FFI@> fl, ffi::Buffer<ffi::S32> act,
                             ffi::Buffer<ffi::S32> ints, ffi::ResultBuffer<ffi::@FFI@> out) {
  const int64_t B = x.element_count() / N;
  constexpr int W = KIND == 0 ? 2 : 1 + N;
  if (fl.element_count() != B * O * K * ROW || out->element_count() != B * O * W) {
    return ffi::Error::InvalidArgument("jlearn lwpr fused query: unexpected shapes");
  }
  for (int64_t b = 0; b < B; ++b) {
    query_model<KIND>(x.typed_data() + b * N, cutoff.typed_data()[b],
                      fl.typed_data() + b * O * K * ROW, act.typed_data() + b * O * K,
                      ints.typed_data() + b * O * K * 2, out->typed_data() + b * O * W);
  }
  return ffi::Error::Success();
}

#define JLEARN_QUERY(NAME, KIND)                                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                      \
      NAME, query_impl<KIND>,                                                         \
      ffi::Ffi::Bind()                                                                \
          .Arg<ffi::Buffer<ffi::@FFI@>>().Arg<ffi::Buffer<ffi::@FFI@>>()              \
          .Arg<ffi::Buffer<ffi::@FFI@>>().Arg<ffi::Buffer<ffi::S32>>()                \
          .Arg<ffi::Buffer<ffi::S32>>().Ret<ffi::Buffer<ffi::@FFI@>>());
JLEARN_QUERY(jlearn_lwpr_predict, 0)
JLEARN_QUERY(jlearn_lwpr_jacobian, 1)

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    jlearn_lwpr_update, update_impl,
    ffi::Ffi::Bind()
        .Arg<ffi::Buffer<ffi::@FFI@>>().Arg<ffi::Buffer<ffi::@FFI@>>()
        .Arg<ffi::Buffer<ffi::@FFI@>>().Arg<ffi::Buffer<ffi::S32>>()
        .Arg<ffi::Buffer<ffi::S32>>().Arg<ffi::Buffer<ffi::S32>>()
        .Ret<ffi::Buffer<ffi::@FFI@>>().Ret<ffi::Buffer<ffi::S32>>()
        .Ret<ffi::Buffer<ffi::S32>>().Ret<ffi::Buffer<ffi::S32>>()
        .Ret<ffi::Buffer<ffi::@FFI@>>());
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
    new, num, den, p_ovf = sc.call(
        *fns["learn"], rf, p.loads((1,), lambda _: "w", dt), sc.constants(np.array([True])),
        p.loads((1, n), lambda idx: f"dx[{idx[1]}]", dt), xs(p), p.loads((), lambda _: "y", dt))
    _store_fields(p, lay, new, "row", "ints", "act", (1,), old=rf)
    p.store("povf[0]", p_ovf[()], np.int32)
    p.store("num[0]", num[()], dt)
    p.store("den[0]", den[()], dt)
    out.append(_function("learn(real* row, int32_t* ints, int32_t* act, real w, const real* dx, "
                         "const real* x, real y, int32_t* povf, real* num, real* den)", p))

    # Step 2's bookkeeping: the visit of one slot (`slots.visit`).
    spec_i = jax.ShapeDtypeStruct((), np.int32)
    names = slots.Visit._fields
    specs = slots.Visit(spec_i, spec_f, spec_i, spec_f, spec_i)
    p = cgen.Program()
    v = slots.Visit(*(p.loads((), lambda _, f=f: f"{f}[0]", s.dtype) for f, s in zip(names, specs)))
    new_v = sc.call(slots.visit, (specs, spec_i, spec_f, spec_b), v,
                    p.loads((), lambda _: "k", np.int32), p.loads((), lambda _: "w", dt),
                    p.loads((), lambda _: "active", bool))
    for f, e, sp in zip(names, new_v, specs):
        p.store(f"{f}[0]", e[()], sp.dtype)
    out.append(_function("visit(int32_t k, real w, bool active, int32_t* i1, real* w1, "
                         "int32_t* i2, real* w2, int32_t* free)", p))

    # Step 4: what it does (`slots.step4`; the sample is learned), the new RF,
    # which of the two goes.
    p = cgen.Program()
    v = slots.Visit(*(p.loads((), lambda _, f=f: f, s.dtype) for f, s in zip(names, specs)))
    s4 = sc.call(lambda v: slots.step4(cfg, v, cfg.max_rfs, True)[:3], (specs,), v)
    for name, e in zip(("add", "overflow", "prune"), s4):
        p.store(f"{name}[0]", e[()], bool)
    out.append(_function("step4(real w1, real w2, int32_t free, bool* add, bool* overflow, "
                         "bool* prune)", p))

    p = cgen.Program()
    near = _fields(p, lay, dt, "near", "near_ints", "near_act")
    new = sc.call(*fns["new_rf"], near, p.loads((), lambda _: "w1", dt), xs(p),
                  p.loads((), lambda _: "y", dt))
    _store_fields(p, lay, new, "row", "ints", "act")
    out.append(_function("new_rf(const real* near, const int32_t* near_ints, "
                         "const int32_t* near_act, real w1, const real* x, real y, real* row, "
                         "int32_t* ints, int32_t* act)", p))

    # Prediction and Jacobian (doc, "Prediction", "Jacobian dy/dx"): whether a
    # slot predicts, the terms of one that does, and the result from their sums.
    p = cgen.Program()
    (pred,) = sc.call(lambda a, t, w, cut: (rule.predicts(cfg, blank._replace(
        active=a, trustworthy=t), w, cut),), (spec_b, spec_b, spec_f, spec_f),
        *(p.loads((), lambda _, v=v: v, d) for v, d in (("(act[0] != 0)", bool),
                                                        ("(ints[0] != 0)", bool),
                                                        ("w", dt), ("cutoff", dt))))
    p.store("pred[0]", pred[()], bool)
    out.append(_function("predicts(const int32_t* act, const int32_t* ints, real w, "
                         "real cutoff, bool* pred)", p))
    rf1 = fns["learn"][1][0]
    f0 = jax.ShapeDtypeStruct((), dt)
    f1 = jax.ShapeDtypeStruct((1,), dt)
    vec = jax.ShapeDtypeStruct((n,), dt)
    yes = np.array([True])
    for kind, terms, from_sums, specs in (
            ("predict", rule.predict_terms, rule.predict_from_sums, (f0,) * 4),
            ("jacobian", rule.jacobian_terms, rule.jacobian_from_sums, (f0, f0, vec, vec))):
        def slot(rf, xn, dx, w, terms=terms, kind=kind):
            if kind == "predict":
                return terms(cfg, rf, xn, w, yes)
            return terms(cfg, rf, xn, dx, w, yes)

        p = cgen.Program()
        ts = sc.call(slot, (rf1, vec, jax.ShapeDtypeStruct((1, n), dt), f1),
                     _fields(p, lay, dt, "row", "ints", "act", (1,)), xs(p),
                     p.loads((1, n), lambda idx: f"dx[{idx[1]}]", dt),
                     p.loads((1,), lambda _: "w", dt))
        flat = [e for t in ts for e in t.reshape(-1)]  # the slot's terms, one after another
        for j, e in enumerate(flat):
            p.store(f"t[{j}]", e, dt)
        out.append(f"constexpr int {kind.upper()}_TERMS = {len(flat)};\n" + _function(
            f"{kind}_terms(const real* row, const int32_t* ints, const int32_t* act, "
            "const real* x, const real* dx, real w, real* t)", p))
        p = cgen.Program()
        sums, j = [], 0
        for spec in specs:
            size = int(np.prod(spec.shape, dtype=np.int64))
            sums.append(p.loads(spec.shape, lambda idx, j=j, spec=spec: "t[%d]" % (
                j + (int(np.ravel_multi_index(idx, spec.shape)) if spec.shape else 0)), dt))
            j += size
        res = [e for r in sc.call(from_sums, specs, *sums) for e in np.reshape(r, -1)]
        for i, e in enumerate(res):
            p.store(f"y[{i}]", e, dt)
        out.append(_function(f"{kind}_from_sums(const real* t, real* y)", p))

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
    lit = lambda v: cgen.literal(v, dt_name)  # noqa: E731
    subs = {"K": cfg.max_rfs, "N": cfg.n_in, "O": cfg.n_out, "ROW": lay.row,
            "NORM_IN": ", ".join(map(lit, cfg.norm_in_vector())),
            "NORM_OUT": ", ".join(map(lit, cfg.norm_out_vector())),
            "BIG": lit(float(np.finfo(dt_name).max) ** 0.25),
            "REAL": cgen.ctype(dt_name), "FFI": {"float32": "F32", "float64": "F64"}[dt_name],
            "FUNCTIONS": _functions(cfg, dt_name)}
    text = _DRIVER
    for k, v in subs.items():
        text = text.replace(f"@{k}@", str(v))
    return cgen.PRELUDE + text


HANDLERS = ("fit", "update", "predict", "jacobian")  # a kernel library's FFI handlers


def _register(path: str, handler: str) -> str:
    """handler of the library at path loaded and registered with XLA (once); its
    target name, which follows from the path alone."""
    if (path, handler) not in _TARGETS:
        lib = ctypes.cdll.LoadLibrary(path)
        name = f"jlearn_lwpr_{handler}_" + os.path.basename(path).split(".")[0]
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, f"jlearn_lwpr_{handler}")),
                                    platform="cpu")
        _LIBS.append(lib)
        _TARGETS[path, handler] = name
    return _TARGETS[path, handler]


@functools.lru_cache(maxsize=None)
def target(cfg: LWPRConfig, dt_name: str, handler: str = "fit") -> str:
    """The FFI target name of handler (one of HANDLERS) of cfg's kernel (built or
    found, loaded, registered)."""
    return _register(cgen.build(source(cfg, dt_name)), handler)


def register_built() -> int:
    """The handlers of every kernel library kept unchanged in `cgen.cache_dir()`
    registered, as building it registers them: a program kept by
    `jlearn.runner.programs` calls them by name, and loads in a new process only once
    they are. Returns how many handlers."""
    n = 0
    for path in cgen.kept_libraries():
        for handler in HANDLERS:
            try:
                _register(path, handler)
                n += 1
            except (OSError, AttributeError):  # not one of these kernels' libraries
                continue
    return n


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


def update(cfg: LWPRConfig, fl, act, ints, counts, x, y):
    """One raw sample x (n_in,), y (n_out,) learned by a model's slots in the
    kernel's layout (`fused.KState`'s arrays), in place where XLA can alias
    them. Returns (fl, act, ints, counts, y_pred (n_out,)). Under vmap (any
    leading axes, every argument broadcast to them) one call for the batch,
    its models one after another."""
    dt_name = np.dtype(fl.dtype).name
    out = tuple(jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (fl, act, ints, counts)) + (
        jax.ShapeDtypeStruct(y.shape, fl.dtype),)
    return jax.ffi.ffi_call(target(cfg, dt_name, "update"), out,
                            input_output_aliases={2: 0, 3: 1, 4: 2, 5: 3},
                            vmap_method="broadcast_all")(
        x, y, fl, act, ints, counts)


def query(kind: str, cfg: LWPRConfig, fl, act, ints, x, cutoff):
    """kind "predict": (y, conf) (n_out,) each; "jacobian": (y (n_out,), dy/dx
    (n_out, n_in)), of a model's slots in the kernel's layout at a raw x
    (n_in,). Under vmap one call for the batch."""
    dt = fl.dtype
    n, O = cfg.n_in, cfg.n_out
    width = 2 if kind == "predict" else 1 + n
    out = jax.ffi.ffi_call(target(cfg, np.dtype(dt).name, kind),
                           jax.ShapeDtypeStruct((O, width), dt), vmap_method="broadcast_all")(
        x, jnp.asarray(cutoff, dt), fl, act, ints)
    if kind == "predict":
        return out[..., 0], out[..., 1]
    return out[..., 0], out[..., 1:]
