"""`jlearn-report PATH...`: any experiment's job outputs -> Markdown, CSV and LaTeX tables + PNG plots.

A path is a results file, a job folder holding one, or a sweep folder (every job folder
below it); a job folder's full file (results.npz, drive_raw.npz) is read where it is there,
else its summary.npz (jlearn.results: what the report reads; both give the same report).
Each file is checked and any failure is an error naming the file. The jobs' metadata names
their experiment: planar reaching and its learners (this module), poses
(jlearn.report.pose) or driving (jlearn.report.drive); one experiment per report. The
report is built in a temporary folder and renamed into place, into a new or empty folder or
over an earlier report, never over anything else (`check_out`).

Reaching: each results file is one job (one method, all its noise levels and runs); a
*cell* is one (job, noise level). The tables: movements per cluster (Tp totals) with the
chapter's own numbers beside them, the last-100-targets summary (mean, bootstrap 95% CI,
quartiles, fraction reached), and naive vs integrated tests per noise level: paired t /
Wilcoxon on per-seed differences, which decide the verdicts (`run_test`), and Welch's on the
pooled targets, the chapter's test, beside them. With more than one learner
(reach.ReachConfig.learner: lwpr, mlp) the tables put the learner beside the method, naive
and integrated are compared within each learner, and each method's learners are compared
with LWPR on the same keys (paired by run id). The cap `max_moves` is stated with the
results: a target not reached counts max_moves movements, so the cap shapes means.
"""

import argparse
import csv
import dataclasses
import json
import os
import re
import shutil
import sys
import tempfile
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from jlearn import results
from jlearn.report import stats

RESULTS_FILE = results.RESULTS_FILE
METHOD_ORDER = ("lm", "naive", "integrated", "integrated_once", "integrated_model",
                "integrated_broyden", "integrated_true")
LEARNER_ORDER = ("lwpr", "mlp")


class ReportError(ValueError):
    """Bad arguments or inputs of a report (the message names the path and the reason)."""
# The chapter's Tp totals (Figs. 3-5) per noise sigma: integrated, naive; its t-tests give
# p < 0.01 at every level (section 4.1).
CHAPTER_TP = {
    0.005: {"integrated": (108, 154, 177, 250), "naive": (130, 217, 229, 202)},
    0.03: {"integrated": (130, 161, 152, 303), "naive": (235, 302, 285, 366)},
    0.06: {"integrated": (223, 237, 290, 299), "naive": (442, 493, 502, 654)},
}
CHAPTER_P = "< 0.01"


@dataclasses.dataclass
class Cell:
    """One (job, noise level): the arrays of one method at one sigma."""

    sweep: str
    label: str
    tag: str
    method: str
    jacobian: str
    sigma: float
    noise: str
    max_moves: int
    tol: float
    seed: int
    run_ids: np.ndarray
    moves: np.ndarray  # (R, T)
    reached: np.ndarray  # (R, T)
    n_rfs: np.ndarray  # (R, T)
    cluster: np.ndarray  # (T,)
    n_overflow: np.ndarray  # (R,)
    source: str
    precision: str = ""
    wrap: str = ""
    max_rfs: int = 0
    name: str = ""  # the method's name in tables (label, tag, sweep)
    learner: str = "lwpr"
    full_name: str = ""  # name plus the learner where cells have several (figures, verdicts)


JOB_FILES = (results.RESULTS_FILE, results.DRIVE_FILE, results.SUMMARY_FILE)  # preferred first


def find_results(paths: Sequence[str]) -> List[str]:
    """The results files of the given paths (a file; a folder: in every job folder at or
    below it, its full results file, else its summary.npz), in order, each once; ReportError
    for a path that does not exist or holds none."""
    found = []
    for p in paths:
        if os.path.isfile(p):
            here = [p]
        elif os.path.isdir(p):
            here = sorted(os.path.join(root, next(n for n in JOB_FILES if n in files))
                          for root, dirs, files in os.walk(p)
                          if any(n in files for n in JOB_FILES)
                          and not os.path.basename(root).startswith("."))
            if not here:
                raise ReportError(f"{p}: no {', '.join(JOB_FILES[:-1])} or {JOB_FILES[-1]} at "
                                  "or below this folder")
        else:
            raise ReportError(f"{p}: no such file or folder")
        found += [f for f in here if f not in found]
    return found


