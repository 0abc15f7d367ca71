"""The runner: a protocol's runs for every (noise level, key), however they best advance.

A protocol (jlearn.protocols.reach.Reach) gives one run as init / step / done / result
and says nothing of batching. The runner decides: `run` is one run in its own compiled
loop; `run_batch` runs seeds x noise levels as one batch (sigma traced), its step loop
driven from the host in compiled chunks, the lanes in lockstep or each in its own loop
(jlearn.runner.lanes), looped lanes on a CPU split over host threads, the run axis sharded
over all local devices when there are several. A run in its own loop of a variant that
shares a program (`Reach.family`) goes through that program, so a sweep over the variants
compiles it once. The learner's execution is chosen here, in one place (`execution`).
Everything runs in the protocol's precision (`Reach.scope`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jlearn.learners import lwpr
from jlearn.runner import lanes as lanes_lib
from jlearn.runner import programs

CHUNK_MOVES = 256  # steps of every lane per compiled chunk of run_batch

# The LWPR execution of a run per way of advancing. The fused per-sample kernel
# (lwpr.fused.update: the model kept in the kernel's layout between calls; C++ on a CPU,
# Pallas on a GPU, lwpr's XLA path where neither builds) learns, predicts and
# differentiates the reach model in one call each: the planar learning sweep runs in about
# half the time of the XLA path (results/bench/reach_sweep_cpu.md). The XLA settings stay
# for machines without the kernel and for comparison (XLA_EXECUTION): looped, the gathered
# update (the RFs that take part in a sample, 8 slots a round); in lockstep every slot, which
# keeps the lanes' work the same shape. Results do not depend on the execution beyond
# rounding; in a closed loop a rounding difference can flip a decision, so the learning
# variants agree with the XLA path in distribution (benchmarks/reach_sweep.py --fused-check).
XLA_EXECUTION = {"loop": lwpr.Execution(learn_chunk=8, chunk_buckets=1),
                 "vmap": lwpr.Execution(learn_chunk=0)}
EXECUTION = {m: dataclasses.replace(e, fused=True) for m, e in XLA_EXECUTION.items()}


def execution(mode: str, fused: bool = True) -> lwpr.Execution:
    """The LWPR execution of a run advanced in `mode` ("loop" or "vmap"): the fused kernel's
    (EXECUTION) or, fused=False, lwpr's XLA path (XLA_EXECUTION)."""
    if not isinstance(fused, (bool, np.bool_)):
        raise ValueError(f"fused={fused!r}: expected True (the fused LWPR kernel) or False "
                         "(lwpr's XLA path)")
    table = EXECUTION if fused else XLA_EXECUTION
    if mode not in table:
        raise ValueError(f"mode={mode!r}: expected 'loop' or 'vmap' (resolve 'auto' first)")
    return table[mode]


def _program(protocol, mode: str, fused: bool = True):
    """(protocol, variant) that a run advancing in `mode` is compiled and called with: the
    learner executing as `execution(mode)`; looped, the shared program of its variant
    family and the traced variant index (None: its own program)."""
    p = protocol.executing(execution(mode, fused))
    return p.family() if mode == "loop" else (p, None)


def check_sigma(sigma):
    """sigma must be finite and >= 0; checked on concrete values before anything compiles."""
    try:
        v = np.asarray(sigma, dtype=float)
    except (TypeError, jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return  # traced: the caller's responsibility
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError(f"sigma={sigma!r}: noise levels must be finite and >= 0")


@functools.partial(jax.jit, static_argnums=0)
def _run_jit(p, key, sigma, variant=None):
    s = p.init(key, sigma, variant)
    s = jax.lax.while_loop(lambda s: ~p.done(s), p.step, s)
    return p.result(s, key)


def run(protocol, key, sigma, fused: bool = True):
    """One run of the protocol for (key, sigma), in its own compiled loop and precision
    (fused: the learner through the fused LWPR kernel, else lwpr's XLA path)."""
    check_sigma(sigma)
    with protocol.scope():
        p, variant = _program(protocol, "loop", fused)
        return _run_jit(p, key, sigma, variant)


@programs.jit(static_argnums=0)
def _batch_init(p, keys, sigmas, variant=None):
    """(S, R) lanes' initial states: vmap over sigmas of vmap over keys (variant: the same
    for every lane)."""

    def init(key, sigma):
        return p.init(key, sigma, variant)

    return jax.vmap(jax.vmap(init, in_axes=(0, None)), in_axes=(None, 0))(keys, sigmas)


@programs.jit(static_argnums=(0, 3))
def _advance(p, k, s, mode: str = "vmap"):
    """Up to k steps of every lane, fewer if all lanes finish first: (state, progress of
    the slowest lane); k is traced. A finished lane records nothing more, so the result
    does not depend on how the loop is cut into chunks."""
    s = lanes_lib.advance(p, mode, k, s)
    return s, jnp.min(p.progress(s))


@programs.jit(static_argnums=0)
def _batch_result(p, s, keys):
    S = jax.tree.leaves(s)[0].shape[0]
    kk = jnp.broadcast_to(keys[None], (S,) + keys.shape)
    return lanes_lib.over(p.result)(s, kk)


def place(keys, sigmas, shard="auto", devices=None):
    """(keys, sigmas, R) ready for the batched program.

    With several local devices and shard enabled: keys padded (repeating the last key) to
    a multiple of the device count and sharded over a 1-D mesh ("runs"), sigmas replicated.
    Otherwise the arrays as given (default device). R is the number of runs before
    padding. devices: the devices to shard over (default: all local devices).
    """
    if shard not in ("auto", True, False):
        raise ValueError(f"shard={shard!r}: expected 'auto', True or False")
    sigmas = jnp.asarray(sigmas, jnp.result_type(float)).reshape(-1)
    keys = keys if isinstance(keys, jax.Array) else jnp.asarray(keys)
    R = keys.shape[0]
    devs = list(devices) if devices is not None else jax.local_devices()
    if shard and len(devs) > 1:
        pad = (-R) % len(devs)
        if pad:
            keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)], axis=0)
        mesh = Mesh(np.asarray(devs), ("runs",))
        keys = jax.device_put(keys, NamedSharding(mesh, PartitionSpec("runs")))
        sigmas = jax.device_put(sigmas, NamedSharding(mesh, PartitionSpec()))
    return keys, sigmas, R


