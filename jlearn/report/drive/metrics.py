"""Per-phase metrics of a driving run (drive-design.md, "Metrics and figures").

Plain NumPy over the frame records a phase returns: mode per frame
(operator.MANUAL / AUTONOMOUS / CORRECTION), whether the demonstration was
over (released), cross-track error, progress along the track in laps,
corners completed, and the teacher's, predicted and executed steering.
Across seeds, `claims` states each of the chapter's claims (section 4.2) as
the rate of seeds that meet a stated criterion, with a bootstrap CI over seeds.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np

from jlearn.report import stats
from jlearn.worlds.drive.operator import AUTONOMOUS, CORRECTION, MANUAL

PENALTY_S = 6.0  # PilotNet: each intervention costs 6 s of autonomy

COLUMNS = (
    ("phase", "phase"),
    ("seed", "seed"),
    ("demo_s", "demo s"),
    ("demo_corners", "demo corners"),
    ("demo_laps", "demo laps"),
    ("auto_s", "after release s"),
    ("laps", "laps after release"),
    ("interventions", "interventions"),
    ("interventions_per_lap", "interv./lap"),
    ("autonomy_pct", "autonomy %"),
    ("clean_laps", "laps w/o interv."),
    ("corr_pct", "% frames corrected"),
    ("ct_mean_lw", "mean |ct| (lw)"),
    ("ct_rms_lw", "RMS ct (lw)"),
    ("ct_max_lw", "max |ct| (lw)"),
    ("steer_rms", "steer err RMS"),
    ("n_rfs", "RFs at end"),
)


def count_interventions(mode, prev_mode=None) -> int:
    """Takeovers: frames in CORRECTION whose previous frame was AUTONOMOUS."""
    mode = np.asarray(mode)
    prev = np.concatenate([[MANUAL if prev_mode is None else prev_mode], mode[:-1]])
    return int(np.sum((mode == CORRECTION) & (prev == AUTONOMOUS)))


def autonomy_pct(interventions, elapsed_s, penalty_s=PENALTY_S) -> float:
    """NVIDIA PilotNet's autonomy: 100 (1 - interventions * 6 s / elapsed s)."""
    if elapsed_s <= 0:
        return float("nan")
    return 100.0 * (1.0 - interventions * penalty_s / elapsed_s)


def release_index(released) -> int:
    """First frame after the demonstration (len if never released)."""
    released = np.asarray(released, bool)
    idx = np.flatnonzero(released)
    return int(idx[0]) if idx.size else int(released.size)


def clean_laps(progress, mode, start=0) -> int:
    """Complete laps driven from frame `start` on with every frame autonomous.

    Lap k spans progress [p0 + k, p0 + k + 1) with p0 = progress[start];
    it counts when the car reached its end within the record.
    """
    progress = np.asarray(progress, float)[start:]
    mode = np.asarray(mode)[start:]
    if progress.size == 0:
        return 0
    rel = progress - progress[0]
    n_done = int(np.floor(rel.max() + 1e-9))
    count = 0
    for k in range(n_done):
        sel = (rel >= k) & (rel < k + 1)
        if sel.any() and np.all(mode[sel] == AUTONOMOUS):
            count += 1
    return count


def cross_track_stats(cross_track, lane_width, select=None):
    """Mean, RMS and max |cross-track| in lane widths over selected frames."""
    ct = np.abs(np.asarray(cross_track, float)) / lane_width
    if select is not None:
        ct = ct[np.asarray(select, bool)]
    if ct.size == 0:
        return float("nan"), float("nan"), float("nan")
    return float(ct.mean()), float(np.sqrt(np.mean(ct ** 2))), float(ct.max())


def steering_rms(u_pred, u_teacher, valid) -> float:
    """RMS of predicted - teacher steering on frames where LWPR predicts."""
    valid = np.asarray(valid, bool)
    if not valid.any():
        return float("nan")
    d = np.asarray(u_pred, float)[valid] - np.asarray(u_teacher, float)[valid]
    return float(np.sqrt(np.mean(d ** 2)))