def drive_config(meta: Dict):
    """The `scenario.DriveConfig` a driving job ran with, from its metadata."""
    from jlearn import plain
    from jlearn.protocols import drive as scenario

    try:
        return plain.build(scenario.DriveConfig, meta["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise results.ResultsError(f"the metadata's config is not a DriveConfig "
                                   f"({type(e).__name__}: {e})") from None


def _load_full(path: str):
    """(arrays, meta, rows) of a full results file that passes its checks (results.validate,
    pose.validate); rows: a driving job's metric rows per phase and seed, else None."""
    _, meta = results.load(path)
    kind = meta.get("experiment")
    if kind == "reach_pose":
        from jlearn.report import pose

        arrays, meta = pose.validate(path)
    else:
        arrays, meta = results.validate(path)
    rows = None
    if kind == "drive":
        from jlearn.protocols import drive as scenario
        from jlearn.report import drive

        try:
            rows = scenario.phase_tables(drive_config(meta), drive.records_of(arrays),
                                         meta["lane_widths"], meta.get("seed_ids"))
        except results.ResultsError as e:
            raise results.ResultsError(f"{path}: {e}") from None
    return arrays, meta, rows


def load_job(path: str):
    """(arrays, meta) of one job's file in summary form (`results.summary_of`): a full file
    is checked and summarized, a summary.npz checked (`results.load_summary`). A report reads
    both the same way, so that its numbers do not depend on which of the two a job folder
    holds. ResultsError names the file."""
    if os.path.basename(path) == results.SUMMARY_FILE:
        return results.load_summary(path)
    return results.summary_of(*_load_full(path))


def write_summaries(paths: Sequence[str]) -> List[str]:
    """Write summary.npz beside every full results file at or below `paths`, from its arrays
    (checked first); returns the summaries written."""
    return [results.save_summary(os.path.dirname(f), *_load_full(f))
            for f in find_results(paths) if os.path.basename(f) != results.SUMMARY_FILE]


def load_cells(paths: Sequence[str]) -> List[Cell]:
    """Cells of every reaching job of `paths`; each file must pass `results.validate`."""
    files = find_results(paths)
    if not files:
        raise ReportError("no results files given")
    cells = []
    for f in files:
        arrays, meta = load_job(f)
        if meta.get("experiment") != "reach":
            raise ReportError(f"{f}: a {meta.get('experiment')!r} results file, not reaching")
        learner = str(meta.get("learner") or (meta.get("config") or {}).get("learner") or "lwpr")
        tag = ",".join(t for t in meta.get("tag", "").split(",") if t and not t.startswith(
            "learner="))  # the learner has its own column
        for s, sigma in enumerate(meta["sigmas"]):
            cells.append(Cell(
                sweep=meta.get("sweep_name", ""), label=meta["label"], tag=tag, learner=learner,
                method=meta["method"], jacobian=meta.get("jacobian", ""), sigma=float(sigma),
                noise=meta["noise_labels"][s], max_moves=int(meta["max_moves"]),
                tol=float(meta["tol"]), seed=int(meta["seed"]),
                run_ids=np.asarray(meta["run_ids"]), moves=arrays["moves"][s],
                reached=arrays["reached"][s], n_rfs=arrays["n_rfs"][s],
                cluster=arrays["cluster"][s, 0], n_overflow=arrays["n_overflow"][s], source=f,
                precision=meta.get("precision", ""), wrap=meta.get("wrap", ""),
                max_rfs=int(meta.get("max_rfs", 0))))
    sweeps = {c.sweep for c in cells}
    several = len({c.learner for c in cells}) > 1
    for c in cells:
        tag = ",".join(t.split(".")[-1] for t in c.tag.split(",")) if c.tag else ""
        c.name = c.label + (f" [{tag}]" if tag else "") + (
            f" ({c.sweep})" if len(sweeps) > 1 else "")
        c.full_name = c.name + (f" / {c.learner}" if several else "")
    cells.sort(key=_order)
    return cells


def _order(c: Cell):
    m = METHOD_ORDER.index(c.label) if c.label in METHOD_ORDER else len(METHOD_ORDER)
    ln = LEARNER_ORDER.index(c.learner) if c.learner in LEARNER_ORDER else len(LEARNER_ORDER)
    return (c.sigma, c.sweep, c.tag, ln, c.learner, m, c.label)


def _with_learner(row: dict, learner: str, several: bool) -> dict:
    """row with a learner column after its method column where cells have several learners."""
    if not several:
        return row
    out = {}
    for k, v in row.items():
        out[k] = v
        if k == "method":
            out["learner"] = learner
    return out


def _chapter(sigma: float) -> Optional[Dict[str, tuple]]:
    for s, v in CHAPTER_TP.items():
        if np.isclose(s, sigma):
            return v
    return None


def _compare_last(a, b, last_n: int, n_boot: int):
    """(slice of a's last targets, b's, stats.compare of the two), paired by run id where
    the cells share their seed."""
    sl_a = stats.last_n_slice(a.moves.shape[1], last_n)
    sl_b = stats.last_n_slice(b.moves.shape[1], last_n)
    paired = a.seed == b.seed
    return sl_a, sl_b, stats.compare(a.moves[:, sl_a], b.moves[:, sl_b],
                                     a.run_ids if paired else [], b.run_ids if paired else [],
                                     n_boot=n_boot)


def tables(cells: Sequence[Cell], last_n: int = stats.LAST_N, n_boot: int = stats.N_BOOT) -> Dict[str, list]:
    """The report's tables as lists of row dicts: tp, last, tests (naive vs integrated, within
    a learner) and learners (each learner against LWPR, within a method)."""
    tp_rows, last_rows, test_rows, learner_rows = [], [], [], []
    several = len({c.learner for c in cells}) > 1
    summ = {}
    for i, c in enumerate(cells):
        s = stats.summarize(c.moves, c.reached, c.cluster, c.n_rfs, last_n=last_n,
                            n_boot=n_boot, seed=0, max_moves=c.max_moves)
        summ[id(c)] = s
        ch = _chapter(c.sigma)
        kind = "naive" if c.method == "naive" else ("integrated" if c.method == "integrated"
                                                   else None)
        row = {"noise": c.noise, "sigma": c.sigma, "method": c.name, "runs": s["runs"]}
        for k, v in enumerate(s["tp"]):
            row[f"Tp{k + 1}"] = float(v)
        row["total"] = float(np.sum(s["tp"]))
        row["chapter"] = ("/".join(str(v) for v in ch[kind])
                          if ch and kind and c.learner == "lwpr" and s["targets"] == 200
                          and len(s["tp"]) == 4 else "")
        tp_rows.append(_with_learner(row, c.learner, several))
        q = s["quartiles_last"]
        rq = s["run_quartiles"]
        last_rows.append(_with_learner({
            "noise": c.noise, "sigma": c.sigma, "method": c.name, "precision": c.precision,
            "runs": s["runs"], "mean": s["mean_last"], "ci_low": float(s["ci_last"][0]),
            "ci_high": float(s["ci_last"][1]), "min": q[0], "q1": q[1], "median": q[2],
            "q3": q[3], "max": q[4], "run_q1": rq[1], "run_median": rq[2], "run_q3": rq[3],
            "cap_targets": s["cap_targets"], "cap_runs": s["cap_runs"],
            "reached": s["reached_all"], "reached_last": s["reached_last"],
            "mean_all": s["mean_all"], "rfs_final": s.get("rfs_final", np.nan),
            "overflow_runs": int(np.sum(c.n_overflow > 0)),
        }, c.learner, several))
    # naive vs each integrated variant, same sweep / tag / learner / noise level
    for a in cells:
        if a.method != "naive":
            continue
        for b in cells:
            if b.method != "integrated" or (b.sweep, b.tag, b.learner) != (
                    a.sweep, a.tag, a.learner) or not np.isclose(a.sigma, b.sigma):
                continue
            sl_a, sl_b, r = _compare_last(a, b, last_n, n_boot)
            row = {"noise": a.noise, "sigma": a.sigma}
            if several:
                row["learner"] = a.learner
            test_rows.append({
                **row, "naive": a.name, "integrated": b.name,
                "runs": f"{a.moves.shape[0]}/{b.moves.shape[0]}",
                "mean_naive": float(a.moves[:, sl_a].mean()),
                "mean_integrated": float(b.moves[:, sl_b].mean()), **r,
                "chapter_p": CHAPTER_P if _chapter(a.sigma) and a.learner == "lwpr" else "",
            })
    # LWPR vs each other learner: same sweep / tag / method / noise level, paired by run id
    for a in cells:
        if a.learner != "lwpr":
            continue
        for b in cells:
            if b.learner == "lwpr" or (b.sweep, b.tag, b.label) != (a.sweep, a.tag, a.label) \
                    or not np.isclose(a.sigma, b.sigma):
                continue
            sl_a, sl_b, r = _compare_last(a, b, last_n, n_boot)
            learner_rows.append({
                "noise": a.noise, "sigma": a.sigma, "method": a.name, "other": b.learner,
                "runs": f"{a.moves.shape[0]}/{b.moves.shape[0]}",
                "mean_lwpr": float(a.moves[:, sl_a].mean()),
                "mean_other": float(b.moves[:, sl_b].mean()),
                "reached_lwpr": float(a.reached.mean()), "reached_other": float(b.reached.mean()),
                **r,
            })
    return {"tp": tp_rows, "last": last_rows, "tests": test_rows, "learners": learner_rows}


ALPHA = 0.01  # the chapter's significance level (section 4.1)


def run_test(r: dict, alpha: float = ALPHA) -> Dict[str, object]:
    """The verdict of one comparison row (stats.compare), from the tests whose unit is the
    run: paired t and Wilcoxon on the per-seed differences where the runs are paired (at
    least 2 shared seeds; significant when both are, p < alpha), else Welch on the per-run
    means. Welch on the pooled targets (the chapter's test) never decides: its unit is the
    target, and the targets of one run are not independent.

    Returns {"test": the deciding test's name, "significant", "lower": b needs fewer
    movements than a (diff > 0), "text": what the tests say, with their p-values}."""
    def sig(p):
        return p is not None and not np.isnan(p) and p < alpha

    lower = r["diff"] > 0
    if r["n_pairs"] >= 2:
        name = f"paired t and Wilcoxon on {r['n_pairs']} seeds"
        pt, pw = sig(r["paired_p"]), sig(r["wilcoxon_p"])
        significant = pt and pw
        ps = (f"paired t p = {_fmt(r['paired_p'], 'paired_p')}, Wilcoxon p = "
              f"{_fmt(r['wilcoxon_p'], 'wilcoxon_p')}")
        if pt != pw:
            ps += " (the two disagree)"
    else:
        name = "Welch on the per-run means (runs not paired)"
        significant = sig(r.get("runs_welch_p", np.nan))
        ps = f"p = {_fmt(r.get('runs_welch_p', np.nan), 'runs_welch_p')}"
    return {"test": name, "significant": significant, "lower": lower,
            "text": f"{name}: {ps}"}


def verdicts(test_rows: List[dict], alpha: float = ALPHA) -> List[str]:
    """One line per comparison: does integrated need fewer movements than naive? Decided
    by `run_test`; Welch on the pooled targets follows, labelled as the chapter's test."""
    lines = []
    for r in test_rows:
        v = run_test(r, alpha)
        if not v["significant"]:
            what = "no significant difference"
        elif v["lower"]:
            what = "integrated needs fewer movements, significant"
        else:
            what = "integrated needs MORE movements, significant"
        chapter = ""
        if r.get("chapter_p"):
            chapter = (" The chapter: integrated better, p < 0.01 (Welch on pooled targets). "
                       + ("Reproduced." if v["significant"] and v["lower"] else "Not reproduced."))
        who = f" (learner {r['learner']})" if "learner" in r else ""
        lines.append(
            f"- noise {r['noise']} ({r['sigma']:g}), {r['naive']} vs {r['integrated']}{who}: "
            f"{r['mean_naive']:.2f} vs {r['mean_integrated']:.2f} movements per target; "
            f"**{what}** ({v['text']}; mean paired difference, bootstrap 95% CI "
            f"[{_fmt(r['paired_ci_low'])}, {_fmt(r['paired_ci_high'])}]). The chapter's test, "
            f"Welch on pooled targets: p = {_fmt(r['welch_p'], 'welch_p')}.{chapter}")
    return lines or ["- (no naive and integrated cells to compare)"]


def learner_verdicts(rows: List[dict], alpha: float = ALPHA) -> List[str]:
    """One line per learner comparison: does the other learner need fewer movements than LWPR
    with the same method on the same keys? Decided by `run_test`."""
    lines = []
    for r in rows:
        v = run_test(r, alpha)
        if not v["significant"]:
            what = "no significant difference"
        elif v["lower"]:
            what = f"{r['other']} needs fewer movements, significant"
        else:
            what = f"{r['other']} needs MORE movements, significant"
        lines.append(
            f"- noise {r['noise']} ({r['sigma']:g}), {r['method']}: lwpr {r['mean_lwpr']:.2f} vs "
            f"{r['other']} {r['mean_other']:.2f} movements per target; **{what}** "
            f"({v['text']}; mean paired difference, bootstrap 95% CI "
            f"[{_fmt(r['paired_ci_low'])}, {_fmt(r['paired_ci_high'])}]); Welch on pooled "
            f"targets p = {_fmt(r['welch_p'], 'welch_p')}; reached {r['reached_lwpr']:.3f} vs "
            f"{r['reached_other']:.3f}.")
    return lines


# --------------------------------------------------------------------------- writers


def _fmt(v, key: str = "") -> str:
    if isinstance(v, (float, np.floating)):
        if np.isnan(v):
            return "n/a"
        if key.endswith("_p"):
            return f"{v:.2g}"
        if key.startswith("Tp") or key == "total":
            return f"{v:.0f}"
        if key in ("sigma",):
            return f"{v:g}"
        if key.startswith("reached") or key.startswith("cap_"):
            return f"{v:.3f}"
        return f"{v:.2f}"
    return str(v)


def to_markdown(rows: List[dict]) -> str:
    if not rows:
        return "(none)\n"
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "|".join("---" for _ in keys) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k, ""), k) for k in keys) + " |")
    return "\n".join(lines) + "\n"


