"""`jlearn-report PATH...`: reaching job outputs -> Markdown, CSV and LaTeX tables + PNG plots.

Every `results.npz` under the given paths is one job (one method, all its noise levels and
runs); a *cell* is one (job, noise level). The tables: movements per cluster (Tp totals) with
the chapter's own numbers beside them, the last-100-targets summary (mean, bootstrap 95% CI,
quartiles, fraction reached), and naive vs integrated tests per noise level (Welch's, the
chapter's, and paired t / Wilcoxon on per-seed differences). The cap `max_moves` is stated
with the results: a target not reached counts max_moves movements, so the cap shapes means.
"""

import argparse
import csv
import dataclasses
import os
import sys
import time
from typing import Dict, List, Optional, Sequence

import numpy as np

from jlearn import stats

RESULTS_FILE = "results.npz"
METHOD_ORDER = ("lm", "naive", "integrated", "integrated_model", "integrated_broyden",
                "integrated_true")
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
    name: str = ""


def find_results(paths: Sequence[str]) -> List[str]:
    """Every results file at or under the given paths (sorted)."""
    found = []
    for p in paths:
        if os.path.isfile(p):
            found.append(p)
            continue
        for root, _, files in os.walk(p):
            if RESULTS_FILE in files:
                found.append(os.path.join(root, RESULTS_FILE))
    return sorted(set(found))


def load_cells(paths: Sequence[str]) -> List[Cell]:
    """Cells of every complete reaching job under `paths`."""
    from jlearn.app import load_npz

    files = find_results(paths)
    if not files:
        raise FileNotFoundError(f"no {RESULTS_FILE} under {list(paths)}")
    cells = []
    for f in files:
        arrays, meta = load_npz(f)
        if meta.get("experiment", "reach") != "reach":
            continue
        for s, sigma in enumerate(meta["sigmas"]):
            cells.append(Cell(
                sweep=meta.get("sweep_name", ""), label=meta["label"], tag=meta.get("tag", ""),
                method=meta["method"], jacobian=meta.get("jacobian", ""), sigma=float(sigma),
                noise=meta["noise_labels"][s], max_moves=int(meta["max_moves"]),
                tol=float(meta["tol"]), seed=int(meta["seed"]),
                run_ids=np.asarray(meta["run_ids"]), moves=arrays["moves"][s],
                reached=arrays["reached"][s], n_rfs=arrays["n_rfs"][s],
                cluster=arrays["cluster"][s, 0], n_overflow=arrays["n_overflow"][s], source=f))
    sweeps = {c.sweep for c in cells}
    for c in cells:
        tag = ",".join(t.split(".")[-1] for t in c.tag.split(",")) if c.tag else ""
        c.name = c.label + (f" [{tag}]" if tag else "") + (
            f" ({c.sweep})" if len(sweeps) > 1 else "")
    cells.sort(key=_order)
    return cells


def _order(c: Cell):
    m = METHOD_ORDER.index(c.label) if c.label in METHOD_ORDER else len(METHOD_ORDER)
    return (c.sigma, c.sweep, c.tag, m, c.label)


def _chapter(sigma: float) -> Optional[Dict[str, tuple]]:
    for s, v in CHAPTER_TP.items():
        if np.isclose(s, sigma):
            return v
    return None


