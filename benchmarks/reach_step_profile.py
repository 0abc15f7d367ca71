"""Where a reaching movement's time goes: the parts of one movement, compiled alone.

For the planar reach (ReachConfig defaults) and the pose experiment (PoseConfig defaults,
7-DoF arm), one lane, float64: each part of a movement is compiled on its own and timed
in a loop of --iters calls inside one compiled program (so dispatch is not counted; the
least process CPU time of 5 such loops, which a shared machine's other jobs disturb less
than the wall time), on a
learner trained on --train samples of a run's kind. Parts: the kinematics pass, the
learner update, the model Jacobian (learner Jacobian + pseudo-inverse), the integrated
method's ascent (once per target), and a whole movement (the protocol's step, the state
machine, in the middle of an integrated run). Prints and writes
results/bench/reach_step_profile_<platform>.md. With --old PATH the same parts are timed
for the jlearn source tree at PATH (e.g. a git worktree of an earlier commit) in a
subprocess before this tree's, and the table shows both side by side.

  python benchmarks/reach_step_profile.py
  python benchmarks/reach_step_profile.py --old /tmp/main-old
  XLA_FLAGS=--xla_cpu_use_fusion_emitters=false python benchmarks/reach_step_profile.py --out ...
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time

import importlib

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from machine import cpu_model  # noqa: E402

from jlearn import arm as arm_lib  # noqa: E402
from jlearn import learner, reach  # noqa: E402
from jlearn import reach_pose as rp  # noqa: E402


def per_call_us(f, x, iters):
    """Microseconds per application of f inside a compiled fori_loop (x -> x): the least
    process CPU time of REPEATS calls of the loop (on a shared machine the wall time counts
    the other jobs; the CPU time much less so)."""
    g = jax.jit(lambda x: jax.lax.fori_loop(0, iters, lambda i, x: f(x), x)).lower(x).compile()
    jax.block_until_ready(g(x))
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.process_time()
        jax.block_until_ready(g(x))
        best = min(best, time.process_time() - t0)
    return 1e6 * best / iters


REPEATS = 5


def nudge(tree, v):
    """tree + 0 * v, so that a part's result feeds the loop carry (nothing is dead code)."""
    z = 0.0 * jnp.sum(v)
    return jax.tree.map(lambda a: a + z.astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a,
                        tree)


def protocol_parts(cfg, sigma):
    """(learner config, init(key) -> state, step(state) -> state, ascend(model, x)) of one
    looped run of cfg, the learner executing as the runner runs it, through the protocol
    object where the tree has one (jlearn.protocols), else through the module functions of
    the trees before it."""
    import jlearn

    # A tree before jlearn.protocols: its own module functions (an editable install could
    # otherwise lend it another tree's jlearn.protocols).
    if not os.path.isdir(os.path.join(os.path.dirname(jlearn.__file__), "protocols")):
        mod = importlib.import_module(type(cfg).__module__)
        return (cfg.learner_config(), lambda k: mod._init(cfg, k, sigma),
                lambda s: mod._step(cfg, s), lambda m, x: mod.ascend(cfg, m, x))
    from jlearn import runner
    from jlearn.protocols import reach as protocol

    p = protocol.Reach(cfg, runner.execution("loop"))
    return (p.learner(), lambda k: p.init(k, sigma), p.step,
            lambda m, x: protocol.ascend(cfg, p.learner(), m, x))


