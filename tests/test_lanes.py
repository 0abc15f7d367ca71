"""jlearn.lanes: lockstep and per-lane loops against a plain Python loop per lane."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn import lanes



def _step(s):
    """One step of a toy run: count up to its own stop; x accumulates a lane-dependent sum.
    A finished lane stays as it is (the contract of a step that lockstep may apply)."""
    n, stop, x = s
    go = n < stop
    return (jnp.where(go, n + 1, n), stop,
            jnp.where(go, x + jnp.sin(n.astype(x.dtype)) * stop, x))


def _running(s):
    return s[0] < s[1]


def _state():
    stop = jnp.asarray([[3, 0, 7], [1, 5, 2]], jnp.int32)  # (S, R) = (2, 3)
    return jnp.zeros_like(stop), stop, jnp.zeros(stop.shape, jnp.float32)


def _python(k, s):
    n, stop, x = (np.asarray(a).copy() for a in s)
    for idx in np.ndindex(stop.shape):
        lane = (jnp.asarray(n[idx]), jnp.asarray(stop[idx]), jnp.asarray(x[idx]))
        for _ in range(k):
            if not bool(_running(lane)):
                break
            lane = _step(lane)
        n[idx], x[idx] = int(lane[0]), float(lane[2])
    return n, stop, x


@pytest.mark.parametrize("k", [2, 100])
def test_loop_and_lockstep_equal_a_python_loop_per_lane(k):
    s = _state()
    want = _python(k, s)
    got_loop = jax.jit(lambda s: lanes.loop(_step, _running, k, s))(s)
    vstep = jax.vmap(jax.vmap(_step))
    got_lock = jax.jit(lambda s: lanes.lockstep(vstep, jax.vmap(jax.vmap(_running)), k, s))(s)
    for got in (got_loop, got_lock):
        np.testing.assert_array_equal(got[0], want[0])  # each lane stopped at its own count
        np.testing.assert_allclose(got[2], want[2], rtol=1e-6)


def test_resolve():
    assert lanes.resolve("vmap", True) == "vmap"
    assert lanes.resolve("loop", False) == "loop"
    cpu = jax.default_backend() == "cpu"
    assert lanes.resolve("auto", True) == ("loop" if cpu else "vmap")
    assert lanes.resolve("auto", False) == "vmap"  # lm: lanes finish together
    assert lanes.resolve("auto", True, n_devices=2) == "vmap"  # sharded lanes stay vmapped
    with pytest.raises(ValueError, match="lanes='fast'"):
        lanes.resolve("fast", True)
