"""jlearn.codegen.cgen: C++ written from a traced function equals XLA's evaluation.

Each function is written out element by element, built, and run over inputs
that include signed zeros, infinities and NaN: exact operations must give
XLA's results bit for bit (NaN where XLA gives NaN), transcendental ones
agree to a few units in the last place (libm's and XLA's own approximations).
"""

from __future__ import annotations

import ctypes
import os
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jlearn.codegen import cgen
from jlearn.codegen import scalarize as sc

VALUES = [-np.inf, -1e30, -3.7, -2.5, -1.0, -0.5, -0.0, 0.0, 0.5, 1.0, 1.5, 2.5, 3.0, 1e30,
          np.inf, np.nan]


def compiled(fn, in_dtypes, out_dtype):
    """fn of scalar arguments as a C++ loop over arrays: (ctypes function, body)."""
    p = cgen.Program()
    args = [p.loads((), lambda _, i=i: f"in{i}[j]", dt) for i, dt in enumerate(in_dtypes)]
    specs = tuple(jax.ShapeDtypeStruct((), dt) for dt in in_dtypes)
    (out,) = sc.call(lambda *a: (fn(*a),), specs, *args)
    p.store("out[j]", out[()], out_dtype)
    body = p.body()
    params = ", ".join(f"const {cgen.ctype(dt)}* in{i}" for i, dt in enumerate(in_dtypes))
    src = (cgen.PRELUDE + f'extern "C" void f({params}, {cgen.ctype(out_dtype)}* out, long n) '
           f'{{\n for (long j = 0; j < n; ++j) {{\n{body}\n }}\n}}\n')
    lib = ctypes.CDLL(cgen.build(src))
    return lib.f, body


def run_both(fn, cols, out_dtype):
    """(C++ results, XLA results) of fn over the columns of arguments."""
    cols = [np.ascontiguousarray(c) for c in cols]
    f, _ = compiled(fn, [c.dtype for c in cols], out_dtype)
    out = np.zeros(len(cols[0]), out_dtype)
    f(*[c.ctypes.data_as(ctypes.c_void_p) for c in cols],
      out.ctypes.data_as(ctypes.c_void_p), ctypes.c_long(len(out)))
    cpu = jax.devices("cpu")[0]  # XLA:CPU's semantics (a GPU's float32 division may differ)
    want = np.asarray(jax.jit(jax.vmap(fn))(*jax.device_put(cols, cpu)))
    return out, want


def pairs(dtype=np.float64):
    a, b = zip(*itertools.product(VALUES, VALUES))
    return np.array(a, dtype), np.array(b, dtype)


EXACT_BINARY = {
    "add": jnp.add, "sub": jnp.subtract, "mul": jnp.multiply, "div": jnp.divide,
    "max": jnp.maximum, "min": jnp.minimum, "rem": lax.rem, "nextafter": jnp.nextafter,
    "eq": jnp.equal, "ne": jnp.not_equal, "lt": jnp.less, "le": jnp.less_equal,
    "gt": jnp.greater, "ge": jnp.greater_equal,
    "where": lambda a, b: jnp.where(a > b, a, b),
    "clamp": lambda a, b: lax.clamp(jnp.asarray(-1.0, a.dtype), a, b),
}


@pytest.mark.parametrize("name", sorted(EXACT_BINARY))
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_exact_binary(name, dtype):
    fn = EXACT_BINARY[name]
    a, b = pairs(dtype)
    out_dtype = jax.eval_shape(fn, a[0], b[0]).dtype
    got, want = run_both(fn, [a, b], out_dtype)
    np.testing.assert_array_equal(got, want)


EXACT_UNARY = {
    "neg": jnp.negative, "sign": jnp.sign, "floor": jnp.floor, "ceil": jnp.ceil,
    "round_away": lax.round, "round_even": jnp.round, "is_finite": jnp.isfinite,
    "abs": jnp.abs, "square": jnp.square, "sqrt": jnp.sqrt,
    "pow2": lambda a: a ** 2, "pow3": lambda a: a ** 3, "pow5": lambda a: a ** 5,
    "pow-2": lambda a: a ** -2, "pow0": lambda a: a ** 0,
    "to_int": lambda a: jnp.where(jnp.abs(a) < 1e9, a, 0.0).astype(jnp.int32),
    "to_int_saturating": lambda a: a.astype(jnp.int32),
    "to_bool": lambda a: a.astype(bool), "bool_to_float": lambda a: (a > 0).astype(a.dtype),
    "not": lambda a: ~(a > 0), "and_or_xor": lambda a: ((a > 0) & (a < 2)) | ((a < -1) ^ (a < -3)),
    "int_ops": lambda a: ~(jnp.where(jnp.abs(a) < 1e9, a, 0.0).astype(jnp.int32) * 3 % 2),
    "select_n": lambda a: lax.select_n(jnp.clip(jnp.nan_to_num(a), 0, 2).astype(jnp.int32),
                                       a, -a, 2 * a),
    "sum_argmax": lambda a: jnp.sum(jnp.stack([a, 1.0 - a, a * a])) + jnp.argmax(
        jnp.stack([a, 1.0 - a, 0.5])),
    "cumsum": lambda a: jnp.cumsum(jnp.stack([a, 2.0, -a]))[-1],
}