def profile(name, cfg, arm, q0, x_of, sigma, iters, train):
    """Rows (experiment, part, us) for one experiment."""
    lc, init, step, ascend = protocol_parts(cfg, sigma)
    key = jax.random.PRNGKey(0)
    n = arm.n_joints
    qs = jnp.asarray(q0) + 0.3 * jax.random.uniform(key, (train, n), minval=-1, maxval=1)
    xs = jax.vmap(x_of)(qs)

    def fit(m, i):
        return learner.update(lc, m, xs[i], qs[i])[0], None

    model = jax.jit(lambda m: jax.lax.scan(fit, m, jnp.arange(train))[0])(learner.init(lc, key))
    q, x = qs[0], xs[0]
    rows = []

    def add(part, us):
        rows.append((name, part, us))
        print(f"| {name} | {part} | {us:.1f} |", flush=True)

    add("kinematics pass", per_call_us(lambda q: nudge(q, arm_lib.kinematics(arm, q).pos), q, iters))
    add("learner update", per_call_us(lambda m: learner.update(lc, m, x, q)[0], model, iters))
    # A query feeds its input, not the model (a nudge of the model would add a model-sized
    # copy to every call).
    add("learner predict", per_call_us(lambda x: nudge(x, learner.predict(lc, model, x)[0]), x, iters))
    add("learner Jacobian", per_call_us(lambda x: nudge(x, learner.jacobian(lc, model, x)[1]), x, iters))
    add("ascent (once per target)", per_call_us(
        lambda x: nudge(x, ascend(model, x + 0.05)), x, max(iters // 10, 1)))
    s = init(key)
    s = jax.jit(lambda s: jax.lax.fori_loop(0, cfg.n_init + 40, lambda i, s: step(s), s))(s)
    add("whole movement (integrated run)", per_call_us(step, s, iters))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--train", type=int, default=300)
    ap.add_argument("--out", default=None)
    ap.add_argument("--old", default=None, help="a jlearn source tree to time first (its root)")
    ap.add_argument("--rows-json", default=None, help=argparse.SUPPRESS)  # --old's subprocess
    a = ap.parse_args(argv)
    out = a.out or os.path.join("results", "bench", f"reach_step_profile_{jax.default_backend()}.md")
    old = {}
    if a.old:
        env = {**os.environ, "PYTHONPATH": os.path.abspath(a.old)}
        res = subprocess.run([sys.executable, os.path.abspath(__file__), "--iters", str(a.iters),
                              "--train", str(a.train), "--rows-json", "-"], env=env,
                             capture_output=True, text=True, check=True)
        old = {(e, p): us for e, p, us in json.loads(res.stdout.strip().splitlines()[-1])}
    rows = []
    with jax.enable_x64(True):
        cfg = reach.ReachConfig(method="integrated")
        arm = cfg.arm_model()
        rows += profile("reach (planar3)", cfg, arm, jnp.asarray([0.3, 0.6, 0.9]),
                        lambda q: arm_lib.fk(arm, q), 0.03, a.iters, a.train)
        pc = rp.PoseConfig(method="integrated")
        parm = pc.arm_model()
        ref = rp.reference_orientation(pc)
        rows += profile("reach_pose (kuka_lwr)", pc, parm, jnp.asarray(pc.init_center),
                        lambda q: arm_lib.pose(parm, q, ref, pc.rot_scale), 0.004, a.iters,
                        a.train)
    if a.rows_json:
        print(json.dumps(rows))
        return
    d = jax.devices()
    lines = ["# A reaching movement's parts: microseconds per call", "",
             f"- command: `{' '.join([os.path.basename(sys.executable)] + sys.argv)}`",
             f"- platform: {jax.default_backend()} ({len(d)} x {d[0].device_kind}); CPU: "
             f"{cpu_model()}, {os.cpu_count()} cores; jax {jax.__version__}, Python "
             f"{platform.python_version()}; XLA_FLAGS: `{os.environ.get('XLA_FLAGS', '')}`",
             f"- date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; "
             f"load average at start: {os.getloadavg()[0]:.1f}",
             f"- one lane, float64, each part compiled alone and called {a.iters} times in a "
             f"compiled loop (least process CPU time of {REPEATS}); learner trained on {a.train} samples near the start "
             "configuration", ""]
    if old:
        lines += [f"- old: the tree at `{a.old}`, timed in a subprocess just before; new: this "
                  "tree", "", "| experiment | part | old us | new us | new / old |",
                  "|---|---|---:|---:|---:|"]
        lines += [f"| {e} | {p} | {old[(e, p)]:.1f} | {us:.1f} | {us / old[(e, p)]:.2f} |"
                  for e, p, us in rows]
    else:
        lines += ["| experiment | part | microseconds |", "|---|---|---:|"]
        lines += [f"| {e} | {p} | {us:.1f} |" for e, p, us in rows]
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