def _tex(s: str) -> str:
    for a, b in (("\\", "\\textbackslash{}"), ("_", "\\_"), ("%", "\\%"), ("&", "\\&"),
                 ("#", "\\#"), ("<", "$<$"), (">", "$>$")):
        s = s.replace(a, b)
    return s


def to_latex(rows: List[dict]) -> str:
    if not rows:
        return "% (none)\n"
    keys = list(rows[0])
    out = ["\\begin{tabular}{" + "l" * 3 + "r" * (len(keys) - 3) + "}", "\\hline",
           " & ".join(_tex(k) for k in keys) + " \\\\", "\\hline"]
    for r in rows:
        out.append(" & ".join(_tex(_fmt(r.get(k, ""), k)) for k in keys) + " \\\\")
    out += ["\\hline", "\\end{tabular}"]
    return "\n".join(out) + "\n"


def write_csv(path: str, rows: List[dict]) -> None:
    with open(path, "w", newline="") as f:
        if not rows:
            return
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items()})


def unique_names(stems: Sequence[str]) -> List[str]:
    """The stems with every repeat numbered (a, a -> a, a_2), so that no figure overwrites
    another (e.g. two noise levels of one label)."""
    out: List[str] = []
    for s in stems:
        name, k = s, 1
        while name in out:
            k += 1
            name = f"{s}_{k}"
        out.append(name)
    return out


