"""jlearn.runner.jax_private: what each JAX private API gives on a supported version, and that a
JAX it does not know makes jlearn.runner.programs fall back to plain jax.jit (nothing kept, the
same numbers) rather than key or load programs wrongly."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn.runner import jax_private, programs


def test_version_parse():
    assert jax_private.version("0.10.2") == (0, 10)
    assert jax_private.version("0.11.0rc1") == (0, 11)
    assert jax_private.supported("0.11.2") and jax_private.supported("0.10.0")
    assert not jax_private.supported("0.12.0") and not jax_private.supported("0.4.35")


@pytest.mark.skipif(not jax_private.supported(), reason=f"jax {jax.__version__} is not supported")
def test_each_private_api_works_on_this_supported_jax():
    """On 0.10 and 0.11 (the versions SUPPORTED names) all three work: the trace context
    says the x64 flag (a kept program of the other flag has another key), LAPACK is set up,
    and compiling afresh is a context manager."""
    assert jax_private.status() == {"trace_context": True, "initialize_lapack": True,
                                    "fresh_compilation": True}
    with jax.enable_x64(False):
        off = jax_private.trace_context()
    with jax.enable_x64(True):
        on = jax_private.trace_context()
    assert isinstance(off, tuple) and off != on
    with jax_private.fresh_compilation():
        assert float(jax.jit(lambda x: x + 1)(1.0)) == 2.0


def _solve(a, b):
    return jnp.linalg.solve(a + 3 * jnp.eye(a.shape[0], dtype=a.dtype), b)


def test_an_unknown_jax_runs_programs_through_jax_jit(tmp_path, monkeypatch):
    """Under a JAX version jax_private does not know, every private API reports itself
    missing and programs.jit keeps nothing on disk, with jax.jit's numbers."""
    monkeypatch.setattr(jax, "__version__", "0.99.0")
    jax_private.initialize_lapack.cache_clear()
    try:
        assert jax_private.status() == {"trace_context": False, "initialize_lapack":
                                        jax.default_backend() != "cpu", "fresh_compilation": False}
        monkeypatch.setattr(programs, "directory", lambda: str(tmp_path))
        f = programs.jit(_solve)
        rng = np.random.default_rng(0)
        a, b = rng.normal(size=(4, 4)).astype(np.float32), rng.normal(size=(4,)).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(f(a, b)), np.asarray(jax.jit(_solve)(a, b)))
        assert list(tmp_path.iterdir()) == []
    finally:
        jax_private.initialize_lapack.cache_clear()
