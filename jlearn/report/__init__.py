"""`jlearn-report PATH...`: reaching job outputs -> Markdown, CSV and LaTeX tables + PNG plots.

A path is a results file, a job folder holding one, or a sweep folder (every job folder
below it); a job folder's full file (results.npz) is read where it is there, else its
summary.npz (jlearn.results: what the report reads; both give the same report). Each file
is checked (jlearn.results) and any failure is an error naming the file. The report is built in a temporary folder and renamed into place. Each results file
is one job (one method, all its noise levels and
runs); a *cell* is one (job, noise level). The tables: movements per cluster (Tp totals) with
the chapter's own numbers beside them, the last-100-targets summary (mean, bootstrap 95% CI,
quartiles, fraction reached), and naive vs integrated tests per noise level (Welch's, the
chapter's, and paired t / Wilcoxon on per-seed differences). With more than one learner
(reach.ReachConfig.learner: lwpr, mlp) the tables put the learner beside the method, naive
and integrated are compared within each learner, and each method's learners are compared
with LWPR on the same keys (paired by run id). The cap `max_moves` is stated with the
results: a target not reached counts max_moves movements, so the cap shapes means.
"""

import argparse
import csv
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from jlearn import results, stats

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
    from jlearn.drive import scenario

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
        from jlearn.drive import scenario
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


def tables(cells: Sequence[Cell], last_n: int = 100, n_boot: int = 10000) -> Dict[str, list]:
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


def verdicts(test_rows: List[dict], alpha: float = 0.01) -> List[str]:
    """One line per comparison: does integrated need fewer movements than naive (p < alpha)?"""
    lines = []
    for r in test_rows:
        better = r["diff"] > 0
        sig = {k: (not np.isnan(r[k])) and r[k] < alpha for k in ("welch_p", "paired_p",
                                                                   "wilcoxon_p")}
        if better and sig["welch_p"]:
            what = "integrated needs fewer movements, significant (Welch)"
        elif not better and sig["welch_p"]:
            what = "integrated needs MORE movements, significant (Welch)"
        else:
            what = "no significant difference (Welch)"
        chapter = " The chapter: integrated better, p < 0.01." if r.get("chapter_p") else ""
        verdict = ""
        if r.get("chapter_p"):
            verdict = " Reproduced." if better and sig["welch_p"] else " Not reproduced."
        who = f" (learner {r['learner']})" if "learner" in r else ""
        lines.append(
            f"- noise {r['noise']} ({r['sigma']:g}), {r['naive']} vs {r['integrated']}{who}: "
            f"{r['mean_naive']:.2f} vs {r['mean_integrated']:.2f} movements per target; "
            f"{what}; Welch p = {_fmt(r['welch_p'], 'welch_p')}, paired t p = "
            f"{_fmt(r['paired_p'], 'paired_p')}, Wilcoxon p = {_fmt(r['wilcoxon_p'], 'wilcoxon_p')}"
            f" ({r['n_pairs']} paired runs; mean paired difference, bootstrap 95% CI "
            f"[{_fmt(r['paired_ci_low'])}, {_fmt(r['paired_ci_high'])}]).{chapter}{verdict}")
    return lines or ["- (no naive and integrated cells to compare)"]


