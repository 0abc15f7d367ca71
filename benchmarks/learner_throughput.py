"""Learner cost: updates per second and bytes per model, LWPR beside the MLP.

Both learners through jlearn.learners.learner on one task at the reaching
experiment's scale: inputs uniform in a 15 dm square (norm_in 15), three
smooth outputs (jlearn.learners.datasets.map_2d_3d_fn of the input / 7.5).
- lwpr: the reach settings (n_in 2, n_out 3, diag_only, init_D 400,
  init_alpha 50, w_gen 0.2, max_rfs 128) and reach's execution
  (learn_chunk 0);
- mlp: MLPConfig's defaults (n_in 2, n_out 3, norm_in 15).

For each: one model, `learner.fit` (lax.scan of update) from an empty model,
then one more stream from the trained model; and B models vmapped, each on
its own stream, from their trained states. Times are of the second call of
each compiled program (compile excluded). Bytes per model: the state's
arrays (nbytes summed).

Prints a Markdown table and writes results/bench/learner_throughput_<platform>.md.

    python benchmarks/learner_throughput.py --batch 64
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shlex
import subprocess
import sys
import time

import numpy as np
from machine import cpu_model


def parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--learners", default="lwpr,mlp", help="comma list: lwpr,mlp")
    p.add_argument("--batch", type=int, default=64, help="models B of the vmapped part")
    p.add_argument("--lwpr-steps", type=int, default=2000, help="updates per stream, lwpr")
    p.add_argument("--mlp-steps", type=int, default=300, help="updates per stream, mlp")
    p.add_argument("--batch-steps", type=int, default=50, help="updates per model in the vmapped part")
    p.add_argument("--x64", action="store_true", help="float64 (default float32)")
    p.add_argument("--out", default="", help="output file (default results/bench/learner_throughput_<platform>.md)")
    return p.parse_args()


def configs():
    from jlearn import learner, lwpr, mlp

    return {
        "lwpr": learner.LWPRLearner(lwpr.LWPRConfig(
            n_in=2, n_out=3, max_rfs=128, init_D=400.0, init_alpha=50.0, w_gen=0.2,
            diag_only=True, meta=False, norm_in=15.0, norm_out=1.0),
            execution=lwpr.Execution(learn_chunk=0)),
        "mlp": mlp.MLPConfig(n_in=2, n_out=3, norm_in=15.0),
    }


def stream(key, T, B=None):
    import jax
    import jax.numpy as jnp

    from jlearn.learners import datasets

    shape = (T, 2) if B is None else (B, T, 2)
    X = jax.random.uniform(key, shape, jnp.asarray(0.0).dtype, -7.5, 7.5)
    Y = datasets.map_2d_3d_fn(X.reshape(-1, 2) / 7.5).reshape(shape[:-1] + (3,))
    return X, Y


def timed(f, *args):
    """Seconds of the second call (the first compiles)."""
    import jax

    jax.block_until_ready(f(*args))
    t = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return time.perf_counter() - t, out


def bench(name, cfg, T, B, TB):
    import jax

    from jlearn import learner

    fit = jax.jit(lambda s, X, Y: learner.fit(cfg, s, X, Y)[0])
    vfit = jax.jit(jax.vmap(lambda s, X, Y: learner.fit(cfg, s, X, Y)[0]))
    key = jax.random.PRNGKey(0)
    s0 = learner.init(cfg, key)
    nbytes = sum(int(a.nbytes) for a in jax.tree_util.tree_leaves(s0))
    X, Y = stream(jax.random.fold_in(key, 1), T)
    t_a, s1 = timed(fit, s0, X, Y)
    X2, Y2 = stream(jax.random.fold_in(key, 2), T)
    t_b, s2 = timed(fit, s1, X2, Y2)
    sb = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (B,) + a.shape).copy(), s2)
    XB, YB = stream(jax.random.fold_in(key, 3), TB, B)
    t_c, s3 = timed(vfit, sb, XB, YB)
    size = lambda s: int(learner.size(cfg, s))
    size_b = np.asarray(jax.vmap(lambda s: learner.size(cfg, s))(s3))
    rows = [
        (name, "one model, empty -> trained", 1, T, size(s1), t_a),
        (name, "one model, trained", 1, T, size(s2), t_b),
        (name, f"vmap B = {B}, trained", B, TB, f"{size_b.min()}-{size_b.max()}", t_c),
    ]
    return [(n, part, b, t, sz, tt, b * t / tt, nbytes) for n, part, b, t, sz, tt in rows]


def main():
    args = parse()
    if args.x64:
        os.environ["JAX_ENABLE_X64"] = "1"
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    import jax

    cfgs = configs()
    rows = []
    for name in args.learners.split(","):
        T = args.lwpr_steps if name == "lwpr" else args.mlp_steps
        rows += bench(name, cfgs[name], T, args.batch, args.batch_steps)
        print(f"{name}: done", file=sys.stderr)

    plat = jax.devices()[0].platform
    dt = "float64" if args.x64 else "float32"
    cmd = " ".join(shlex.quote(a) for a in [os.path.basename(sys.executable)] + sys.argv)
    try:
        code = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        code = "unknown"
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# Learner cost (benchmarks/learner_throughput.py)", "",
        f"## Updates per second and bytes per model ({plat}, {dt})", "",
        f"- command: `{cmd}`",
        f"- platform: {plat}; device: {jax.devices()[0].device_kind}; CPU: {cpu_model()}; "
        f"cores usable by the process: {len(os.sched_getaffinity(0))} (of {os.cpu_count()}); "
        f"load average at the end {os.getloadavg()[0]:.1f} (other processes share the cores)",
        f"- jax {jax.__version__}, Python {platform.python_version()}, date {now}, code {code} "
        "(with the working tree's jlearn/learners/learner.py and jlearn/learners/mlp.py)",
        "- configs: " + "; ".join(f"{k}: `{v!r}`" for k, v in cfgs.items()
                                  if k in args.learners.split(",")),
        "- task: x uniform in [-7.5, 7.5]^2 dm, y = map_2d_3d_fn(x / 7.5); each stream fresh; "
        "times of the second call of each compiled program",
        "",
        "| learner | part | models B | updates per model | size (end) | time (s) | aggregate updates/s | bytes per model |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for n, part, b, t, sz, tt, ups, nb in rows:
        lines.append(f"| {n} | {part} | {b} | {t} | {sz} | {tt:.3f} | {ups:,.0f} | {nb:,} |")
    text = "\n".join(lines) + "\n"
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "results", "bench",
                                   f"learner_throughput_{plat}.md")
    with open(out, "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
