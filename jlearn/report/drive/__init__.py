"""The driving run's tables and figures, from its results file (jlearn.results).

`write` puts beside drive_raw.npz: metrics.md / metrics.csv (per phase and seed, and the mean
over seeds when there are several; drive-design.md, "Metrics and figures"), claims.md /
claims.csv (each of the chapter's claims as the rate of seeds meeting a criterion, with a
bootstrap CI over seeds, beside the chapter's sentence: `metrics.claims`), worlds.csv (the
drawn worlds' facts per seed, world="random"), run.json (the configs, PCA facts and timings
of the run), trajectories.png (top-down, coloured by mode, Figs. 7-9, of the first seed),
steering.png (manual / predicted / executed, Fig. 10) and distributions.png (per-seed
metrics across seeds). Each file is written to a temporary name and renamed into place.

`combine` reads the jobs of a study split into seed blocks (experiment.first_seed,
experiment.seeds: one job per block, any launcher) and writes the study's tables as one job
of all those seeds would: the claims are computed from every seed's metric rows, so the
table equals that of the seeds run in one job. `python -m jlearn.report.drive SWEEP_DIR`
runs it on a sweep's folder.

`metrics` computes the per-phase metrics and the claims from the frame records, `plots` the
figures.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from jlearn import results


def records_of(arrays: Mapping[str, np.ndarray]) -> Dict[str, Dict[str, np.ndarray]]:
    """Frame records {phase: {field: (seeds, T)}} from a drive results file's arrays."""
    out: Dict[str, Dict[str, np.ndarray]] = {}
    for k, v in arrays.items():
        ph, name = k.split("/", 1)
        out.setdefault(ph, {})[name] = v
    return out


def _replace(tmp: str, path: str) -> str:
    os.replace(tmp, path)
    return path


def write(cfg, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], out_dir: str) -> str:
    """Write the run's tables and figures into out_dir; returns the Markdown table."""
    from jlearn.protocols import drive as scenario

    recs = records_of(arrays)
    rows = scenario.phase_tables(cfg, recs, meta["lane_widths"], meta.get("seed_ids"))
    return write_rows(cfg, rows, recs, meta, out_dir)


def write_rows(cfg, rows, recs, meta: Mapping[str, Any], out_dir: str, figures: bool = True) -> str:
    """`write` from the metric rows of every phase and seed and the frame records of at least
    the first seed (what a summary keeps, jlearn.results); returns the Markdown table."""
    from jlearn.protocols import drive as scenario
    from jlearn.report.drive import metrics, plots

    seed_ids = meta.get("seed_ids")
    table_rows = rows + (scenario.mean_rows(rows, cfg) if int(meta["seeds"]) > 1 else [])
    md = metrics.to_markdown(table_rows)
    results.save_text(os.path.join(out_dir, "metrics.md"), md)
    results.save_text(os.path.join(out_dir, "metrics.csv"), metrics.to_csv(table_rows))
    claims = metrics.claims(rows)
    world = "drawn per seed (world=random)" if cfg.random_worlds else "the chapter's"
    results.save_text(os.path.join(out_dir, "claims.md"),
                      f"# The chapter's claims over {int(meta['seeds'])} seed(s), worlds: "
                      f"{world}, learner: {cfg.learner}\n\n" + metrics.claims_markdown(claims))
    results.save_text(os.path.join(out_dir, "claims.csv"), _csv(claims))
    if meta.get("world_facts"):
        results.save_text(os.path.join(out_dir, "worlds.csv"), _csv(meta["world_facts"]))
    summary = {k: meta[k] for k in ("config", "lwpr_config", "learner_config", "info", "timing",
                                    "seeds", "seed", "seed_ids", "frames", "jax_version",
                                    "backend", "date") if k in meta}
    results.save_text(os.path.join(out_dir, "run.json"),
                      json.dumps(summary, indent=1, default=str))
    if not figures:
        return md
    first = int(seed_ids[0]) if seed_ids else 0
    grounds = {ph.name: scenario.ground_of(cfg, ph, first) for ph in cfg.phases}
    pid = os.getpid()
    for name, draw in (("trajectories.png", lambda p: plots.trajectories(cfg, recs, grounds, p)),
                       ("steering.png", lambda p: plots.steering(cfg, recs, p)),
                       ("distributions.png", lambda p: plots.distributions(cfg, rows, p))):
        tmp = os.path.join(out_dir, f".{name}.tmp{pid}.png")
        draw(tmp)
        _replace(tmp, os.path.join(out_dir, name))
    return md



