"""The pose experiment's report (jlearn.reach_pose): checks, tables, tests and figures.

A pose job writes one results.npz (jlearn.results format, `experiment: reach_pose`) with
arrays of shape (S, R, T) per target (S noise levels, R runs, T targets); a *cell* is one
(job, noise level). The report answers the chapter's three KUKA claims:

- precision over time: movements per target and the final noise-free pose error per
  target over the run, learning methods against lm (Tp totals, last-targets summary with
  bootstrap CI, paired tests on per-seed differences as in the planar report);
- recalibration (jobs with change_at >= 0): movements per target in the window of W
  targets before the change and after it, and the targets a method takes to recover (the
  first target after the change from which the mean movements of the next W targets are
  within RECOVERY times the pre-change mean; W = one visit of every cluster, at least 4);
- near-singular targets (jobs with singular: true): success rate and movements of each
  method beside the DLS oracle with the true Jacobian (its success and iterations).

`jlearn-report PATH...` rebuilds a report from job or sweep folders (jlearn.report reads
the metadata and calls `build`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from jlearn import results
from jlearn.report import stats
from jlearn.report import (ALPHA, ReportError, check_numbers, check_out, find_results, load_job,
                           run_test, to_markdown, unique_names, write_atomically, write_csv,
                           write_markdown)

EXPERIMENT = "reach_pose"
PER_TARGET = ("moves", "probes", "pos_error", "ang_error", "true_pos_error", "true_ang_error",
              "reached", "n_updates", "n_rfs", "cluster", "oracle_iters", "oracle_reached",
              "oracle_pos_error", "oracle_ang_error")
FIELDS = PER_TARGET + ("q_final", "targets", "q_targets", "n_overflow")
METHOD_ORDER = ("lm", "naive", "integrated", "integrated_once", "integrated_model",
                "integrated_broyden", "integrated_true")
RECOVERY = 1.25  # recovered: window mean <= RECOVERY x the pre-change mean


def expect_of(pcfg, S: int, R: int) -> Dict[str, Any]:
    """Shapes and bounds of a pose job's arrays, from its PoseConfig."""
    return {"S": int(S), "R": int(R), "T": int(pcfg.n_targets), "n": int(pcfg.arm_model().n_joints),
            "max_moves": int(pcfg.max_moves), "tol": float(pcfg.tol),
            "tol_angle": float(pcfg.tol_angle), "oracle_iterations": int(pcfg.oracle_iterations)}


def _expect_meta(meta: Mapping[str, Any]) -> Dict[str, Any]:
    return {"S": len(meta["sigmas"]), "R": len(meta["run_ids"]), "T": int(meta["n_targets"]),
            "n": int(meta["n_joints"]), "max_moves": int(meta["max_moves"]),
            "tol": float(meta["tol"]), "tol_angle": float(meta["tol_angle"]),
            "oracle_iterations": int(meta["oracle_iterations"])}