def check_chunk(chunk):
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk={chunk!r}: must be an integer >= 1 (movements per compiled chunk)")


class Batch:
    """A protocol's runs for every (sigma, key), placed and planned as `run_batch` runs them:
    the lanes' mode, the program (shared or its own) and its variant, the groups of runs
    driven from host threads (`parts`: None as run_batch chooses), the LWPR execution
    (`fused`: the fused kernel, else lwpr's XLA path). `compile()` compiles the
    programs ahead of time (timing compilation apart from running); `run()` drives them."""

    def __init__(self, protocol, keys, sigmas, shard="auto", devices=None, lanes: str = "auto",
                 parts: int | None = None, fused: bool = True):
        lanes_lib.check(lanes)
        check_sigma(sigmas)
        with protocol.scope():
            keys, sigmas, self.R = place(keys, sigmas, shard, devices)
            if devices is not None and len(devices) == 1:
                keys, sigmas = jax.device_put(keys, devices[0]), jax.device_put(sigmas, devices[0])
            n_dev = len(keys.sharding.device_set) if hasattr(keys, "sharding") else 1
            self.mode = lanes_lib.resolve(lanes, protocol.learns, n_dev)
            self.protocol, self.variant = _program(protocol, self.mode, fused)
        self.keys, self.sigmas = keys, sigmas
        auto = lanes_lib.host_parts(self.mode, self.R, n_dev)
        self.parts = auto if parts is None else (min(int(parts), self.R) if self.mode == "loop" else 1)
        p, v, mode = self.protocol, self.variant, self.mode
        self.init = lambda ks, sg: _batch_init(p, ks, sg, v)
        self.advance = lambda k, st: _advance(p, k, st, mode)
        self.result = lambda st, ks: _batch_result(p, st, ks)

    def compile(self, chunk: int = CHUNK_MOVES):
        """The programs compiled now for one group of runs (ahead of time); returns self."""
        p, v = self.protocol, self.variant
        with p.scope():
            group = self.keys[:-(-self.keys.shape[0] // self.parts)]
            init = _batch_init.lower(p, group, self.sigmas, v).compile()
            st = init(group, self.sigmas, v)
            advance = _advance.lower(p, jnp.asarray(chunk, jnp.int32), st, self.mode).compile()
            result = _batch_result.lower(p, st, group).compile()
        self.init = lambda ks, sg: init(ks, sg, v)
        self.advance, self.result = advance, result
        return self

    def run(self, chunk: int = CHUNK_MOVES, progress: Callable[[int, int], None] | None = None):
        """The result with leading axes (S, R) as NumPy arrays (run_batch)."""
        check_chunk(chunk)
        out = lanes_lib.drive(self.init, self.advance, self.result, self.keys, self.sigmas,
                              self.protocol.size, chunk, progress, parts=self.parts,
                              scope=self.protocol.scope)
        return out._make(np.asarray(v)[:, :self.R] for v in out)


def run_batch(protocol, keys, sigmas, progress: Callable[[int, int], None] | None = None,
              shard="auto", devices=None, chunk: int = CHUNK_MOVES, lanes: str = "auto",
              fused: bool = True):
    """Runs for every (sigma, key): the protocol's result with leading axes (S, R), on the
    host.

    The host drives the batched step loop in compiled chunks of up to `chunk` steps of
    every lane while any lane has work left; the programs (one set per (protocol, S, R);
    sigma and chunk traced, so new noise levels do not recompile) carry no host callbacks,
    so JAX's persistent compilation cache can keep them, and jlearn.runner.programs keeps their
    executables for a later process to load untraced. Looped lanes on a CPU split into one
    group of runs per core, each driven from its own host thread (lanes.drive; the numbers
    do not depend on it). progress(done_min, total) is called between chunks when the
    slowest lane has moved on, and once at the end; results do not depend on progress or
    chunk. With several local devices (shard="auto"; False disables) the run axis is split
    over a 1-D mesh: R is padded to a multiple of the device count, keys are sharded,
    sigmas replicated, and the results gathered and stripped. lanes: how the lanes
    advance, "vmap" (lockstep), "loop" (one loop per lane) or "auto" (loop for the learning
    methods on a single CPU device; jlearn.runner.lanes). fused: the learner through the
    fused LWPR kernel (EXECUTION), else lwpr's XLA path (XLA_EXECUTION).
    """
    check_chunk(chunk)
    return Batch(protocol, keys, sigmas, shard, devices, lanes, fused=fused).run(chunk, progress)