def tables(cells: Sequence[Cell], last_n: int = 100, n_boot: int = 10000) -> Dict[str, list]:
    """The report's tables as lists of row dicts: tp, last, tests."""
    tp_rows, last_rows, test_rows = [], [], []
    summ = {}
    for i, c in enumerate(cells):
        s = stats.summarize(c.moves, c.reached, c.cluster, c.n_rfs, last_n=last_n,
                            n_boot=n_boot, seed=0)
        summ[id(c)] = s
        ch = _chapter(c.sigma)
        kind = "naive" if c.method == "naive" else ("integrated" if c.method == "integrated"
                                                   else None)
        row = {"noise": c.noise, "sigma": c.sigma, "method": c.name, "runs": s["runs"]}
        for k, v in enumerate(s["tp"]):
            row[f"Tp{k + 1}"] = float(v)
        row["total"] = float(np.sum(s["tp"]))
        row["chapter"] = ("/".join(str(v) for v in ch[kind])
                          if ch and kind and s["targets"] == 200 and len(s["tp"]) == 4 else "")
        tp_rows.append(row)
        q = s["quartiles_last"]
        last_rows.append({
            "noise": c.noise, "sigma": c.sigma, "method": c.name, "runs": s["runs"],
            "mean": s["mean_last"], "ci_low": float(s["ci_last"][0]),
            "ci_high": float(s["ci_last"][1]), "min": q[0], "q1": q[1], "median": q[2],
            "q3": q[3], "max": q[4], "reached": s["reached_all"],
            "reached_last": s["reached_last"], "mean_all": s["mean_all"],
            "rfs_final": s.get("rfs_final", np.nan), "overflow": int(np.sum(c.n_overflow)),
        })
    # naive vs each integrated variant, same sweep / tag / noise level
    for a in cells:
        if a.method != "naive":
            continue
        for b in cells:
            if b.method != "integrated" or (b.sweep, b.tag) != (a.sweep, a.tag) or not np.isclose(
                    a.sigma, b.sigma):
                continue
            sl_a = stats.last_n_slice(a.moves.shape[1], last_n)
            sl_b = stats.last_n_slice(b.moves.shape[1], last_n)
            paired = a.seed == b.seed
            r = stats.compare(a.moves[:, sl_a], b.moves[:, sl_b],
                              a.run_ids if paired else [], b.run_ids if paired else [])
            test_rows.append({
                "noise": a.noise, "sigma": a.sigma, "naive": a.name, "integrated": b.name,
                "runs": f"{a.moves.shape[0]}/{b.moves.shape[0]}",
                "mean_naive": float(a.moves[:, sl_a].mean()),
                "mean_integrated": float(b.moves[:, sl_b].mean()), **r,
                "chapter_p": CHAPTER_P if _chapter(a.sigma) else "",
            })
    return {"tp": tp_rows, "last": last_rows, "tests": test_rows}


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
        lines.append(
            f"- noise {r['noise']} ({r['sigma']:g}), {r['naive']} vs {r['integrated']}: "
            f"{r['mean_naive']:.2f} vs {r['mean_integrated']:.2f} movements per target; "
            f"{what}; Welch p = {_fmt(r['welch_p'], 'welch_p')}, paired t p = "
            f"{_fmt(r['paired_p'], 'paired_p')}, Wilcoxon p = {_fmt(r['wilcoxon_p'], 'wilcoxon_p')}"
            f" ({r['n_pairs']} paired runs).{chapter}{verdict}")
    return lines or ["- (no naive and integrated cells to compare)"]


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
        if key.startswith("reached"):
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
        made.append(plots.moves_per_point([(c.name, c.moves, c.cluster) for c in cs],
                                          f"Noise {noise}", os.path.join(out_dir, fname), cap))
    made.append(plots.box_last({k: [(c.name, c.moves) for c in v] for k, v in by_noise.items()},
                               os.path.join(out_dir, "box_last.png"), last_n, cap))
    made.append(plots.lwpr_size({k: [(c.name, c.n_rfs) for c in v if c.method != "lm"]
                                 for k, v in by_noise.items()},
                                os.path.join(out_dir, "lwpr_size.png")))
    return made


