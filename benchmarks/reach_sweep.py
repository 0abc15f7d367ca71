"""Wall time of the reaching sweep (jlearn.reach.run_batch), compile and run apart.

Modes (combinable):
  --app           the `jlearn` command itself (the default sweep and its report), end to
                  end in a subprocess: with an empty compilation cache, then warm; with
                  --old REV the same for a git worktree of REV, alternated, in one run;
                  --app-args "-cd sweeps -cn seeds_100" times that command instead (the
                  jobs' own times from their log lines too)
  default         the paper sweep: lm, naive, integrated (hybrid), integrated
                  jacobian=hybrid_once and jacobian=model x 3 noise levels x 10
                  runs x 200 targets, end to end including compile, plus sanity
                  figures (movements over the last 100 targets, fraction
                  reached, Tp, RFs, overflow), in each --precision.
  --runs 10,100   wall time for that many runs per cell (cell = method x sigma).
  --devices 1,2,4 the --runs sizes (default 1000,10000) sharded over the first
                  N local devices (multi-GPU scaling, issue 6).

--lanes vmap,loop times each variant with the lanes advancing in lockstep and in
one loop per lane (jlearn.runner.lanes; run_batch's "auto" picks per backend and method).
--threads 1,auto times looped lanes driven from one host thread and from one per core
(lanes.host_parts, run_batch's choice), and checks that both give the same arrays.
--kernel fused,xla times each variant with the learner through the fused per-sample LWPR
kernel and through lwpr's XLA path (run_batch's fused=True / False; default: fused only).
--fused-check 100 runs every learning variant of --methods with that many runs per cell
through both kernels on the same keys and tests, per noise level, that they agree in
distribution: movements per target over the last 100 targets of each run, paired on the
run (paired t and Wilcoxon signed-rank), the share of runs that are identical, and the
run times of both.

Writes a Markdown table to results/bench/reach_sweep_<platform>.md.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import os
import platform
import re
import resource
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from jlearn import reach, runner
from jlearn.protocols.reach import Reach
from jlearn.runner import lanes as lanes_lib
from machine import cpu_model

VARIANTS = {
    "lm": dict(method="lm"),
    "naive": dict(method="naive"),
    "integrated": dict(method="integrated", jacobian="hybrid"),
    "integrated-once": dict(method="integrated", jacobian="hybrid_once"),
    "integrated-model": dict(method="integrated", jacobian="model"),
    # not in the default sweep (pass --methods): variants for comparison
    "integrated-lamreset": dict(method="integrated", jacobian="hybrid", fd_lam_reset=True),
    "integrated-true": dict(method="integrated", jacobian="true"),
    "integrated-broyden": dict(method="integrated", jacobian="broyden"),
}
DEFAULT = ("lm", "naive", "integrated", "integrated-once", "integrated-model")
SIGMAS = (0.005, 0.03, 0.06)


def machine() -> list[str]:
    cpu = cpu_model()
    d = jax.devices()
    return [
        f"- command: `{' '.join([os.path.basename(sys.executable)] + sys.argv)}`",
        f"- platform: {jax.default_backend()} ({len(d)} x {d[0].device_kind}); "
        f"CPU: {cpu}, {os.cpu_count()} cores; jax {jax.__version__}, Python {platform.python_version()}",
        f"- date: {datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- load average at start: {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else "",
    ]


CPU_TIMES = []  # (compile, run) process CPU seconds of each timed_batch call


def timed_batch(cfg, keys, sigmas, devices=None, lanes="auto", threads="auto", fused=True):
    """(compile_s, run_s, result): AOT-compile run_batch's programs (initial
    states, a chunk of movements, results) for a group of runs, then drive the
    chunks as run_batch does (lanes.drive: looped lanes on a CPU in one group per
    core, a host thread each; wall seconds; process CPU seconds are appended to
    CPU_TIMES, a load-independent check on a shared machine). lanes as in
    run_batch ("auto" resolves as there); threads: host threads (groups of runs),
    "auto" as run_batch chooses; fused: the LWPR kernel (run_batch's fused)."""
    shard = devices is None or len(devices) > 1
    t0, p0 = time.perf_counter(), time.process_time()
    b = runner.Batch(Reach(cfg), keys, sigmas, shard=shard, devices=devices, lanes=lanes,
                     parts=None if threads == "auto" else int(threads), fused=fused).compile()
    t1, p1 = time.perf_counter(), time.process_time()
    res = b.run()
    t2, p2 = time.perf_counter(), time.process_time()
    CPU_TIMES.append((p1 - p0, p2 - p1))
    return t1 - t0, t2 - t1, res


def sanity(name, res, lines):
    from scipy import stats

    m = res.moves
    for i, sg in enumerate(SIGMAS):
        last = m[i, :, 100:].mean(1)  # per run
        ci = stats.t.ppf(0.975, len(last) - 1) * last.std(ddof=1) / np.sqrt(len(last)) if len(last) > 1 else np.nan
        C = int(res.cluster.max()) + 1
        tp = m[i].reshape(m.shape[1], -1, C).sum(1).mean(0)
        lines.append(f"| {name} | {sg} | {last.mean():.2f} +- {ci:.2f} | {res.reached[i].mean():.3f} | "
                     f"{'/'.join(f'{v:.0f}' for v in tp)} | {int(res.n_rfs[i, :, -1].max())} | "
                     f"{int(res.n_overflow[i].max())} |")


def welch_paired(res_a, res_b, lines):
    from scipy import stats

    for i, sg in enumerate(SIGMAS):
        a, b = res_a.moves[i, :, 100:], res_b.moves[i, :, 100:]
        w = stats.ttest_ind(a.ravel(), b.ravel(), equal_var=False)
        p = stats.ttest_rel(a.mean(1), b.mean(1))
        lines.append(f"| {sg} | {a.mean():.2f} | {b.mean():.2f} | {w.pvalue:.2g} | {p.pvalue:.2g} |")


def fused_check(cfgs, R, lines, flush):
    """Each learning variant through the fused kernel and lwpr's XLA path on the same R keys
    per cell: per noise level, movements per target over the last 100 targets, the paired
    tests of the two (on the run), the identical runs, and the run times."""
    from scipy import stats

    keys = jax.random.split(jax.random.PRNGKey(2), R)
    lines += [f"## The fused LWPR kernel against lwpr's XLA path: {R} runs per cell, the same keys",
              "", "Movements per target over the last 100 targets (mean over runs); p: paired "
              "on the run (t test; Wilcoxon signed-rank over the runs that differ); identical: "
              "runs whose every movement count is equal; run: the batch's run time (compiled "
              "apart) with each kernel.", "",
              "| variant | sigma | fused | xla | paired t p | Wilcoxon p | identical runs | "
              "run fused (s) | run xla (s) |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m, cfg in cfgs.items():
        if not cfg.learns:
            continue
        _, rf, a = timed_batch(cfg, keys, jnp.asarray(SIGMAS), fused=True)
        _, rx, b = timed_batch(cfg, keys, jnp.asarray(SIGMAS), fused=False)
        for i, sg in enumerate(SIGMAS):
            fa, fb = a.moves[i, :, 100:].mean(1), b.moves[i, :, 100:].mean(1)
            same = np.all(a.moves[i] == b.moves[i], axis=-1)
            t = stats.ttest_rel(fa, fb).pvalue if np.any(fa != fb) else 1.0
            w = stats.wilcoxon(fa, fb).pvalue if np.any(fa != fb) else 1.0
            lines.append(f"| {m} | {sg} | {fa.mean():.3f} | {fb.mean():.3f} | {t:.3g} | {w:.3g} | "
                         f"{same.mean():.2f} | {rf:.2f} | {rx:.2f} |")
            print(lines[-1], flush=True)
        flush()
    lines.append("")


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _jlearn(tree, out, cache, extra=(), log_path=None):
    """(wall seconds, CPU seconds, {job label: its own seconds}) of `python -m jlearn
    out=OUT jax.cache_dir=CACHE EXTRA` run in tree (its own code and configs), progress bars
    on as a user sees them; the log is kept at log_path (default: beside out). CPU: the process's user + system
    time (what the machine's other jobs disturb least)."""
    env = dict(os.environ, PYTHONPATH=tree)
    cmd = [sys.executable, "-m", "jlearn", *extra, f"out={out}", f"jax.cache_dir={cache}"]
    log_path = log_path or out + ".log"
    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    with open(log_path, "w") as log:
        rc = subprocess.run(cmd, cwd=tree, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    dt, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} in {tree} failed (rc {rc}); see {log_path}")
    with open(log_path) as log:
        # (the bars of older trees drawn into a log precede a line with \r)
        jobs = dict(re.findall(r"\[jlearn\] ([^:\n\r]+):[^\n]*?, ([0-9.]+) s -> ", log.read()))
    return dt, cpu, {k: float(v) for k, v in jobs.items()}


def app_times(old, reps, lines, flush, extra=(), keep=None, warm_too=True):
    """The default sweep (or `jlearn EXTRA`) end to end: for each code tree an empty cache
    (cold), then the same cache with a fresh output folder (warm); trees alternated, reps
    times; then each job's own time (its log line) per tree and cache. keep: the folder the
    first cold run of this tree writes to (e.g. the committed results the command makes);
    warm_too=False: the empty cache only."""
    tmp = tempfile.mkdtemp(prefix="jlearn-bench-")
    trees = [("this tree", ROOT)]
    wt = None
    if old:
        wt = os.path.join(tmp, "old")
        subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", wt, old], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rev = subprocess.run(["git", "-C", wt, "rev-parse", "--short", "HEAD"], check=True,
                             capture_output=True, text=True).stdout.strip()
        trees.append((f"old ({rev})", wt))
    what = f"`jlearn {' '.join(extra)}`" if extra else "the default sweep and its report"
    lines += [f"## `jlearn` end to end ({what}, progress bars on)", "",
              "| code | repeat | empty cache (s) | warm cache (s) | CPU, empty / warm (s) | "
              "load average before |", "|---|---|---:|---:|---:|---|"]
    jobs = {}  # (tree, cache) -> {job: [seconds per repeat]}
    try:
        for i in range(reps):
            for label, tree in (trees if i % 2 == 0 else trees[::-1]):
                cache = os.path.join(tmp, f"cache-{i}-{len(label)}")
                load = os.getloadavg()[0]
                dest = (os.path.abspath(keep) if keep and i == 0 and tree == ROOT
                        else os.path.join(tmp, f"out-{i}-{len(label)}-cold"))
                cold, cc, jc = _jlearn(tree, dest, cache, extra,
                                       os.path.join(tmp, f"out-{i}-{len(label)}-cold.log"))
                warm, cw, jw = (_jlearn(tree, os.path.join(tmp, f"out-{i}-{len(label)}-warm"),
                                        cache, extra) if warm_too else (float("nan"),) * 2 + ({},))
                for c, j in (("empty", jc), ("warm", jw)):
                    for k, v in j.items():
                        jobs.setdefault((label, c), {}).setdefault(k, []).append(v)
                lines.append(f"| {label} | {i + 1} | {cold:.1f} | {warm:.1f} | {cc:.1f} / {cw:.1f} | "
                             f"{load:.1f} |")
                print(lines[-1], flush=True)
                flush()
    finally:
        if wt:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", wt],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        shutil.rmtree(tmp, ignore_errors=True)
    names = sorted({k for j in jobs.values() for k in j})
    if names:
        cols = sorted(jobs)
        lines += ["", "Each job's own time (its log line: the batch, compiling included; median "
                  "over repeats), seconds:", "",
                  "| job | " + " | ".join(f"{t}, {c} cache" for t, c in cols) + " |",
                  "|---|" + "---:|" * len(cols)]
        for n in names:
            lines.append(f"| {n} | " + " | ".join(
                f"{np.median(jobs[c][n]):.1f}" if n in jobs[c] else "-" for c in cols) + " |")
    lines.append("")
    flush()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--app", action="store_true", help="time the `jlearn` command end to end")
    ap.add_argument("--old", default="", help="with --app: also a git worktree of this revision")
    ap.add_argument("--app-reps", type=int, default=1)
    ap.add_argument("--app-out", default=None,
                    help="with --app: the folder this tree's first empty-cache run writes to")
    ap.add_argument("--app-no-warm", action="store_true", help="with --app: the empty cache only")
    ap.add_argument("--app-args", default="", help='with --app: the jlearn arguments, e.g. '
                    '"-cd sweeps -cn seeds_100" (default: none, the default sweep)')
    ap.add_argument("--lanes", default="auto", help="comma list of auto, vmap, loop")
    ap.add_argument("--threads", default="auto",
                    help="comma list of host thread counts for looped lanes (1, 2, auto)")
    ap.add_argument("--no-sweep", action="store_true", help="skip the 10-run chapter sweep")
    ap.add_argument("--sweep-runs", type=int, default=10)
    ap.add_argument("--runs", default="", help="comma list of runs per cell to time, e.g. 10,100,1000,10000")
    ap.add_argument("--devices", default="", help="comma list of device counts for the scaling table")
    ap.add_argument("--methods", default=",".join(DEFAULT), help=f"comma list of {list(VARIANTS)}")
    ap.add_argument("--big-methods", default="",
                    help="variants timed at the --runs sizes >= 10000 (default: --methods)")
    ap.add_argument("--n-per-cluster", type=int, default=50)
    ap.add_argument("--max-rfs", type=int, default=None)
    ap.add_argument("--precision", default="float64", help="comma list of float64, float32")
    ap.add_argument("--kernel", default="fused", help="comma list of fused, xla (the LWPR kernel)")
    ap.add_argument("--fused-check", type=int, default=0,
                    help="runs per cell of the fused-vs-XLA agreement table (0: none)")
    ap.add_argument("--out", default=None, help="output .md (default results/bench/reach_sweep_<platform>.md)")
    args = ap.parse_args(argv)
    kernels = [k for k in args.kernel.split(",") if k]
    for k in kernels:
        if k not in ("fused", "xla"):
            raise SystemExit(f"--kernel {k!r}: expected fused or xla")

    methods = [m for m in args.methods.split(",") if m]
    big_methods = [m for m in (args.big_methods or args.methods).split(",") if m]
    out = args.out or os.path.join("results", "bench", f"reach_sweep_{jax.default_backend()}.md")
    os.makedirs(os.path.dirname(out), exist_ok=True)

    def flush():
        """Write the table so far: a run cut short by a time limit keeps its rows."""
        with open(out, "w") as f:
            f.write("\n".join(lines) + "\n")

    extra = dict(n_per_cluster=args.n_per_cluster)
    if args.max_rfs:
        extra["lwpr"] = dict(max_rfs=args.max_rfs)
    precisions = [p for p in args.precision.split(",") if p]
    cfgs = {(f"{m} {p}" if len(precisions) > 1 else m): reach.ReachConfig(**VARIANTS[m], precision=p, **extra)
            for p in precisions for m in methods}
    sig = jnp.asarray(SIGMAS)
    lines = ["# Reaching sweep: wall time", ""] + [x for x in machine() if x] + [""]
    modes = [lanes_lib.check(m) for m in args.lanes.split(",") if m]
    threads = [t for t in args.threads.split(",") if t]
    for t in threads:
        if t != "auto" and not (t.isdigit() and int(t) >= 1):
            raise SystemExit(f"--threads {t!r}: expected a count >= 1 or 'auto'")
    runs_of = [(lm_, th, k) for lm_ in modes for th in threads for k in kernels]

    if args.app:
        app_times(args.old, args.app_reps, lines, flush, shlex.split(args.app_args), args.app_out,
                  not args.app_no_warm)

    if not args.no_sweep:
        R = args.sweep_runs
        keys = jax.random.split(jax.random.PRNGKey(0), R)
        lines += [f"## The chapter's sweep: {len(methods)} variants x {len(SIGMAS)} noise levels x {R} runs x "
                  f"{next(iter(cfgs.values())).n_targets} targets", "",
                  "| variant | compile (s) | run (s) | total (s) | compile / run, process CPU (s) |",
                  "|---|---|---|---|---|"]
        results, tc, tr = {}, 0.0, 0.0
        t_all = time.perf_counter()
        by_mode, by_threads = {}, {}
        for m, cfg in cfgs.items():
            for lm_, th, k in runs_of:
                c, r, res = timed_batch(cfg, keys, sig, lanes=lm_, threads=th, fused=k == "fused")
                mode = lanes_lib.resolve(lm_, cfg.learns)
                results.setdefault(m, res)
                by_mode.setdefault(m, {}).setdefault(mode, res)
                by_threads.setdefault(m, {})[th] = res
                if (lm_, th, k) == runs_of[0]:
                    tc, tr = tc + c, tr + r
                pc, pr = CPU_TIMES[-1]
                tag = f" [{lm_ if lm_ == mode else f'{lm_}: {mode}'}]" if len(modes) > 1 or lm_ != "auto" else ""
                if len(threads) > 1:
                    tag += f" [threads {th}]"
                if len(kernels) > 1:
                    tag += f" [{k}]"
                lines.append(f"| {m}{tag} | {c:.1f} | {r:.1f} | {c + r:.1f} | {pc:.1f} / {pr:.1f} |")
                print(lines[-1], flush=True)
                flush()
        t_all = time.perf_counter() - t_all
        pcs = np.sum(CPU_TIMES[::len(runs_of)][-len(cfgs):], axis=0)
        first = (f" [threads {runs_of[0][1]}]" if len(threads) > 1 else "") + (
            f" [{runs_of[0][2]}]" if len(kernels) > 1 else "")  # sums the first of each
        lines += [f"| **all**{first} | {tc:.1f} | {tr:.1f} | {tc + tr:.1f} (end to end {t_all:.1f}) | "
                  f"{pcs[0]:.1f} / {pcs[1]:.1f} |", "",
                  "Sanity figures (mean over runs; CI over runs of the per-run mean; Tp = movements "
                  "per cluster, the chapter's totals; max_moves = "
                  f"{next(iter(cfgs.values())).max_moves}):", "",
                  "| variant | sigma | moves/target, last 100 (95% CI) | reached | Tp per cluster | RFs (max) | overflow (max) |",
                  "|---|---|---|---|---|---|---|"]
        for m, res in results.items():
            sanity(m, res, lines)
        if len(threads) > 1:
            lines += ["", f"The same runs driven from {' and '.join(threads)} host thread(s): arrays "
                      "equal to the first's (moves, errors, RF counts, all fields):", "",
                      "| variant | " + " | ".join(f"threads {t}" for t in threads[1:]) + " |",
                      "|---|" + "---|" * (len(threads) - 1)]
            for m, d in by_threads.items():
                ref = d[threads[0]]
                same = [all(np.array_equal(np.asarray(getattr(ref, f)), np.asarray(getattr(d[t], f)),
                                           equal_nan=True) for f in ref._fields) for t in threads[1:]]
                lines.append(f"| {m} | " + " | ".join("equal" if e else "DIFFERENT" for e in same) + " |")
        pairs = [(m, d["vmap"], d["loop"]) for m, d in by_mode.items() if {"vmap", "loop"} <= set(d)]
        if pairs:
            lines += ["", "The same runs with the lanes in lockstep (vmap) and one loop per lane "
                      "(loop): fraction of targets whose movement count is equal, largest "
                      "difference of a final error, and movements per target of each:", "",
                      "| variant | moves equal | max error difference | moves/target vmap | loop |",
                      "|---|---:|---:|---:|---:|"]
            for m, a, b in pairs:
                lines.append(f"| {m} | {np.mean(a.moves == b.moves):.4f} | "
                             f"{np.max(np.abs(a.error - b.error)):.2g} | {a.moves.mean():.3f} | "
                             f"{b.moves.mean():.3f} |")
        for p in precisions:
            suffix = f" {p}" if len(precisions) > 1 else ""
            a, b = results.get("naive" + suffix), results.get("integrated" + suffix)
            if a is not None and b is not None:
                lines += ["", f"naive vs integrated on the last 100 targets ({p}):", "",
                          "| sigma | naive | integrated | Welch p | paired p (run means) |", "|---|---|---|---|---|"]
                welch_paired(a, b, lines)
        lines.append("")
        print("\n".join(lines[-30:]), flush=True)

    if args.fused_check:
        fused_check(cfgs, args.fused_check, lines, flush)

    if args.runs and not args.devices:
        lines += ["## Runs per cell (3 noise levels per call)", "",
                  "| variant | runs per cell | compile (s) | run (s) | run per run-cell (ms) |", "|---|---|---|---|---|"]
        for R in [int(x) for x in args.runs.split(",")]:
            keys = jax.random.split(jax.random.PRNGKey(1), R)
            for m, cfg in cfgs.items():
                if R >= 10000 and m.split(" ")[0] not in big_methods:
                    continue
                for lm_, k in itertools.product(modes, kernels):
                    c, r, _ = timed_batch(cfg, keys, sig, lanes=lm_, fused=k == "fused")
                    tag = f" [{lanes_lib.resolve(lm_, cfg.learns)}]" + (
                        f" [{k}]" if len(kernels) > 1 else "")
                    lines.append(f"| {m}{tag} | {R} | {c:.1f} | {r:.2f} | "
                                 f"{1e3 * r / (R * len(SIGMAS)):.2f} |")
                    print(lines[-1], flush=True)
                    flush()
        lines.append("")

    if args.devices:
        sizes = [int(x) for x in (args.runs or "1000,10000").split(",")]
        devs = jax.local_devices()
        lines += ["## Multi-device scaling (run axis sharded)", "",
                  "| variant | runs per cell | devices | compile (s) | run (s) | speed-up vs 1 |", "|---|---|---|---|---|---|"]
        for R in sizes:
            keys = jax.random.split(jax.random.PRNGKey(1), R)
            for m, cfg in cfgs.items():
                base = None
                for nd in [int(x) for x in args.devices.split(",")]:
                    if nd > len(devs):
                        lines.append(f"| {m} | {R} | {nd} | - | - | only {len(devs)} devices |")
                        continue
                    c, r, _ = timed_batch(cfg, keys, sig, devices=devs[:nd])
                    base = r if nd == 1 else base
                    sp = f"{base / r:.2f}" if base else "-"
                    lines.append(f"| {m} | {R} | {nd} | {c:.1f} | {r:.2f} | {sp} |")
                    print(lines[-1], flush=True)
                    flush()
        lines.append("")

    flush()
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
