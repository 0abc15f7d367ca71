"""Statistics of reaching runs (the chapter's section 4.1 numbers), on host NumPy arrays.

One *cell* is one (method, noise level): `moves` of shape (R, T), R runs x T targets in
visiting order. What the chapter reports and how it is computed here:

- Tp totals ("Tp1 (130)", Figs. 3-5): per cluster, the sum over the cluster's targets of the
  mean over runs of the movements.
- The last 100 targets (Fig. 2 and the t-tests): mean with a bootstrap 95% CI that resamples
  runs (the independent unit; targets of one run are not independent), and quartiles of the
  pooled per-(run, target) counts.
- Per-run means of the last targets (median, quartiles): a minority of collapsed runs sets
  the means, so the spread over runs is shown beside them; the fraction of targets at the
  movement cap and of runs with any target there.
- naive vs integrated: Welch's t-test on the pooled last-100 counts (the chapter's test,
  whose unit is the target: the targets of one run are not independent, so its p-values
  are too small); paired t-test, Wilcoxon signed-rank and a bootstrap CI of the mean of the
  per-seed differences of the per-run means (runs of one seed share initial set, targets
  and noise draws across methods), and Welch's t-test on the per-run means (the unit the
  run, for cells whose runs are not paired).
"""

from typing import Dict, Optional, Sequence

import numpy as np
from scipy import stats as st

LAST_N = 100  # the chapter's "last 100 evaluation points"
N_BOOT = 10000  # bootstrap resamples of every CI
# The most resamples a CI takes: beyond, the Monte-Carlo error of a 95 % bound is below 1e-3
# of the CI's width while the time grows without bound (2^32 resamples ran for hours).
MAX_BOOT = 10**7
BOOT_BATCH = 1 << 24  # resampled values held at once by a bootstrap


