"""jlearn.report.stats against hand computations and scipy.stats on the same data."""

import math

import numpy as np
import pytest
from scipy import stats as st

from jlearn.report import stats


def test_last_n_slice():
    assert stats.last_n_slice(200, 100) == slice(100, 200)
    assert stats.last_n_slice(400, 100) == slice(300, 400)
    assert stats.last_n_slice(6, 100) == slice(3, 6)  # short runs: the second half
    assert stats.last_n_slice(7, 100) == slice(3, 7)
    assert stats.last_n_slice(200, 10) == slice(190, 200)


def test_cluster_totals_is_sum_over_cluster_of_mean_over_runs():
    rng = np.random.default_rng(0)
    moves = rng.integers(1, 30, size=(5, 12))
    cluster = np.tile(np.arange(3), 4)  # interleaved visiting order
    want = [sum(np.mean([moves[r, t] for r in range(5)]) for t in range(12) if cluster[t] == c)
            for c in range(3)]
    np.testing.assert_allclose(stats.cluster_totals(moves, cluster), want, rtol=1e-12)
    np.testing.assert_allclose(stats.per_target_mean(moves), moves.mean(0))
    # a cluster that never occurs still has its (zero) entry
    assert stats.cluster_totals(moves, cluster, n_clusters=4).shape == (4,)


def test_quartiles_closed_form():
    np.testing.assert_allclose(stats.quartiles(np.arange(1, 10)), [1, 3, 5, 7, 9])
    np.testing.assert_allclose(stats.quartiles([[1, 2], [3, 4]]), [1, 1.75, 2.5, 3.25, 4])


def test_bootstrap_ci_matches_scipy_and_normal_theory():
    rng = np.random.default_rng(1)
    x = rng.normal(5.0, 2.0, size=400)
    lo, hi = stats.bootstrap_ci(x, n_boot=2000, seed=3)
    ref = st.bootstrap((x,), np.mean, n_resamples=2000, confidence_level=0.95,
                       method="percentile", random_state=np.random.default_rng(3))
    assert lo == pytest.approx(ref.confidence_interval.low, rel=1e-12)
    assert hi == pytest.approx(ref.confidence_interval.high, rel=1e-12)
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)  # normal-theory half width
    assert lo < x.mean() < hi
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.15)
    assert np.all(np.isnan(stats.bootstrap_ci([1.0])))
    np.testing.assert_allclose(stats.bootstrap_ci([2.0, 2.0, 2.0]), [2.0, 2.0])


def test_welch_against_formula_and_scipy():
    rng = np.random.default_rng(2)
    a = rng.poisson(6.0, size=(10, 100)).astype(float)
    b = rng.poisson(5.0, size=(10, 100)).astype(float)
    r = stats.compare(a, b)
    x, y = a.ravel(), b.ravel()
    vx, vy = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    t = (x.mean() - y.mean()) / math.sqrt(vx + vy)
    dof = (vx + vy) ** 2 / (vx ** 2 / (x.size - 1) + vy ** 2 / (y.size - 1))
    assert r["welch_t"] == pytest.approx(t, rel=1e-10)
    assert r["welch_p"] == pytest.approx(2 * st.t.sf(abs(t), dof), rel=1e-8)
    ref = st.ttest_ind(x, y, equal_var=False)
    assert r["welch_p"] == pytest.approx(ref.pvalue, rel=1e-12)
    d = (x.mean() - y.mean()) / math.sqrt((x.var(ddof=1) + y.var(ddof=1)) / 2)
    assert r["welch_d"] == pytest.approx(d, rel=1e-12)
    assert r["diff"] == pytest.approx(x.mean() - y.mean())
    assert r["welch_p"] < 0.01 and r["diff"] > 0


def test_paired_tests_pair_runs_by_id():
    rng = np.random.default_rng(3)
    base = rng.poisson(5.0, size=(6, 20)).astype(float)
    ids_b = np.array([0, 1, 2, 3, 4, 5])
    shift = np.array([0.5, 1.0, 0.2, 0.9, 0.4, 1.3])
    # a holds runs 5, 3, 1, 0 in that order, each run's counts shifted by its own amount
    ids_a = np.array([5, 3, 1, 0])
    a = base[ids_a] + shift[ids_a, None]
    r = stats.compare(a, base, ids_a, ids_b)
    assert r["n_pairs"] == 4
    d = shift[np.sort(ids_a)]  # per-seed differences of the per-run means
    t = d.mean() / (d.std(ddof=1) / math.sqrt(d.size))
    assert r["paired_t"] == pytest.approx(t, rel=1e-9)
    assert r["paired_p"] == pytest.approx(2 * st.t.sf(abs(t), d.size - 1), rel=1e-8)
    assert r["paired_dz"] == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-9)
    w = st.wilcoxon(d)
    assert r["wilcoxon_p"] == pytest.approx(w.pvalue) and r["wilcoxon_w"] == w.statistic
    assert r["wilcoxon_r"] == pytest.approx(1.0)  # every difference positive
    # no shared run ids: no paired test
    r = stats.compare(a, base, [10, 11, 12, 13], ids_b)
    assert r["n_pairs"] == 0 and np.isnan(r["paired_p"]) and np.isnan(r["wilcoxon_p"])