def check(arrays: Mapping[str, np.ndarray], expect: Mapping[str, Any]) -> List[str]:
    """What is wrong with a pose job's arrays (empty: nothing): shapes against the config,
    counts within their caps, finite non-negative errors, and `reached` exactly the
    measured errors within both tolerances (compared in the run's dtype)."""
    S, R, T, n = (int(expect[k]) for k in ("S", "R", "T", "n"))
    missing = [f for f in FIELDS if f not in arrays]
    if missing:
        return [f"missing arrays {missing}"]
    want = {f: (S, R, T) for f in PER_TARGET}
    want.update(q_final=(S, R, T, n), q_targets=(S, R, T, n), targets=(S, R, T, 6),
                n_overflow=(S, R))
    bad = [f"{f} has shape {tuple(arrays[f].shape)}, the config gives {s}"
           for f, s in want.items() if tuple(arrays[f].shape) != s]
    if bad:
        return bad
    for f in ("moves", "probes", "n_updates", "n_rfs", "n_overflow", "oracle_iters", "cluster"):
        a = arrays[f]
        if a.size and a.min() < 0:
            bad.append(f"{f} has negative values (min {a.min()})")
    if arrays["moves"].size and arrays["moves"].max() > int(expect["max_moves"]):
        bad.append(f"moves exceed max_moves={expect['max_moves']} (max {arrays['moves'].max()})")
    if np.any(arrays["probes"] > arrays["moves"]):
        bad.append("probes exceed moves")
    if arrays["oracle_iters"].size and arrays["oracle_iters"].max() > int(expect["oracle_iterations"]):
        bad.append("oracle_iters exceed oracle_iterations")
    for f in ("pos_error", "ang_error", "true_pos_error", "true_ang_error", "oracle_pos_error",
              "oracle_ang_error"):
        a = arrays[f]
        if not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
            bad.append(f"{f} has non-finite or negative values")
    pe, ae = arrays["pos_error"], arrays["ang_error"]
    if not bad and pe.dtype.kind == "f":
        ok = (pe <= np.asarray(expect["tol"], pe.dtype)) & (ae <= np.asarray(expect["tol_angle"], ae.dtype))
        k = int(np.sum(ok != arrays["reached"].astype(bool)))
        if k:
            bad.append(f"reached disagrees with the errors within tol={expect['tol']} and "
                       f"tol_angle={expect['tol_angle']} on {k} targets")
    bad += results.check_kinds(
        arrays, ints=("moves", "probes", "n_updates", "n_rfs", "cluster", "oracle_iters",
                      "n_overflow"), bools=("reached", "oracle_reached"),
        floats=("q_final", "targets", "q_targets"))
    if not bad:
        bad += results.check_protocol(arrays, int(expect["max_moves"]), (
            "targets", "q_targets", "oracle_iters", "oracle_reached", "oracle_pos_error",
            "oracle_ang_error"))
    return bad


def validate(path: str, signature: Optional[Mapping[str, Any]] = None,
             expect: Optional[Mapping[str, Any]] = None):
    """(arrays, meta) of a pose results file that passes every check, else ResultsError."""
    arrays, meta = results.load(path)
    if signature is not None and meta.get("signature") != json.loads(
            json.dumps(signature, default=str)):
        raise results.ResultsError(f"{path}: made by another config or code version (signature differs)")
    if meta.get("experiment") != EXPERIMENT:
        raise results.ResultsError(f"{path}: a {meta.get('experiment')!r} results file, not {EXPERIMENT}")
    try:
        problems = check(arrays, expect or _expect_meta(meta))
    except (KeyError, TypeError, ValueError) as e:
        problems = [f"metadata incomplete ({type(e).__name__}: {e})"]
    if problems:
        raise results.ResultsError(f"{path}: " + "; ".join(problems))
    return arrays, meta


@dataclasses.dataclass
class Cell:
    """One (job, noise level) of the pose experiment."""

    label: str
    tag: str
    method: str
    sigma: float
    noise: str
    seed: int
    run_ids: np.ndarray
    a: Dict[str, np.ndarray]  # per-target arrays of this noise level, (R, T) / (R, T, k)
    meta: Dict[str, Any]
    source: str
    name: str = ""

    @property
    def cfg(self) -> Dict[str, Any]:
        return self.meta["config"]