@pytest.mark.parametrize("name", sorted(EXACT_UNARY))
def test_exact_unary(name):
    fn = EXACT_UNARY[name]
    a = np.array(VALUES, np.float64)
    out_dtype = jax.eval_shape(fn, a[0]).dtype
    got, want = run_both(fn, [a], out_dtype)
    np.testing.assert_array_equal(got, want)


APPROX = {
    "exp": jnp.exp, "exp2": jnp.exp2, "log": jnp.log, "log1p": jnp.log1p, "expm1": jnp.expm1,
    "tanh": jnp.tanh, "logistic": jax.nn.sigmoid, "rsqrt": lax.rsqrt, "cbrt": jnp.cbrt,
    "sin": jnp.sin, "cos": jnp.cos, "erf": jax.scipy.special.erf,
    "pow": lambda a: jnp.power(jnp.abs(a), 0.37), "atan2": lambda a: jnp.arctan2(a, 0.75),
}


@pytest.mark.parametrize("name", sorted(APPROX))
def test_transcendental_to_rounding(name):
    a = np.concatenate([np.array(VALUES, np.float64),
                        np.random.default_rng(0).uniform(-8, 8, 200)])
    if name in ("sin", "cos"):
        a = a[np.abs(a) < 1e3]  # far arguments reduce differently
    got, want = run_both(APPROX[name], [a], np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-300, equal_nan=True)


def test_constants_folded_and_literals_exact():
    """Constant subexpressions are folded when written; a float32 literal
    keeps its float32 value (and float32 arithmetic)."""
    fn = lambda a: a * jnp.float32(0.1) + jnp.exp(jnp.float32(2.0))  # noqa: E731
    _, body = compiled(fn, [np.float32], np.float32)
    assert "std::exp" not in body and "double" not in body
    a = np.array([0.0, 1.0, 3.0, -7.25], np.float32)
    got, want = run_both(fn, [a], np.float32)
    np.testing.assert_allclose(got, want, rtol=2e-7)


def test_unhandled_primitive_is_named():
    with pytest.raises(NotImplementedError, match="erf_inv"):
        compiled(lax.erf_inv, [np.float64], np.float64)


def test_missing_compiler_is_named(monkeypatch):
    monkeypatch.setenv("CXX", "no-such-c++")
    with pytest.raises(RuntimeError, match="no-such-c\\+\\+"):
        cgen.build("// a source never built before\n")


def test_dtype_without_cpp_type_is_named():
    with pytest.raises(NotImplementedError, match="float16"):
        compiled(lambda a: a * 2, [np.float16], np.float16)


def _kernel(tag: str) -> str:
    return (cgen.PRELUDE + f"// {tag}\n"
            'extern "C" double f(double x) { return 3.0 * x + 1.0; }\n')


def _call_copy(path, tmp_path, name):
    """f(2.0) from a copy of the library under a fresh name (a process loads a path once)."""
    import shutil

    copy = tmp_path / f"{name}.so"
    shutil.copy(path, copy)
    f = ctypes.CDLL(str(copy)).f
    f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double]
    return f(2.0)


def test_a_changed_or_swapped_kernel_is_built_again(tmp_path, monkeypatch):
    """The stamp beside a kept library names its key and sha256: a one-bit flip, or another
    key's library and stamp copied over it, is built again, never handed back."""
    import subprocess

    monkeypatch.setattr(cgen, "cache_dir", lambda: str(tmp_path / "kernels"))
    cgen.host()  # (cached) before counting the compiler's runs
    builds = []
    run = subprocess.run
    monkeypatch.setattr(cgen.subprocess, "run", lambda *a, **k: builds.append(a) or run(*a, **k))
    cgen.build.cache_clear()
    a, b = cgen.build(_kernel("a")), cgen.build(_kernel("b"))
    assert len(builds) == 2 and _call_copy(a, tmp_path, "a0") == 7.0
    good = open(a, "rb").read()
    cgen.build.cache_clear()
    assert cgen.build(_kernel("a")) == a and len(builds) == 2  # kept: not built again

    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x10
    open(a, "wb").write(bytes(flipped))
    cgen.build.cache_clear()
    assert cgen.build(_kernel("a")) == a and len(builds) == 3
    assert open(a, "rb").read() != bytes(flipped)
    assert _call_copy(a, tmp_path, "a1") == 7.0

    for ext in (".so", ".sha256"):  # b's library and stamp copied over a's
        open(a[:-3] + ext, "wb").write(open(b[:-3] + ext, "rb").read())
    cgen.build.cache_clear()
    assert cgen.build(_kernel("a")) == a and len(builds) == 4
    assert _call_copy(a, tmp_path, "a2") == 7.0
    assert open(a[:-3] + ".sha256").read().split()[0] == os.path.basename(a)[:-3]
    cgen.build.cache_clear()
