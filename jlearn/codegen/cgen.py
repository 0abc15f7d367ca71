"""C++ code of a traced function, element by element, and its build.

`Program` is a straight-line C++ function body being written: its elements
(`Sym`, a `jlearn.codegen.scalarize.Symbolic`) are named constants of the body, and
`jlearn.codegen.scalarize.call` on arguments whose elements are `Program.load`s
writes one statement per elementwise operation (constants folded, structural
primitives only moving elements, as for lane vectors). `Program.store` then
writes results to memory, after every load, so that a function may update
its arguments in place. Each primitive is the C++ operation of XLA's own
semantics (max and min propagate NaN, integer_pow multiplies as JAX lowers
it, round away from zero); a primitive without one raises
NotImplementedError naming it.

`build(source)` compiles a C++ source (with XLA's FFI headers, from jaxlib)
into a shared library, kept under a cache directory by the hash of its
source, compiler and flags, so that a later process loads it; a stamp beside
it records that key and the library's sha256, checked before it is handed
back (a changed or swapped file is built again).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile

import numpy as np

from jlearn.codegen import scalarize as sc

_CTYPES = {"float32": "float", "float64": "double", "int32": "int32_t", "int64": "int64_t",
           "uint32": "uint32_t", "uint8": "uint8_t", "int8": "int8_t", "bool": "bool"}
# exponent and mantissa bits of the float types (reduce_precision to these is a no-op)
_BITS = {"float32": (8, 23), "float64": (11, 52)}

# C++ helpers the statements use: XLA's max/min return NaN if either operand is.
PRELUDE = r"""
#include <cmath>
#include <cstdint>
#include <limits>
template <class T> static inline T jl_max(T a, T b) {
  return (a != a) ? a : ((b != b) ? b : (a > b ? a : b));
}
template <class T> static inline T jl_min(T a, T b) {
  return (a != a) ? a : ((b != b) ? b : (a < b ? a : b));
}
// float to integer as XLA converts: NaN to 0, out of range to the nearest end.
template <class I, class F> static inline I jl_f2i(F x) {
  if (x != x) return I(0);
  if (x >= F(std::numeric_limits<I>::max())) return std::numeric_limits<I>::max();
  if (x <= F(std::numeric_limits<I>::min())) return std::numeric_limits<I>::min();
  return I(x);
}
template <class T> static inline T jl_sign(T x) {
  return (x != x) ? x : (x > T(0) ? T(1) : (x < T(0) ? T(-1) : x));
}
"""


def ctype(dtype) -> str:
    name = np.dtype(dtype).name
    if name not in _CTYPES:
        raise NotImplementedError(f"cgen: dtype {name} has no C++ type here")
    return _CTYPES[name]


def literal(value, dtype) -> str:
    """A C++ literal of this dtype, exact (hexadecimal for floats)."""
    dt = np.dtype(dtype)
    v = np.asarray(value).astype(dt)[()]
    if dt == np.bool_:
        return "true" if v else "false"
    if np.issubdtype(dt, np.integer):
        return f"(({ctype(dt)})({int(v)}LL))"
    t = ctype(dt)
    if np.isnan(v):
        return f"std::numeric_limits<{t}>::quiet_NaN()"
    if np.isinf(v):
        return f"({'-' if v < 0 else ''}std::numeric_limits<{t}>::infinity())"
    return f"({float(v).hex()}{'f' if dt == np.float32 else ''})"


class Sym(sc.Symbolic):
    """A named constant of a Program's body, of one dtype."""

    __slots__ = ("prog", "name", "dtype")

    def __init__(self, prog: "Program", name: str, dtype):
        self.prog, self.name, self.dtype = prog, name, np.dtype(dtype)

    def apply(self, prim, params, elems, in_dtypes, out_dtype):
        return self.prog.apply(prim, params, elems, in_dtypes, out_dtype)

    def astype(self, dtype):
        dtype = np.dtype(dtype)
        if dtype == self.dtype:
            return self
        return self.prog.let(_convert(self.name, self.dtype, dtype), dtype)


def _convert(x: str, src, dtype) -> str:
    src, dtype = np.dtype(src), np.dtype(dtype)
    if dtype == np.bool_:
        return f"({x} != 0)"
    if np.issubdtype(src, np.floating) and np.issubdtype(dtype, np.integer):
        return f"jl_f2i<{ctype(dtype)}>({x})"
    return f"(({ctype(dtype)})({x}))"


_INFIX = {"add": "+", "sub": "-", "mul": "*", "div": "/", "eq": "==", "ne": "!=", "lt": "<",
          "le": "<=", "gt": ">", "ge": ">=", "and": "&", "or": "|", "xor": "^"}