def load_cells(paths: Sequence[str]) -> List[Cell]:
    files = find_results(paths)
    if not files:
        raise ReportError("no results files given")
    cells = []
    for f in files:
        arrays, meta = load_job(f)
        if meta.get("experiment") != EXPERIMENT:
            raise ReportError(f"{f}: a {meta.get('experiment')!r} results file, not {EXPERIMENT}")
        for s, sigma in enumerate(meta["sigmas"]):
            cells.append(Cell(
                label=meta["label"], tag=meta.get("tag", ""), method=meta["method"],
                sigma=float(sigma), noise=meta["noise_labels"][s], seed=int(meta["seed"]),
                run_ids=np.asarray(meta["run_ids"]), a={k: v[s] for k, v in arrays.items()},
                meta=meta, source=f))
    for c in cells:
        tag = ",".join(t.split(".")[-1] for t in c.tag.split(",")) if c.tag else ""
        c.name = c.label + (f" [{tag}]" if tag else "")
    cells.sort(key=lambda c: (c.sigma, c.tag, METHOD_ORDER.index(c.label)
                              if c.label in METHOD_ORDER else len(METHOD_ORDER), c.label))
    return cells


def recovery(moves: np.ndarray, change_at: int, window: int) -> Dict[str, float]:
    """Movements before and after a change at target change_at, (R, T) -> numbers.

    pre / post: mean movements per target over the `window` targets before change_at and
    the `window` from it on; first: mean movements at the first target after the change.
    targets_to_recover: on the mean-over-runs curve, the number of targets after the change
    until the mean of the next `window` targets is <= RECOVERY * pre (NaN if never);
    run_recover_median / recovered_runs: the same rule per run (median over the runs that
    recover, and the fraction that do)."""
    m = np.asarray(moves, float)
    T = m.shape[1]
    k, w = int(change_at), int(window)
    if not (0 < k < T) or w < 1:
        raise ValueError(f"recovery: change_at={change_at!r} must lie in (0, {T}) and window >= 1")
    lo = max(0, k - w)

    def first_within(curve, pre):
        for i in range(0, T - k - w + 1):
            if curve[k + i:k + i + w].mean() <= RECOVERY * pre:
                return i
        return np.nan

    curve = m.mean(axis=0)
    pre = curve[lo:k].mean()
    per_run = np.array([first_within(m[r], m[r, lo:k].mean()) for r in range(m.shape[0])])
    ok = ~np.isnan(per_run)
    return {"pre": float(pre), "first": float(curve[k]),
            "post": float(curve[k:k + w].mean()),
            "targets_to_recover": first_within(curve, pre),
            "run_recover_median": float(np.median(per_run[ok])) if ok.any() else np.nan,
            "recovered_runs": float(ok.mean())}


def _window(c: Cell) -> int:
    return max(4, len(c.cfg["cluster_angles"]))


