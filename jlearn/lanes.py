"""How a batch of independent runs advances: in lockstep, or one loop per lane.

A batch of runs (reach.run_batch, reach_pose.run_batch) is a pytree with leading (S, R)
axes, one lane per (noise level, seed), advanced by a one-run step `step(s) -> s`:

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

Either way a lane's numbers are those of one run (`reach.run`), up to the rounding of
differently compiled programs; over many movements that rounding can tip a decision, so
the two modes' runs agree in distribution rather than bit for bit.

The mode also picks how an LWPR learner's update executes (`execution`; results do not
depend on it beyond rounding): a run in its own loop (`loop`, and a single `run`) gathers
the RFs that take part in a sample, 8 slots a round, since a handful do; lanes in lockstep
compute every slot, which keeps the lanes' work the same shape.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jlearn import lwpr

LANES = ("auto", "vmap", "loop")

# LWPR engine execution per mode (module docstring). Looped, the gathered update halved the
# run time of the learning pose batches and cut the planar sweep's by a third, for a few
# seconds more compilation (results/bench/reach_sweep_cpu.md, reach_pose_sweep_cpu.md).
_EXECUTION = {"loop": lwpr.Execution(learn_chunk=8, chunk_buckets=1),
              "vmap": lwpr.Execution(learn_chunk=0)}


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


def execution(mode: str) -> lwpr.Execution:
    """The LWPR execution of a run advanced in `mode` ("loop" or "vmap")."""
    if mode not in _EXECUTION:
        raise ValueError(f"mode={mode!r}: expected 'loop' or 'vmap' (resolve 'auto' first)")
    return _EXECUTION[mode]


def over(f: Callable) -> Callable:
    """f of one run -> f of (S, R) lanes (vmap over noise levels of vmap over seeds)."""
    return jax.vmap(jax.vmap(f))


def move_then_start(move: Callable, start: Callable, s):
    """move(s), then start(...) only where some lane finished a target, so that the next
    target's setup (with the integrated method's ascent) is skipped in the other
    movements. move(s) -> (s, go, q, x); start(s, go, q, x) -> (phase, q0, lms), which
    replace the state's fields. For one run, or for lanes (move and start over lanes)."""
    s, go, q, x = move(s)
    phase, q0, lms = jax.lax.cond(jnp.any(go), lambda: start(s, go, q, x),
                                  lambda: (s.phase, s.q0, s.lms))
    return s._replace(phase=phase, q0=q0, lms=lms)


def advance(parts: Callable[[lwpr.Execution], tuple], mode: str,
            running: Callable[[Any], jax.Array], k, s):
    """Up to k movements of every lane of s in `mode` ("loop" or "vmap"), while running
    holds (a lane's test, such as `s.t < T`, that also applies elementwise to the lanes).
    parts(execution) -> (move, start): the one-run halves of a movement
    (`move_then_start`), the learner executing as `execution(mode)`."""
    move, start = parts(execution(mode))
    if mode == "loop":
        return loop(functools.partial(move_then_start, move, start), running, k, s)
    step = functools.partial(move_then_start, over(move), over(start))
    return lockstep(step, running, k, s)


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
