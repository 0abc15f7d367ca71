"""Gist speed: ms per frame of the jitted JAX Gist, 1 frame and vmapped batches.

Run on one CPU core as the online loop does:
    taskset -c 0 python benchmarks/gist_speed.py
On a GPU (sizes by flag):
    python benchmarks/gist_speed.py --batches 1 64 1024 --filter-chunks 1 32
Prints a Markdown table and writes results/bench/gist_speed_<platform>.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import os
import pathlib
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from jlearn import gist  # noqa: E402


from machine import cpu_model  # noqa: E402


def command() -> str:
    """The command line, with the taskset prefix when the process is pinned to some cores."""
    cmd = " ".join(shlex.quote(a) for a in ["python"] + sys.argv)
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return cmd
    if len(cpus) < (os.cpu_count() or len(cpus)):
        cmd = f"taskset -c {','.join(map(str, cpus))} {cmd}"
    return cmd


def time_call(fn, repeats: int, min_seconds: float):
    """Per-call wall and process-CPU times (s): at least `repeats` calls and `min_seconds`.

    The CPU time (all threads of this process) is what the call costs a
    core of its own; on a shared machine the wall time also holds the time
    other processes took from it.
    """
    jax.block_until_ready(fn())  # compile
    jax.block_until_ready(fn())
    wall, cpu = [], []
    start = time.perf_counter()
    while len(wall) < repeats or time.perf_counter() - start < min_seconds:
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.array(wall), np.array(cpu)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64], help="frames per call (1 = no vmap)")
    ap.add_argument("--filter-chunks", type=int, nargs="+", default=[1, 32], help="GistConfig.filter_chunk values")
    ap.add_argument(
        "--modes", nargs="+", default=["vmap", "vmap_sequential", "map"], choices=["vmap", "vmap_sequential", "map"],
        help="how batches run: jit(vmap(gist)), the same with GistConfig(vmap_sequential=True), "
        "or jit(lax.map(gist)) (frames in sequence)",
    )
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--input-size", type=int, nargs=2, default=[128, 128], metavar=("H", "W"))
    ap.add_argument("--repeats", type=int, default=20, help="minimum timed calls per row")
    ap.add_argument("--min-seconds", type=float, default=2.0, help="minimum timed seconds per row")
    ap.add_argument("--cv", action="store_true", help="also time gist_cv (OpenCV, one frame, float32)")
    ap.add_argument("--out", default="results/bench", help="output folder")
    args = ap.parse_args(argv)

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.dtype(args.dtype)
    dev = jax.devices()[0]
    rng = np.random.default_rng(0)
    h, w = args.input_size

    rows = []
    for chunk in args.filter_chunks:
        cfg = gist.GistConfig(filter_chunk=chunk)
        one = functools.partial(gist.gist, cfg)
        seq = functools.partial(gist.gist, dataclasses.replace(cfg, vmap_sequential=True))
        fns = {
            "vmap": jax.jit(jax.vmap(one)),
            "vmap_sequential": jax.jit(jax.vmap(seq)),
            "map": jax.jit(lambda ims, one=one: jax.lax.map(one, ims)),
        }
        single = jax.jit(one)
        for b in args.batches:
            imgs = jax.device_put(jnp.asarray(rng.random((b, h, w)) * 255, dtype))
            for mode in ["single"] if b == 1 else args.modes:
                fn = (lambda: single(imgs[0])) if b == 1 else (lambda f=fns[mode]: f(imgs))
                wall, cpu = time_call(fn, args.repeats, args.min_seconds)
                rows.append((f"jax gist, filter_chunk={chunk}", mode, b, wall / b * 1e3, cpu / b * 1e3))
                print(rows[-1][:3], f"wall min {rows[-1][3].min():.2f} ms, cpu median {np.median(rows[-1][4]):.2f} ms", flush=True)
    if args.cv:
        cfg = gist.GistConfig()
        img = (rng.random((h, w)) * 255).astype(np.float32)
        wall, cpu = time_call(lambda: gist.gist_cv(cfg, img, np.float32), args.repeats, args.min_seconds)
        rows.append(("gist_cv (OpenCV, float32)", "single", 1, wall * 1e3, cpu * 1e3))

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count()
    header = [
        "# Gist speed",
        "",
        f"Command: `{command()}`",
        "",
        f"- platform: {jax.default_backend()}, device: {dev.device_kind}",
        f"- CPU: {cpu_model()}, cores usable by this process: {affinity} (of {os.cpu_count()})",
        f"- jax {jax.__version__}, dtype {args.dtype}, input {h} x {w} -> 128 x 128, 2048 features",
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}, "
        f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}",
        "",
        "ms per frame = time of one jitted call / frames in it; batches as jit(vmap(gist)) or",
        "jit(lax.map(gist)). Wall: elapsed time; CPU: process CPU time of the call (all threads),",
        "the cost on a core of its own when the machine is shared.",
        "",
        "| implementation | batching | frames per call | wall ms/frame (min) | wall ms/frame (median) "
        "| CPU ms/frame (median) | frames/s (CPU median) | calls |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    lines = [
        f"| {name} | {mode} | {b} | {wall.min():.2f} | {np.median(wall):.2f} | {np.median(cpu):.2f} "
        f"| {1e3 / np.median(cpu):.0f} | {len(wall)} |"
        for name, mode, b, wall, cpu in rows
    ]
    text = "\n".join(header + lines) + "\n"
    print(text)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"gist_speed_{jax.default_backend()}.md"
    path.write_text(text)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
