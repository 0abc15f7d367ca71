"""jlearn.runner.lanes: lockstep and per-lane loops against a plain Python loop per lane."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jlearn import runner
from jlearn.learners import lwpr
from jlearn.runner import lanes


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


class _Run(NamedTuple):
    """A toy run for `lanes.advance`: n movements of its own stop; every third is a
    target's end (go), whose start counts up `phase`."""

    n: jax.Array
    stop: jax.Array
    phase: jax.Array
    go: jax.Array


class _Toy:
    """A protocol of _Run: move / starting / start / step / done, counting its starts."""

    def __init__(self):
        self.starts = 0

    def move(self, s):
        go = (s.n < s.stop) & ((s.n + 1) % 3 == 0)
        return s._replace(n=jnp.where(s.n < s.stop, s.n + 1, s.n), go=go)

    def starting(self, s):
        return s.go

    def start(self, s):
        self.starts += 1  # traced once per program
        return s._replace(phase=jnp.where(s.go, s.phase + 1, s.phase))

    def step(self, s):
        s = self.move(s)
        return jax.lax.cond(self.starting(s), self.start, lambda s: s, s)

    def done(self, s):
        return s.n >= s.stop


@pytest.mark.parametrize("mode", ["loop", "vmap"])
def test_advance_runs_each_lane_and_starts_only_where_a_target_ended(mode):
    stop = jnp.asarray([[3, 0, 7], [1, 5, 9]], jnp.int32)
    z = jnp.zeros_like(stop)
    s = _Run(z, stop, z, jnp.zeros(stop.shape, bool))
    toy = _Toy()
    out = jax.jit(lambda s: lanes.advance(toy, mode, 100, s))(s)
    np.testing.assert_array_equal(out.n, stop)  # each lane moved to its own stop
    np.testing.assert_array_equal(out.phase, stop // 3)  # one start per third movement
    assert toy.starts == 1


def test_execution_per_mode():
    assert runner.execution("loop") == lwpr.Execution(learn_chunk=8, chunk_buckets=1, fused=True)
    assert runner.execution("vmap") == lwpr.Execution(learn_chunk=0, fused=True)
    assert runner.execution("loop", fused=False) == lwpr.Execution(learn_chunk=8, chunk_buckets=1)
    assert runner.execution("vmap", fused=False) == lwpr.Execution(learn_chunk=0)
    with pytest.raises(ValueError, match="mode='auto'"):
        runner.execution("auto")
    with pytest.raises(ValueError, match="fused='yes'"):
        runner.execution("loop", fused="yes")


def test_drive_splits_runs_into_host_threads_with_equal_results():
    """drive over 1, 2 or 3 groups of 5 runs (padded to 6) gives the same arrays,
    reports progress that only grows and ends at the total, and traces each program
    once however many threads use it."""
    T = 7
    traced = {"init": 0, "advance": 0}

    @jax.jit
    def init(keys, sigmas):
        traced["init"] += 1
        n = jnp.zeros((sigmas.shape[0], keys.shape[0]), jnp.int32)
        return n, keys[None, :] * sigmas[:, None]

    @jax.jit
    def advance(k, s):
        traced["advance"] += 1

        def body(c):
            i, (n, x) = c
            go = n < T - (x > 1.0)  # lanes of large x stop one target early...
            return i + 1, (jnp.where(go, n + 1, n), jnp.where(go, x + jnp.sin(x), x))

        _, (n, x) = jax.lax.while_loop(lambda c: c[0] < k, body, (0, s))
        return (jnp.where(n == T - 1, T, n), x), jnp.min(n)  # ...then finish

    keys = jnp.asarray([0.1, 0.4, 0.9, 1.3, 0.7], jnp.float32)
    sigmas = jnp.asarray([1.0, 2.0], jnp.float32)
    outs = []
    for parts in (1, 2, 3):
        traced.update(init=0, advance=0)
        seen = []
        out = lanes.drive(init, advance, lambda s, ks: s, keys, sigmas, T, 2,
                          lambda d, t: seen.append((d, t)), parts=parts)
        assert [a.shape for a in out] == [(2, 5), (2, 5)]
        assert seen[-1] == (T, T) and [d for d, _ in seen] == sorted(d for d, _ in seen)
        assert traced == {"init": 1, "advance": 1}, (parts, traced)  # a new group shape each
        outs.append(out)
    for out in outs[1:]:
        for a, b in zip(out, outs[0]):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(outs[0][0], np.full((2, 5), T))


def test_host_parts():
    cpu = jax.default_backend() == "cpu"
    assert lanes.host_parts("vmap", 30) == 1
    assert lanes.host_parts("loop", 30, n_devices=2) == 1
    assert lanes.host_parts("loop", 1) == 1
    assert (lanes.host_parts("loop", 30) >= 1) and (not cpu or lanes.host_parts("loop", 30) <= 30)
