"""Trace the reaching runs movement by movement and measure why targets stall at the cap.

For each method, runs of the paper sweep (keys fold_in(PRNGKey(seed), i), as `jlearn` draws
them) are stepped one movement at a time on the host (the protocol's `step`). A target is *capped*
when it used max_moves movements without being reached. For the trials of capped targets
the script records: whether the trial was accepted (the next movement starts from a lower
cost), the damping lambda, how far (wrapped joint-space norm, rad) the last accepted
configuration had moved from the configuration at which the Jacobian in use was estimated
(a finite-difference estimate is made at the accepted configuration of its probes; a model
Jacobian at the accepted configuration where it was taken), and at the target's last
trial the measured and the true (noise-free) error of the accepted configuration: a
measurement that happened to fall below the true error is a bar that later trials,
measured with fresh noise, rarely clear.

    python benchmarks/reach_stalls.py --runs 10 --sigma 0.03 --out results/reach/stalls.md
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from jlearn import arm, reach, runner  # noqa: E402
from jlearn.protocols import reach as protocol  # noqa: E402

METHODS = {"integrated": "hybrid", "integrated_once": "hybrid_once", "integrated_model": "model"}


def wrapped_norm(dq):
    return float(np.linalg.norm(np.mod(dq + np.pi, 2 * np.pi) - np.pi))


def trace_run(cfg, fk, key, sigma):
    """Per target: list of trials (accepted, lam before, distance from the estimate) and
    whether the target capped."""
    n = 3
    p = protocol.Reach(cfg, runner.execution("loop"))
    step, s = jax.jit(p.step), jax.jit(p.init)(key, sigma)
    targets, last = {}, {}
    q_est = None
    prev = None
    while int(s.t) < cfg.n_targets:
        t, ph = int(s.t), int(s.phase)
        q_acc, cost, lam = np.asarray(s.lms.q), float(s.lms.cost), float(s.lms.lam)
        if prev is not None:  # label the previous movement now that its successor is known
            pt, pph, pcost, plam, pdist = prev
            if pph == n + 1:
                acc = (t == pt) and cost < pcost
                targets.setdefault(pt, []).append((acc, plam, pdist))
        if ph == protocol.INIT:
            q_est = None
        dist = wrapped_norm(q_acc - q_est) if q_est is not None else 0.0
        prev = (t, ph, cost, lam, dist)
        if ph == n + 1:
            x_d = np.asarray(s.targets[t])
            true = float(np.linalg.norm(x_d - np.asarray(fk(q_acc))))
            last[t] = (float(np.linalg.norm(np.asarray(s.lms.r))), true, dist)
        J_before = np.asarray(s.J)
        s = step(s)
        # A new Jacobian in use from now on: estimated at the accepted configuration.
        if int(s.t) == t and not np.array_equal(np.asarray(s.J), J_before):
            q_est = np.asarray(s.lms.q)
    return targets, last


def summarize(cfg, runs_targets, moves):
    capped, rej_frac, lam_end, dist_last, meas, true = 0, [], [], [], [], []
    for r, (targets, last) in enumerate(runs_targets):
        for t, trials in targets.items():
            if moves[r][t] < cfg.max_moves or not trials:
                continue
            capped += 1
            acc = np.array([a for a, _, _ in trials])
            rej_frac.append(1 - acc.mean())
            lam_end.append(trials[-1][1])
            m, tr, d = last[t]
            meas.append(m)
            true.append(tr)
            dist_last.append(d)
    med = lambda v: float(np.median(v)) if len(v) else float("nan")  # noqa: E731
    meas, true = np.asarray(meas), np.asarray(true)
    return dict(capped=capped, rejected=med(rej_frac), lam_end=med(lam_end),
                dist_median=med(dist_last), moved=float(np.mean(np.asarray(dist_last) > 0.05)) if capped else float("nan"),
                meas=med(meas), true=med(true),
                lucky=float(np.mean(meas < true)) if capped else float("nan"),
                true_over_tol=float(np.mean(true > cfg.tol)) if capped else float("nan"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--sigma", type=float, default=0.03)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wrap", default="all")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    rows = []
    t0 = time.time()
    with jax.enable_x64(True):
        for name in a.methods.split(","):
            cfg = reach.ReachConfig(method="integrated", jacobian=METHODS[name], wrap=a.wrap)
            a_ = cfg.arm_model()
            fk = jax.jit(lambda q: arm.fk(a_, q))
            keys = [jax.random.fold_in(jax.random.PRNGKey(a.seed), i) for i in range(a.runs)]
            runs = [trace_run(cfg, fk, k, a.sigma) for k in keys]
            # The traced runs' own counts (reach.run: the same one-run program as the
            # trace); the batched program's beside them (a batch of several runs is
            # compiled differently from one run, and rounding can flip a decision).
            moves = np.stack([np.asarray(reach.run(cfg, k, a.sigma).moves) for k in keys])
            batch = np.asarray(reach.run_batch(cfg, jnp.stack(keys), [a.sigma]).moves)[0]
            row = summarize(cfg, runs, moves)
            row.update(method=name, targets=moves.size, capped_run_batch=int((batch >= cfg.max_moves).sum()))
            rows.append(row)
            print(row, flush=True)
    head = ("| method | targets | capped | capped (run_batch) | trials rejected (median over capped "
            "targets) | lambda at the last trial (median) | moved since the estimate at the last trial: "
            "median rad / fraction > 0.05 rad | accepted error at the last trial, measured / true "
            "(median, dm) | measured < true | true > tol |\n|---|---|---|---|---|---|---|---|---|---|")
    lines = [f"| {r['method']} | {r['targets']} | {r['capped']} | {r['capped_run_batch']} | "
             f"{r['rejected']:.2f} | {r['lam_end']:.3g} | {r['dist_median']:.2f} / {r['moved']:.2f} | "
             f"{r['meas']:.3f} / {r['true']:.3f} | {r['lucky']:.2f} | {r['true_over_tol']:.2f} |"
             for r in rows]
    text = "\n".join([
        "# Why reaching targets stall at the cap (traced movement by movement)", "",
        f"Command: `python benchmarks/reach_stalls.py --runs {a.runs} --sigma {a.sigma} --seed {a.seed} "
        f"--wrap {a.wrap}{' --out ' + a.out if a.out else ''}` ({time.time() - t0:.0f} s; float64, the "
        "paper sweep's keys and defaults).", "",
        "A capped target used max_moves movements without being reached. q_est: the accepted "
        "configuration at which the Jacobian in use was estimated (finite differences: where its "
        "probes were taken; model: where it was read). `capped (run_batch)`: the same runs as one "
        "batched program (XLA compiles a batch of several runs differently from one run, and in "
        "a closed loop a rounding difference can flip a decision later on). Accepted error: the "
        "measured error of the last accepted configuration, which every trial must beat, and its "
        "noise-free error.", "", head, *lines, ""])
    print(text)
    if a.out:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
