"""LWPR update throughput of this tree against an older commit, side by side.

Every measurement runs in a subprocess of its own (`--worker`), on the code
of this tree ("new") or of --old REV ("old", extracted with `git archive`
into /tmp/jlearn_src_REV), alternating old and new --rounds times; the
best time of each is kept. Parts:

(a) single: one model in `lax.scan` (`lwpr.fit`) on the doc's 2-D cross
    (full metric, meta), a trained model learning one more 20-epoch pass;
    pinned to one core (`taskset -c 0`, one XLA thread) unless --cores all.
(r) reach: the reach model (n_in 2, n_out 3, diag_only, max_rfs 128,
    computing every slot: learn_chunk 0) learning in `lax.scan` from a
    trained state, on the same core.
(c) the models of parts a and r learning the same streams through the fused
    kernel, `lwpr.fused.fit` (on a CPU its C++ kernel), on the same core: the
    whole stream in one call, and in lax.scan a call per 100 samples; also
    the largest field difference from lax.scan's models and whether they
    have the same RFs.
(p) per sample: the reach model (trained) learning the part r stream one
    sample per call inside lax.scan, as a reaching movement does, on the
    same core: `lwpr.update` (the looped runs' execution, 8 slots a round,
    and learn_chunk 0), `fused.fit` called on one sample (the state converted
    to the kernel's layout and back per call) and `fused.update` on a
    `fused.KState` (this tree only); then a predict and a Jacobian per
    sample, `lwpr.predict` / `lwpr.jacobian` against `fused.predict` /
    `fused.jacobian` (the time column is per call here too).
(b) --batches B1,B2,...: B copies of the trained cross model, each on its
    own stream, in one jitted vmap(fit) (for a GPU; not pinned).
(f) the same batches through the fused kernel, vmap(lwpr.fused.fit) (Pallas
    Triton on a GPU, for each --fused BLOCKxSLOTS, default its own choice; C++
    on a CPU, over all cores); also the largest field difference from part
    b's models (float32 rounding) and whether every model has the same RFs.

Also prints the bytes per model of each state and the instruction count of
each compiled program (which, unlike a time on a shared machine, does not
vary with load). Writes a Markdown table to
results/bench/lwpr_throughput_<platform>.md.

    python benchmarks/lwpr_throughput.py --old a1891a9
    python benchmarks/lwpr_throughput.py --old a1891a9 --parts b --batches 1024,32768
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))

CROSS = dict(n_in=2, n_out=1, max_rfs=64, init_D=25.0, init_alpha=250.0, w_gen=0.2,
             diag_only=False, meta=True, meta_rate=250.0)
# The tasks of benchmarks/lwpr_profile.py: LWPRConfig fields and the
# jlearn.learners.datasets generator.
TASKS = {
    "cross": dict(cfg=CROSS, data="cross_2d"),
    "map3": dict(cfg=dict(n_in=2, n_out=3, max_rfs=128, init_D=50.0, init_alpha=50.0, w_gen=0.2,
                          diag_only=True, meta=False), data="map_2d_3d"),
}
REACH = dict(n_in=2, n_out=3, max_rfs=128, init_D=400.0, init_alpha=50.0, w_gen=0.2,
             diag_only=True, meta=False, norm_in=15.0, norm_out=1.0)


def parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--old", default="a1891a9",
                   help="the commit to compare against, a folder holding its jlearn/ package, "
                        "or none (this tree alone)")
    p.add_argument("--parts", default="a,r,c",
                   help="comma list of a (single), r (reach), c (fused single), p (per "
                        "sample), b (batches), f (fused batches)")
    p.add_argument("--batches", default="", help="comma list of B for part b")
    p.add_argument("--steps", type=int, default=1000, help="updates per model in parts b, f")
    p.add_argument("--fused", default="auto",
                   help="comma list of BLOCKxSLOTS or auto (fused.fit's defaults) for part f")
    p.add_argument("--epochs", type=int, default=20, help="epochs of the 500-point set")
    p.add_argument("--interpret", action="store_true",
                   help="part f interpreted (any backend: a check of the kernel, not a timing)")
    p.add_argument("--rounds", type=int, default=3, help="old/new alternations (best kept)")
    p.add_argument("--repeat", type=int, default=3, help="timed calls per worker (best kept)")
    p.add_argument("--cores", default="1", choices=["1", "all"], help="pin parts a, r to core 0")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--out", default="results/bench", help="output folder")
    p.add_argument("--worker", nargs=2, metavar=("SRC", "PART"), help=argparse.SUPPRESS)
    return p.parse_args()


# ---------------------------------------------------------------------------
# Worker: one part on one source tree; prints one JSON line per row
# ---------------------------------------------------------------------------


def tree_module(*names):
    """The first of the module `names` that the tree being timed has (where a module lives
    moved between trees)."""
    for name in names[:-1]:
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError as e:
            if not (e.name and name.startswith(e.name)):  # there, but what it imports is not
                raise
    return importlib.import_module(names[-1])


def worker(args, src, part):
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, src)
    from jlearn import lwpr  # a name of the package in every tree

    ds = tree_module("jlearn.learners.datasets", "jlearn.datasets")

    has_ex = hasattr(lwpr, "Execution")

    def config(kw, learn_chunk=None):
        """(cfg, fit(state, X, Y)) on either API: the execution knobs in the
        config (old) or an Execution (new)."""
        if has_ex:
            cfg = lwpr.LWPRConfig(**kw)
            ex = None if learn_chunk is None else lwpr.Execution(learn_chunk=learn_chunk)
            return cfg, lambda s, X, Y: lwpr.fit(cfg, s, X, Y, execution=ex)
        if learn_chunk is not None:
            kw = dict(kw, learn_chunk=learn_chunk)
        cfg = lwpr.LWPRConfig(**kw)
        return cfg, lambda s, X, Y: lwpr.fit(cfg, s, X, Y)

    def best(f, *a):
        jax.block_until_ready(f(*a))
        ts = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    def nbytes(st):
        return int(sum(np.asarray(leaf).nbytes for leaf in jax.tree_util.tree_leaves(st)))

    def stream(gen, scale=1.0):
        rng = np.random.default_rng(0)
        X, Y = getattr(ds, gen)(rng, 500)
        Xs, Ys = ds.epochs(rng, X * scale, Y, args.epochs)
        return jnp.asarray(Xs), jnp.asarray(Ys)

    def emit(**row):
        print("ROW " + json.dumps(row), flush=True)

    def instructions(f, *a):
        """HLO instructions of the compiled program (load-independent: equal
        counts and fusions mean the same program up to small changes)."""
        return sum(" = " in line for line in f.lower(*a).compile().as_text().splitlines())

    def trained_cross():
        """The cross config, its fit, and a model trained on the 20-epoch stream."""
        cfg, fit = config(CROSS)
        Xs, Ys = stream("cross_2d")
        run = jax.jit(fit)
        st = run(lwpr.init(cfg), Xs, Ys)
        return cfg, fit, run, st, "/".join(map(str, np.asarray(lwpr.num_rfs(st)))), Xs, Ys

    def batches(st):
        """(B, streams X, Y, B copies of st) for each B of --batches."""
        for B in [int(b) for b in args.batches.split(",") if b]:
            keys = jax.random.split(jax.random.PRNGKey(1), B)
            X, Y = jax.jit(jax.vmap(lambda k: ds.cross_2d(k, args.steps)))(keys)
            yield B, X, Y, jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), st)

    def compare(ref, got):
        """The largest float difference between two states' slots, and whether
        they hold the same RFs."""
        diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in
                   zip(jax.tree_util.tree_leaves(ref.rfs), jax.tree_util.tree_leaves(got.rfs))
                   if jnp.issubdtype(a.dtype, jnp.floating))
        same = bool(jnp.all(ref.rfs.active == got.rfs.active))
        return f"max diff {diff:.1e}, same RFs {'yes' if same else 'NO'}"

    def reach_model():
        cfg, fit = config(REACH, learn_chunk=0)
        Xs, Ys = stream("map_2d_3d", scale=7.5)
        run = jax.jit(fit)
        st = run(lwpr.init(cfg), Xs, Ys)
        return cfg, run, st, "/".join(map(str, np.asarray(lwpr.num_rfs(st)))), Xs, Ys

    if part == "c":
        fused = tree_module("jlearn.learners.lwpr.fused", "jlearn.lwpr.fused")

        cfg, _, run, st, nrf, Xs, Ys = trained_cross()
        for task, cfg, run, st, nrf, Xs, Ys in (("cross", cfg, run, st, nrf, Xs, Ys),
                                                 ("reach model", *reach_model())):
            runf = jax.jit(lambda s, X, Y, cfg=cfg: fused.fit(cfg, s, X, Y))
            dt = best(runf, st, Xs, Ys)
            emit(task=task, part="c: one model, fused.fit, trained", B=1, T=int(Xs.shape[0]),
                 rfs=nrf, time=dt, bytes=nbytes(st),
                 hlo=compare(run(st, Xs, Ys), runf(st, Xs, Ys)))
            # The same inside lax.scan, a call per 100 samples (learning interleaved with
            # other work per chunk): the state's layout changes twice per call.
            chunk = lambda a: a.reshape((-1, 100) + a.shape[1:])  # noqa: E731
            runc = jax.jit(lambda s, X, Y, cfg=cfg: jax.lax.scan(
                lambda s, xy: (fused.fit(cfg, s, *xy), None), s, (chunk(X), chunk(Y)))[0])
            dt = best(runc, st, Xs, Ys)
            emit(task=task, part="c: one model, lax.scan of fused.fit per 100 samples, trained",
                 B=1, T=int(Xs.shape[0]), rfs=nrf, time=dt, bytes=nbytes(st),
                 hlo=compare(run(st, Xs, Ys), runc(st, Xs, Ys)))
    elif part == "f":
        fused = tree_module("jlearn.learners.lwpr.fused", "jlearn.lwpr.fused")

        cfg, fit, _, st, nrf, _, _ = trained_cross()
        runb = jax.jit(jax.vmap(fit))
        combos = [None if c == "auto" else tuple(int(v) for v in c.split("x"))
                  for c in args.fused.split(",")]
        for B, X, Y, sb in batches(st):
            ref = runb(sb, X, Y)
            for c in combos:
                kw = {} if c is None else dict(block=c[0], slots=c[1])
                kw["interpret"] = args.interpret
                runf = jax.jit(jax.vmap(lambda s, X, Y, kw=kw: fused.fit(cfg, s, X, Y, **kw)))
                dt = best(runf, sb, X, Y)
                label = "auto" if c is None else f"block {c[0]}, slots {c[1]}"
                emit(task="cross", part=f"f: vmap(fused.fit), trained start, {label}", B=B,
                     T=args.steps, rfs=nrf, time=dt, bytes=nbytes(st),
                     hlo=compare(ref, runf(sb, X, Y)))
            del X, Y, sb, ref
    elif part == "p":
        cfg, _, st, nrf, Xs, Ys = reach_model()
        T = int(Xs.shape[0])

        def per_sample(name, step, s0, ref=None):
            run = jax.jit(lambda s, X, Y: jax.lax.scan(step, s, (X, Y))[0])
            dt = best(run, s0, Xs, Ys)
            emit(task="reach model", part=f"p: {name}", B=1, T=T, rfs=nrf, time=dt,
                 bytes=nbytes(st), hlo=ref(run(s0, Xs, Ys)) if ref else "")

        for chunk in (8, 0):
            ex = lwpr.Execution(learn_chunk=chunk, chunk_buckets=1) if has_ex else None
            kw = {} if ex is None else {"execution": ex}
            per_sample(f"lax.scan of lwpr.update, learn_chunk {chunk}",
                       lambda s, xy, kw=kw: (lwpr.update(cfg, s, *xy, **kw)[0], None), st)
        def per_query(name, fn, s):
            """fn(s, x) per sample x of the stream, s fixed; its outputs summed."""
            run = jax.jit(lambda s, X: jax.lax.scan(lambda acc, x: (acc + sum(
                jnp.sum(v) for v in fn(s, x)), None), jnp.zeros((), Xs.dtype), X)[0])
            emit(task="reach model", part=f"p: {name}", B=1, T=T, rfs=nrf,
                 time=best(run, s, Xs), bytes=nbytes(st), hlo="")

        ex = {"execution": lwpr.Execution(learn_chunk=8, chunk_buckets=1)} if has_ex else {}
        for fn in ("predict", "jacobian"):
            per_query(f"lax.scan of lwpr.{fn}", lambda s, x, fn=fn: getattr(lwpr, fn)(
                cfg, s, x, **ex), st)
        try:
            fused = tree_module("jlearn.learners.lwpr.fused", "jlearn.lwpr.fused")
        except ImportError:
            return
        ref = jax.jit(lambda s, X, Y: jax.lax.scan(
            lambda s, xy: (lwpr.update(cfg, s, *xy)[0], None), s, (X, Y))[0])(st, Xs, Ys)
        per_sample("lax.scan of fused.fit on one sample",
                   lambda s, xy: (fused.fit(cfg, s, xy[0][None], xy[1][None]), None), st,
                   lambda got: compare(ref, got))
        if not hasattr(fused, "KState"):
            return
        ks = fused.to_kstate(cfg, st)
        per_sample("lax.scan of fused.update on a KState",
                   lambda s, xy: (fused.update(cfg, s, *xy)[0], None), ks,
                   lambda got: compare(ref, fused.from_kstate(cfg, got)))
        for fn in ("predict", "jacobian"):
            per_query(f"lax.scan of fused.{fn} on a KState",
                      lambda s, x, fn=fn: getattr(fused, fn)(cfg, s, x), ks)
    elif part == "a":
        _, _, run, st, nrf, Xs, Ys = trained_cross()
        dt = best(run, st, Xs, Ys)
        emit(task="cross", part="a: one model, lax.scan, trained", B=1, T=int(Xs.shape[0]),
             rfs=nrf, time=dt, bytes=nbytes(st), hlo=instructions(run, st, Xs, Ys))
    elif part == "b":
        _, fit, _, st, nrf, _, _ = trained_cross()
        runb = jax.jit(jax.vmap(fit))
        for B, X, Y, sb in batches(st):
            dt = best(runb, sb, X, Y)
            emit(task="cross", part="b: vmap(fit), trained start", B=B, T=args.steps,
                 rfs=nrf, time=dt, bytes=nbytes(st), hlo=instructions(runb, sb, X, Y))
            del X, Y, sb
    elif part == "r":
        _, run, st, nrf, Xs, Ys = reach_model()
        dt = best(run, st, Xs, Ys)
        emit(task="reach model", part="r: one model, lax.scan, learn_chunk 0, trained", B=1,
             T=int(Xs.shape[0]), rfs=nrf, time=dt, bytes=nbytes(st),
             hlo=instructions(run, st, Xs, Ys))


# ---------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------


def old_source(rev):
    """The jlearn package of commit rev, extracted once under /tmp (or rev itself where it is
    a folder holding jlearn/, as on a machine without the git history)."""
    if os.path.isdir(os.path.join(rev, "jlearn")):
        return os.path.basename(os.path.abspath(rev)), os.path.abspath(rev)
    sha = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    dst = f"/tmp/jlearn_src_{sha}"
    if not os.path.isdir(os.path.join(dst, "jlearn")):
        tmp = dst + ".part"
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        arc = subprocess.run(["git", "-C", ROOT, "archive", sha, "jlearn"], check=True,
                             capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=arc, check=True)
        os.replace(tmp, dst)
    return sha, dst


def run_worker(args, src, part):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", src, part,
           "--epochs", str(args.epochs), "--repeat", str(args.repeat),
           "--steps", str(args.steps), "--batches", args.batches, "--fused", args.fused]
    if args.x64:
        cmd.append("--x64")
    if args.interpret:
        cmd.append("--interpret")
    env = dict(os.environ)
    if part in ("a", "r", "c", "p") and args.cores == "1":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
        env["JAX_PLATFORMS"] = env.get("JAX_PLATFORMS", "cpu")
        if shutil.which("taskset"):
            cmd = ["taskset", "-c", "0"] + cmd
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd="/tmp")
    if out.returncode != 0:
        raise SystemExit(f"worker {part} on {src} failed:\n{out.stderr[-4000:]}")
    return [json.loads(line[4:]) for line in out.stdout.splitlines() if line.startswith("ROW ")]


def main():
    args = parse()
    if args.worker:
        return worker(args, *args.worker)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from machine import cpu_model

    trees = []
    if args.old != "none":
        sha, old_src = old_source(args.old)
        trees.append((f"old ({sha})", old_src))
    new_sha = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "jlearn"],
                           capture_output=True, text=True).stdout.strip()
    new_label = f"this tree ({new_sha}{' + changes' if dirty else ''})"
    parts = [p for p in args.parts.split(",") if p]
    load = os.getloadavg()[0]
    best = {}
    for _ in range(args.rounds):
        for label, src in trees + [(new_label, ROOT)]:
            for part in parts:
                if part in ("c", "f") and label != new_label:
                    continue  # the fused kernels are of this tree only
                for row in run_worker(args, src, part):
                    key = (row["task"], row["part"], row["B"], label)
                    if key not in best or row["time"] < best[key]["time"]:
                        best[key] = dict(row, code=label)
                    print(label, row, flush=True)
    import jax  # only for the platform of the table

    plat = jax.devices()[0].platform if {"b", "f"} & set(parts) else "cpu"
    cmd = " ".join(shlex.quote(a) for a in [os.path.basename(sys.executable)] + sys.argv)
    lines = [
        "# LWPR update throughput (benchmarks/lwpr_throughput.py)",
        "",
        f"- command: `{cmd}`",
        f"- machine: {cpu_model()}, {os.cpu_count()} cores; parts a, r, c, p pinned to one core "
        f"({'taskset -c 0, one XLA thread' if args.cores == '1' else 'not pinned'}); "
        f"{'float64' if args.x64 else 'float32'}; best of {args.rounds} old/new alternations "
        f"x {args.repeat} calls",
        *([f"- device: {jax.devices()[0].device_kind}"] if plat != "cpu" else []),
        f"- jax {jax.__version__}, Python {platform.python_version()}, date "
        f"{datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; load "
        f"average at start {load:.1f}, at the end {os.getloadavg()[0]:.1f}",
        "",
        "| task | part | code | models B | updates per model | RFs per output | time (s) "
        "| us per update (per call, part p) | aggregate updates/s | state bytes per model "
        "| compiled HLO instructions (parts c, f, p: against lax.scan's models) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for key in sorted(best, key=lambda k: (k[0], k[1], k[2], k[3])):
        r = best[key]
        ups = r["B"] * r["T"] / r["time"]
        hlo = f"{r['hlo']:,}" if isinstance(r["hlo"], int) else r["hlo"]
        lines.append(f"| {r['task']} | {r['part']} | {r['code']} | {r['B']} | {r['T']} | "
                     f"{r['rfs']} | {r['time']:.3f} | {1e6 * r['time'] / r['T']:.2f} | "
                     f"{ups:,.0f} | {r['bytes']:,} | {hlo} |")
    text = "\n".join(lines) + "\n"
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"lwpr_throughput_{plat}.md")
    with open(path, "w") as f:
        f.write(text)
    print(text + f"\nwrote {path}")


if __name__ == "__main__":
    main()