def last_n_slice(n_targets: int, last_n: int = LAST_N) -> slice:
    """The chapter's "last 100 evaluation points"; for short runs, at most the second half."""
    n = max(1, min(int(last_n), n_targets - n_targets // 2))
    return slice(n_targets - n, n_targets)


def per_target_mean(moves: np.ndarray) -> np.ndarray:
    """Mean over runs of each target's movements, (R, T) -> (T,) (the curves of Figs. 3-5)."""
    return np.asarray(moves, dtype=float).mean(axis=0)


def cluster_totals(moves: np.ndarray, cluster: np.ndarray,
                   n_clusters: Optional[int] = None) -> np.ndarray:
    """Tp totals: per cluster c, sum over its targets t of mean_r moves[r, t]. -> (C,)."""
    cluster = np.asarray(cluster).reshape(-1)
    c = int(cluster.max()) + 1 if n_clusters is None else int(n_clusters)
    return np.bincount(cluster, weights=per_target_mean(moves), minlength=c)[:c]


def quartiles(x: np.ndarray) -> np.ndarray:
    """(min, Q1, median, Q3, max) of all values of x (linear interpolation)."""
    return np.percentile(np.asarray(x, dtype=float).reshape(-1), [0, 25, 50, 75, 100])


def check_n_boot(n_boot) -> None:
    """ValueError unless n_boot is a number of resamples in [1, MAX_BOOT]."""
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot!r}")
    if int(n_boot) > MAX_BOOT:
        raise ValueError(f"n_boot must be at most {MAX_BOOT} (MAX_BOOT), got {n_boot!r}")


def bootstrap_ci(x: np.ndarray, n_boot: int = N_BOOT, level: float = 0.95,
                 seed: int = 0) -> np.ndarray:
    """Percentile bootstrap CI of the mean of the 1-D sample x (scipy.stats.bootstrap); the
    resamples are drawn in batches of at most BOOT_BATCH values, so that memory does not grow
    with n_boot."""
    check_n_boot(n_boot)
    x = np.asarray(x, dtype=float).reshape(-1)
    if x.size < 2 or np.all(x == x[0]):
        m = x.mean() if x.size else np.nan
        return np.array([m, m]) if x.size >= 2 else np.array([np.nan, np.nan])
    batch = None if int(n_boot) * x.size <= BOOT_BATCH else max(1, BOOT_BATCH // x.size)
    res = st.bootstrap((x,), np.mean, n_resamples=n_boot, confidence_level=level,
                       method="percentile", random_state=np.random.default_rng(seed),
                       batch=batch)
    return np.array([res.confidence_interval.low, res.confidence_interval.high])


def mean_band(moves: np.ndarray, level: float = 0.95):
    """(mean, low, high) over runs of each target, (R, T) -> 3 x (T,): Student-t CI of the
    mean over runs (the band around the curves of Figs. 3-5; equal to the mean for R = 1)."""
    m = np.asarray(moves, dtype=float)
    mean = m.mean(axis=0)
    r = m.shape[0]
    if r < 2:
        return mean, mean.copy(), mean.copy()
    half = st.t.ppf(0.5 + level / 2, r - 1) * m.std(axis=0, ddof=1) / np.sqrt(r)
    return mean, mean - half, mean + half


def run_means(moves: np.ndarray, last_n: int = LAST_N) -> np.ndarray:
    """Mean movements per target of each run over its last targets, (R, T) -> (R,)."""
    m = np.asarray(moves, dtype=float)
    return m[:, last_n_slice(m.shape[1], last_n)].mean(axis=1)


def at_cap(moves: np.ndarray, reached: np.ndarray, max_moves: int, last_n: int = LAST_N):
    """(fraction of last targets at the cap, fraction of runs with any last target there).

    A target is at the cap when it used max_moves movements without being reached."""
    m = np.asarray(moves)
    sl = last_n_slice(m.shape[1], last_n)
    cap = (m[:, sl] >= int(max_moves)) & ~np.asarray(reached, bool)[:, sl]
    return float(cap.mean()), float(cap.any(axis=1).mean())


def summarize(moves: np.ndarray, reached: np.ndarray, cluster: np.ndarray,
              n_rfs: Optional[np.ndarray] = None, last_n: int = LAST_N, n_boot: int = N_BOOT,
              seed: int = 0, max_moves: Optional[int] = None) -> Dict[str, object]:
    """Every per-cell number of the report. moves, reached, n_rfs: (R, T); cluster: (T,)."""
    check_n_boot(n_boot)
    moves = np.asarray(moves, dtype=float)
    reached = np.asarray(reached, dtype=bool)
    r, t = moves.shape
    sl = last_n_slice(t, last_n)
    last = moves[:, sl]
    run_means = last.mean(axis=1)
    out = {
        "runs": r, "targets": t, "last_n": sl.stop - sl.start,
        "tp": cluster_totals(moves, cluster),
        "mean_all": float(moves.mean()),
        "mean_last": float(last.mean()),
        "ci_last": bootstrap_ci(run_means, n_boot=n_boot, seed=seed),
        "sd_last": float(last.std(ddof=1)) if last.size > 1 else np.nan,
        "quartiles_last": quartiles(last),
        "reached_all": float(reached.mean()),
        "reached_last": float(reached[:, sl].mean()),
        "run_quartiles": quartiles(run_means),
    }
    if max_moves is not None:
        out["cap_targets"], out["cap_runs"] = at_cap(moves, reached, max_moves, last_n)
    if n_rfs is not None:
        out["rfs_final"] = float(np.asarray(n_rfs, dtype=float)[:, -1].mean())
    return out


def cohen_d(a: np.ndarray, b: np.ndarray) -> float:
    """(mean a - mean b) / sqrt((var a + var b) / 2): the effect size beside Welch's t."""
    a, b = np.asarray(a, float).reshape(-1), np.asarray(b, float).reshape(-1)
    s = np.sqrt((a.var(ddof=1) + b.var(ddof=1)) / 2.0)
    return float((a.mean() - b.mean()) / s) if s > 0 else np.nan


def rank_biserial(d: np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation (W+ - W-) / (W+ + W-), zeros dropped."""
    d = np.asarray(d, float).reshape(-1)
    d = d[d != 0]
    if d.size == 0:
        return np.nan
    ranks = st.rankdata(np.abs(d))
    wp, wm = ranks[d > 0].sum(), ranks[d < 0].sum()
    return float((wp - wm) / (wp + wm))


def compare(a_last: np.ndarray, b_last: np.ndarray, a_ids: Optional[Sequence[int]] = None,
            b_ids: Optional[Sequence[int]] = None, n_boot: int = N_BOOT,
            seed: int = 0) -> Dict[str, float]:
    """Tests of "a needs more movements than b" on their last-n targets, (Ra, n) and (Rb, n).

    diff = mean(a) - mean(b). Welch: pooled per-(run, target) counts. runs_welch: Welch on
    the per-run means. Paired: the per-run means of the runs both cells share (by run id;
    all runs in order when ids are None); paired_ci_*: percentile bootstrap 95% CI of the
    mean per-seed difference.
    """
    check_n_boot(n_boot)
    a_last, b_last = np.asarray(a_last, float), np.asarray(b_last, float)
    out = {"diff": float(a_last.mean() - b_last.mean())}
    if a_last.size > 1 and b_last.size > 1 and (a_last.std() > 0 or b_last.std() > 0):
        w = st.ttest_ind(a_last.reshape(-1), b_last.reshape(-1), equal_var=False)
        out.update(welch_t=float(w.statistic), welch_p=float(w.pvalue),
                   welch_d=cohen_d(a_last, b_last))
    else:
        out.update(welch_t=np.nan, welch_p=np.nan, welch_d=np.nan)
    ma, mb = a_last.mean(axis=1), b_last.mean(axis=1)
    out.update(runs_welch_t=np.nan, runs_welch_p=np.nan)
    if ma.size > 1 and mb.size > 1 and (ma.std() > 0 or mb.std() > 0):
        w = st.ttest_ind(ma, mb, equal_var=False)
        out.update(runs_welch_t=float(w.statistic), runs_welch_p=float(w.pvalue))
    if a_ids is None or b_ids is None:
        n = min(len(a_last), len(b_last))
        ia, ib = np.arange(n), np.arange(n)
    else:
        common, ia, ib = np.intersect1d(np.asarray(a_ids), np.asarray(b_ids),
                                        return_indices=True)
    d = a_last[ia].mean(axis=1) - b_last[ib].mean(axis=1)
    out["n_pairs"] = int(d.size)
    ci = bootstrap_ci(d, n_boot=n_boot, seed=seed) if d.size else np.array([np.nan, np.nan])
    out["paired_ci_low"], out["paired_ci_high"] = float(ci[0]), float(ci[1])
    out.update(paired_t=np.nan, paired_p=np.nan, paired_dz=np.nan, wilcoxon_w=np.nan,
               wilcoxon_p=np.nan, wilcoxon_r=np.nan)
    if d.size >= 2 and d.std(ddof=1) > 0:
        p = st.ttest_rel(a_last[ia].mean(axis=1), b_last[ib].mean(axis=1))
        out.update(paired_t=float(p.statistic), paired_p=float(p.pvalue),
                   paired_dz=float(d.mean() / d.std(ddof=1)))
    if d.size >= 2 and np.any(d != 0):
        w = st.wilcoxon(d)
        out.update(wilcoxon_w=float(w.statistic), wilcoxon_p=float(w.pvalue),
                   wilcoxon_r=rank_biserial(d))
    return out