def build(paths: Sequence[str], out_dir: str, last_n: int = 100, n_boot: int = 10000,
          plots: bool = True, command: Optional[str] = None) -> Dict[str, str]:
    """Write report.md, {tp,last,tests}.{csv,tex} and the PNG figures into out_dir."""
    cells = load_cells(paths)
    os.makedirs(out_dir, exist_ok=True)
    tabs = tables(cells, last_n=last_n, n_boot=n_boot)
    written = {}
    for name, rows in tabs.items():
        for ext, fn in (("csv", None), ("tex", to_latex), ("md", to_markdown)):
            p = os.path.join(out_dir, f"{name}.{ext}")
            if ext == "csv":
                write_csv(p, rows)
            else:
                with open(p, "w") as f:
                    f.write(fn(rows))
            written[f"{name}.{ext}"] = p
    figs = _plots(cells, out_dir, last_n) if plots else []
    caps = sorted({c.max_moves for c in cells})
    tols = sorted({c.tol for c in cells})
    n_last = stats.last_n_slice(cells[0].moves.shape[1], last_n)
    srcs = sorted({os.path.relpath(os.path.dirname(c.source), out_dir) for c in cells})
    md = [
        "# Reaching results",
        "",
        f"- Command: `{command or 'jlearn-report ' + ' '.join(paths)}`",
        f"- Written {time.strftime('%Y-%m-%d %H:%M:%S')} from {len(srcs)} job(s): "
        + ", ".join(f"`{s}`" for s in srcs),
        f"- max_moves = {', '.join(map(str, caps))} (a target not reached counts max_moves "
        "movements: the cap shapes the means); tol = "
        + ", ".join(f"{t:g}" for t in tols) + " dm",
        f"- Targets per run: {cells[0].moves.shape[1]}; 'last' = the last "
        f"{n_last.stop - n_last.start} targets; runs per cell as in the tables.",
        "",
        "## Movements per cluster (Tp totals: per cluster, sum over its targets of the mean "
        "over runs)",
        "",
        "`chapter` is the chapter's own Tp1/Tp2/Tp3/Tp4 (Figs. 3-5; other arm, tolerance and LM "
        "implementation: compare the ordering, not the values).",
        "",
        to_markdown(tabs["tp"]),
        "## Last targets: mean movements per target with bootstrap 95% CI (resampling runs), "
        "quartiles of all counts, fraction reached",
        "",
        to_markdown(tabs["last"]),
        "## naive vs integrated on the last targets",
        "",
        "diff = mean(naive) - mean(integrated) (> 0: integrated needs fewer movements). Welch: "
        "t-test on the pooled per-(run, target) counts, Cohen's d (the chapter's test, which "
        "found p < 0.01 at every noise level). Paired t (d_z) and Wilcoxon signed-rank "
        "(rank-biserial r) on the per-seed differences of the per-run means.",
        "",
        to_markdown(tabs["tests"]),
    ]
    md += ["## The chapter's claim, tested", ""] + verdicts(tabs["tests"]) + [""]
    if figs:
        md += ["## Figures", ""] + [f"![{os.path.basename(p)}]({os.path.basename(p)})"
                                    for p in figs] + [""]
    p = os.path.join(out_dir, "report.md")
    with open(p, "w") as f:
        f.write("\n".join(md))
    written["report.md"] = p
    for q in figs:
        written[os.path.basename(q)] = q
    return written


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="jlearn-report", description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", help="job dirs, sweep dirs or results.npz files")
    ap.add_argument("--out", default=None, help="output dir (default: <first path>/report)")
    ap.add_argument("--last-n", type=int, default=100)
    ap.add_argument("--n-boot", type=int, default=10000)
    ap.add_argument("--no-plots", action="store_true")
    a = ap.parse_args(argv)
    out = a.out or os.path.join(a.paths[0] if os.path.isdir(a.paths[0])
                                else os.path.dirname(a.paths[0]), "report")
    cmd = "jlearn-report " + " ".join(sys.argv[1:] if argv is None else list(argv))
    try:
        written = build(a.paths, out, last_n=a.last_n, n_boot=a.n_boot, plots=not a.no_plots,
                        command=cmd)
    except FileNotFoundError as e:
        print(f"jlearn-report: {e}", file=sys.stderr)
        return 2
    print(f"jlearn-report: wrote {written['report.md']} and {len(written) - 1} more files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