def learner_verdicts(rows: List[dict], alpha: float = 0.01) -> List[str]:
    """One line per learner comparison: does the other learner need fewer movements than LWPR
    with the same method on the same keys (paired t, p < alpha)?"""
    lines = []
    for r in rows:
        if np.isnan(r["paired_p"]) or r["paired_p"] >= alpha:
            what = "no significant difference (paired t)"
        elif r["diff"] > 0:
            what = f"{r['other']} needs fewer movements, significant (paired t)"
        else:
            what = f"{r['other']} needs MORE movements, significant (paired t)"
        lines.append(
            f"- noise {r['noise']} ({r['sigma']:g}), {r['method']}: lwpr {r['mean_lwpr']:.2f} vs "
            f"{r['other']} {r['mean_other']:.2f} movements per target; {what}; paired t p = "
            f"{_fmt(r['paired_p'], 'paired_p')}, Wilcoxon p = {_fmt(r['wilcoxon_p'], 'wilcoxon_p')}"
            f", Welch p = {_fmt(r['welch_p'], 'welch_p')} ({r['n_pairs']} paired runs; mean "
            f"paired difference, bootstrap 95% CI [{_fmt(r['paired_ci_low'])}, "
            f"{_fmt(r['paired_ci_high'])}]); reached {r['reached_lwpr']:.3f} vs "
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


def _plots(cells: Sequence[Cell], out_dir: str, last_n: int) -> List[str]:
    from jlearn import plots

    made = []
    caps = sorted({c.max_moves for c in cells})
    cap = caps[0] if len(caps) == 1 else None
    by_noise: Dict[str, List[Cell]] = {}
    for c in cells:
        by_noise.setdefault(f"{c.noise} ({c.sigma:g})", []).append(c)
    for noise, cs in by_noise.items():
        fname = "moves_" + cs[0].noise.replace(" ", "_") + ".png"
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
        "diff = mean(naive) - mean(integrated) (> 0: integrated needs fewer movements). Welch: "
        "t-test on the pooled per-(run, target) counts, Cohen's d (the chapter's test, which "
        "found p < 0.01 at every noise level). Paired t (d_z), Wilcoxon signed-rank "
        "(rank-biserial r) and a bootstrap 95% CI of the mean (paired_ci_low, paired_ci_high) "
        "on the per-seed differences of the per-run means.",
        "",
        to_markdown(tabs["tests"]),
    ]
    md += ["## The chapter's claim, tested", ""] + verdicts(tabs["tests"]) + [""]
    if tabs["learners"]:
        md += [
            "## Learners: LWPR vs the others on the last targets",
            "",
            "Same method, same noise level, same keys (run i's initial set, targets and noise "
            "draws are those of run i of the other learner): diff = mean(lwpr) - mean(other) "
            "(> 0: the other learner needs fewer movements); paired t, Wilcoxon and the "
            "bootstrap CI on the per-seed differences of the per-run means, Welch on the pooled "
            "counts; reached_*: fraction of all targets reached.",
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


def build(paths: Sequence[str], out_dir: str, last_n: int = 100, n_boot: int = 10000,
          plots: bool = True, command: Optional[str] = None) -> Dict[str, str]:
    """Write report.md, {tp,last,tests}.{csv,tex,md} and the PNG figures into out_dir.

    Built in a temporary folder beside out_dir and renamed into place: out_dir holds either
    the previous report or the whole new one. ReportError / ResultsError name the bad input.
    """
    if int(last_n) < 1:
        raise ReportError(f"last_n must be >= 1, got {last_n!r}")
    if int(n_boot) < 1:
        raise ReportError(f"n_boot must be >= 1, got {n_boot!r}")
    cells = load_cells(paths)
    return write_atomically(out_dir, lambda tmp, srcs: _write_all(
        cells, tmp, last_n, n_boot, plots, command or "jlearn-report " + " ".join(paths), srcs),
        [c.source for c in cells])


def write_atomically(out_dir: str, write, sources: Sequence[str]) -> Dict[str, str]:
    """Run write(tmp, srcs) into a temporary folder beside out_dir, then rename it into
    place: out_dir holds either its previous contents or all of the new ones. srcs: the
    folders of `sources` relative to out_dir; write returns the names it wrote."""
    out_dir = os.path.abspath(out_dir)
    parent = os.path.dirname(out_dir)
    os.makedirs(parent, exist_ok=True)
    srcs = sorted({os.path.relpath(os.path.dirname(s), out_dir) for s in sources})
    tmp = tempfile.mkdtemp(prefix=".report-", dir=parent)
    os.chmod(tmp, 0o755)
    try:
        names = write(tmp, srcs)
        old = None
        if os.path.exists(out_dir):
            old = tempfile.mkdtemp(prefix=".report-old-", dir=parent)
            os.rename(out_dir, os.path.join(old, "report"))
        os.rename(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {n: os.path.join(out_dir, n) for n in names}


def _positive(name: str):
    def parse(v: str) -> int:
        try:
            x = int(v)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1, got {v!r}")
        if x < 1:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1, got {x}")
        return x

    return parse


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="jlearn-report", description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", help="results.npz files, job folders or sweep folders")
    ap.add_argument("--out", default=None, help="output folder (default: <first path>/report)")
    ap.add_argument("--last-n", type=_positive("--last-n"), default=100,
                    help="targets at the end of each run that the summaries use (>= 1)")
    ap.add_argument("--n-boot", type=_positive("--n-boot"), default=10000,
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
    first = a.paths[0]
    out = a.out or os.path.join(first if os.path.isdir(first) else os.path.dirname(first),
                                "report")
    cmd = "jlearn-report " + " ".join(sys.argv[1:] if argv is None else list(argv))
    try:
        written = build(a.paths, out, last_n=a.last_n, n_boot=a.n_boot, plots=not a.no_plots,
                        command=cmd)
    except (ReportError, results.ResultsError) as e:
        print(f"jlearn-report: {e}", file=sys.stderr)
        return 2
    print(f"jlearn-report: wrote {written['report.md']} and {len(written) - 1} more files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
