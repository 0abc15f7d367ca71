"""Compiled programs kept on disk and found again without tracing.

JAX's persistent compilation cache keys a program by its lowered module, so a process that
finds a program there has still traced and lowered it, which for the reaching protocol's
batched programs costs seconds per program and job. `jit` here keys a program by what
determines it instead: the function, its static arguments (frozen config dataclasses, whose
repr is their value), the abstract values of the other arguments, the jlearn source that
can compute a number (jlearn.source: the code identity results use too, so that editing a
report keeps every program), JAX's version and trace-affecting flags, XLA_FLAGS and the
backend. The executable is serialized (jax.experimental.serialize_executable) under JAX's
cache directory, in `jlearn-programs/`, and loaded by a later process without tracing. It is
jax.jit on accelerators (`directory`), while JAX has no cache directory, for arguments
spread over several devices, for a closure (whose name does not say its values), and on a
JAX whose private APIs it needs are not known (jlearn.runner.jax_private).

A program kept here is compiled afresh rather than read from JAX's cache (jlearn.runner.jax_private
says why). A file holds its full key and the sha256 of its payload, checked before the
payload is read: a file that fails (changed bytes, another key's file copied over it) or
does not load (another jaxlib) is compiled again and replaced; a program that cannot be
serialized runs through jax.jit.
"""

from __future__ import annotations

import enum
import functools
import hashlib
import os
import pickle
import threading
from collections.abc import Callable, Sequence

import jax
import jaxlib

from jlearn.runner import jax_private

from jlearn import source

SUBDIR = "jlearn-programs"


@functools.cache
def source_hash() -> str:
    """The code identity of every module that can compute a number (jlearn.source.digest:
    the one results share), read once per process."""
    return source.digest()


def directory() -> str | None:
    """Where programs are kept: `jlearn-programs/` in JAX's compilation cache directory;
    None (programs not kept) while JAX has none, and on accelerators, where a loaded
    executable's behaviour has not been checked (the XLA:CPU one has: tests/test_programs)."""
    root = jax.config.jax_compilation_cache_dir
    if not root or jax.default_backend() != "cpu":
        return None
    return os.path.join(os.path.expanduser(root), SUBDIR)


def _trace_flags() -> tuple | None:
    """The values of JAX's flags that enter jit's own cache key (x64, matmul precision,
    ...), less objects without a stable value; None where this JAX does not say them
    (jlearn.runner.jax_private), and then no program is kept."""
    ctx = jax_private.trace_context()
    if ctx is None:
        return None
    keep = (type(None), bool, int, float, str, enum.Enum)
    return tuple(v if isinstance(v, keep) else type(v).__name__ for v in ctx)


@functools.cache
def _kernels() -> None:
    """jlearn's own FFI kernels (the C++ LWPR kernels built so far) registered, as a trace
    that calls one registers it, so that a kept program calling them loads."""
    if jax.default_backend() == "cpu":
        from jlearn.learners.lwpr import fused_cpu

        fused_cpu.register_built()


def _on_default_device(leaf) -> bool:
    sharding = getattr(leaf, "sharding", None)
    if sharding is None:
        return True
    devs = sharding.device_set
    return len(devs) == 1 and next(iter(devs)) == jax.devices()[0]


_MAGIC = b"jlearn-program 1\n"


def _pack(key: str, blob: bytes) -> bytes:
    """A kept file: magic line, the full key, the payload's sha256, the payload."""
    return _MAGIC + f"{key}\n{hashlib.sha256(blob).hexdigest()}\n".encode() + blob


def _unpack(data: bytes, key: str) -> bytes | None:
    """The payload of a kept file made for `key` whose bytes are unchanged, else None."""
    if not data.startswith(_MAGIC):
        return None
    parts = data[len(_MAGIC):].split(b"\n", 2)
    if len(parts) != 3 or parts[0].decode(errors="replace") != key:
        return None
    blob = parts[2]
    return blob if hashlib.sha256(blob).hexdigest().encode() == parts[1] else None


