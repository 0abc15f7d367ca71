"""Wall time of the pose sweep (jlearn.reach_pose.run_batch), compile and run apart.

For each method (lm, naive, integrated), each --runs size and each --lanes mode: one batch
of runs x the noise levels (a cell = method x noise level), compiled ahead of time and then
driven in chunks as run_batch does, with XLA's CPU fusion emitters on or off (--emitters;
`both` runs each setting in its own process, since XLA_FLAGS acts before JAX starts). A
first table times one kinematics pass of the arm. Prints and writes a Markdown table to
results/bench/reach_pose_sweep_<platform>.md with the machine.

  python benchmarks/reach_pose_sweep.py --runs 10 --targets 15 --lanes loop,vmap --emitters both
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

from jlearn import app  # starts no backend: XLA_FLAGS still acts

FLAG = app.NO_CPU_FUSION_EMITTERS

if "--child" in sys.argv:  # the setting of this process, before JAX starts
    on = sys.argv[sys.argv.index("--emitters") + 1] == "on"
    if not on and not app.cpu_fusion_flag_known():
        sys.exit(f"--emitters off: this jaxlib's XLA has no {FLAG.split('=')[0]} (gone since "
                 f"jaxlib {'.'.join(map(str, app.CPU_FUSION_FLAG_REMOVED_IN))}); use --emitters on")
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + ("" if on else " " + FLAG)

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine import cpu_model  # noqa: E402

from jlearn import arm as arm_lib  # noqa: E402
from jlearn import reach_pose as rp  # noqa: E402
from jlearn import runner  # noqa: E402
from jlearn.protocols.reach import Reach  # noqa: E402
from jlearn.runner import lanes as lanes_lib  # noqa: E402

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


def kinematics_us(arm_name="kuka_lwr", n=50):
    """Microseconds of one compiled kinematics pass (float64, one configuration)."""
    with jax.enable_x64(True):
        a = arm_lib.load(arm_name)
        q = jnp.full((a.n_joints,), 0.3)
        f = jax.jit(lambda q: arm_lib.kinematics(a, q)).lower(q).compile()
        jax.block_until_ready(f(q))
        t0 = time.perf_counter()
        for _ in range(n):
            jax.block_until_ready(f(q))
    return 1e6 * (time.perf_counter() - t0) / n


def timed_batch(cfg, keys, sigmas, lanes="auto"):
    """(compile_s, run_s, result): AOT-compile run_batch's programs for a group of runs,
    then drive the chunks as run_batch does (lanes.drive, a host thread per group)."""
    t0 = time.perf_counter()
    b = runner.Batch(Reach(cfg), keys, sigmas, lanes=lanes).compile()
    t1 = time.perf_counter()
    res = b.run()
    return t1 - t0, time.perf_counter() - t1, res


def rows(a):
    """This process's rows: (kinematics us, [row dicts])."""
    out = [dict(kind="kinematics", emitters=a.emitters, us=kinematics_us())]
    if a.sweep_emitters and a.emitters not in a.sweep_emitters.split(","):
        return out
    for m in a.methods.split(","):
        cfg = rp.PoseConfig(method=m, n_per_cluster=a.targets, lwpr=dict(max_rfs=a.max_rfs))
        for r in (int(x) for x in a.runs.split(",")):
            keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(0), i))(jnp.arange(r))
            for ln in a.lanes.split(","):
                c, t, res = timed_batch(cfg, keys, SIGMAS, ln)
                out.append(dict(kind="sweep", method=m, emitters=a.emitters, runs=r,
                                lanes=lanes_lib.resolve(ln, cfg.learns), compile=c, run=t,
                                n=r * len(SIGMAS), moves=float(res.moves.mean()),
                                reached=float(res.reached.mean())))
                print(out[-1], flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="2,10", help="runs per cell, comma-separated")
    ap.add_argument("--methods", default="lm,naive,integrated")
    ap.add_argument("--targets", type=int, default=10, help="targets per cluster")
    ap.add_argument("--max-rfs", type=int, default=128)
    ap.add_argument("--lanes", default="auto", help="comma list of auto, vmap, loop")
    ap.add_argument("--emitters", default="off", choices=("on", "off", "both"),
                    help="XLA's CPU fusion emitters (jlearn's pose jobs: off)")
    ap.add_argument("--sweep-emitters", default="",
                    help="with --emitters both: the settings that time the sweep too (default both)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help="Markdown file (default results/bench/...)")
    a = ap.parse_args(argv)
    if a.child:
        with open(a.child, "w") as f:
            json.dump(rows(a), f)
        return
    out = a.out or os.path.join("results", "bench", f"reach_pose_sweep_{jax.default_backend()}.md")
    found = []
    for em in (("off", "on") if a.emitters == "both" else (a.emitters,)):
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tf:
            path = tf.name
        argv2 = [x for x in sys.argv[1:]]
        i = argv2.index("--emitters") if "--emitters" in argv2 else None
        if i is not None:
            del argv2[i:i + 2]
        subprocess.run([sys.executable, os.path.abspath(__file__), *argv2, "--emitters", em,
                        "--child", path], check=True)
        with open(path) as f:
            found += json.load(f)
        os.unlink(path)
    lines = ["# Pose sweep (reach_pose.run_batch): wall time", ""] + machine() + [
        "", "One kinematics pass of the 7-DoF arm (float64, compiled, one configuration):", "",
        "| XLA CPU fusion emitters | microseconds |", "|---|---:|"]
    lines += [f"| {r['emitters']} | {r['us']:.0f} |" for r in found if r["kind"] == "kinematics"]
    lines += ["", f"The sweep: {len(SIGMAS)} noise levels x runs per cell; {a.targets} targets per "
              f"cluster x 4 clusters; max_rfs {a.max_rfs}; float64; compile = ahead-of-time "
              "compile of the three programs; run = the chunked movement loop and the oracle; "
              "lanes: vmap (lockstep) or loop (one loop per lane, jlearn.runner.lanes).", "",
              "| method | emitters | lanes | runs per cell | runs | compile s | run s | "
              "run s per run | moves/target | reached |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in found:
        if r["kind"] == "sweep":
            lines.append(f"| {r['method']} | {r['emitters']} | {r['lanes']} | {r['runs']} | "
                         f"{r['n']} | {r['compile']:.1f} | {r['run']:.1f} | "
                         f"{r['run'] / r['n']:.3f} | {r['moves']:.2f} | {r['reached']:.3f} |")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