def test_rank_biserial_closed_form():
    # |d| ranks 1..4, W+ = 1 + 2 + 4 = 7, W- = 3: r = (7 - 3) / 10
    assert stats.rank_biserial([1.0, 2.0, -3.0, 4.0, 0.0]) == pytest.approx(0.4)
    assert np.isnan(stats.rank_biserial([0.0, 0.0]))


def test_identical_cells_give_nan_tests_not_errors():
    a = np.full((3, 10), 2.0)
    r = stats.compare(a, a.copy())
    assert r["diff"] == 0 and np.isnan(r["welch_p"]) and np.isnan(r["paired_p"])
    assert np.isnan(r["wilcoxon_p"])


def test_summarize():
    moves = np.array([[10, 20, 3, 4], [12, 22, 1, 2]])
    reached = np.array([[True, False, True, True], [True, True, True, True]])
    cluster = np.array([0, 1, 0, 1])
    n_rfs = np.array([[3, 4, 5, 6], [3, 5, 7, 9]])
    s = stats.summarize(moves, reached, cluster, n_rfs, last_n=100, n_boot=200)
    assert s["last_n"] == 2 and s["runs"] == 2 and s["targets"] == 4
    np.testing.assert_allclose(s["tp"], [11 + 2, 21 + 3])
    assert s["mean_last"] == pytest.approx(2.5)
    assert s["reached_all"] == pytest.approx(7 / 8) and s["reached_last"] == 1.0
    assert s["rfs_final"] == pytest.approx(7.5)
    want = np.percentile([3, 4, 1, 2], [0, 25, 50, 75, 100])
    np.testing.assert_allclose(s["quartiles_last"], want)
    assert s["ci_last"][0] <= 2.5 <= s["ci_last"][1]


def test_mean_band_is_the_t_interval_over_runs():
    rng = np.random.default_rng(3)
    moves = rng.poisson(5.0, size=(7, 12)).astype(float)
    mean, lo, hi = stats.mean_band(moves)
    for t in range(12):
        ref = st.t.interval(0.95, 6, loc=moves[:, t].mean(), scale=st.sem(moves[:, t]))
        assert (lo[t], hi[t]) == pytest.approx(ref, rel=1e-12)
    np.testing.assert_allclose(mean, moves.mean(0))
    one = stats.mean_band(moves[:1])
    np.testing.assert_array_equal(one[1], moves[0])


def test_run_means_and_cap_fractions_hand_computed():
    moves = np.array([[1, 5, 10, 10], [2, 2, 3, 10], [4, 4, 4, 4]])
    reached = np.array([[1, 1, 0, 1], [1, 1, 1, 0], [1, 1, 1, 1]], bool)
    np.testing.assert_allclose(stats.run_means(moves, last_n=2), [10.0, 6.5, 4.0])
    # last 2 targets: (10 not reached), (10 reached), (3), (10 not reached), (4), (4)
    frac_t, frac_r = stats.at_cap(moves, reached, max_moves=10, last_n=2)
    assert frac_t == pytest.approx(2 / 6) and frac_r == pytest.approx(2 / 3)
    s = stats.summarize(moves, reached, np.array([0, 1, 0, 1]), last_n=2, n_boot=100,
                        max_moves=10)
    assert s["cap_targets"] == pytest.approx(2 / 6)
    np.testing.assert_allclose(s["run_quartiles"], np.percentile([10.0, 6.5, 4.0],
                                                                 [0, 25, 50, 75, 100]))


def test_paired_bootstrap_ci_of_the_differences():
    rng = np.random.default_rng(5)
    a = rng.poisson(6.0, size=(9, 20)).astype(float)
    b = rng.poisson(4.0, size=(9, 20)).astype(float)
    r = stats.compare(a, b, n_boot=400)
    d = a.mean(1) - b.mean(1)
    ref = st.bootstrap((d,), np.mean, n_resamples=400, confidence_level=0.95,
                       method="percentile", random_state=np.random.default_rng(0))
    assert r["paired_ci_low"] == pytest.approx(ref.confidence_interval.low, rel=1e-12)
    assert r["paired_ci_high"] == pytest.approx(ref.confidence_interval.high, rel=1e-12)
    assert r["paired_ci_low"] < d.mean() < r["paired_ci_high"]


def test_bad_n_boot_is_a_clear_error():
    m = np.ones((3, 4))
    with pytest.raises(ValueError, match="n_boot must be >= 1, got 0"):
        stats.summarize(m, m > 0, np.zeros(4, int), n_boot=0)
    with pytest.raises(ValueError, match="n_boot must be >= 1, got -2"):
        stats.compare(m, m, n_boot=-2)


def test_bootstrap_in_batches_equals_one_draw(monkeypatch):
    """Many resamples are drawn in batches (bounded memory) with the same numbers."""
    x = np.random.default_rng(3).normal(size=37)
    whole = stats.bootstrap_ci(x, n_boot=5000, seed=2)
    monkeypatch.setattr(stats, "BOOT_BATCH", 37 * 64)
    np.testing.assert_array_equal(stats.bootstrap_ci(x, n_boot=5000, seed=2), whole)