def _plots(cells: Sequence[Cell], out_dir: str, last_n: int) -> List[str]:
    from jlearn.report import plots

    made = []
    caps = sorted({c.max_moves for c in cells})
    cap = caps[0] if len(caps) == 1 else None
    by_noise: Dict[str, List[Cell]] = {}
    for c in cells:
        by_noise.setdefault(f"{c.noise} ({c.sigma:g})", []).append(c)
    names = unique_names(["moves_" + cs[0].noise.replace(" ", "_") for cs in by_noise.values()])
    for (noise, cs), stem in zip(by_noise.items(), names):
        fname = stem + ".png"
        made.append(plots.moves_per_point([(c.full_name, c.moves, c.cluster) for c in cs],
                                          f"Noise {noise}", os.path.join(out_dir, fname), cap))
    made.append(plots.run_means({k: [(c.full_name, c.moves) for c in v]
                                 for k, v in by_noise.items()},
                                os.path.join(out_dir, "run_means.png"), last_n, cap))
    sizes = {k: [(c.full_name, c.n_rfs) for c in v if c.method != "lm" and c.learner == "lwpr"]
             for k, v in by_noise.items()}
    if any(sizes.values()):
        made.append(plots.lwpr_size(sizes, os.path.join(out_dir, "lwpr_size.png")))
    return made