def phase_metrics(rec: dict, *, dt: float, lane_width: float, name: str = "", seed: int = 0) -> dict:
    """One phase's row of the metric table from its frame records (one seed).

    rec keys: mode, released, cross_track, progress (laps), corners,
    u_teacher, u_pred, pred_valid, n_rfs.
    """
    mode = np.asarray(rec["mode"])
    T = mode.size
    r = release_index(rec["released"])
    progress = np.asarray(rec["progress"], float)
    corners = np.asarray(rec["corners"])
    auto_s = (T - r) * dt
    n_int = count_interventions(mode[r:], prev_mode=AUTONOMOUS if r > 0 else None)
    laps = float(progress[-1] - progress[r]) if r < T else 0.0
    after = np.arange(T) >= r
    ct_mean, ct_rms, ct_max = cross_track_stats(
        rec["cross_track"], lane_width, select=after & (mode == AUTONOMOUS))
    return {
        "phase": name,
        "seed": seed,
        "demo_s": r * dt,
        "demo_corners": int(corners[min(r, T - 1)]) if r > 0 else 0,
        "demo_laps": float(progress[min(r, T - 1)] - progress[0]) if r > 0 else 0.0,
        "auto_s": auto_s,
        "laps": laps,
        "interventions": n_int,
        "interventions_per_lap": n_int / laps if laps > 0 else float("nan"),
        "autonomy_pct": autonomy_pct(n_int, auto_s),
        "clean_laps": clean_laps(progress, mode, start=r) if r < T else 0,
        "corr_pct": 100.0 * float(np.mean(mode[r:] == CORRECTION)) if r < T else float("nan"),
        "ct_mean_lw": ct_mean,
        "ct_rms_lw": ct_rms,
        "ct_max_lw": ct_max,
        "steer_rms": steering_rms(rec["u_pred"], rec["u_teacher"], rec["pred_valid"]),
        "n_rfs": int(np.asarray(rec["n_rfs"])[-1]),
    }


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def to_markdown(rows) -> str:
    """Rows of phase_metrics as a Markdown table."""
    head = "| " + " | ".join(t for _, t in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    lines = [head, sep]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row.get(k)) for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def to_csv(rows) -> str:
    """Rows of phase_metrics as CSV (full precision)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=[k for k, _ in COLUMNS], extrasaction="ignore")
    w.writeheader()
    for row in rows:
        w.writerow(row)
    return buf.getvalue()


# --------------------------------------------------------------------------
# The chapter's claims as rates over seeds
# --------------------------------------------------------------------------

CW_DEMO_LAPS = 1.5  # "1.5 laps of demonstration is sufficient"
CCW_DEMO_LAPS = 1.0  # "three quarters of one lap": about 0.75, at most one lap

# (key, the chapter's sentence (section 4.2.1-4.2.2), the criterion a seed meets)
CLAIMS = (
    ("cw", "For the indoor track, 1.5 laps of demonstration is sufficient for autonomous "
           "operation.",
     f"cw: released after <= {CW_DEMO_LAPS:g} laps of demonstration, then >= 1 lap "
     "without intervention"),
    ("ccw", "After turning the robot around, additional demonstration during three "
            "quarters of one lap is enough for successful autonomous driving counter "
            "clockwise around the track.",
     f"ccw: released after <= {CCW_DEMO_LAPS:g} lap of demonstration, then >= 1 lap "
     "without intervention"),
    ("markers", "Road side markers are changed and the robot generalizes, that is it "
                "successfully continues to navigate the track without additional training.",
     "markers (learning off): no intervention"),
    ("road", "When changing the road itself, the robot is still able to follow the track",
     "road (learning off): no intervention"),
    ("road_cut", "... with a tendency to cut the upper left corner compared to the "
                 "autonomous trajectories from the unaltered track.",
     "max abs cross-track on the changed road > on the unaltered track (recheck_cw, else "
     "cw after release), same seed"),
)


def _by_seed(rows, phase):
    return {r["seed"]: r for r in rows if r["phase"] == phase}


def claim_outcomes(rows) -> dict:
    """{claim key: (seeds, outcome 0/1 per seed, measured value per seed, what the
    value is)} for the claims whose phases the rows hold (phase names of
    scenario.CHAPTER_PHASES)."""
    out = {}
    for key, limit in (("cw", CW_DEMO_LAPS), ("ccw", CCW_DEMO_LAPS)):
        ph = _by_seed(rows, key)
        if ph:
            s = sorted(ph)
            ok = [ph[i]["auto_s"] > 0 and ph[i]["demo_laps"] <= limit + 1e-9
                  and ph[i]["clean_laps"] >= 1 for i in s]
            out[key] = (s, np.asarray(ok, float),
                        np.asarray([ph[i]["demo_laps"] if ph[i]["auto_s"] > 0 else np.nan
                                    for i in s], float), "demo laps (released seeds)")
    for key in ("markers", "road"):
        ph = _by_seed(rows, key)
        if ph:
            s = sorted(ph)
            out[key] = (s, np.asarray([ph[i]["interventions"] == 0 for i in s], float),
                        np.asarray([ph[i]["interventions_per_lap"] for i in s], float),
                        "interventions per lap")
    road = _by_seed(rows, "road")
    ref = _by_seed(rows, "recheck_cw") or _by_seed(rows, "cw")
    s = sorted(set(road) & set(ref))
    if s:
        d = np.asarray([road[i]["ct_max_lw"] - ref[i]["ct_max_lw"] for i in s], float)
        out["road_cut"] = (s, (d > 0).astype(float), d,
                           "max abs ct, changed - unaltered (lane widths)")
    return out


def _mean_ci(x, n_boot, level):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")
    lo, hi = stats.bootstrap_ci(x, n_boot=n_boot, level=level)
    return float(x.mean()), float(lo), float(hi)


def claims(rows, n_boot: int = stats.N_BOOT, level: float = 0.95) -> list:
    """One dict per claim the rows can test: key, sentence, criterion, n (seeds),
    rate (fraction of seeds meeting the criterion) with its percentile
    bootstrap CI over seeds (rate_lo, rate_hi; NaN for one seed), and the
    measured value behind it: value (what), value_mean, value_lo, value_hi."""
    got = claim_outcomes(rows)
    out = []
    for key, sentence, criterion in CLAIMS:
        if key not in got:
            continue
        seeds, ok, val, what = got[key]
        rate, lo, hi = _mean_ci(ok, n_boot, level)
        vm, vlo, vhi = _mean_ci(val, n_boot, level)
        out.append(dict(key=key, sentence=sentence, criterion=criterion, n=len(seeds),
                        rate=rate, rate_lo=lo, rate_hi=hi, value=what, value_mean=vm,
                        value_lo=vlo, value_hi=vhi))
    return out


def claims_markdown(claim_rows, level: float = 0.95) -> str:
    """The claims as a Markdown table beside the chapter's sentences."""
    pct = f"{100 * level:g}%"
    lines = [f"| the chapter (section 4.2) | criterion per seed | seeds | rate | {pct} CI "
             f"| measured: mean [{pct} CI] |", "|---|---|---:|---:|---|---|"]
    for c in claim_rows:
        ci = "-" if math.isnan(c["rate_lo"]) else f"[{c['rate_lo']:.2f}, {c['rate_hi']:.2f}]"
        if math.isnan(c["value_mean"]):
            v = f"{c['value']}: -"
        elif math.isnan(c["value_lo"]):
            v = f"{c['value']}: {c['value_mean']:.3g}"
        else:
            v = f"{c['value']}: {c['value_mean']:.3g} [{c['value_lo']:.3g}, {c['value_hi']:.3g}]"
        lines.append(f"| \"{c['sentence']}\" | {c['criterion']} | {c['n']} | {c['rate']:.2f} "
                     f"| {ci} | {v} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------
# Which world features go with failure (world="random")
# --------------------------------------------------------------------------

# numeric features of a drawn world (scenario.make_drawn_worlds' facts) the fit takes
FACTORS = ("corners", "tiles", "lane_width", "teacher_noise_std", "gain", "gamma", "offset",
           "d_height", "d_pitch_deg")
# the looks and markers, stratified
CATEGORIES = ("ground", "road", "markers")


def logistic_fit(X, y, ridge: float = 1e-2, iters: int = 50):
    """Logistic regression of y (0/1) on the columns of X plus an intercept, by Newton's
    method (IRLS) on the log-likelihood with a small ridge penalty ridge |b|^2 / 2 on the
    slopes (it keeps a separable sample finite). Returns (coef (1 + p,), standard errors
    from the inverse of the penalised Hessian, the intercept first)."""
    X = np.asarray(X, float)
    y = np.asarray(y, float)
    A = np.column_stack([np.ones(len(y)), X])
    pen = np.full(A.shape[1], ridge)
    pen[0] = 0.0
    b = np.zeros(A.shape[1])
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-A @ b))
        g = A.T @ (y - p) - pen * b
        H = (A * (p * (1 - p))[:, None]).T @ A + np.diag(pen)
        step = np.linalg.solve(H, g)
        b = b + step
        if np.max(np.abs(step)) < 1e-10:
            break
    p = 1.0 / (1.0 + np.exp(-A @ b))
    H = (A * (p * (1 - p))[:, None]).T @ A + np.diag(pen)
    return b, np.sqrt(np.diag(np.linalg.inv(H)))


