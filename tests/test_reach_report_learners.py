"""jlearn-report on a reaching sweep with two learners (synthetic results): the learner
column beside the method, naive vs integrated within each learner, and LWPR vs the MLP per
method on the same keys, its paired statistics recomputed with scipy."""

import os
import zlib

import numpy as np
import pytest
from scipy import stats as st

from jlearn import report, results

SIGMAS = [0.005, 0.06]
LABELS = ["low", "high"]
R, C, P = 8, 4, 10
T = C * P
RATES = {("naive", "lwpr"): 4.0, ("integrated", "lwpr"): 3.0, ("naive", "mlp"): 6.0,
         ("integrated", "mlp"): 5.0}


def _job(root, method, learner, seed=0):
    rng = np.random.default_rng([zlib.crc32(f"{method}/{learner}".encode()), seed])
    moves = np.minimum(rng.poisson(RATES[method, learner], size=(len(SIGMAS), R, T)) + 1, 30)
    reached = moves < 30
    error = np.where(reached, 0.15 * rng.random(moves.shape), 0.2 + rng.random(moves.shape))
    arrays = {
        "moves": moves.astype(np.int32), "error": error, "true_error": error,
        "reached": reached, "n_updates": np.cumsum(moves, -1).astype(np.int32),
        "n_rfs": np.minimum(np.cumsum(moves, -1), 100).astype(np.int32),
        "targets": np.zeros(moves.shape + (2,)),
        "cluster": np.broadcast_to(np.tile(np.arange(C), P), moves.shape).astype(np.int32),
        "n_overflow": np.zeros((len(SIGMAS), R), np.int32),
    }
    tag = f"learner={learner}"
    meta = {"experiment": "reach", "sweep_name": "learners", "label": method, "tag": tag,
            "method": method, "jacobian": "hybrid", "sigmas": SIGMAS, "noise_labels": LABELS,
            "run_ids": list(range(R)), "seed": seed, "max_moves": 30, "tol": 0.15,
            "n_targets": T, "precision": "float64", "wrap": "all", "max_rfs": 128,
            "config": {"learner": learner, "method": method}}
    d = os.path.join(root, f"{tag},method={method}")
    os.makedirs(d, exist_ok=True)
    results.save(os.path.join(d, "results.npz"), arrays, meta)
    return arrays


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("learners"))
    arrays = {(m, ln): _job(root, m, ln) for m, ln in RATES}
    return root, arrays


def test_cells_know_their_learner_and_drop_it_from_the_tag(sweep):
    root, _ = sweep
    cells = report.load_cells([root])
    assert len(cells) == len(RATES) * len(SIGMAS)
    assert {(c.label, c.learner) for c in cells} == set(RATES)
    assert all(c.tag == "" and c.name == c.label for c in cells)
    assert {c.full_name for c in cells} == {f"{m} / {ln}" for m, ln in RATES}
    # per noise level: lwpr's cells first, then mlp's, methods in their order
    assert [(c.learner, c.label) for c in cells[:4]] == [
        ("lwpr", "naive"), ("lwpr", "integrated"), ("mlp", "naive"), ("mlp", "integrated")]


def test_tables_put_the_learner_beside_the_method(sweep):
    root, _ = sweep
    tabs = report.tables(report.load_cells([root]), last_n=20, n_boot=200)
    for name in ("tp", "last"):
        keys = list(tabs[name][0])
        assert keys[keys.index("method") + 1] == "learner", name
    # naive vs integrated: within each learner only
    assert sorted((r["learner"], r["sigma"]) for r in tabs["tests"]) == sorted(
        (ln, s) for ln in ("lwpr", "mlp") for s in SIGMAS)
    # the chapter's claim is about LWPR: its p beside LWPR's tests only
    assert all((r["chapter_p"] != "") == (r["learner"] == "lwpr") for r in tabs["tests"])
    # tables of one learner have no learner column
    one = [c for c in report.load_cells([root]) if c.learner == "lwpr"]
    t1 = report.tables(one, last_n=20, n_boot=200)
    assert "learner" not in t1["last"][0] and t1["learners"] == []


def test_learners_are_compared_paired_on_the_same_keys(sweep):
    root, arrays = sweep
    rows = report.tables(report.load_cells([root]), last_n=20, n_boot=200)["learners"]
    assert sorted((r["method"], r["sigma"]) for r in rows) == sorted(
        (m, s) for m in ("naive", "integrated") for s in SIGMAS)
    for r in rows:
        s = SIGMAS.index(r["sigma"])
        a = arrays[r["method"], "lwpr"]["moves"][s][:, -20:].astype(float)
        b = arrays[r["method"], "mlp"]["moves"][s][:, -20:].astype(float)
        assert r["other"] == "mlp" and r["n_pairs"] == R
        assert r["mean_lwpr"] == pytest.approx(a.mean()) and r["mean_other"] == pytest.approx(b.mean())
        want = st.ttest_rel(a.mean(1), b.mean(1))
        assert r["paired_p"] == pytest.approx(want.pvalue, rel=1e-10)
        assert r["paired_t"] == pytest.approx(want.statistic, rel=1e-10)
        assert r["wilcoxon_p"] == pytest.approx(st.wilcoxon(a.mean(1) - b.mean(1)).pvalue, rel=1e-10)
        assert r["diff"] < 0  # the synthetic MLP needs more movements
    lines = report.learner_verdicts(rows)
    assert len(lines) == len(rows) and all("mlp needs MORE movements" in ln for ln in lines)


def test_learners_pair_only_by_shared_run_ids(tmp_path):
    """Another seed: no pairs (the keys differ), so no paired test."""
    root = str(tmp_path)
    _job(root, "naive", "lwpr", seed=0)
    _job(root, "naive", "mlp", seed=1)
    rows = report.tables(report.load_cells([root]), last_n=20, n_boot=200)["learners"]
    assert rows and all(r["n_pairs"] == 0 and np.isnan(r["paired_p"]) for r in rows)


def test_report_with_two_learners_writes_its_section(sweep):
    root, _ = sweep
    out = os.path.join(root, "report")
    written = report.build([root], out, last_n=20, n_boot=200, plots=False, command="jlearn t")
    assert {"learners.csv", "learners.md", "learners.tex", "report.md"} <= set(written)
    md = open(written["report.md"]).read()
    assert "## Learners: LWPR vs the others" in md and "- Learner: lwpr, mlp" in md
    assert "(learner mlp)" in md and "(learner lwpr)" in md
