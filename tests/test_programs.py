"""jlearn.runner.programs: executables kept on disk equal jax.jit's, load without tracing, and are
keyed by everything that determines them."""

import dataclasses
import os
import subprocess
import sys
import textwrap
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.runner import programs


@dataclasses.dataclass(frozen=True)
class Cfg:
    scale: float = 2.0
    n: int = 3


TRACES = []


def _solve(cfg, a, b):
    TRACES.append(cfg)
    x = jnp.linalg.solve(a + cfg.n * jnp.eye(a.shape[0], dtype=a.dtype), b)  # a LAPACK call
    return {"x": cfg.scale * x, "norm": jnp.sum(x * x)}


def _fresh():
    """_solve as a new function object (jax keeps traces per function object, across
    jits), module-level like the programs jlearn keeps."""
    return types.FunctionType(_solve.__code__, _solve.__globals__, "_solve")


def _args(dtype=np.float32):
    rng = np.random.default_rng(0)
    return rng.normal(size=(4, 4)).astype(dtype), rng.normal(size=(4,)).astype(dtype)


@pytest.fixture
def kept(tmp_path, monkeypatch):
    monkeypatch.setattr(programs, "directory", lambda: str(tmp_path))
    TRACES.clear()
    return tmp_path


def test_without_a_cache_directory_it_is_jax_jit(monkeypatch):
    monkeypatch.setattr(programs, "directory", lambda: None)
    TRACES.clear()
    f = programs.jit(_fresh(), static_argnums=0)
    a, b = _args()
    got = [f(Cfg(), a, b), f(Cfg(), a, b)]
    want = jax.jit(_fresh(), static_argnums=0)(Cfg(), a, b)
    assert len(TRACES) == 2  # one trace of ours, one of the reference jit
    for g in got:
        np.testing.assert_array_equal(g["x"], want["x"])


def test_a_kept_program_loads_without_tracing_and_equals_jit(kept):
    f = programs.jit(_fresh(), static_argnums=0)
    a, b = _args()
    first = f(Cfg(), a, b)
    assert len(TRACES) == 1 and len(os.listdir(kept)) == 1
    f.clear_cache()  # as a new process: nothing in memory, the file on disk
    again = f(Cfg(), a, b)
    assert len(TRACES) == 1, "loading a kept program traced it"
    want = jax.jit(_fresh(), static_argnums=0)(Cfg(), a, b)
    for got in (first, again):
        assert set(got) == {"x", "norm"}
        np.testing.assert_array_equal(got["x"], want["x"])
        np.testing.assert_array_equal(got["norm"], want["norm"])


def test_the_key_follows_static_config_shape_and_dtype(kept):
    f = programs.jit(_fresh(), static_argnums=0)
    a, b = _args()
    f(Cfg(), a, b)
    f(Cfg(scale=3.0), a, b)  # another static config
    f(Cfg(), a[:3, :3], b[:3])  # another shape
    with jax.enable_x64(True):
        a64, b64 = _args(np.float64)
        out = f(Cfg(), a64, b64)  # another dtype (and x64 flag)
        assert out["x"].dtype == jnp.float64
    assert len(os.listdir(kept)) == 4 and len(TRACES) == 4
    f(Cfg(scale=3.0), a, b)
    assert len(TRACES) == 4  # the same call again: in memory


def test_a_closure_stays_with_jax_jit(kept):
    scale = 5.0
    f = programs.jit(lambda cfg, a, b: scale * _solve(cfg, a, b)["x"], static_argnums=0)
    f(Cfg(), *_args())
    assert os.listdir(kept) == []


def test_a_torn_file_is_compiled_again(kept):
    f = programs.jit(_fresh(), static_argnums=0)
    a, b = _args()
    want = f(Cfg(), a, b)
    (path,) = [os.path.join(kept, p) for p in os.listdir(kept)]
    with open(path, "wb") as fh:
        fh.write(b"not a program")
    f.clear_cache()
    got = f(Cfg(), a, b)
    np.testing.assert_array_equal(got["x"], want["x"])
    f.clear_cache()
    TRACES.clear()
    f(Cfg(), a, b)  # the replaced file loads
    assert TRACES == []