def _wilson(k: int, n: int, z: float = 1.96):
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def failure_factors(rows, facts, claim: str = "cw") -> dict:
    """How the world features of `facts` (one dict per seed, world="random"; features not
    in every seed's facts are left out) go with a seed failing `claim`
    (`claim_outcomes`): 'n', 'failures'; 'strata': rows (feature,
    value or bin, seeds, failures, rate, Wilson 95% CI) by corner count, by lane width and
    teacher noise in thirds of the seeds, and by each CATEGORIES look; 'fit': rows
    (feature, coef, se, z) of `logistic_fit` of failure on the FACTORS and an indicator
    of each level of the CATEGORIES but the commonest, each standardised (coef: change in
    log-odds per standard deviation)."""
    seeds, ok, _, _ = claim_outcomes(rows)[claim]
    fail = {s: 1 - int(o) for s, o in zip(seeds, ok)}
    fx = {int(d["seed"]): d for d in facts if int(d["seed"]) in fail}
    ids = sorted(fx)
    y = np.asarray([fail[s] for s in ids], float)
    strata = []

    def add(feature, label, sel):
        sel = np.asarray(sel, bool)
        n, k = int(sel.sum()), int(y[sel].sum())
        lo, hi = _wilson(k, n)
        strata.append(dict(feature=feature, value=label, seeds=n, failures=k,
                           rate=k / n if n else float("nan"), lo=lo, hi=hi))

    def has(name):
        return all(name in fx[s] for s in ids)

    if has("corners"):
        corners = np.asarray([fx[s]["corners"] for s in ids])
        for c in sorted(set(corners.tolist())):
            add("corners", str(c), corners == c)
    for name in ("lane_width", "teacher_noise_std"):
        if not has(name):
            continue
        v = np.asarray([float(fx[s][name]) for s in ids])
        edges = np.quantile(v, [1 / 3, 2 / 3])
        bins = np.digitize(v, edges)
        for b in range(3):
            if np.any(bins == b):
                add(name, f"{v[bins == b].min():.3g}-{v[bins == b].max():.3g}", bins == b)
    for name in (c for c in CATEGORIES if has(c)):
        v = np.asarray([str(fx[s][name]) for s in ids])
        for c in sorted(set(v.tolist())):
            add(name, c, v == c)
    feats = [f for f in FACTORS if has(f)]
    cols = [[float(fx[s][f]) for s in ids] for f in feats]
    for name in (c for c in CATEGORIES if has(c)):  # indicators, the commonest level left out
        v = [str(fx[s][name]) for s in ids]
        levels = sorted(set(v), key=lambda c: (-v.count(c), c))
        for c in levels[1:]:
            feats.append(f"{name}={c}")
            cols.append([float(x == c) for x in v])
    X = np.asarray(cols, float).T.reshape(len(ids), -1)
    sd = X.std(axis=0)
    keep = sd > 0
    Z = (X[:, keep] - X[:, keep].mean(axis=0)) / sd[keep]
    fit = []
    if Z.shape[1] and len(ids) > Z.shape[1] + 1 and 0 < y.sum() < len(y):
        b, se = logistic_fit(Z, y)
        names = ["intercept"] + [f for f, k in zip(feats, keep) if k]
        fit = [dict(feature=n, coef=float(c), se=float(e), z=float(c / e))
               for n, c, e in zip(names, b, se)]
    return dict(claim=claim, n=len(ids), failures=int(y.sum()), strata=strata, fit=fit)


def factors_markdown(f: dict) -> str:
    """`failure_factors` as Markdown: the stratified rates, then the logistic fit."""
    lines = [f"Failing the `{f['claim']}` claim: {f['failures']} of {f['n']} seeds.", "",
             "| feature | value | seeds | failures | failure rate | 95% CI (Wilson) |",
             "|---|---|---:|---:|---:|---|"]
    for r in f["strata"]:
        lines.append(f"| {r['feature']} | {r['value']} | {r['seeds']} | {r['failures']} | "
                     f"{r['rate']:.2f} | [{r['lo']:.2f}, {r['hi']:.2f}] |")
    if f["fit"]:
        lines += ["", "Logistic fit of failure on the standardised features (coef: log-odds "
                  "per standard deviation; `name=level`: an indicator against the commonest "
                  "level; ridge 0.01 on the slopes):", "",
                  "| feature | coef | se | z |", "|---|---:|---:|---:|"]
        for r in f["fit"]:
            lines.append(f"| {r['feature']} | {r['coef']:.2f} | {r['se']:.2f} | "
                         f"{r['z']:.2f} |")
    return "\n".join(lines) + "\n"