def tables(cells: Sequence[Cell], last_n: int = stats.LAST_N, n_boot: int = stats.N_BOOT) -> Dict[str, list]:
    """The report's tables as lists of row dicts: tp, precision, tests, and recalibration /
    singular where the jobs have a change / near-singular targets."""
    tp, prec, tests, recal, sing = [], [], [], [], []
    oracle_done = set()
    for c in cells:
        a = c.a
        T = a["moves"].shape[1]
        sl = stats.last_n_slice(T, last_n)
        s = stats.summarize(a["moves"], a["reached"], a["cluster"][0], a["n_rfs"], last_n=last_n,
                            n_boot=n_boot, max_moves=int(c.cfg["max_moves"]))
        row = {"noise": c.noise, "sigma": c.sigma, "method": c.name, "runs": s["runs"]}
        for k, v in enumerate(s["tp"]):
            row[f"Tp{k + 1}"] = float(v)
        row["total"] = float(np.sum(s["tp"]))
        tp.append(row)
        first = slice(0, sl.stop - sl.start)
        prec.append({
            "noise": c.noise, "sigma": c.sigma, "method": c.name, "runs": s["runs"],
            "moves_first": float(a["moves"][:, first].mean()), "moves_last": s["mean_last"],
            "ci_low": float(s["ci_last"][0]), "ci_high": float(s["ci_last"][1]),
            "probes_last": float(a["probes"][:, sl].mean()),
            "pos_err_mm_first": 1e3 * float(np.median(a["true_pos_error"][:, first])),
            "pos_err_mm_last": 1e3 * float(np.median(a["true_pos_error"][:, sl])),
            "ang_err_deg_last": float(np.rad2deg(np.median(a["true_ang_error"][:, sl]))),
            "reached": s["reached_all"], "reached_last": s["reached_last"],
            "cap_targets": s["cap_targets"], "rfs_final": s.get("rfs_final", np.nan),
            "overflow_runs": int(np.sum(a["n_overflow"] > 0)),
        })
        ok_key = (c.sigma, c.tag)
        if ok_key not in oracle_done:
            oracle_done.add(ok_key)
            prec.append({
                "noise": c.noise, "sigma": c.sigma, "method": "oracle (DLS, true J)" + (
                    f" [{c.name.split(' [', 1)[1]}" if " [" in c.name else ""), "runs": s["runs"],
                "moves_first": float(a["oracle_iters"][:, first].mean()),
                "moves_last": float(a["oracle_iters"][:, sl].mean()), "ci_low": np.nan,
                "ci_high": np.nan, "probes_last": 0.0,
                "pos_err_mm_first": 1e3 * float(np.median(a["oracle_pos_error"][:, first])),
                "pos_err_mm_last": 1e3 * float(np.median(a["oracle_pos_error"][:, sl])),
                "ang_err_deg_last": float(np.rad2deg(np.median(a["oracle_ang_error"][:, sl]))),
                "reached": float(a["oracle_reached"].mean()),
                "reached_last": float(a["oracle_reached"][:, sl].mean()), "cap_targets": np.nan,
                "rfs_final": np.nan, "overflow_runs": 0})
        k = int(c.cfg.get("change_at", -1))
        if k > 0:
            w = _window(c)
            r = recovery(a["moves"], k, w)
            ro = a["oracle_reached"].astype(float)
            recal.append({"noise": c.noise, "sigma": c.sigma, "method": c.name,
                          "change": f"{c.cfg['change']}={c.cfg['change_value']:g} at {k}",
                          "window": w, **r,
                          "reached_pre": float(a["reached"][:, max(0, k - w):k].mean()),
                          "reached_post": float(a["reached"][:, k:k + w].mean()),
                          "oracle_reached_pre": float(ro[:, max(0, k - w):k].mean()),
                          "oracle_reached_post": float(ro[:, k:].mean())})
        if c.cfg.get("singular"):
            q6 = a["q6_final"]
            sing.append({"noise": c.noise, "sigma": c.sigma, "method": c.name,
                         "runs": s["runs"], "success": s["reached_all"],
                         "success_last": s["reached_last"], "moves": s["mean_all"],
                         "moves_last": s["mean_last"],
                         "q6_final_median": float(np.median(q6)),
                         "oracle_success": float(a["oracle_reached"].mean()),
                         "oracle_iters": float(a["oracle_iters"].mean()),
                         "oracle_iters_median": float(np.median(a["oracle_iters"]))})
    # paired tests on the last targets: each learning method vs lm, integrated vs naive
    for x in cells:
        for y in cells:
            pair = (x.method, y.method)
            if (x.tag, x.seed) != (y.tag, y.seed) or not np.isclose(x.sigma, y.sigma) or x is y:
                continue
            if not (pair in (("lm", "naive"), ("lm", "integrated"), ("naive", "integrated"))):
                continue
            sl = stats.last_n_slice(x.a["moves"].shape[1], last_n)
            r = stats.compare(x.a["moves"][:, sl], y.a["moves"][:, sl], x.run_ids, y.run_ids,
                              n_boot=n_boot)
            tests.append({"noise": x.noise, "sigma": x.sigma, "a": x.name, "b": y.name,
                          "mean_a": float(x.a["moves"][:, sl].mean()),
                          "mean_b": float(y.a["moves"][:, sl].mean()), **r})
    out = {"tp": tp, "precision": prec, "tests": tests}
    if recal:
        out["recalibration"] = recal
    if sing:
        out["singular"] = sing
    return out


