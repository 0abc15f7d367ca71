"""How a batch of independent runs advances: in lockstep, or one loop per lane.

A batch of runs (jlearn.runner.run_batch) is a pytree with leading (S, R) axes, one lane
per (noise level, seed), advanced by a protocol's one-run step (init / step / done / result;
jlearn.protocols.reach.Reach):

- "vmap": the lanes step together (jax.vmap); the loop runs while any lane has work, so
  every lane pays for every iteration of the slowest, and a branch one lane takes (the
  next target's setup) is computed for all. On a GPU the lanes run in parallel and this
  costs little.
- "loop": each lane runs its own while loop (jax.lax.map over the lanes): a finished lane
  costs nothing more and a branch is paid only where it is taken. On a CPU the learning
  methods ran up to 3x faster so (results/bench/reach_sweep_cpu.md,
  results/bench/reach_pose_sweep_cpu.md); lm, with no learner and lanes that finish
  together, ran several times faster vmapped.
- "auto": "loop" on a CPU backend with a single device for methods that learn, else "vmap".

Either way a lane's numbers are those of one run (`runner.run`), up to the rounding of
differently compiled programs; over many movements that rounding can tip a decision, so
the two modes' runs agree in distribution rather than bit for bit. In lockstep, a step is
the protocol's `move` for every lane, then its `start` (the next target's setup) only where
`starting` holds for some lane.

`drive` is the host side of a batch: compiled chunks of movements until every lane is done,
progress between them. Looped lanes on a CPU split into one group per core, each group
driven from a host thread of its own (XLA runs the executions side by side; one thread's
dispatches would run one after the other): a lane's numbers do not depend on its group.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

LANES = ("auto", "vmap", "loop")


def check(lanes) -> str:
    """lanes, validated (a clear error before anything compiles)."""
    if not isinstance(lanes, str) or lanes not in LANES:
        raise ValueError(f"lanes={lanes!r}: expected one of {LANES}")
    return lanes


def resolve(lanes: str, learns: bool, n_devices: int = 1) -> str:
    """The mode "auto" stands for here (module docstring); "vmap" and "loop" as given."""
    check(lanes)
    if lanes != "auto":
        return lanes
    return "loop" if learns and n_devices == 1 and jax.default_backend() == "cpu" else "vmap"


def host_parts(mode: str, n_runs: int, n_devices: int = 1) -> int:
    """How many groups of runs `drive` advances side by side, each from a host thread: one
    per core (at most n_runs) for looped lanes on a single CPU device, else 1 (lanes in
    lockstep, or an accelerator, run as one program)."""
    if mode != "loop" or n_devices != 1 or jax.default_backend() != "cpu":
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(int(n_runs), cores or 1))


def drive(init: Callable, advance: Callable, result: Callable, keys, sigmas, n_targets: int,
          chunk: int, progress: Callable[[int, int], None] | None = None, parts: int = 1,
          scope: Callable = contextlib.nullcontext):
    """The runs of (sigma, key) for every sigma and key, as NumPy arrays of leading axes (S, R).

    init(keys, sigmas) -> s; advance(k, s) -> (s, targets done by the slowest lane), up to k
    movements (k traced); result(s, keys) -> a (named) tuple of per-lane arrays, of whose
    type the return is. The host calls
    advance in chunks of `chunk` movements until every lane is done, and progress(done,
    n_targets) between chunks when the slowest lane has moved on, and once at the end.
    parts > 1: the keys split into that many equal groups (the last key repeated to pad),
    each advanced from its own thread; `scope()` (the run's precision context, which is
    per thread) is entered in each. The first chunk of the first group is compiled before
    the threads start (a chunk of 0 movements), so the program is traced once.
    """
    R = keys.shape[0]
    parts = max(1, min(int(parts), R))
    size = -(-R // parts)
    if size * parts > R:
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], size * parts - R, axis=0)], axis=0)
    groups = [keys[i * size:(i + 1) * size] for i in range(parts)] if parts > 1 else [keys]
    k = jnp.asarray(chunk, jnp.int32)
    done = [-1] * len(groups)
    shown = [-1]
    lock = threading.Lock()

    def report(i, t):
        with lock:
            done[i] = t
            low = min(done)
            if progress is not None and low != shown[0] and low < n_targets:
                progress(low, n_targets)
                shown[0] = low

    def run(i, s):
        with scope():
            while True:
                s, t = advance(k, s)
                t = int(t)
                report(i, t)
                if t >= n_targets:
                    return jax.device_get(result(s, groups[i]))

    with scope():
        states = [init(g, sigmas) for g in groups]
        if len(groups) > 1:
            states[0], _ = advance(jnp.asarray(0, jnp.int32), states[0])
    if len(groups) == 1:
        outs = [run(0, states[0])]
    else:
        with ThreadPoolExecutor(len(groups)) as pool:
            outs = list(pool.map(run, range(len(groups)), states))
    if progress is not None:
        progress(n_targets, n_targets)
    cols = [np.concatenate([np.asarray(o[j]) for o in outs], axis=1)[:, :R]
            for j in range(len(outs[0]))]
    return type(outs[0])._make(cols) if hasattr(outs[0], "_make") else tuple(cols)


def over(f: Callable) -> Callable:
    """f of one run -> f of (S, R) lanes (vmap over noise levels of vmap over seeds)."""
    return jax.vmap(jax.vmap(f))


def advance(protocol, mode: str, k, s):
    """Up to k steps of every lane of s in `mode` ("loop" or "vmap") while the protocol's
    `done` does not hold for it."""

    def running(st):
        return ~protocol.done(st)

    if mode == "loop":
        return loop(protocol.step, running, k, s)

    def step_lanes(st):
        st = over(protocol.move)(st)
        return jax.lax.cond(jnp.any(over(protocol.starting)(st)), over(protocol.start),
                            lambda st: st, st)

    return lockstep(step_lanes, running, k, s)


def loop(step: Callable[[Any], Any], running: Callable[[Any], jax.Array], k, s):
    """Up to k applications of the one-run `step` to each lane of s (leading (S, R) axes)
    while running(lane) holds, each lane in its own while loop."""
    S, R = jax.tree.leaves(s)[0].shape[:2]
    flat = jax.tree.map(lambda a: a.reshape((S * R,) + a.shape[2:]), s)

    def one(lane):
        def body(c):
            i, st = c
            return i + 1, step(st)

        _, lane = jax.lax.while_loop(lambda c: (c[0] < k) & running(c[1]), body,
                                     (jnp.asarray(0, jnp.int32), lane))
        return lane

    out = jax.lax.map(one, flat)
    return jax.tree.map(lambda a: a.reshape((S, R) + a.shape[1:]), out)


def lockstep(step_lanes: Callable[[Any], Any], running: Callable[[Any], jax.Array], k, s):
    """Up to k applications of the batched `step_lanes` to s while running(s) holds for
    some lane (running maps the batch to a per-lane bool array). Every lane is stepped:
    the step must leave a finished lane's results as they are."""

    def body(c):
        i, st = c
        return i + 1, step_lanes(st)

    _, s = jax.lax.while_loop(lambda c: (c[0] < k) & jnp.any(running(c[1])), body,
                              (jnp.asarray(0, jnp.int32), s))
    return s
