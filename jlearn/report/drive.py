"""The driving run's tables and figures, from its results file (jlearn.results).

`write` puts beside drive_raw.npz: metrics.md / metrics.csv (per phase and seed, and the mean
over seeds when there are several; drive-design.md, "Metrics and figures"), claims.md /
claims.csv (each of the chapter's claims as the rate of seeds meeting a criterion, with a
bootstrap CI over seeds, beside the chapter's sentence: `metrics.claims`), worlds.csv (the
drawn worlds' facts per seed, world="random"), run.json (the configs, PCA facts and timings
of the run), trajectories.png (top-down, coloured by mode, Figs. 7-9, of the first seed),
steering.png (manual / predicted / executed, Fig. 10) and distributions.png (per-seed
metrics across seeds). Each file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

import csv
import io
import json
import os
from typing import Any, Dict, Mapping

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
    from jlearn.drive import scenario

    recs = records_of(arrays)
    rows = scenario.phase_tables(cfg, recs, meta["lane_widths"], meta.get("seed_ids"))
    return write_rows(cfg, rows, recs, meta, out_dir)


def write_rows(cfg, rows, recs, meta: Mapping[str, Any], out_dir: str, figures: bool = True) -> str:
    """`write` from the metric rows of every phase and seed and the frame records of at least
    the first seed (what a summary keeps, jlearn.results); returns the Markdown table."""
    from jlearn.drive import metrics, plots, scenario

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