class _Program:
    """A jitted function whose executables are also kept on disk (module docstring)."""

    def __init__(self, fun: Callable, static_argnums: Sequence[int]):
        self.fun = fun
        self.static = tuple(sorted(static_argnums))
        self.jitted = jax.jit(fun, static_argnums=self.static)
        self.loaded: dict[str, Callable] = {}
        self.plain: set[str] = set()  # keys whose program could not be serialized
        self.lock = threading.Lock()
        # the key names the function by module and name: a closure or a local function
        # would share its name with others of other values, so it stays with jax.jit
        self.keepable = (getattr(fun, "__closure__", None) is None
                         and "<" not in getattr(fun, "__qualname__", "<"))
        functools.update_wrapper(self, fun)

    def __call__(self, *args):
        root = directory()
        dynamic = [a for i, a in enumerate(args) if i not in self.static]
        leaves, tree = jax.tree.flatten(dynamic)
        if (root is None or not self.keepable or not jax_private.initialize_lapack()
                or _trace_flags() is None
                or not all(map(_on_default_device, leaves))):
            return self.jitted(*args)
        key = self.key(args, leaves, tree)
        exe = self.loaded.get(key)
        if exe is None:
            if key in self.plain:
                return self.jitted(*args)
            with self.lock:
                exe = self.loaded.get(key) or self._load_or_compile(root, key, args)
        if exe is None:
            return self.jitted(*args)
        return exe(*dynamic)

    def key(self, args, leaves, tree) -> str:
        """What determines the executable of this call (module docstring), hashed."""
        statics = [(i, type(args[i]).__qualname__, repr(args[i])) for i in self.static
                   if i < len(args)]
        avals = [(str(jax.typeof(x)), type(x).__name__) for x in leaves]
        dev = jax.devices()[0]
        parts = (self.fun.__module__, self.fun.__qualname__, statics, str(tree), avals,
                 source_hash(), jax.__version__, jaxlib.__version__, dev.platform, dev.device_kind, dev.client.platform_version,
                 os.environ.get("XLA_FLAGS", ""), _trace_flags())
        return hashlib.sha256(repr(parts).encode()).hexdigest()

    def _load_or_compile(self, root: str, key: str, args):
        from jax.experimental import serialize_executable

        path = os.path.join(root, f"{self.fun.__qualname__.strip('_')}-{key[:32]}.pkl")
        exe = None
        if os.path.isfile(path):
            try:
                with open(path, "rb") as fh:
                    blob = _unpack(fh.read(), key)
                if blob is not None:
                    payload, in_tree, out_tree = pickle.loads(blob)
                    _kernels()
                    exe = serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
            except Exception:  # another jaxlib: compile it again
                exe = None
        if exe is None:
            fresh = jax_private.fresh_compilation()
            if fresh is None:  # another JAX: no way to compile afresh
                self.plain.add(key)
                return None
            with fresh:
                exe = self.jitted.lower(*args).compile()
            try:
                blob = pickle.dumps(serialize_executable.serialize(exe))
            except Exception:  # not serializable (a closed-over constant, a callback)
                self.plain.add(key)
                return None
            os.makedirs(root, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
            with open(tmp, "wb") as fh:
                fh.write(_pack(key, blob))
            os.replace(tmp, path)
        self.loaded[key] = exe
        return exe

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def clear_cache(self):
        """Forget the programs of this process (the files stay) and jit's own cache."""
        self.loaded.clear()
        self.plain.clear()
        self.jitted.clear_cache()


def jit(fun: Callable | None = None, *, static_argnums: Sequence[int] = ()):
    """jax.jit(fun, static_argnums=...) whose executables are kept on disk while JAX has a
    compilation cache directory (module docstring). Usable as a decorator."""
    if fun is None:
        return functools.partial(jit, static_argnums=static_argnums)
    if isinstance(static_argnums, int):
        static_argnums = (static_argnums,)
    return _Program(fun, static_argnums)
