"""Where the time of a vmapped LWPR update goes: a profiler trace, per kernel.

Runs the jitted vmap(fit) of benchmarks/lwpr_throughput.py (B trained models,
each on its own stream) once untimed, once timed, and once under
`jax.profiler.trace`, then sums the trace's device events (GPU kernels and
copies; on the CPU, XLA's thunks) by name and maps each name to the jlearn
source line it was compiled from (the optimized HLO's metadata). Prints a
Markdown table and writes results/bench/lwpr_profile_<platform>.md.

    python benchmarks/lwpr_profile.py --task cross --batches 1,8192 --set chunk_buckets=1
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import datetime
import glob
import gzip
import json
import os
import platform
import re
import shlex
import sys
import tempfile
import time

import numpy as np
from machine import cpu_model


def parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="cross", choices=["cross", "map3"])
    p.add_argument("--batches", default="1,8192", help="comma list of B")
    p.add_argument("--steps", type=int, default=200, help="updates per model")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="LWPRConfig or Execution field for this run, e.g. chunk_buckets=1 (repeatable)")
    p.add_argument("--top", type=int, default=15, help="kernels listed per run")
    p.add_argument("--out", default="results/bench", help="output folder")
    p.add_argument("--hlo", action="store_true", help="also write each run's optimized HLO")
    p.add_argument("--append", action="store_true", help="append to the output file")
    p.add_argument("--command-buffers", action="store_true",
                   help="keep XLA's GPU command buffers (CUDA graphs), whose kernels the "
                        "trace shows only as one event per graph")
    return p.parse_args()


# Host-side bookkeeping events of the CPU runtime, which are not work.
_HOST_NOISE = ("ThreadpoolListener", "ThunkExecutor", "end: ")


def device_events(trace_dir):
    """(name, duration in us) of every device event in the trace under trace_dir:
    the CUDA streams' events, or on the CPU those of XLA's client and worker threads."""
    path = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.trace.json.gz")))[-1]
    with gzip.open(path) as f:
        ev = json.load(f)["traceEvents"]
    procs = {e["pid"]: e["args"]["name"] for e in ev
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in ev
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    gpu = {p for p, n in procs.items() if "GPU" in n.upper()}
    # A GPU process also has summary lines (modules, ops, steps) over the
    # same time; the CUDA streams alone hold each kernel and copy once.
    streams = {k for k, n in threads.items() if k[0] in gpu and n.startswith("Stream")}
    out = []
    for e in ev:
        if e.get("ph") != "X":
            continue
        th = threads.get((e["pid"], e["tid"]), "")
        if gpu:
            if e["pid"] in gpu and (not streams or (e["pid"], e["tid"]) in streams):
                # A kernel's event names the HLO instruction it runs, where known.
                op = (e.get("args") or {}).get("hlo_op") or e["name"]
                out.append((op, float(e.get("dur", 0.0))))
        elif ("XLAPjRtCpuClient" in th or "XLAEigen" in th) and not e["name"].startswith(_HOST_NOISE):
            out.append((e["name"], float(e.get("dur", 0.0))))
    return out, bool(gpu)


CONTAINER = "(loop or branch: its body's events are counted)"
_HLO_LINE = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{([^}]*)\}")


def hlo_sources(text):
    """Instruction name -> 'file:line function' of the innermost traced
    frame (the optimized HLO's stack-frame tables), else its op_name."""
    section, tables = None, {"FileNames": {}, "FunctionNames": {}, "FileLocations": {},
                             "StackFrames": {}}
    src = {}
    for line in text.splitlines():
        if line in tables:
            section = line
            continue
        if section:
            m = re.match(r"^(\d+) (.*)$", line)
            if m:
                tables[section][int(m.group(1))] = m.group(2)
                continue
            section = None
        m = _HLO_LINE.match(line)
        if m:
            src.setdefault(m.group(1), m.group(2))
    field = lambda s, k: re.search(k + r"=(\d+)", s)  # noqa: E731

    def describe(meta):
        fr = field(meta, "stack_frame_id")
        loc = tables["FileLocations"].get(int(field(tables["StackFrames"].get(
            int(fr.group(1)), ""), "file_location_id").group(1))) if fr else None
        if loc:
            name = tables["FileNames"].get(int(field(loc, "file_name_id").group(1)), "")
            fn = tables["FunctionNames"].get(int(field(loc, "function_name_id").group(1)), "")
            return f"{os.path.basename(name.strip(chr(34)))}:{field(loc, 'line').group(1)} {fn.strip(chr(34))}"
        op = re.search(r'op_name="([^"]*)"', meta)
        return op.group(1).split("/")[-1] if op else ""

    out = {}
    # Loops and conditionals: their events span their bodies' events.
    for m in re.finditer(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?\s(while|conditional|call)\(",
                         text, re.M):
        out[m.group(1)] = CONTAINER
    for name, meta in src.items():
        try:
            desc = describe(meta)
        except (AttributeError, ValueError):
            desc = ""
        for key in (name, name.replace(".", "_"), name.replace("-", "_")):
            out.setdefault(key, desc)
    return out


def main():
    args = parse()
    if not args.command_buffers:
        # Before jax starts its backend: one event per kernel, not per graph.
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + " --xla_gpu_enable_command_buffer=").strip()
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from lwpr_throughput import TASKS

    from jlearn.learners import datasets as ds
    from jlearn import lwpr

    task = TASKS[args.task]
    kw, ekw = dict(task["cfg"]), {}
    defaults = lwpr.LWPRConfig(n_in=1, n_out=1)
    for s in args.set:
        name, _, val = s.partition("=")
        if name in {f.name for f in dataclasses.fields(lwpr.Execution)}:
            dst, kind = ekw, type(getattr(lwpr.Execution(), name))
        elif name in {f.name for f in dataclasses.fields(lwpr.LWPRConfig)}:
            dst, kind = kw, type(getattr(defaults, name))
        else:
            raise SystemExit(f"--set {s!r}: neither LWPRConfig nor Execution has {name!r}")
        dst[name] = val.lower() in ("1", "true") if kind is bool else kind(val)
    cfg = lwpr.LWPRConfig(**kw)
    ex = lwpr.Execution(**ekw)

    rng = np.random.default_rng(0)
    data = getattr(ds, task["data"])
    X, Y = data(rng, 500)
    Xs, Ys = ds.epochs(rng, X, Y, 20)
    st = jax.jit(lambda s, X, Y: lwpr.fit(cfg, s, X, Y, execution=ex))(
        lwpr.init(cfg), jnp.asarray(Xs), jnp.asarray(Ys))
    run = jax.jit(jax.vmap(lambda s, X, Y: lwpr.fit(cfg, s, X, Y, execution=ex)))
    gen = jax.jit(jax.vmap(lambda k: data(k, args.steps)))

    dev = jax.devices()[0]
    plat = dev.platform
    cmd = " ".join(shlex.quote(a) for a in [os.path.basename(sys.executable)] + sys.argv)
    sets = ", ".join(args.set) or "task defaults"
    if plat == "gpu" and not args.command_buffers:
        sets += ", no command buffers"
    lines = [f"## {args.task}, {sets} ({plat}, float32)", "",
             f"- command: `{cmd}`",
             f"- device: {dev.device_kind}; CPU: {cpu_model()}; jax {jax.__version__}, "
             f"Python {platform.python_version()}, date "
             f"{datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}", ""]
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"lwpr_profile_{plat}.md")
    old = open(path).read().rstrip("\n") + "\n" if (args.append and os.path.exists(path)) else (
        "# Where the LWPR update's time goes (benchmarks/lwpr_profile.py)\n\n"
        "Device time per update step of the vmapped `fit`, summed by kernel (on the CPU: by XLA "
        "thunk), from one traced call; 'source' is the jlearn line the kernel was compiled from "
        "(its fusion's root). 'busy' is the sum of the device events; 'wall' the untraced "
        "call's time. Where busy is far below wall, the step waits on launches and on the "
        "host (loop conditions, branch indices).\n")

    for B in [int(b) for b in args.batches.split(",")]:
        keys = jax.random.split(jax.random.PRNGKey(1), B)
        Xb, Yb = gen(keys)
        sb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), st)
        hlo = run.lower(sb, Xb, Yb).compile().as_text()
        src = hlo_sources(hlo)
        if args.hlo:
            with open(os.path.join(args.out, f"lwpr_profile_{args.task}_B{B}.hlo.txt"), "w") as f:
                f.write(hlo)
        jax.block_until_ready(run(sb, Xb, Yb))
        t0 = time.perf_counter()
        jax.block_until_ready(run(sb, Xb, Yb))
        wall = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d):
                jax.block_until_ready(run(sb, Xb, Yb))
            events, on_gpu = device_events(d)
        tot = collections.defaultdict(float)
        cnt = collections.Counter()
        for name, dur in events:
            if src.get(name) == CONTAINER:
                continue
            tot[name] += dur
            cnt[name] += 1
        busy = sum(tot.values())
        T = args.steps
        by_src = collections.defaultdict(float)
        for name, t in tot.items():
            by_src[src.get(name, "").split(".<locals>")[0] or "(unmapped)"] += t
        start = len(lines)
        lines += [f"### B = {B}: wall {1e6 * wall / T:.1f} us per step "
                  f"({B * T / wall:,.0f} updates/s), busy {busy / T:.1f} us per step, "
                  f"{sum(cnt.values()) / T:.1f} device events per step", "",
                  "| kernel | per step | us per step | share of busy | source |",
                  "|---|---:|---:|---:|---|"]
        for name, t in sorted(tot.items(), key=lambda kv: -kv[1])[:args.top]:
            lines.append(f"| `{name[:60]}` | {cnt[name] / T:.1f} | {t / T:.2f} | "
                         f"{100 * t / max(busy, 1e-9):.1f} % | {src.get(name, '')} |")
        if not on_gpu:
            lines += ["", "(On the CPU the thunks of parallel threads overlap, so busy can "
                      "exceed wall, and tracing costs about 1 us per thunk: where thunks are "
                      "tiny, as at B = 1, the shares are the tracer's.)"]
        lines += ["", "By source line: " + "; ".join(
            f"{k} {100 * v / max(busy, 1e-9):.0f} %"
            for k, v in sorted(by_src.items(), key=lambda kv: -kv[1])[:10]), ""]
        print("\n".join(lines[start:]), flush=True)
        with open(path, "w") as f:
            f.write(old + "\n" + "\n".join(lines) + "\n")
        del Xb, Yb, sb
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
