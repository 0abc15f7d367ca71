"""JAX's private APIs that jlearn relies on, in one place, per supported JAX version.

jlearn.runner.programs keeps compiled executables on disk and loads them untraced; for that it
needs three things JAX has no public API for: the values of the flags that enter jit's own
cache key (so that a kept program is never loaded under other flags), the set-up of the
LAPACK custom calls that a loaded CPU executable calls (JAX does it when it lowers a
linear-algebra op, which a loaded program never does), and a way to compile afresh rather
than from JAX's persistent cache (an XLA:CPU executable read from that cache serializes
without the code of some of its kernels).

Each function returns None (or False) where this JAX is not one of SUPPORTED or its
private API has moved; jlearn.runner.programs then runs the program through plain jax.jit,
keeping and loading nothing: a JAX whose internals changed costs speed, never a wrong
result. `status()` says which of the three work here.
"""

from __future__ import annotations

import contextlib
import functools
import threading

import jax

SUPPORTED = ((0, 10), (0, 11))  # (major, minor) versions whose private APIs below were checked


def version(v: str | None = None) -> tuple[int, int]:
    """(major, minor) of JAX (or of the version string v)."""
    parts = (v or jax.__version__).split(".")
    return int(parts[0]), int("".join(c for c in parts[1] if c.isdigit()) or 0)


def supported(v: str | None = None) -> bool:
    return version(v) in SUPPORTED


def trace_context() -> tuple | None:
    """The values of the flags in jit's cache key (x64, matmul precision, ...), from
    jax._src.config.trace_context; None where unsupported."""
    if not supported():
        return None
    try:
        from jax._src import config as jax_config

        ctx = jax_config.trace_context()
    except (ImportError, AttributeError):
        return None
    return ctx if isinstance(ctx, tuple) else None


@functools.cache
def initialize_lapack() -> bool:
    """Set up the LAPACK custom-call handlers of the CPU (jax._src.lax.linalg); whether it
    was done (True on other backends, which need none)."""
    if jax.default_backend() != "cpu":
        return True
    if not supported():
        return False
    try:
        from jax._src.lax import linalg

        linalg.initialize_lapack()
    except (ImportError, AttributeError):
        return False
    return True


_FRESH = threading.Lock()


@contextlib.contextmanager
def _fresh(jax_config, cache):
    with _FRESH, jax_config.enable_compilation_cache(False):
        cache.reset_cache()
        try:
            yield
        finally:
            cache.reset_cache()


def fresh_compilation():
    """A context in which JAX compiles afresh, not from its persistent cache
    (jax._src.config.enable_compilation_cache(False), and jax._src.compilation_cache's
    once-per-process decision whether to use the cache, memoized, taken again inside and
    after: with the flag alone, a process that had compiled anything before still read
    from it); None where unsupported."""
    if not supported():
        return None
    try:
        from jax._src import compilation_cache
        from jax._src import config as jax_config
    except ImportError:
        return None
    if not (callable(getattr(compilation_cache, "reset_cache", None))
            and callable(getattr(jax_config, "enable_compilation_cache", None))):
        return None
    return _fresh(jax_config, compilation_cache)


def status() -> dict:
    """{name: works} of the three private APIs on this JAX."""
    return {"trace_context": trace_context() is not None, "initialize_lapack": initialize_lapack(),
            "fresh_compilation": fresh_compilation() is not None}