def overflow_lines(cells: Sequence[Cell]) -> List[str]:
    """One line per cell with a run whose LWPR overflowed its RF capacity, naming the runs."""
    lines = []
    for c in cells:
        bad = np.flatnonzero(c.n_overflow > 0)
        if bad.size:
            runs = ", ".join(f"run {int(c.run_ids[i])} ({int(c.n_overflow[i])})" for i in bad)
            lines.append(f"- noise {c.noise}, {c.full_name} (max_rfs {c.max_rfs}): {bad.size} of "
                         f"{c.n_overflow.size} runs overflowed: {runs}")
    return lines


def _write_all(cells: Sequence[Cell], out_dir: str, last_n: int, n_boot: int, plots: bool,
               command: str, sources: Sequence[str]) -> List[str]:
    tabs = tables(cells, last_n=last_n, n_boot=n_boot)
    for name, rows in tabs.items():
        if name == "learners" and not rows:  # one learner: nothing to compare
            continue
        write_csv(os.path.join(out_dir, f"{name}.csv"), rows)
        for ext, fn in (("tex", to_latex), ("md", to_markdown)):
            with open(os.path.join(out_dir, f"{name}.{ext}"), "w") as f:
                f.write(fn(rows))
    figs = _plots(cells, out_dir, last_n) if plots else []
    caps = sorted({c.max_moves for c in cells})
    tols = sorted({c.tol for c in cells})
    precisions = sorted({c.precision or "unrecorded" for c in cells})
    n_last = stats.last_n_slice(cells[0].moves.shape[1], last_n)
    over = overflow_lines([c for c in cells if c.learner == "lwpr"])
    learners = sorted({c.learner for c in cells}, key=lambda n: (
        LEARNER_ORDER.index(n) if n in LEARNER_ORDER else len(LEARNER_ORDER), n))
    md = [
        "# Reaching results",
        "",
        f"- Command: `{command}`",
        f"- Written {time.strftime('%Y-%m-%d %H:%M:%S')} from {len(sources)} job(s): "
        + ", ".join(f"`{s}`" for s in sources),
        f"- max_moves = {', '.join(map(str, caps))} (a target not reached counts max_moves "
        "movements: the cap shapes the means); tol = "
        + ", ".join(f"{t:g}" for t in tols) + " dm; precision: " + ", ".join(precisions),
        f"- Targets per run: {cells[0].moves.shape[1]}; 'last' = the last "
        f"{n_last.stop - n_last.start} targets; runs per cell as in the tables.",
        f"- Learner: {', '.join(learners)} (docs/learners.md)"
        + ("; rfs_final of a learner other than LWPR is its size (an MLP: samples in its "
           "window)." if learners != ["lwpr"] else "."),
        "",
        "## Movements per cluster (Tp totals: per cluster, sum over its targets of the mean "
        "over runs)",
        "",
        "`chapter` is the chapter's own Tp1/Tp2/Tp3/Tp4 (Figs. 3-5; other arm, tolerance and LM "
        "implementation: compare the ordering, not the values).",
        "",
        to_markdown(tabs["tp"]),
        "## Last targets",
        "",
        "mean: movements per target with a bootstrap 95% CI (ci_low, ci_high; resampling runs); "
        "min/q1/median/q3/max: quartiles of all (run, target) counts; run_q1/run_median/run_q3: "
        "quartiles of the per-run means (a few collapsed runs set the mean); cap_targets: "
        "fraction of the last targets that used max_moves without being reached; cap_runs: "
        "fraction of runs with at least one such target; reached: fraction reached (all / last "
        "targets); overflow_runs: runs whose LWPR wanted a new RF with all max_rfs slots full "
        "(see below).",
        "",
        to_markdown(tabs["last"]),
        "## RF capacity",
        "",
        "n_overflow of a run counts the RFs its LWPR would have added when every one of its "
        "max_rfs slots was taken (those RFs were not added: the model is not the one an "
        "unbounded LWPR would learn). LWPR cells only (an MLP's window evicts by design).",
        "",
    ]
    md += (over or ["- No run overflowed its RF capacity (n_overflow = 0 in every run)."]) + [""]
    md += [
        "## naive vs integrated on the last targets",
        "",
        "diff = mean(naive) - mean(integrated) (> 0: integrated needs fewer movements). The "
        "verdicts below come from the tests whose unit is the run: paired t (d_z) and Wilcoxon "
        "signed-rank (rank-biserial r) on the per-seed differences of the per-run means, with a "
        "bootstrap 95% CI of their mean (paired_ci_low, paired_ci_high), both p < 0.01 for a "
        "significant difference; runs_welch: Welch on the per-run means, the verdict's test "
        "where runs are not paired. welch: the chapter's test, Welch's t on the pooled "
        "per-(run, target) counts with Cohen's d (it found p < 0.01 at every noise level); its "
        "unit is the target, and the targets of one run are not independent, so it is shown "
        "beside the verdicts and never decides them.",
        "",
        to_markdown(tabs["tests"]),
    ]
    md += ["## The chapter's claim, tested (per run)", ""] + verdicts(tabs["tests"]) + [""]
    if tabs["learners"]:
        md += [
            "## Learners: LWPR vs the others on the last targets",
            "",
            "Same method, same noise level, same keys (run i's initial set, targets and noise "
            "draws are those of run i of the other learner): diff = mean(lwpr) - mean(other) "
            "(> 0: the other learner needs fewer movements); paired t and Wilcoxon (both p < "
            "0.01 for a significant difference) and the bootstrap CI on the per-seed differences "
            "of the per-run means decide; Welch on the pooled counts is shown beside them (its "
            "unit is the target); reached_*: fraction of all targets reached.",
            "",
            to_markdown(tabs["learners"]),
        ] + learner_verdicts(tabs["learners"]) + [""]
    return write_markdown(out_dir, md, figs)


