"""Wall time of the pose sweep (jlearn.reach_pose.run_batch), compile and run apart.

For each method (lm, naive, integrated) and each --runs size: one batch of runs x the
noise levels (a cell = method x noise level), compiled ahead of time and then driven in
chunks as run_batch does. Prints and writes a Markdown table to
results/bench/reach_pose_sweep_<platform>.md with the machine, and the per-run cost so
that larger sizes can be extrapolated (the movement loop's cost grows with the lanes;
compile does not).

  python benchmarks/reach_pose_sweep.py --runs 2,10 --targets 10
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine import cpu_model  # noqa: E402

from jlearn import reach_pose as rp  # noqa: E402

SIGMAS = (0.0007, 0.004, 0.008)


def machine() -> list[str]:
    d = jax.devices()
    return [
        f"- command: `{' '.join([os.path.basename(sys.executable)] + sys.argv)}`",
        f"- platform: {jax.default_backend()} ({len(d)} x {d[0].device_kind}); CPU: {cpu_model()}, "
        f"{os.cpu_count()} cores; jax {jax.__version__}, Python {platform.python_version()}",
        f"- date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- load average at start: {os.getloadavg()[0]:.1f}",
    ]


def timed_batch(cfg, keys, sigmas):
    """(compile_s, run_s, result): AOT-compile run_batch's programs, then drive the chunks."""
    T = cfg.n_targets
    with rp._precision(cfg):
        s = jnp.asarray(sigmas, cfg.dtype)
        t0 = time.perf_counter()
        init = rp._batch_init.lower(cfg, keys, s).compile()
        st = init(keys, s)
        chunk = jnp.asarray(rp.CHUNK_MOVES, jnp.int32)
        advance = rp._advance.lower(cfg, chunk, st).compile()
        result = rp._batch_result.lower(cfg, st, keys).compile()
        t1 = time.perf_counter()
        while True:
            st, tmin = advance(chunk, st)
            if int(tmin) >= T:
                break
        out = jax.device_get(result(st, keys))
        t2 = time.perf_counter()
    return t1 - t0, t2 - t1, rp.PoseResult(*(np.asarray(v) for v in out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="2,10", help="runs per cell, comma-separated")
    ap.add_argument("--methods", default="lm,naive,integrated")
    ap.add_argument("--targets", type=int, default=10, help="targets per cluster")
    ap.add_argument("--max-rfs", type=int, default=128)
    ap.add_argument("--extrapolate", type=int, default=100, help="runs per cell to extrapolate to")
    ap.add_argument("--out", default=None, help="Markdown file (default results/bench/...)")
    a = ap.parse_args(argv)
    runs = [int(r) for r in a.runs.split(",")]
    out = a.out or os.path.join("results", "bench", f"reach_pose_sweep_{jax.default_backend()}.md")
    lines = ["# Pose sweep (reach_pose.run_batch): wall time", ""] + machine() + [
        "", f"- {len(SIGMAS)} noise levels x runs per cell; {a.targets} targets per cluster x 4 "
        f"clusters; max_rfs {a.max_rfs}; float64; compile = ahead-of-time compile of the three "
        "programs; run = the chunked movement loop and the oracle.", "",
        "| method | runs per cell | lanes | compile s | run s | run s per lane | mean moves | "
        f"extrapolated run s at {a.extrapolate} runs per cell |", "|---|---|---|---|---|---|---|---|"]

    def flush():
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        with open(out, "w") as f:
            f.write("\n".join(lines) + "\n")

    for m in a.methods.split(","):
        cfg = rp.PoseConfig(method=m, n_per_cluster=a.targets, lwpr=dict(max_rfs=a.max_rfs))
        for r in runs:
            keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(0), i))(jnp.arange(r))
            c, t, res = timed_batch(cfg, keys, SIGMAS)
            lanes = r * len(SIGMAS)
            lines.append(f"| {m} | {r} | {lanes} | {c:.1f} | {t:.1f} | {t / lanes:.3f} | "
                         f"{res.moves.mean():.2f} | {t / r * a.extrapolate:.0f} (linear) |")
            print(lines[-1], flush=True)
            flush()
    lines += ["", "The linear extrapolation is an upper bound where lanes run in parallel "
              "(GPU: more lanes cost little until the device is full)."]
    flush()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
