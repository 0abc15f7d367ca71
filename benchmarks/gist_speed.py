"""Gist speed: ms per frame of the jitted JAX Gist, 1 frame and vmapped batches.

Run on one CPU core as the online loop does:
    taskset -c 0 python benchmarks/gist_speed.py
On a GPU (sizes by flag):
    python benchmarks/gist_speed.py --batches 1 64 1024 --filter-chunks 1 32
Prints a Markdown table and writes results/bench/gist_speed_<platform>.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import platform
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from jlearn import gist  # noqa: E402


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def time_call(fn, arg, repeats: int, min_seconds: float):
    """Per-call wall times (s): at least `repeats` calls and `min_seconds` in all."""
    jax.block_until_ready(fn(arg))  # compile
    jax.block_until_ready(fn(arg))
    times = []
    start = time.perf_counter()
    while len(times) < repeats or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg))
        times.append(time.perf_counter() - t0)
    return np.array(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64], help="frames per call (1 = no vmap)")
    ap.add_argument("--filter-chunks", type=int, nargs="+", default=[1, 32], help="GistConfig.filter_chunk values")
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
        single = jax.jit(lambda im, cfg=cfg: gist.gist(cfg, im))
        batched = jax.jit(jax.vmap(lambda im, cfg=cfg: gist.gist(cfg, im)))
        for b in args.batches:
            imgs = jax.device_put(jnp.asarray(rng.random((b, h, w)) * 255, dtype))
            fn, arg = (single, imgs[0]) if b == 1 else (batched, imgs)
            t = time_call(fn, arg, args.repeats, args.min_seconds) / b * 1e3
            rows.append((f"jax gist, filter_chunk={chunk}", b, np.min(t), np.median(t), len(t)))
            print(rows[-1], flush=True)
    if args.cv:
        cfg = gist.GistConfig()
        img = (rng.random((h, w)) * 255).astype(np.float32)
        gist.gist_cv(cfg, img, np.float32)
        t = []
        start = time.perf_counter()
        while len(t) < args.repeats or time.perf_counter() - start < args.min_seconds:
            t0 = time.perf_counter()
            gist.gist_cv(cfg, img, np.float32)
            t.append(time.perf_counter() - t0)
        t = np.array(t) * 1e3
        rows.append(("gist_cv (OpenCV, float32)", 1, np.min(t), np.median(t), len(t)))

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count()
    header = [
        "# Gist speed",
        "",
        f"Command: `{' '.join(shlex.quote(a) for a in [sys.executable.rsplit('/', 1)[-1]] + sys.argv)}`",
        "",
        f"- platform: {jax.default_backend()}, device: {dev.device_kind}",
        f"- CPU: {cpu_model()}, cores usable by this process: {affinity} (of {os.cpu_count()})",
        f"- jax {jax.__version__}, dtype {args.dtype}, input {h} x {w} -> 128 x 128, 2048 features",
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}, "
        f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}",
        "",
        "ms per frame = wall time of one jitted call / frames in it (batches: jit(vmap(gist))).",
        "",
        "| implementation | frames per call | ms per frame (min) | ms per frame (median) | frames/s (median) | calls |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    lines = [f"| {name} | {b} | {mn:.2f} | {md:.2f} | {1e3 / md:.0f} | {n} |" for name, b, mn, md, n in rows]
    text = "\n".join(header + lines) + "\n"
    print(text)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"gist_speed_{jax.default_backend()}.md"
    path.write_text(text)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
