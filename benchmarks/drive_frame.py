"""Driving loop speed: ms per frame of the online loop, and frames/s with cars vmapped.

One frame = render + Gist + PCA + learner predict and readiness (+ learner
update on a manual frame) + teacher, operator, car step, exactly
`jlearn.protocols.drive.frame`, run as the scenario runs it (a jitted lax.scan
over frames): `run_chunk` for one car, `run_chunk_batch` for cars sharing the
chapter's world, `run_chunk_worlds` for cars each in its own drawn world
(`--world random`, the seeds study: `--distinct` worlds drawn and built, repeated
over the cars). The target (drive-design.md) is under 10 ms per frame on one CPU
core.

One CPU core (pins the process and turns XLA's threading off):
    python benchmarks/drive_frame.py --cores 1 --cars 1
The batched scenario over drawn worlds at 1, 64 and 1024 seeds (a GPU; on the
2-core CPU stop at 64 with --cars 1 64):
    python benchmarks/drive_frame.py --cores 0 --world random --cars 1 64 1024 --pca 32
The chapter's world, both learners:
    python benchmarks/drive_frame.py --cores 0 --cars 1 64 --pca 32 --learner lwpr mlp
The LWPR learner through lwpr's XLA path instead of the fused kernel: --kernel xla.
Prints a Markdown table and writes results/bench/drive_frame_<platform>.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import os
import shlex
import sys


def _args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cores", type=int, default=1,
                    help="pin to this many CPU cores and single-thread XLA when 1 (0: leave as is)")
    ap.add_argument("--cars", type=int, nargs="+", default=[1], help="cars per call (1 = no vmap)")
    ap.add_argument("--pca", type=int, nargs="+", default=[256], help="PCA dimensions (learner inputs)")
    ap.add_argument("--world", choices=("chapter", "random"), default="chapter",
                    help="cars share the chapter's world, or each drives its own drawn world")
    ap.add_argument("--distinct", type=int, default=8,
                    help="drawn worlds built for --world random (repeated over the cars)")
    ap.add_argument("--learner", nargs="+", choices=("lwpr", "mlp"), default=["lwpr"],
                    help="learners to time")
    ap.add_argument("--gist-steps", default="default",
                    help="Gist sample steps per scale, e.g. 2,2,4,4; 'none' for every pixel "
                         "(default: DriveConfig's)")
    ap.add_argument("--lanes", choices=("auto", "vmap", "loop"), default="auto",
                    help="how a batch of cars advances (scenario.run_phase, jlearn.runner.lanes): "
                         "auto loops on a CPU, one group of cars per core")
    ap.add_argument("--kernel", choices=("fused", "xla"), default=None,
                    help="the LWPR learner's execution: the fused per-sample kernel or lwpr's XLA "
                         "path (default: the scenario's, scenario.learner_config)")
    ap.add_argument("--max-rfs", type=int, default=None, help="LWPR RF slots (default: DriveConfig's)")
    ap.add_argument("--frames", type=int, default=60, help="frames per timed call, one car")
    ap.add_argument("--batch-frames", type=int, default=4, help="frames per timed call, vmapped cars")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per row (after warm-up)")
    ap.add_argument("--max-gb", type=float, default=None,
                    help="skip batches whose LWPR states would exceed this (default: 60%% of RAM "
                         "on CPU, none on accelerators)")
    ap.add_argument("--out", default=None, help="output file (default results/bench/drive_frame_<platform>.md)")
    return ap.parse_args(argv)


ARGS = _args() if __name__ == "__main__" else None
if ARGS is not None and ARGS.cores >= 1:
    os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[:ARGS.cores]))
    if ARGS.cores == 1:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import pathlib  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
from jlearn import gist, learner, lwpr, pca  # noqa: E402
from jlearn.protocols import drive as scenario  # noqa: E402
from jlearn.protocols.drive import DriveConfig, Phase  # noqa: E402
from jlearn.worlds.drive import camera, car, track  # noqa: E402
from jlearn.worlds.drive import worlds as dworlds  # noqa: E402


from machine import cpu_model  # noqa: E402


def timed(fn, repeats):
    """Wall and process-CPU seconds of each call, after two warm-up calls (compile)."""
    jax.block_until_ready(fn())
    jax.block_until_ready(fn())
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.array(wall), np.array(cpu)


def gist_config(steps: str):
    """The GistConfig of --gist-steps (None: DriveConfig's)."""
    if steps == "default":
        return None
    return gist.GistConfig(sample_steps=None if steps == "none" else tuple(
        int(v) for v in steps.split(",")))


def setup(k: int, max_rfs, learner_name: str = "lwpr", gcfg=None, kernel=None):
    """World, a PCA basis from 300 teacher frames and a model trained on them
    (the scenario's learner config `lc`), the target being the car's heading
    change per frame (the steering it executed), so that LWPR's RFs take part
    in updates and grow projections as the scenario's do (they set the cost of
    an update) and the network's window holds 300 samples."""
    kw = {} if max_rfs is None else {"max_rfs": max_rfs}
    if gcfg is not None:
        kw["gist"] = gcfg
    cfg = DriveConfig(pca_dim=k, phases=(Phase("bench", laps=1.0, demo_corners=1000),), chunk=30,
                      pca_laps=0.5, learner=learner_name, **kw)
    worlds = scenario.make_worlds(cfg)
    w = worlds["bench"]
    c0 = car.from_pose(track.pose_at(w.trk, 0.0))
    G, P = scenario._teacher_scan_jit(cfg, 300, w, c0, scenario.teacher.init(cfg.teacher),
                                      jax.random.PRNGKey(0))
    per, lcfg, _ = scenario.fit_perception(cfg, G)
    lc = (scenario.learner_config(cfg, lcfg) if kernel is None else
          scenario.learner_config(cfg, lcfg, fused=kernel == "fused"))
    Z = jax.vmap(lambda g: pca.project(per.pca, g))(G)
    dyaw = jnp.angle(jnp.exp(1j * jnp.diff(P[:, 2])))
    ls, _ = jax.jit(learner.fit, static_argnums=0)(
        lc, learner.init(lc, jax.random.PRNGKey(2)), Z[:-1],
        dyaw[:, None] / jnp.max(jnp.abs(dyaw)))
    return cfg, lcfg, lc, w, per, ls


def drawn(cfg, n_distinct: int, B: int):
    """B cars' worlds: n_distinct worlds drawn (seeds 0..n_distinct-1) and built, repeated."""
    ranges = dworlds.WorldRanges(world="random")
    built = [dworlds.build(dworlds.draw(ranges, s), ranges) for s in range(min(n_distinct, B))]
    idx = np.arange(B) % len(built)
    data = dworlds.stack_worlds([built[i] for i in idx])
    return scenario.drawn_world(data, "cw"), data


def carry_for(cfg, w, ls, key):
    pose = scenario.start_pose(cfg, w, key)
    return scenario.phase_carry(cfg, cfg.phases[0], w, pose, ls, key)


def components(cfg, lc, w, per, ls, repeats):
    """ms per call of each step of `scenario.frame` alone (jitted), one car, in the
    frame's order: render, Gist, PCA, learner predict, readiness, update, teacher,
    track location with the corner count, operator, car."""
    f = scenario._float()
    c = carry_for(cfg, w, ls, jax.random.PRNGKey(1))
    pose = car.pose(c.car)
    view = w.view
    f_render = jax.jit(lambda p: camera.render(cfg.camera, w.image, w.meta, p, view=view))
    img = f_render(pose)
    f_gist = jax.jit(lambda i: gist.gist(cfg.gist, i))
    g = f_gist(img)
    f_pca = jax.jit(lambda gg: pca.project(per.pca, gg))
    z = f_pca(g)
    y = jnp.zeros((1,), f)
    f_pred = jax.jit(lambda s, x: learner.predict(lc, s, x))
    f_ready = jax.jit(lambda s, x: learner.readiness(lc, s, x))
    # the state donated and carried from call to call, as the scenario's scan updates it
    f_upd = jax.jit(lambda s, x: learner.update(lc, s, x, y)[0], donate_argnums=0)
    held = [jax.tree_util.tree_map(jnp.copy, ls)]

    def update():
        held[0] = f_upd(held[0], z)
        return held[0]
    f_teach = jax.jit(lambda ts, cs, k: scenario.teacher.step(cfg.teacher, ts, w.trk, cs, k,
                                                              noise_std=w.noise_std))

    def where(cc):
        ct, s_, _ = track.locate(w.trk, car.pose(cc.car)[:2])
        prog = cc.progress + scenario._wrap(s_ - cc.s_prev, w.trk.length)
        return ct, scenario.corners_done(w, cc.s0, prog)

    f_where = jax.jit(where)
    ct, corners = f_where(c)
    f_op = jax.jit(lambda st, ct_, dn: scenario.operator.step(
        cfg.operator, st, cross_track=ct_, half_lane=w.trk.half_width, dt=cfg.dt,
        demo_done=dn, is_ready=jnp.asarray(True)))
    f_car = jax.jit(lambda cs, u: car.step(cfg.car, cs, u))
    u = jnp.asarray(0.1, f)
    stages = {
        "render": lambda: f_render(pose),
        "gist": lambda: f_gist(img),
        "pca project": lambda: f_pca(g),
        "learner predict": lambda: f_pred(ls, z),
        "learner readiness": lambda: f_ready(ls, z),
        "learner update (manual frames)": update,
        "teacher": lambda: f_teach(c.teacher, c.car, c.key),
        "track locate + corners": lambda: f_where(c),
        "operator": lambda: f_op(c.op, ct, corners >= 0),
        "car": lambda: f_car(c.car, u),
    }
    out = {}
    for name, fn in stages.items():
        wall, cpu = timed(fn, max(repeats * 10, 50))
        out[name] = (np.min(wall) * 1e3, np.median(cpu) * 1e3)
    return out


def main(a):
    platform_name = jax.default_backend()
    dev = jax.devices()[0]
    total_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    max_gb = a.max_gb if a.max_gb is not None else (0.6 * total_gb if platform_name == "cpu" else 1e9)
    rows, comp_rows, notes, models = [], [], [], []
    for k, lname in itertools.product(a.pca, a.learner):
        cfg, lcfg, lc, w, per, ls = setup(k, a.max_rfs, lname, gist_config(a.gist_steps),
                                          a.kernel)
        if lname == "lwpr":
            st = learner._lwpr_state(lc, ls)
            act = np.asarray(st.rfs.active)
            used = np.bincount(np.asarray(st.rfs.n_reg)[act])
            how = ("the fused kernel (model kept as a fused.KState)"
                   if type(ls).__name__ == "KState" else "lwpr's XLA path, compiled widths "
                   f"{lwpr.engine._widths(lcfg, lwpr.engine.execution(lc.execution))}")
            models.append(f"- LWPR model of the PCA-{k} rows: {int(act.sum())} RFs, projections "
                          "in use: " + ", ".join(f"{c} RFs with {r}" for r, c in enumerate(used)
                                                 if c) + f"; learned through {how}")
        else:
            models.append(f"- MLP of the PCA-{k} rows: hidden {lc.hidden}, ensemble "
                          f"{lc.ensemble}, window {lc.window} ({int(learner.size(lc, ls))} "
                          f"samples held), {lc.steps_per_sample} steps of batch {lc.batch} a sample")
        state_gb = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(ls)) / 2**30
        if 1 in a.cars and lname == "lwpr":
            wc = w if a.world == "chapter" else jax.tree_util.tree_map(
                lambda x: x[0], drawn(cfg, 1, 1)[0])
            for name, (wm, cm) in components(cfg, lc, wc, per, ls, a.repeats).items():
                comp_rows.append((k, a.world, name, wm, cm))
        for B in a.cars:
            tex_gb = 0.0
            if a.world == "random":
                r0 = dworlds.WorldRanges()
                tex_gb = 3 * (r0.canvas_m * r0.px_per_m) ** 2 / 2**30  # textures (+ stacking copies)
            if B * (state_gb + tex_gb) > max_gb:
                notes.append(f"PCA {k}, {lname}, {B} cars skipped: states and textures "
                             f"{B * (state_gb + tex_gb):.1f} GB > {max_gb:.1f} GB")
                continue
            wb = drawn(cfg, a.distinct, B)[0] if a.world == "random" else None
            for manual in (True, False):
                demo = jnp.asarray(1000 if manual else 0, jnp.int32)
                learn = jnp.asarray(manual)
                if B == 1:
                    n = a.frames
                    w1 = w if wb is None else jax.tree_util.tree_map(lambda x: x[0], wb)
                    c = carry_for(cfg, w1, ls, jax.random.PRNGKey(1))
                    if not manual:
                        c = c._replace(op=scenario.operator.init(True))
                    fn = lambda c=c, n=n, demo=demo, learn=learn, w1=w1: scenario.run_chunk(  # noqa: E731
                        cfg, lc, n, w1, per, c, demo, learn)[1]["u_exec"]
                else:
                    n = a.batch_frames
                    keys = jax.random.split(jax.random.PRNGKey(1), B)
                    lsb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), ls)
                    if wb is None:
                        c = jax.vmap(lambda kk, l: carry_for(cfg, w, l, kk))(keys, lsb)
                    else:
                        c = jax.vmap(lambda ww, kk, l: carry_for(cfg, ww, l, kk))(wb, keys, lsb)
                    if not manual:
                        c = c._replace(op=jax.vmap(lambda _: scenario.operator.init(True))(keys))
                    ph = Phase("bench", laps=1.0, demo_corners=1000 if manual else 0,
                               learn=manual)
                    bcfg = dataclasses.replace(cfg, chunk=n)
                    how = True if wb is None else "worlds"
                    ww = w if wb is None else wb
                    fn = lambda c=c, n=n, ph=ph, bcfg=bcfg, how=how, ww=ww: scenario.run_phase(  # noqa: E731
                        bcfg, lc, ww, per, c, ph, how, n=n, lanes=a.lanes)[1]["u_exec"]
                wall, cpu = timed(fn, a.repeats)
                fw = np.median(wall) / (n * B)
                fc = np.median(cpu) / (n * B)
                rows.append((k, lname, B, "manual (predict + update)" if manual else
                             "autonomous (predict)", n, fw * 1e3, np.min(wall) / (n * B) * 1e3,
                             fc * 1e3, 1 / fw))
                print(rows[-1], flush=True)
                del c, fn
            del wb
    cmd = " ".join(shlex.quote(x) for x in ["python"] + sys.argv)
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    cores = len(os.sched_getaffinity(0))
    lines = [
        "# Driving loop: ms per frame", "",
        f"Command: `{cmd}`", "",
        f"- platform: {platform_name}, device: {dev.device_kind}",
        f"- CPU: {cpu_model()}, cores usable by this process: {cores} (of {os.cpu_count()})"
        + (", XLA single-threaded" if a.cores == 1 else ""),
        f"- worlds: {'each car its own drawn world (world=random, ' + str(a.distinct) + ' distinct, repeated), run_chunk_worlds' if a.world == 'random' else 'the chapter world shared by the cars'}",
        f"- jax {jax.__version__}, dtype {jnp.zeros(()).dtype}, camera {cfg.camera.size} x "
        f"{cfg.camera.size}, Gist {gist.n_features(cfg.gist)} features (sample steps "
        f"{getattr(cfg.gist, 'sample_steps', None)}), LWPR max_rfs "
        f"{lcfg.max_rfs}, max_proj {lcfg.max_proj}, diag_only",
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, "
        f"load average at end: {load}",
        *models,
        "",
        "One frame = `scenario.frame` (render + Gist + PCA + learner predict and readiness, "
        "+ learner update when manual, + teacher, operator, car step) inside the scenario's "
        "jitted scan. frames/s counts the frames of all cars. "
        "An LWPR update costs in proportion to the RFs that take part in it and the "
        "projection columns they use. Wall: elapsed; CPU: "
        "process CPU time (all threads), the cost on a core of its own when the machine "
        "is shared.", "",
        "| PCA dims | learner | cars | frame kind | frames per call | wall ms/frame (median) | "
        "wall ms/frame (min) | CPU ms/frame (median) | frames/s (wall) |",
        "|---:|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for k, lname, B, kind, n, wm, wmin, cm, fps in rows:
        lines.append(f"| {k} | {lname} | {B} | {kind} | {n} | {wm:.2f} | {wmin:.2f} | {cm:.2f} "
                     f"| {fps:.0f} |")
    if comp_rows:
        lines += ["", "Steps of one frame alone (one car, each jitted on its own; wall: the "
                  "fastest call, CPU: the median process CPU time of a call; share: of the "
                  "steps' CPU sum, the update counted as on a manual frame; on a loaded "
                  "machine the CPU times are the steady ones):", "",
                  "| PCA dims | world | step | wall ms | CPU ms | share |",
                  "|---:|---|---|---:|---:|---:|"]
        total = {}
        for k, wname, name, wm, cm in comp_rows:
            total[k] = total.get(k, 0.0) + cm
        for k, wname, name, wm, cm in comp_rows:
            lines.append(f"| {k} | {wname} | {name} | {wm:.3f} | {cm:.3f} | "
                         f"{100 * cm / total[k]:.0f} % |")
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    text = "\n".join(lines) + "\n"
    print(text)
    out = a.out or str(pathlib.Path(__file__).resolve().parents[1] / "results" / "bench" /
                       f"drive_frame_{platform_name}.md")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        f.write(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(ARGS)
