"""Figures of a driving run, like the chapter's Figs. 7-10 (matplotlib, PNG).

- `trajectories`: one panel per phase, the car's path over the top-down
  ground texture, coloured by mode (manual dashed blue, autonomous solid
  magenta, correction dashed black), as Figs. 7-9.
- `steering`: steering over time, the teacher's (manual), LWPR's predicted
  and the executed command, with manual stretches shaded, as Fig. 10.
- `events` and `animation`: a GIF of one seed around its release and each
  intervention: the camera frame the learner saw, the top-down path with the
  car, and the mode.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jlearn.report import plots  # noqa: E402
from jlearn.worlds.drive.operator import AUTONOMOUS, CORRECTION, MANUAL  # noqa: E402

STYLE = {  # manual and corrections drawn over the autonomous laps that pass there again
    MANUAL: dict(color="tab:blue", ls="--", label="manual", zorder=3),
    AUTONOMOUS: dict(color="m", ls="-", label="autonomous", zorder=2),
    CORRECTION: dict(color="k", ls="--", label="correction", zorder=4),
}


def _save(fig, path):
    return plots.savefig(fig, path, tight=False)


def _runs(mode):
    """(start, stop, mode) of the maximal runs of equal mode."""
    mode = np.asarray(mode)
    cut = np.flatnonzero(np.diff(mode) != 0) + 1
    starts = np.concatenate([[0], cut])
    stops = np.concatenate([cut, [mode.size]])
    return [(int(a), int(b), int(mode[a])) for a, b in zip(starts, stops)]


def draw_path(ax, x, y, mode):
    """Path coloured by mode; each run overlaps the next by one point (no gaps)."""
    seen = set()
    for a, b, m in _runs(mode):
        st = dict(STYLE[m])
        lab = st.pop("label")
        ax.plot(x[a:b + 1], y[a:b + 1], lw=1.1, label=None if m in seen else lab, **st)
        seen.add(m)


def trajectories(cfg, records, grounds, path, seed: int = 0, stride: int = 4):
    """One panel per phase: path of `seed` over the phase's ground, by mode.

    records: {phase name: {field: (seeds, T)}} (a scenario's frame records);
    grounds: {phase name: `track.Ground`} the texture each phase drove on."""
    phases = cfg.phases
    n = len(phases)
    cols = min(3, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.2 * rows), squeeze=False,
                             layout="constrained")
    for ax, ph in zip(axes.ravel(), phases):
        g = grounds[ph.name]
        ax.imshow(g.image[::stride, ::stride], cmap="gray", vmin=0, vmax=255,
                  extent=g.extent, interpolation="bilinear")
        rec = records[ph.name]
        draw_path(ax, rec["x"][seed], rec["y"][seed], rec["mode"][seed])
        m = 2.0  # the texture's margin around the tiles (track.texture's default)
        ext = np.array(g.extent) + np.array([m, -m, m, -m])
        ax.set_xlim(ext[0] - 0.3, ext[1] + 0.3)
        ax.set_ylim(ext[2] - 0.3, ext[3] + 0.3)
        laps = float(rec["progress"][seed, -1])
        learn = "learning" if ph.learn else "learning off"
        ax.set_title(f"{ph.name}: {ph.direction}, {laps:.1f} laps, {learn}", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    return _save(fig, path)


def steering(cfg, records, path, seed: int = 0, phases=None, t_max=None):
    """Teacher, predicted and executed steering over time for `phases`
    (default: the phases with a demonstration), manual frames shaded."""
    if phases is None:
        phases = [p.name for p in cfg.phases if p.demo_corners > 0] or [cfg.phases[0].name]
    fig, axes = plt.subplots(len(phases), 1, figsize=(11, 2.8 * len(phases)), squeeze=False,
                             layout="constrained")
    for ax, name in zip(axes[:, 0], phases):
        rec = records[name]
        T = rec["mode"].shape[1]
        t = np.arange(T) * cfg.dt
        sel = slice(None) if t_max is None else t <= t_max
        mode = rec["mode"][seed]
        for a, b, m in _runs(mode):
            if m != AUTONOMOUS:
                ax.axvspan(t[a], t[min(b, T - 1)], color="tab:blue" if m == MANUAL else "0.6",
                           alpha=0.12, lw=0)
        ax.plot(t[sel], rec["u_exec"][seed][sel], color="0.15", lw=2.4, alpha=0.3,
                label="executed")
        ax.plot(t[sel], rec["u_teacher"][seed][sel], color="tab:blue", lw=0.8,
                label="manual (teacher)")
        pv = np.where(rec["pred_valid"][seed], rec["u_pred"][seed], np.nan)
        ax.plot(t[sel], pv[sel], color="tab:green", lw=0.8, label="predicted")
        ax.set_ylim(-1.1, 1.1)
        ax.set_ylabel("steering (-1 right)")
        ax.set_title(f"{name}: shaded blue = manual, grey = correction", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    axes[-1, 0].set_xlabel("time in phase (s)")
    return _save(fig, path)


# per-seed metrics shown by `distributions`: (row key, axis label, phases it applies to)
DISTRIBUTIONS = (
    ("demo_laps", "demonstration laps until release", "demo"),
    ("interventions_per_lap", "interventions per lap after release", "all"),
    ("clean_laps", "laps without intervention", "all"),
    ("ct_mean_lw", "mean |cross-track| (lane widths), autonomous", "all"),
)


def distributions(cfg, rows, path):
    """Per-seed metrics across seeds, one panel per metric, one column per phase:
    each seed a dot (jittered sideways), the median a bar (phase_metrics rows)."""
    names = [p.name for p in cfg.phases]
    demo = [p.name for p in cfg.phases if p.demo_corners > 0]
    fig, axes = plt.subplots(len(DISTRIBUTIONS), 1, figsize=(max(6.0, 1.3 * len(names)), 2.6 *
                                                             len(DISTRIBUTIONS)),
                             squeeze=False, layout="constrained")
    rng = np.random.default_rng(0)
    n_seeds = len({r["seed"] for r in rows})
    for ax, (key, label, which) in zip(axes[:, 0], DISTRIBUTIONS):
        cols = demo if which == "demo" else names
        for i, name in enumerate(cols):
            v = np.asarray([r[key] for r in rows if r["phase"] == name], float)
            v = v[np.isfinite(v)]
            if v.size == 0:
                continue
            ax.scatter(i + rng.uniform(-0.18, 0.18, v.size), v, s=9, alpha=0.55,
                       color="tab:blue", lw=0)
            ax.hlines(np.median(v), i - 0.3, i + 0.3, color="k", lw=1.6)
        ax.set_xticks(range(len(cols)), cols, fontsize=8)
        ax.set_xlim(-0.6, len(cols) - 0.4)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].set_title(f"per-seed metrics over {n_seeds} seed(s); bar = median", fontsize=9)
    return _save(fig, path)


MODE_NAMES = {MANUAL: "teacher", AUTONOMOUS: "autonomous", CORRECTION: "correction"}


def events(records, seed: int = 0, phases=None) -> list:
    """[(phase, frame, what)] of one seed: the release in each phase (the first released
    frame after a demonstration) and the start of every intervention (a switch into
    correction), in driving order."""
    out = []
    for name in phases or list(records):
        mode = np.asarray(records[name]["mode"][seed])
        rel = np.asarray(records[name]["released"][seed]) if "released" in records[name] else None
        if rel is not None and mode.size and mode[0] == MANUAL and rel.any():
            out.append((name, int(np.argmax(rel)), "release"))
        starts = np.flatnonzero((mode[1:] == CORRECTION) & (mode[:-1] != CORRECTION)) + 1
        out += [(name, int(t), "intervention") for t in starts]
    return out


def animation(cfg, records, worlds, path, seed: int = 0, before_s: float = 1.0,
              after_s: float = 2.0, stride: int = 6, max_events: int = 4, dpi: int = 48,
              label: str | None = None):
    """A GIF (matplotlib's PillowWriter) of the seed in row `seed` of records around `events` (at most max_events, the
    first in driving order): per shown frame the camera image rendered from the recorded
    pose (what the learner saw), the top-down lane (its edges) with the last 20 s of path
    coloured by mode and the car, and the mode in the title. Frames from before_s to after_s seconds around
    each event, every `stride`-th (30 Hz / 6: 5 frames a second, played at that rate); the
    defaults keep a GIF under 1 MB (about 10 kB a frame, 16 frames an event).

    records: {phase: {field: (seeds, T)}} with x, y, yaw, mode, released; worlds: {phase:
    (scenario.World of this seed, track.Ground)} to render from and draw on; label: the
    seed's name in the title (default: its row). Returns (path, number of frames)."""
    import jax
    import jax.numpy as jnp
    from matplotlib.animation import PillowWriter

    from jlearn.worlds.drive import camera

    ev = events(records, seed, [p.name for p in cfg.phases])[:max_events]
    if not ev:
        ev = [(cfg.phases[0].name, 0, "start")]
    rate = 1.0 / cfg.dt
    shown = []
    for name, t, what in ev:
        n = records[name]["mode"].shape[1]
        a, b = max(0, t - int(before_s * rate)), min(n, t + int(after_s * rate) + 1)
        shown += [(name, i, what) for i in range(a, b, stride)]
    render = {name: jax.jit(lambda p, w=w: camera.render(cfg.camera, w.image, w.meta, p,
                                                         view=w.view))
              for name, (w, _) in worlds.items()}
    fig, (ax_cam, ax_top) = plt.subplots(1, 2, figsize=(6.4, 3.2), layout="constrained")
    writer = PillowWriter(fps=rate / stride)
    with writer.saving(fig, path, dpi):
        cur = None
        for name, i, what in shown:
            rec = records[name]
            x, y, yaw = (np.asarray(rec[k][seed], float) for k in ("x", "y", "yaw"))
            mode = np.asarray(rec["mode"][seed])
            if name != cur:
                cur = name
                g = worlds[name][1]
                trk = worlds[name][0].trk
                ax_top.cla()
                pts, tan = np.asarray(trk.points, float), np.asarray(trk.tangents, float)
                nrm = np.stack([-tan[:, 1], tan[:, 0]], axis=1) * float(trk.half_width)
                for side in (1.0, -1.0):  # the lane's edges (a plain drawing: a small GIF)
                    e = np.concatenate([pts + side * nrm, pts[:1] + side * nrm[:1]])
                    ax_top.plot(e[:, 0], e[:, 1], color="0.6", lw=0.8, zorder=1)
                ax_top.set_aspect("equal")
                ax_top.set_xticks([])
                ax_top.set_yticks([])
                m = 2.0
                ext = np.array(g.extent) + np.array([m, -m, m, -m])
                ax_top.set_xlim(ext[0] - 0.3, ext[1] + 0.3)
                ax_top.set_ylim(ext[2] - 0.3, ext[3] + 0.3)
                lines = []
            for ln in lines:
                ln.remove()
            lines = []
            lo = max(0, i - int(20 * rate))  # the last 20 s of path
            before = len(ax_top.lines)
            draw_path(ax_top, x[lo:i + 1], y[lo:i + 1], mode[lo:i + 1])
            lines += ax_top.lines[before:]
            lines.append(ax_top.arrow(x[i], y[i], 0.35 * np.cos(yaw[i]), 0.35 * np.sin(yaw[i]),
                                      width=0.06, color=STYLE[int(mode[i])]["color"], zorder=6))
            img = np.asarray(render[name](jnp.asarray([x[i], y[i], yaw[i]], jnp.float32)))
            ax_cam.cla()
            ax_cam.imshow(img, cmap="gray", vmin=0, vmax=255)
            ax_cam.set_xticks([])
            ax_cam.set_yticks([])
            ax_cam.set_title("camera (learner input)", fontsize=8)
            md = int(mode[i])
            ax_top.set_title(f"{name}, t = {i * cfg.dt:5.1f} s: {MODE_NAMES[md]}",
                             fontsize=8, color=STYLE[md]["color"])
            fig.suptitle(f"{label or f'seed {seed}'}: {what}", fontsize=9)
            writer.grab_frame()
    plt.close(fig)
    return path, len(shown)