def verdicts(test_rows: Sequence[dict], alpha: float = ALPHA) -> List[str]:
    """One line per pair of methods, decided by the tests whose unit is the run
    (`jlearn.report.run_test`); Welch on the pooled targets shown beside."""
    lines = []
    for r in test_rows:
        v = run_test(r, alpha)
        what = ("no significant difference" if not v["significant"] else
                f"{r['b']} needs fewer movements" if v["lower"] else f"{r['b']} needs MORE movements")
        lines.append(f"- noise {r['noise']} ({r['sigma']:g}): {r['a']} {r['mean_a']:.2f} vs {r['b']} "
                     f"{r['mean_b']:.2f} movements per target (last targets): **{what}** "
                     f"({v['text']}; Welch on pooled targets p = {_p(r['welch_p'])}).")
    return lines or ["- (no pairs of methods to compare)"]


def _p(v) -> str:
    return "n/a" if v is None or np.isnan(v) else f"{v:.2g}"


# --------------------------------------------------------------------------- figures


def _figures(cells: Sequence[Cell], out_dir: str, last_n: int) -> List[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jlearn.report import plots

    made = []
    by_noise: Dict[str, List[Cell]] = {}
    for c in cells:
        by_noise.setdefault(f"{c.noise} ({c.sigma:g} m)", []).append(c)
    names = unique_names([f"moves_{cs[0].noise}" for cs in by_noise.values()])
    for (noise, cs), fname in zip(by_noise.items(), names):
        fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
        for c in cs:
            col = plots.color_of(c.name)
            mean, lo, hi = stats.mean_band(c.a["moves"])
            x = np.arange(1, mean.size + 1)
            axes[0].plot(x, mean, color=col, lw=1.0, label=c.name)
            axes[0].fill_between(x, lo, hi, color=col, alpha=0.15, lw=0)
            axes[1].plot(x, 1e3 * np.median(c.a["true_pos_error"], axis=0), color=col, lw=1.0)
            k = int(c.cfg.get("change_at", -1))
            if k > 0:
                for ax in axes:
                    ax.axvline(k + 0.5, color="k", ls="--", lw=0.8)
        o = cs[0].a
        axes[1].plot(np.arange(1, o["moves"].shape[1] + 1),
                     1e3 * np.median(o["oracle_pos_error"], axis=0), color="k", lw=0.8, ls=":",
                     label="oracle (DLS, true J)")
        axes[0].set_ylabel("Movements (mean, 95% CI)")
        axes[0].set_ylim(bottom=0)
        axes[1].set_ylabel("Final position error (mm, median)")
        axes[1].set_yscale("log")
        axes[1].set_xlabel("Evaluation point ID")
        cap = cs[0].cfg["max_moves"]
        axes[0].set_title(f"Pose reaching, noise {noise}, max_moves {cap}")
        for ax in axes:
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        path = os.path.join(out_dir, f"{fname}.png")
        made.append(plots.savefig(fig, path))
    made.append(plots.run_means({k: [(c.name, c.a["moves"]) for c in v] for k, v in by_noise.items()},
                                os.path.join(out_dir, "run_means.png"), last_n,
                                int(cells[0].cfg["max_moves"])))
    return made


# --------------------------------------------------------------------------- writing


def _write_all(cells: Sequence[Cell], out_dir: str, last_n: int, n_boot: int, plots: bool,
               command: str, sources: Sequence[str]) -> List[str]:
    tabs = tables(cells, last_n=last_n, n_boot=n_boot)
    for name, rows in tabs.items():
        write_csv(os.path.join(out_dir, f"{name}.csv"), rows)
        with open(os.path.join(out_dir, f"{name}.md"), "w") as f:
            f.write(to_markdown(rows))
    figs = _figures(cells, out_dir, last_n) if plots else []
    c0 = cells[0].cfg
    T = cells[0].a["moves"].shape[1]
    sl = stats.last_n_slice(T, last_n)
    md = [
        "# Pose reaching results (7-DoF arm, 6-DoF poses)",
        "",
        f"- Command: `{command}`",
        f"- Written {time.strftime('%Y-%m-%d %H:%M:%S')} from {len(sources)} job(s): "
        + ", ".join(f"`{s}`" for s in sources),
        f"- arm {c0['arm']}; {T} targets per run ({len(c0['cluster_angles'])} clusters); "
        f"max_moves {c0['max_moves']} (a target not reached counts max_moves movements); tol "
        f"{c0['tol']:g} m and {c0['tol_angle']:g} rad; rot_scale {c0['rot_scale']:g} m/rad; "
        f"precision {c0['precision']}; 'first' / 'last' = the first / last {sl.stop - sl.start} "
        "targets.",
        "",
        "## Movements per cluster (Tp: per cluster, sum over its targets of the mean over runs)",
        "",
        to_markdown(tabs["tp"]),
        "## Precision over time",
        "",
        "moves_first / moves_last: movements per target over the first / last targets (ci: "
        "bootstrap 95% over runs); probes_last: of which forward-difference probes; "
        "pos_err_mm_*, ang_err_deg_last: median noise-free error of the final configuration; "
        "reached: fraction within both tolerances (measured); cap_targets: fraction of the last "
        "targets at max_moves. The oracle row: DLS IK with the true Jacobian of the nominal arm, "
        "noise-free (its 'moves' are DLS iterations until within tolerance on its own model, "
        "never arm movements; it moves the arm once).",
        "",
        to_markdown(tabs["precision"]),
        "## Paired tests on the last targets",
        "",
        "diff = mean(a) - mean(b) (> 0: b needs fewer movements); paired t and Wilcoxon (both "
        "p < 0.01 for a significant difference) and the bootstrap CI on per-seed differences of "
        "per-run means (same initial set, targets and noise draws) decide; Welch on pooled "
        "counts is shown beside them (its unit is the target).",
        "",
        to_markdown(tabs["tests"]),
        "",
    ] + verdicts(tabs["tests"]) + [""]
    if "recalibration" in tabs:
        md += ["## Recalibration", "",
               f"pre / post: mean movements per target over the `window` targets before / from "
               f"the change; first: at the first target after it; targets_to_recover: targets "
               f"after the change until the next `window` targets average <= {RECOVERY} x pre "
               "(mean curve; run_recover_median: the same per run, over the recovered_runs "
               "fraction). oracle_reached_*: the nominal-model oracle within tolerance on the "
               "real arm before / after.", "",
               to_markdown(tabs["recalibration"]), ""]
    if "singular" in tabs:
        md += ["## Near-singular desired poses (joint 6 near 0: joints 5 and 7 near parallel)",
               "", "success: fraction of targets reached within max_moves; q6_final_median: "
               "median |joint 6| at the end of a target (rad).", "",
               to_markdown(tabs["singular"]), ""]
    return write_markdown(out_dir, md, figs)


def build(paths: Sequence[str], out_dir: str, last_n: int = stats.LAST_N, n_boot: int = stats.N_BOOT,
          plots: bool = True, command: Optional[str] = None) -> Dict[str, str]:
    """Write report.md, the tables (.csv, .md) and figures into out_dir (built in a
    temporary folder beside it and renamed into place; `jlearn.report.check_out`)."""
    check_numbers(last_n, n_boot)
    check_out(out_dir)
    cells = load_cells(paths)
    return write_atomically(out_dir, lambda tmp, srcs: _write_all(
        cells, tmp, last_n, n_boot, plots, command or "jlearn-report " + " ".join(paths), srcs),
        [c.source for c in cells])


if __name__ == "__main__":  # the same as jlearn-report
    from jlearn.report import main

    sys.exit(main())