def write_markdown(out_dir: str, md: List[str], figs: Sequence[str]) -> List[str]:
    """report.md in out_dir: the lines md, then a Figures section linking figs; returns
    out_dir's listing (the files of the report)."""
    if figs:
        md = md + ["## Figures", ""] + [f"![{os.path.basename(p)}]({os.path.basename(p)})"
                                        for p in figs] + [""]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n".join(md))
    return sorted(os.listdir(out_dir))


def build(paths: Sequence[str], out_dir: str, last_n: int = stats.LAST_N, n_boot: int = stats.N_BOOT,
          plots: bool = True, command: Optional[str] = None) -> Dict[str, str]:
    """Write report.md, {tp,last,tests}.{csv,tex,md} and the PNG figures of reaching jobs
    into out_dir.

    Built in a temporary folder beside out_dir and renamed into place: out_dir holds either
    the previous report or the whole new one (`check_out`: only a report replaces a report).
    ReportError / ResultsError name the bad input.
    """
    check_numbers(last_n, n_boot)
    check_out(out_dir)
    cells = load_cells(paths)
    return write_atomically(out_dir, lambda tmp, srcs: _write_all(
        cells, tmp, last_n, n_boot, plots, command or "jlearn-report " + " ".join(paths), srcs),
        [c.source for c in cells])


def check_numbers(last_n: int, n_boot: int) -> None:
    if int(last_n) < 1:
        raise ReportError(f"last_n must be >= 1, got {last_n!r}")
    if int(n_boot) < 1:
        raise ReportError(f"n_boot must be >= 1, got {n_boot!r}")


# --------------------------------------------------------------------------- every experiment

EXPERIMENTS = ("reach", "reach_pose", "drive")


def experiments_of(files: Sequence[str]) -> Dict[str, List[str]]:
    """{experiment: its files} of results / summary files, by their metadata; ReportError
    naming a file of an experiment no report reads."""
    out: Dict[str, List[str]] = {}
    for f in files:
        kind = results.load(f)[1].get("experiment")
        if kind not in EXPERIMENTS:
            raise ReportError(f"{f}: experiment {kind!r} in its metadata; jlearn-report reads "
                              f"{', '.join(EXPERIMENTS)}")
        out.setdefault(kind, []).append(f)
    return out