def _csv(dicts) -> str:
    """Dicts of one set of keys as CSV (full precision)."""
    buf = io.StringIO()
    keys = list(dicts[0]) if dicts else []
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    for d in dicts:
        w.writerow(d)
    return buf.getvalue()


# --------------------------------------------------------------------------
# A study split into seed blocks
# --------------------------------------------------------------------------


def load_blocks(paths: Sequence[str]) -> List[tuple]:
    """[(file, meta)] of the driving jobs at or below `paths` (each job's full file, else its
    summary.npz; jlearn.report.load_job), in the order of their first seed. Every job must
    have run the same config and PRNG seed, and no seed may be in two jobs; ResultsError
    names the offending files."""
    from jlearn import report

    files = report.find_results(paths)
    if not files:
        raise results.ResultsError(f"no driving jobs at or below {list(paths)}")
    jobs = []
    for f in files:
        _, meta = report.load_job(f)
        if meta.get("experiment") != "drive":
            raise results.ResultsError(f"{f}: a {meta.get('experiment')!r} job, not driving")
        jobs.append((f, meta))
    f0, m0 = jobs[0]
    owner = {}
    for f, m in jobs:
        for key in ("config", "seed"):
            if m.get(key) != m0.get(key):
                raise results.ResultsError(f"{f} and {f0} ran different {key}s: the blocks of "
                                           "one study share every setting but their seeds")
        for sd in m.get("seed_ids") or range(int(m["seeds"])):
            if sd in owner:
                raise results.ResultsError(f"seed {sd} is in both {owner[sd]} and {f}")
            owner[sd] = f
    return sorted(jobs, key=lambda fm: min(fm[1].get("seed_ids") or [0]))


def block_rows(cfg, jobs) -> List[dict]:
    """Every seed's metric rows of the blocks, in the order one job of all their seeds gives
    them (`scenario.phase_tables`: phase by phase, seeds ascending)."""
    order = {ph.name: i for i, ph in enumerate(cfg.phases)}
    rows = [dict(r) for _, m in jobs for r in m["rows"]]
    return sorted(rows, key=lambda r: (order[r["phase"]], int(r["seed"])))


def combine(paths: Sequence[str], out_dir: str, n_boot: Optional[int] = None,
            command: Optional[str] = None) -> Dict[str, str]:
    """The study's tables from its seed-block jobs at or below `paths`, into out_dir:
    claims.md / claims.csv (over every seed), metrics.md / metrics.csv (per phase and seed,
    and the mean over seeds), worlds.csv and factors.md (world="random": the drawn worlds'
    facts, and which of them go with failing each claim, `metrics.failure_factors`),
    blocks.md (which job holds which seeds, with its time), distributions.png, and report.md
    (claims, factors and blocks on one page). Returns {name: path}."""
    from jlearn import report
    from jlearn.protocols import drive as scenario
    from jlearn.report.drive import metrics, plots

    jobs = load_blocks(paths)
    cfg = report.drive_config(jobs[0][1])
    rows = block_rows(cfg, jobs)
    seeds = sorted({int(r["seed"]) for r in rows})
    claims = metrics.claims(rows) if n_boot is None else metrics.claims(rows, n_boot=n_boot)
    world = "drawn per seed (world=random)" if cfg.random_worlds else "the chapter's"
    facts = sorted((d for _, m in jobs for d in (m.get("world_facts") or [])),
                   key=lambda d: int(d["seed"]))
    cmd = command or "python -m jlearn.report.drive " + " ".join(paths)

    def write(tmp, srcs):
        out = {}

        def put(name, text):
            results.save_text(os.path.join(tmp, name), text)
            out[name] = name

        put("claims.md", f"# The chapter's claims over {len(seeds)} seed(s), worlds: {world}, "
            f"learner: {cfg.learner}\n\n" + metrics.claims_markdown(claims))
        put("claims.csv", _csv(claims))
        table = rows + (scenario.mean_rows(rows, cfg) if len(seeds) > 1 else [])
        put("metrics.md", metrics.to_markdown(table))
        put("metrics.csv", metrics.to_csv(table))
        if facts:
            put("worlds.csv", _csv(facts))
            parts = [f"# Which world features go with failure ({len(seeds)} seeds)", ""]
            for key in ("cw", "ccw", "markers", "road"):
                if key in metrics.claim_outcomes(rows):
                    parts += [f"## {key}", "",
                              metrics.factors_markdown(metrics.failure_factors(rows, facts,
                                                                               key))]
            put("factors.md", "\n".join(parts))
        lines = [f"# Seed blocks of this study ({len(jobs)} job(s), {len(seeds)} seeds)", "",
                 f"Command: `{cmd}`", "", "| job | seeds | wall s |", "|---|---|---:|"]
        for f, m in jobs:
            ids = m.get("seed_ids") or list(range(int(m["seeds"])))
            t = (m.get("timing") or {}).get("total", m.get("elapsed_s", float("nan")))
            lines.append(f"| {os.path.basename(os.path.dirname(os.path.abspath(f)))} | "
                         f"{min(ids)}-{max(ids)} | {float(t):.0f} |")
        put("blocks.md", "\n".join(lines) + "\n")
        plots.distributions(cfg, rows, os.path.join(tmp, "distributions.png"))
        out["distributions.png"] = "distributions.png"
        parts = [open(os.path.join(tmp, n)).read().rstrip() for n in
                 ("claims.md", "factors.md", "blocks.md") if n in out]
        put("report.md", "\n\n".join(parts + ["![distributions](distributions.png)"]) + "\n")
        return list(out)

    return report.write_atomically(out_dir, write, [f for f, _ in jobs])