_CALL = {"exp": "std::exp", "exp2": "std::exp2", "log": "std::log", "log1p": "std::log1p",
         "expm1": "std::expm1", "tanh": "std::tanh", "sin": "std::sin", "cos": "std::cos",
         "tan": "std::tan", "sqrt": "std::sqrt", "cbrt": "std::cbrt", "floor": "std::floor",
         "ceil": "std::ceil", "is_finite": "std::isfinite", "erf": "std::erf",
         "atan2": "std::atan2", "pow": "std::pow", "nextafter": "std::nextafter",
         "max": "jl_max", "min": "jl_min", "sign": "jl_sign"}
_SAME = ("copy", "copy_p", "stop_gradient")


class Program:
    """A C++ function body written statement by statement."""

    def __init__(self):
        self.lines: list[str] = []
        self._stores: list[tuple[str, object, np.dtype]] = []
        self._n = 0

    def let(self, expr: str, dtype) -> Sym:
        """A new constant of the body holding expr."""
        name = f"t{self._n}"
        self._n += 1
        self.lines.append(f"const {ctype(dtype)} {name} = {expr};")
        return Sym(self, name, dtype)

    def load(self, expr: str, dtype) -> sc.Lazy:
        """An element read from expr (memory, an argument) where first used."""
        return sc.Lazy(lambda: self.let(expr, dtype))

    def loads(self, shape, expr, dtype) -> np.ndarray:
        """An object array of loads; expr(idx) is element idx's C++ expression."""
        return sc.elements(shape, lambda idx: self.load(expr(idx), dtype))

    def operand(self, e, dtype) -> str:
        e = sc.force(e)
        if sc.is_const(e):
            return literal(e, dtype)
        if e.prog is not self:
            raise ValueError("cgen: an element of another Program")
        return e.name if e.dtype == np.dtype(dtype) else _convert(e.name, e.dtype, dtype)

    def store(self, target: str, e, dtype) -> None:
        """`target = e;` written by `body()`, after every statement."""
        self._stores.append((target, e, np.dtype(dtype)))

    def body(self) -> str:
        """The statements, then the stores (their values computed first)."""
        values = [(t, self.operand(e, dt), dt) for t, e, dt in self._stores]
        lines = self.lines + [f"{t} = {v};" for t, v, _ in values]
        self._stores = []
        return "\n".join("  " + ln for ln in lines)

    # ----------------------------------------------------------------------

    def apply(self, prim, params, elems, in_dtypes, out_dtype) -> Sym:
        """One elementwise primitive (scalarize's `_bind` for Syms)."""
        name = prim.name
        out_dtype = np.dtype(out_dtype)
        if name in _SAME:
            return elems[0]
        if name == "reduce_precision":
            if _BITS.get(np.dtype(in_dtypes[0]).name) == (params["exponent_bits"],
                                                          params["mantissa_bits"]):
                return elems[0]
            self._unhandled(name, params)
        if name == "integer_pow":
            return self._integer_pow(elems[0], params["y"], out_dtype)
        ops = [self.operand(e, dt) for e, dt in zip(elems, in_dtypes)]
        kind = np.dtype(in_dtypes[-1])
        if name in _INFIX:
            expr = f"({ops[0]} {_INFIX[name]} {ops[1]})"
        elif name in _CALL:
            expr = f"{_CALL[name]}({', '.join(ops)})"
        elif name == "neg":
            expr = f"(-{ops[0]})"
        elif name == "not":
            expr = f"(!{ops[0]})" if kind == np.bool_ else f"(~{ops[0]})"
        elif name == "abs":
            expr = f"std::abs({ops[0]})"
        elif name == "square":
            expr = f"({ops[0]} * {ops[0]})"
        elif name == "rsqrt":
            expr = f"({literal(1, kind)} / std::sqrt({ops[0]}))"
        elif name == "logistic":
            one = literal(1, kind)
            expr = f"({one} / ({one} + std::exp(-{ops[0]})))"
        elif name == "round":
            method = int(getattr(params.get("rounding_method", 0), "value",
                                 params.get("rounding_method", 0)))
            expr = f"{'std::round' if method == 0 else 'std::nearbyint'}({ops[0]})"
        elif name == "rem":
            expr = (f"std::fmod({ops[0]}, {ops[1]})" if np.issubdtype(kind, np.floating)
                    else f"({ops[0]} % {ops[1]})")
        elif name == "clamp":  # clamp(lo, x, hi)
            expr = f"jl_min(jl_max({ops[1]}, {ops[0]}), {ops[2]})"
        elif name == "select_n":  # select_n(which, case0, case1, ...)
            which, cases = ops[0], ops[1:]
            if np.dtype(in_dtypes[0]) == np.bool_:
                expr = f"({which} ? {cases[1]} : {cases[0]})"
            else:
                expr = cases[-1]
                for i in range(len(cases) - 2, -1, -1):
                    expr = f"({which} == {i} ? {cases[i]} : {expr})"
        elif name == "convert_element_type":
            expr = _convert(ops[0], in_dtypes[0], out_dtype)
        else:
            self._unhandled(name, params)
        return self.let(expr, out_dtype)

    def _integer_pow(self, x, y: int, dtype):
        """x ** y by the multiplications JAX lowers integer_pow to."""
        recip, y = y < 0, abs(y)
        acc = None
        while y > 0:
            if y & 1:
                acc = x if acc is None else self.let(
                    f"({self.operand(acc, dtype)} * {self.operand(x, dtype)})", dtype)
            y >>= 1
            if y:
                x = self.let(f"({self.operand(x, dtype)} * {self.operand(x, dtype)})", dtype)
        if acc is None:
            return np.asarray(1, dtype)[()]
        if recip:
            return self.let(f"({literal(1, dtype)} / {self.operand(acc, dtype)})", dtype)
        return acc

    @staticmethod
    def _unhandled(name, params):
        raise NotImplementedError(
            f"cgen: primitive {name!r} has no C++ form here (params {dict(params)})")