def report(paths: Sequence[str], out_dir: str, last_n: int = stats.LAST_N,
           n_boot: int = stats.N_BOOT, plots: bool = True,
           command: Optional[str] = None) -> Dict[str, str]:
    """The report of the jobs of `paths`, whichever experiment they ran (their metadata says):
    planar reaching and its learners (`build`), poses (`pose.build`) or driving
    (`build_drive`; the seed blocks of one driving study, jobs of one config and disjoint
    seeds, are combined into one claims table: jlearn.report.drive.combine). One experiment
    per report: paths holding several are an error naming what each holds."""
    check_numbers(last_n, n_boot)
    check_out(out_dir)
    files = find_results(paths)
    kinds = experiments_of(files)
    if len(kinds) > 1:
        held = "; ".join(f"{k}: {len(v)} job(s), e.g. {v[0]}" for k, v in kinds.items())
        raise ReportError(f"the paths hold jobs of {len(kinds)} experiments ({held}); report "
                          "one experiment at a time")
    (kind, files), = kinds.items()
    command = command or "jlearn-report " + " ".join(paths)
    if kind == "reach":
        return build(files, out_dir, last_n=last_n, n_boot=n_boot, plots=plots, command=command)
    if kind == "reach_pose":
        from jlearn.report import pose

        return pose.build(files, out_dir, last_n=last_n, n_boot=n_boot, plots=plots,
                          command=command)
    from jlearn.report import drive

    if len(files) > 1:
        try:
            drive.load_blocks(files)
        except results.ResultsError:
            pass  # jobs of different settings (or overlapping seeds): a report per job
        else:  # seed blocks of one study: one claims table over all their seeds
            return drive.combine(files, out_dir, n_boot=n_boot, command=command)
    return build_drive(files, out_dir, plots=plots, command=command)


def build_drive(paths: Sequence[str], out_dir: str, plots: bool = True,
                command: Optional[str] = None) -> Dict[str, str]:
    """The report of driving jobs: each job's tables and figures (jlearn.report.drive:
    metrics, claims, worlds, run.json, trajectories, steering, distributions), from its full
    file or its summary, in out_dir (one job) or one folder per job, and report.md holding
    every job's metrics and claims."""
    from jlearn.report import drive

    check_out(out_dir)
    files = find_results(paths)
    jobs = []
    for f in files:
        arrays, meta = load_job(f)
        if meta.get("experiment") != "drive":
            raise ReportError(f"{f}: a {meta.get('experiment')!r} results file, not drive")
        try:
            cfg = drive_config(meta)
        except results.ResultsError as e:
            raise results.ResultsError(f"{f}: {e}") from None
        jobs.append((f, arrays, meta, cfg))
    names = unique_names([os.path.basename(os.path.dirname(os.path.abspath(f))) or "job"
                          for f in files]) if len(files) > 1 else [""]

    def write(tmp, srcs):
        md = ["# Driving results", "", f"- Command: `{command or 'jlearn-report ' + ' '.join(paths)}`",
              f"- Written {time.strftime('%Y-%m-%d %H:%M:%S')} from {len(jobs)} job(s): "
              + ", ".join(f"`{s}`" for s in srcs), ""]
        for (f, arrays, meta, cfg), name in zip(jobs, names):
            sub = os.path.join(tmp, name) if name else tmp
            os.makedirs(sub, exist_ok=True)
            drive.write_rows(cfg, meta["rows"], drive.records_of(arrays), meta, sub,
                             figures=plots)
            rel = (name + "/") if name else ""
            md += [f"## {name or 'the job'}: {int(meta['seeds'])} seed(s), learner "
                   f"{cfg.learner}, PCA {cfg.pca_dim}", "",
                   f"From `{os.path.relpath(os.path.dirname(f), out_dir)}`; tables as Markdown "
                   f"and CSV in `{rel or './'}`.", "",
                   open(os.path.join(sub, "metrics.md")).read(), "",
                   open(os.path.join(sub, "claims.md")).read(), ""]
            md += [f"![{rel}{n}]({rel}{n})" for n in sorted(os.listdir(sub))
                   if n.endswith(".png")] + [""]
        return write_markdown(tmp, md, [])

    return write_atomically(out_dir, write, files)


# --------------------------------------------------------------------------- the output folder

MARKER = ".jlearn-report"  # in a report folder: the names the report wrote (JSON)
# what a report of this package writes (a report folder of an earlier version, without MARKER,
# holds only these)
REPORT_NAMES = re.compile(
    r"report\.md|(tp|last|tests|learners|precision|recalibration|singular|metrics|claims|worlds)"
    r"\.(md|csv|tex)|run\.json|(moves_.+|run_means|lwpr_size|trajectories|steering|"
    r"distributions)\.png")


def is_report(path: str) -> bool:
    """Whether folder `path` holds a report this tool wrote and nothing else: the names its
    MARKER lists, or (written before there was a marker) report.md and only report files."""
    names = set(os.listdir(path))
    marker = os.path.join(path, MARKER)
    if os.path.isfile(marker):
        try:
            with open(marker) as f:
                wrote = set(json.load(f)["files"])
        except (OSError, ValueError, KeyError, TypeError):
            return False
        return names - {MARKER} <= wrote
    return "report.md" in names and all(
        REPORT_NAMES.fullmatch(n) and os.path.isfile(os.path.join(path, n)) for n in names)