def seed_worlds(cfg, seed: int) -> dict:
    """{phase: (scenario.World, track.Ground)} that seed `seed` drove in each phase."""
    from jlearn.protocols import drive as scenario
    from jlearn.worlds.drive import worlds as dworlds

    if not cfg.random_worlds:
        ws = scenario.make_worlds(cfg)
        return {ph.name: (ws[ph.name], scenario.ground_of(cfg, ph)) for ph in cfg.phases}
    out = {}
    for ph in cfg.phases:
        data = dworlds.build(scenario.phase_spec(cfg, ph, seed), cfg.world)
        out[ph.name] = (scenario.drawn_world(data, ph.direction),
                        scenario.ground_of(cfg, ph, seed))
    return out


def animate(path: str, seed: int, out: Optional[str] = None, **kw) -> tuple:
    """A GIF of seed `seed` of the driving job at `path` (a folder or its drive_raw.npz; the
    full file: the camera frames are rendered again from the recorded poses) around its
    release and interventions (`plots.animation`, keywords passed on); default out:
    <job>/seed<seed>.gif. Returns (path, frames)."""
    from jlearn import report
    from jlearn.report.drive import plots

    f = os.path.join(path, results.DRIVE_FILE) if os.path.isdir(path) else path
    if not os.path.isfile(f):
        raise results.ResultsError(f"{f}: no such file (an animation needs a job's full file, "
                                   f"{results.DRIVE_FILE}; summaries hold no headings)")
    arrays, meta = results.load(f)
    ids = [int(v) for v in (meta.get("seed_ids") or range(int(meta["seeds"])))]
    if seed not in ids:
        raise results.ResultsError(f"{f}: seed {seed} is not among its seeds {ids}")
    cfg = report.drive_config(meta)
    recs = records_of(arrays)
    out = out or os.path.join(os.path.dirname(f), f"seed{seed}.gif")
    return plots.animation(cfg, recs, seed_worlds(cfg, seed), out, seed=ids.index(seed),
                           label=f"seed {seed}", **kw)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """`python -m jlearn.report.drive PATHS [--out DIR]`: `combine` of the driving jobs at or
    below PATHS (default out: <first path>/report); `--animate SEED JOB`: a GIF of one seed."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m jlearn.report.drive",
                                 description="One claims table of a driving study's seed blocks "
                                             "(or, with --animate, a GIF of one seed of a job)")
    ap.add_argument("paths", nargs="+", help="job folders or the sweep's folder")
    ap.add_argument("--out", default=None, help="output folder (default: <first path>/report), "
                                                "or the GIF's file with --animate")
    ap.add_argument("--n-boot", type=int, default=None,
                    help="bootstrap resamples (default: metrics.claims')")
    ap.add_argument("--animate", type=int, default=None, metavar="SEED",
                    help="write a GIF of this seed of the job PATHS[0] instead")
    a = ap.parse_args(argv)
    if a.animate is not None:
        try:
            p, n = animate(a.paths[0], a.animate, a.out)
        except results.ResultsError as e:
            print(f"jlearn.report.drive: {e}", file=sys.stderr)
            return 2
        print(f"jlearn.report.drive: wrote {p} ({n} frames, {os.path.getsize(p)} bytes)")
        return 0
    out = a.out or os.path.join(a.paths[0], "report")
    try:
        written = combine(a.paths, out, n_boot=a.n_boot,
                          command="python -m jlearn.report.drive " + " ".join(
                              sys.argv[1:] if argv is None else list(argv)))
    except results.ResultsError as e:
        print(f"jlearn.report.drive: {e}", file=sys.stderr)
        return 2
    print(f"jlearn.report.drive: wrote {len(written)} files into {out}")
    return 0