SCRIPT = textwrap.dedent("""
    import sys, jax, numpy as np
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import tests.test_programs as t
    from jlearn.runner import programs
    f = programs.jit(t._solve, static_argnums=0) if sys.argv[2] == "kept" else \\
        jax.jit(t._solve, static_argnums=0)
    out = f(t.Cfg(), *t._args())
    print("traces", len(t.TRACES), "x", *np.asarray(out["x"]).tolist())
""")


def test_a_new_process_loads_the_program_with_its_lapack_kernels(tmp_path):
    """Across processes: one fills JAX's own cache with the program, the next keeps its own
    copy (compiled afresh), the last loads it, traces nothing and runs its LAPACK call. On
    the CPU backend (programs are kept there only), also on a machine with an accelerator."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")

    def run(mode):
        r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), mode], cwd=root,
                           env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        return [ln for ln in r.stdout.splitlines() if ln.startswith("traces")][0].split()

    plain = run("jit")
    made = run("kept")
    loaded = run("kept")
    assert plain[1] == made[1] == "1" and loaded[1] == "0"
    assert plain[3:] == made[3:] == loaded[3:]
    assert len(os.listdir(tmp_path / programs.SUBDIR)) == 1


def test_a_changed_or_swapped_program_file_is_compiled_again(kept):
    """A kept file holds its full key and its payload's sha256: another key's file copied
    over it, or one flipped bit, is compiled again (never loaded) and gives jit's numbers."""
    f = programs.jit(_fresh(), static_argnums=0)
    a, b = _args()
    f(Cfg(), a, b)
    f(Cfg(scale=3.0), a, b)
    want = jax.jit(_fresh(), static_argnums=0)(Cfg(scale=3.0), a, b)
    paths = sorted(os.path.join(kept, p) for p in os.listdir(kept))
    assert len(paths) == 2
    files = {p: open(p, "rb").read() for p in paths}
    for src, dst in ((paths[0], paths[1]), (paths[1], paths[0])):
        open(dst, "wb").write(files[src])  # the other key's program under this key's name
    f.clear_cache()
    TRACES.clear()
    got = f(Cfg(scale=3.0), a, b)
    assert len(TRACES) == 1  # compiled again, not loaded
    np.testing.assert_array_equal(got["x"], want["x"])

    for p in paths:  # one bit of each payload flipped
        data = bytearray(open(p, "rb").read())
        data[-100] ^= 0x01
        open(p, "wb").write(bytes(data))
    f.clear_cache()
    TRACES.clear()
    got = f(Cfg(scale=3.0), a, b)
    assert len(TRACES) == 1
    np.testing.assert_array_equal(got["x"], want["x"])
    f.clear_cache()
    TRACES.clear()
    f(Cfg(scale=3.0), a, b)  # the file written again loads
    assert TRACES == []


@pytest.mark.slow  # three reaching jobs (about a minute each on 2 busy cores)
def test_a_program_kept_where_jax_cache_holds_it_loads_in_a_new_process(tmp_path):
    """A job's programs compiled while JAX's own cache holds them (their kept files gone)
    are compiled afresh all the same: the next process loads and runs them (it failed
    with 'Function convert_broadcast_fusion not found' where the cache was read)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cache = tmp_path / "cache"
    args = [sys.executable, "-m", "jlearn", "hydra.mode=RUN", "method=naive", "resume=false",
            "experiment.n_per_cluster=2", "experiment.runs=2", "report.enabled=false",
            "progress=false", f"jax.cache_dir={cache}", f"out={tmp_path / 'out'}"]
    for i in range(3):
        r = subprocess.run(args, capture_output=True, text=True, timeout=900, cwd=root,
                           env=dict(os.environ, JAX_PLATFORMS="cpu"))
        assert r.returncode == 0, (i, r.stderr[-3000:])
        if i == 0:
            import shutil

            shutil.rmtree(cache / programs.SUBDIR)