def check_out(out_dir: str) -> None:
    """ReportError unless out_dir may take a report: a new or empty folder, or a report this
    tool wrote (`is_report`; it is replaced). A tool never deletes what it did not write: a
    file, a job or sweep folder, or a folder of the user's is refused."""
    if not os.path.lexists(out_dir):
        return
    if not os.path.isdir(out_dir) or os.path.islink(out_dir):
        raise ReportError(f"--out {out_dir}: exists and is not a folder; give a new folder "
                          "(a report replaces only a report it wrote)")
    if os.listdir(out_dir) and not is_report(out_dir):
        held = sorted(os.listdir(out_dir))
        raise ReportError(
            f"--out {out_dir}: exists and is not a report of jlearn-report (it holds "
            f"{', '.join(held[:5])}{', ...' if len(held) > 5 else ''}); give a new folder, or "
            "the folder of an earlier report (which is replaced)")


def default_out(path: str) -> str:
    """Where a report goes without --out: outputs/reports/<the first path, less a leading
    results/ or outputs/> under the current folder (git-ignored in the repository), never
    beside committed results."""
    p = os.path.abspath(path if os.path.isdir(path) else os.path.dirname(path) or ".")
    rel = os.path.relpath(p, os.getcwd())
    parts = [q for q in rel.split(os.sep) if q not in ("", ".")]
    if not parts or parts[0] == "..":
        parts = [os.path.basename(p) or "report"]
    elif parts[0] in ("results", "outputs") and len(parts) > 1:
        parts = parts[1:]
    return os.path.join("outputs", "reports", *parts)


def write_atomically(out_dir: str, write, sources: Sequence[str]) -> Dict[str, str]:
    """Run write(tmp, srcs) into a temporary folder beside out_dir, then rename it into
    place: out_dir holds either its previous contents or all of the new ones; a MARKER file
    lists what was written. out_dir must pass `check_out`. srcs: the folders of `sources`
    relative to out_dir; write returns the names it wrote."""
    check_out(out_dir)
    out_dir = os.path.abspath(out_dir)
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    srcs = sorted({os.path.relpath(os.path.dirname(s), out_dir) for s in sources})
    tmp = tempfile.mkdtemp(prefix=".report-", dir=parent)
    os.chmod(tmp, 0o755)
    try:
        names = write(tmp, srcs)
        with open(os.path.join(tmp, MARKER), "w") as f:
            json.dump({"tool": "jlearn-report", "files": sorted(names)}, f)
        old = None
        if os.path.exists(out_dir):
            check_out(out_dir)
            old = tempfile.mkdtemp(prefix=".report-old-", dir=parent)
            os.rename(out_dir, os.path.join(old, "report"))
        os.rename(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {n: os.path.join(out_dir, n) for n in names}


def _positive(name: str, most: int | None = None):
    def parse(v: str) -> int:
        try:
            x = int(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1, got {v!r}")
        if x < 1:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1, got {x}")
        if most is not None and x > most:
            raise argparse.ArgumentTypeError(f"{name} must be at most {most}, got {x}")
        return x

    return parse


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="jlearn-report", description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+",
                    help="results files (results.npz, drive_raw.npz, summary.npz), job folders "
                         "or sweep folders of one experiment (reach, reach_pose or drive)")
    ap.add_argument("--out", default=None,
                    help="output folder: new, empty, or an earlier report (replaced); default "
                         "outputs/reports/<first path, less a leading results/ or outputs/>")
    ap.add_argument("--last-n", type=_positive("--last-n"), default=stats.LAST_N,
                    help="targets at the end of each run that the summaries use (>= 1)")
    ap.add_argument("--n-boot", type=_positive("--n-boot", stats.MAX_BOOT), default=stats.N_BOOT,
                    help="bootstrap resamples (>= 1)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--summarize", action="store_true",
                    help=f"write {results.SUMMARY_FILE} beside every full results file at or "
                         "below the paths, from its arrays, and write no report")
    a = ap.parse_args(argv)
    if a.summarize:
        try:
            done = write_summaries(a.paths)
        except (ReportError, results.ResultsError) as e:
            print(f"jlearn-report: {e}", file=sys.stderr)
            return 2
        for p in done:
            print(f"jlearn-report: wrote {p} ({os.path.getsize(p)} bytes)")
        return 0
    out = a.out or default_out(a.paths[0])
    cmd = "jlearn-report " + " ".join(sys.argv[1:] if argv is None else list(argv))
    try:
        written = report(a.paths, out, last_n=a.last_n, n_boot=a.n_boot, plots=not a.no_plots,
                         command=cmd)
    except (ReportError, results.ResultsError) as e:
        print(f"jlearn-report: {e}", file=sys.stderr)
        return 2
    print(f"jlearn-report: wrote {written['report.md']} and {len(written) - 1} more files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
