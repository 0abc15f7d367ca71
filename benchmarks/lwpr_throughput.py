"""LWPR update throughput: one model in lax.scan, and B vmapped models.

Tasks: the doc's 2-D cross (full metric, meta) and a 2-D -> 3-D map
(diagonal metric, no meta; jlearn.datasets.map_2d_3d).

(a) --single: one model, `lwpr.fit` (lax.scan) over the doc's 20-epoch stream
    from an empty model, then one more pass from the trained model. Run it
    under `taskset -c 0` for the one-core figure.
(b) --batches B1,B2,...: B copies of the trained model keep learning, each on
    its own stream (generated on the device), in one jitted vmap(fit).

Prints a Markdown table and writes results/bench/lwpr_throughput_<platform>.md
(--append adds to that file instead of replacing it).

    python benchmarks/lwpr_throughput.py --single --batches 1,64,1024,8192
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import shlex
import sys
import time

import numpy as np
from machine import cpu_model


# The two tasks: LWPRConfig fields and the jlearn.datasets generator.
TASKS = {
    "cross": dict(
        cfg=dict(n_in=2, n_out=1, max_rfs=64, init_D=25.0, init_alpha=250.0, w_gen=0.2,
                 diag_only=False, meta=True, meta_rate=250.0),
        data="cross_2d"),
    "map3": dict(
        cfg=dict(n_in=2, n_out=3, max_rfs=128, init_D=50.0, init_alpha=50.0, w_gen=0.2,
                 diag_only=True, meta=False),
        data="map_2d_3d"),
}


def parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="cross,map3", help="comma list: cross,map3")
    p.add_argument("--single", action="store_true", help="run part (a)")
    p.add_argument("--batches", default="", help="comma list of B for part (b), e.g. 1,64,1024,8192")
    p.add_argument("--steps", type=int, default=1000, help="updates per model in part (b)")
    p.add_argument("--chunk-buckets", default="",
                   help="comma list of LWPRConfig.chunk_buckets for part (b) (default: the config's)")
    p.add_argument("--learn-chunks", default="",
                   help="comma list of LWPRConfig.learn_chunk for part (b) (default: the config's)")
    p.add_argument("--batch-pools", default="",
                   help="comma list of LWPRConfig.batch_pool for part (b) (default: the config's)")
    p.add_argument("--epochs", type=int, default=20, help="epochs of the 500-point set in (a)")
    p.add_argument("--max-rfs", type=int, default=0, help="RF slots per output (0: task default)")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--repeat", type=int, default=3, help="timed repetitions (best is kept)")
    p.add_argument("--out", default="results/bench", help="output folder")
    p.add_argument("--append", action="store_true", help="append to the output file")
    return p.parse_args()


def main():
    args = parse()
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from jlearn import datasets as ds
    from jlearn import lwpr

    dev = jax.devices()[0]
    plat = dev.platform
    try:
        ncores = len(os.sched_getaffinity(0))
    except AttributeError:
        ncores = os.cpu_count()
    cpu = cpu_model()
    dtype = "float64" if args.x64 else "float32"
    cmd = " ".join(shlex.quote(a) for a in [os.path.basename(sys.executable)] + sys.argv)
    head = [
        f"## LWPR throughput ({plat}, {dtype})",
        "",
        f"- command: `{cmd}`",
        f"- platform: {plat}; device: {dev.device_kind}; CPU: {cpu}; "
        f"cores usable by the process: {ncores} (of {os.cpu_count()})",
        f"- jax {jax.__version__}, Python {platform.python_version()}, "
        f"date {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        "",
    ]
    # The file begins with its title, or with what it held (--append).
    path = out_path(args, plat)
    old = open(path).read().rstrip("\n") if (args.append and os.path.exists(path)) else ""
    head.insert(0, (old or "# LWPR update throughput (benchmarks/lwpr_throughput.py)") + "\n")
    rows = []

    fit = jax.jit(lwpr.fit, static_argnums=0)

    def best_time(f, *a):
        jax.block_until_ready(f(*a))  # compile + warm up
        ts = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    trained = {}
    for name in args.tasks.split(","):
        t = TASKS[name]
        kw = dict(t["cfg"])
        if args.max_rfs:
            kw["max_rfs"] = args.max_rfs
        cfg = lwpr.LWPRConfig(**kw)
        rng = np.random.default_rng(0)
        X, Y = getattr(ds, t["data"])(rng, 500)
        Xs, Ys = ds.epochs(rng, X, Y, args.epochs)
        Xs, Ys = jnp.asarray(Xs), jnp.asarray(Ys)
        st0 = lwpr.init(cfg)
        st = fit(cfg, st0, Xs, Ys)
        trained[name] = (cfg, st)
        nrf = np.asarray(lwpr.num_rfs(st))
        if args.single:
            T = Xs.shape[0]
            for label, start in (("a: empty -> trained", st0), ("a: trained model", st)):
                dt = best_time(lambda s: fit(cfg, s, Xs, Ys), start)
                rows.append((name, label, 1, T, "/".join(map(str, nrf)), dt, T / dt, 1e6 * dt / T))
                print(rows[-1], flush=True)
                write(args, plat, head, rows)

    if args.batches:
        ints = lambda s: [int(c) for c in s.split(",")] if s else [None]  # noqa: E731
        strs = lambda s: s.split(",") if s else [None]  # noqa: E731
        for name, lc, cb, bp in [(n, lc, cb, bp) for n in args.tasks.split(",")
                                 for lc in ints(args.learn_chunks)
                                 for cb in ints(args.chunk_buckets)
                                 for bp in strs(args.batch_pools)]:
            cfg, st = trained[name]
            label = "b: vmap, trained start"
            if bp is not None:
                cfg = dataclasses.replace(cfg, batch_pool=bp)
                label += f", batch_pool {bp}"
            if lc is not None:
                cfg = dataclasses.replace(cfg, learn_chunk=lc)
                label += f", learn_chunk {lc}"
            if cb is not None:
                cfg = dataclasses.replace(cfg, chunk_buckets=cb)
                label += f", chunk_buckets {cb}"
            gen = getattr(ds, TASKS[name]["data"])

            def make(key, n=args.steps):
                X, Y = gen(key, n)
                return X, Y

            run = jax.jit(jax.vmap(lambda s, X, Y: lwpr.fit(cfg, s, X, Y)))
            for B in [int(b) for b in args.batches.split(",")]:
                keys = jax.random.split(jax.random.PRNGKey(1), B)
                X, Y = jax.jit(jax.vmap(make))(keys)
                sb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), st)
                dt = best_time(run, sb, X, Y)
                out = run(sb, X, Y)
                nrf = np.asarray(jnp.mean(jnp.sum(out.rfs.active, -1), axis=0))
                nrf_s = "/".join(f"{v:.0f}" for v in nrf)
                rows.append((name, label, B, args.steps, nrf_s, dt,
                             B * args.steps / dt, 1e6 * dt / args.steps))
                print(rows[-1], flush=True)
                write(args, plat, head, rows)
                del X, Y, sb, out

    print(write(args, plat, head, rows, final=True))


def out_path(args, plat):
    os.makedirs(args.out, exist_ok=True)
    return os.path.join(args.out, f"lwpr_throughput_{plat}.md")


def write(args, plat, head, rows, final=False):
    """Write the table so far (after every row, so a cut-off run keeps its rows)."""
    table = [
        "| task | part | models B | updates per model | RFs per output (end) | time (s) "
        "| aggregate updates/s | time per update step (us) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for (name, part, B, T, nrf, dt, ups, us) in rows:
        table.append(f"| {name} | {part} | {B} | {T} | {nrf} | {dt:.3f} | {ups:,.0f} | {us:.1f} |")
    text = "\n".join(head + table) + "\n"
    path = out_path(args, plat)
    with open(path, "w") as f:
        f.write(text)
    return (text + f"\nwrote {path}") if final else path


if __name__ == "__main__":
    main()