# --------------------------------------------------------------------------
# Build
# --------------------------------------------------------------------------

# For this machine's CPU, contracting a * b + c to one rounding where it can, as XLA:CPU does
# (float32 sums then round as XLA's do).
FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC", "-march=native", "-ffp-contract=fast",
         "-fno-math-errno")


@functools.lru_cache(maxsize=None)
def host() -> str:
    """What a library built with -march=native depends on: the machine and its CPU's
    model and features (a cache directory may be shared by other machines)."""
    import platform

    info = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "flags", "Features", "CPU part")):
                    info.append(line.strip())
                if line.strip() == "":
                    break  # the first processor's entry
    except OSError:
        pass
    return "\n".join(info)


def compiler() -> str:
    """The C++ compiler: $CXX, else c++ or g++ on the PATH."""
    cxx = os.environ.get("CXX")
    if cxx:
        if not shutil.which(cxx):
            raise RuntimeError(f"jlearn.codegen.cgen: CXX={cxx!r} is not a program on the PATH")
        return cxx
    cxx = shutil.which("c++") or shutil.which("g++")
    if not cxx:
        raise RuntimeError("jlearn.codegen.cgen: no C++ compiler found (set CXX, or install g++)")
    return cxx


def cache_dir() -> str:
    """Where built libraries are kept: `jlearn-kernels/` in JAX's compilation
    cache directory if it has one, else in $XDG_CACHE_HOME (~/.cache)/jlearn."""
    import jax

    root = jax.config.jax_compilation_cache_dir
    if root:
        return os.path.join(os.path.expanduser(root), "jlearn-kernels")
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(xdg, "jlearn", "kernels")


@functools.lru_cache(maxsize=None)
def build(source: str) -> str:
    """The path of a shared library compiled from source (kept by its hash)."""
    import jax
    import jaxlib

    cxx = compiler()
    include = jax.ffi.include_dir()
    key = hashlib.sha256("\0".join((source, cxx, " ".join(FLAGS), jaxlib.__version__, host()))
                         .encode()).hexdigest()[:24]
    folder = cache_dir()
    path = os.path.join(folder, f"{key}.so")
    if _kept(path, key):
        return path
    os.makedirs(folder, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src = os.path.join(tmp, "kernel.cc")
        with open(src, "w") as f:
            f.write(source)
        out = os.path.join(tmp, "kernel.so")
        cmd = [cxx, *FLAGS, "-I", include, src, "-o", out]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"jlearn.codegen.cgen: compiling a kernel failed "
                               f"({shlex.join(cmd)}):\n{res.stderr[-4000:]}")
        with open(out, "rb") as fh:
            digest = hashlib.sha256(fh.read()).hexdigest()
        stamp = os.path.join(tmp, "kernel.sha256")
        with open(stamp, "w") as fh:
            fh.write(f"{key} {digest}\n")
        os.replace(out, path)  # atomic: a concurrent build leaves one whole file
        os.replace(stamp, _stamp(path))
    return path


def kept_libraries() -> list[str]:
    """The libraries kept in `cache_dir()` that are unchanged since built (`_kept`)."""
    folder = cache_dir()
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return []
    paths = [os.path.join(folder, n) for n in names if n.endswith(".so")]
    return [p for p in paths if _kept(p, os.path.basename(p)[:-len(".so")])]


def _stamp(path: str) -> str:
    """The file beside a kept library that records what it was built for."""
    return path[:-len(".so")] + ".sha256"


def _kept(path: str, key: str) -> bool:
    """Whether `path` is the library built for `key`, unchanged since: its stamp names
    `key` and the sha256 of its bytes (one hash of a file of some 100 kB, read once per
    process). A library that fails this is built again, never loaded."""
    try:
        with open(_stamp(path)) as fh:
            got_key, digest = fh.read().split()
        with open(path, "rb") as fh:
            return got_key == key and hashlib.sha256(fh.read()).hexdigest() == digest
    except (OSError, ValueError):
        return False
