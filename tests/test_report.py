"""jlearn-report: tables recomputed from known arrays (scipy on the same data), files, the
CLI and its failure exits."""

import csv
import os
import shutil
import zlib

import numpy as np
import pytest
from scipy import stats as st

from jlearn import report, results

SIGMAS = [0.005, 0.03]
LABELS = ["low", "medium"]
R, C, P = 6, 4, 50  # the chapter's 4 x 50 targets, so its numbers appear beside ours
T = C * P


def _job(root, label, method, jacobian, rate, seed=0, max_moves=100, tag="", overflow=None):
    """A results file shaped like run_batch's output, Poisson movements of the given rate."""
    rng = np.random.default_rng([zlib.crc32(label.encode()), seed])
    moves = np.minimum(rng.poisson(rate, size=(len(SIGMAS), R, T)) + 1, max_moves)
    reached = moves < max_moves
    error = np.where(reached, 0.15 * rng.random(moves.shape), 0.2 + rng.random(moves.shape))
    arrays = {
        "moves": moves.astype(np.int32), "error": error,
        "true_error": error * 0.99, "reached": reached,  # within the noise of error
        "n_updates": np.cumsum(moves, -1).astype(np.int32),
        "n_rfs": (10 + np.cumsum(moves, -1) // 20).astype(np.int32),
        "targets": np.zeros(moves.shape + (2,)),
        "cluster": np.broadcast_to(np.tile(np.arange(C), P), moves.shape).astype(np.int32),
        "n_overflow": np.zeros((len(SIGMAS), R), np.int32) if overflow is None else overflow,
    }
    meta = {"experiment": "reach", "sweep_name": "test", "label": label, "tag": tag,
            "method": method, "jacobian": jacobian, "sigmas": SIGMAS, "noise_labels": LABELS,
            "run_ids": list(range(R)), "seed": seed, "max_moves": max_moves, "tol": 0.15,
            "n_targets": T, "precision": "float64", "wrap": "all", "max_rfs": 128}
    d = os.path.join(root, f"method={label}")
    os.makedirs(d, exist_ok=True)
    results.save(os.path.join(d, "results.npz"), arrays, meta)
    return arrays


@pytest.fixture(scope="module")
def jobs(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("sweep"))
    arrays = {
        "lm": _job(root, "lm", "lm", "hybrid", 15.0, max_moves=20),
        "naive": _job(root, "naive", "naive", "hybrid", 4.0),
        "integrated": _job(root, "integrated", "integrated", "hybrid", 3.0),
    }
    return root, arrays


@pytest.fixture(scope="module")
def built(jobs):
    root, _ = jobs
    out = os.path.join(root, "report")
    written = report.build([root], out, n_boot=500, command="jlearn test")
    return out, written


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_files_written(built):
    out, written = built
    for name in ("report.md", "tp.csv", "tp.tex", "tp.md", "last.csv", "last.tex",
                 "tests.csv", "tests.tex", "moves_low.png", "moves_medium.png", "run_means.png",
                 "lwpr_size.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    md = open(os.path.join(out, "report.md")).read()
    assert "max_moves = 20, 100" in md and "`jlearn test`" in md and "precision: float64" in md
    assert "No run overflowed" in md
    assert not [f for f in os.listdir(os.path.dirname(out)) if f.startswith(".report")]
    assert "235/302/285/366" in md  # the chapter's naive Tp at sigma 0.03
    tex = open(os.path.join(out, "tests.tex")).read()
    assert tex.startswith("\\begin{tabular}") and "\\_" in tex


def test_tp_table_recomputed(built, jobs):
    out, _ = built
    _, arrays = jobs
    rows = _rows(os.path.join(out, "tp.csv"))
    assert len(rows) == 3 * len(SIGMAS)
    for row in rows:
        s = SIGMAS.index(float(row["sigma"]))
        m = arrays[row["method"]]["moves"][s]
        for c in range(C):
            want = sum(m[:, t].mean() for t in range(c, T, C))
            assert float(row[f"Tp{c + 1}"]) == pytest.approx(want, rel=1e-9)
    chap = {(r["method"], r["noise"]): r["chapter"] for r in rows}
    assert chap[("integrated", "medium")] == "130/161/152/303"
    assert chap[("lm", "low")] == ""


def test_last_table_against_scipy(built, jobs):
    out, _ = built
    _, arrays = jobs
    for row in _rows(os.path.join(out, "last.csv")):
        s = SIGMAS.index(float(row["sigma"]))
        last = arrays[row["method"]]["moves"][s][:, 100:].astype(float)
        assert float(row["mean"]) == pytest.approx(last.mean())
        ref = st.bootstrap((last.mean(axis=1),), np.mean, n_resamples=500,
                           confidence_level=0.95, method="percentile",
                           random_state=np.random.default_rng(0))
        assert float(row["ci_low"]) == pytest.approx(ref.confidence_interval.low, rel=1e-9)
        assert float(row["ci_high"]) == pytest.approx(ref.confidence_interval.high, rel=1e-9)
        q = np.percentile(last, [25, 50, 75])
        np.testing.assert_allclose([float(row[k]) for k in ("q1", "median", "q3")], q)
        reached = arrays[row["method"]]["reached"][s]
        assert float(row["reached"]) == pytest.approx(reached.mean())
        rq = np.percentile(last.mean(axis=1), [25, 50, 75])
        np.testing.assert_allclose([float(row[k]) for k in ("run_q1", "run_median", "run_q3")],
                                   rq)
        cap = 20 if row["method"] == "lm" else 100
        capped = (last >= cap) & ~reached[:, 100:]
        assert float(row["cap_targets"]) == pytest.approx(capped.mean())
        assert float(row["cap_runs"]) == pytest.approx(capped.any(axis=1).mean())
        assert row["precision"] == "float64" and row["overflow_runs"] == "0"
    lm = [r for r in _rows(os.path.join(out, "last.csv")) if r["method"] == "lm"]
    assert all(float(r["cap_targets"]) > 0 for r in lm)  # rate 15, cap 20: some capped


def test_tests_table_against_scipy(built, jobs):
    out, _ = built
    _, arrays = jobs
    rows = _rows(os.path.join(out, "tests.csv"))
    assert [(r["naive"], r["integrated"]) for r in rows] == [("naive", "integrated")] * 2
    for row in rows:
        s = SIGMAS.index(float(row["sigma"]))
        a = arrays["naive"]["moves"][s][:, 100:].astype(float)
        b = arrays["integrated"]["moves"][s][:, 100:].astype(float)
        w = st.ttest_ind(a.ravel(), b.ravel(), equal_var=False)
        assert float(row["welch_t"]) == pytest.approx(w.statistic, rel=1e-9)
        assert float(row["welch_p"]) == pytest.approx(w.pvalue, rel=1e-6, abs=1e-300)
        p = st.ttest_rel(a.mean(1), b.mean(1))
        assert float(row["paired_p"]) == pytest.approx(p.pvalue, rel=1e-9)
        wr = st.ttest_ind(a.mean(1), b.mean(1), equal_var=False)
        assert float(row["runs_welch_p"]) == pytest.approx(wr.pvalue, rel=1e-9)
        wx = st.wilcoxon(a.mean(1) - b.mean(1))
        assert float(row["wilcoxon_p"]) == pytest.approx(wx.pvalue, rel=1e-9)
        ci = st.bootstrap((a.mean(1) - b.mean(1),), np.mean, n_resamples=500,
                          confidence_level=0.95, method="percentile",
                          random_state=np.random.default_rng(0)).confidence_interval
        assert float(row["paired_ci_low"]) == pytest.approx(ci.low, rel=1e-9)
        assert float(row["paired_ci_high"]) == pytest.approx(ci.high, rel=1e-9)
        assert int(row["n_pairs"]) == R and row["chapter_p"] == "< 0.01"
        assert float(row["diff"]) > 0  # rate 4 vs 3: integrated needs fewer movements


def test_different_seeds_are_not_paired(tmp_path):
    _job(str(tmp_path), "naive", "naive", "hybrid", 4.0, seed=0)
    _job(str(tmp_path), "integrated", "integrated", "hybrid", 3.0, seed=1)
    t = report.tables(report.load_cells([str(tmp_path)]), n_boot=200)["tests"]
    assert len(t) == 2 and all(r["n_pairs"] == 0 and np.isnan(r["paired_p"]) for r in t)
    assert all(r["welch_p"] < 1 for r in t)
    for r, line in zip(t, report.verdicts(t)):  # the verdict's unit is the run, unpaired
        assert f"Welch on the per-run means (runs not paired): p = {r['runs_welch_p']:.2g}" in line


def test_overflowing_runs_are_flagged(tmp_path):
    over = np.zeros((len(SIGMAS), R), np.int32)
    over[1, 2], over[1, 4] = 3, 1
    _job(str(tmp_path), "naive", "naive", "hybrid", 4.0, overflow=over)
    report.build([str(tmp_path)], str(tmp_path / "report"), n_boot=50, plots=False)
    md = open(tmp_path / "report" / "report.md").read()
    assert "noise medium, naive (max_rfs 128): 2 of 6 runs overflowed: run 2 (3), run 4 (1)" in md
    assert "every one of its max_rfs slots was taken" in md
    rows = _rows(str(tmp_path / "report" / "last.csv"))
    assert [r["overflow_runs"] for r in rows] == ["0", "2"]


def test_cli(jobs, tmp_path, capsys):
    root, _ = jobs
    out = str(tmp_path / "rep")
    assert report.main([root, "--out", out, "--n-boot", "200", "--no-plots"]) == 0
    assert os.path.exists(os.path.join(out, "report.md"))
    assert not os.path.exists(os.path.join(out, "run_means.png"))
    assert report.main([str(tmp_path / "nothing")]) == 2
    assert "nothing: no such file or folder" in capsys.readouterr().err


def test_cli_failures_name_the_file_and_keep_the_old_report(jobs, tmp_path, capsys):
    root, _ = jobs
    sweep = tmp_path / "sweep"
    import shutil

    shutil.copytree(root, sweep, ignore=shutil.ignore_patterns("report"))
    out = str(tmp_path / "rep")
    assert report.main([str(sweep), "--out", out, "--n-boot", "50", "--no-plots"]) == 0
    before = open(os.path.join(out, "report.md")).read()
    capsys.readouterr()
    # a misspelt path beside a valid one
    assert report.main([str(sweep), str(tmp_path / "sweeep"), "--out", out]) == 2
    assert "sweeep: no such file or folder" in capsys.readouterr().err
    # a truncated results file: its name and the reason
    bad = sweep / "method=naive" / "results.npz"
    with open(bad, "r+b") as f:
        f.truncate(200)
    assert report.main([str(sweep), "--out", out, "--n-boot", "50", "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "unreadable results file" in err and "Traceback" not in err
    # edited values fail the checks
    arrays = _job(str(sweep), "naive", "naive", "hybrid", 4.0)
    a, meta = results.load(str(bad))
    a["moves"][0, 0, 0] = -3
    results.save(str(bad), a, meta)
    assert report.main([str(sweep), "--out", out, "--no-plots"]) == 2
    assert "moves has negative values" in capsys.readouterr().err
    assert open(os.path.join(out, "report.md")).read() == before
    assert arrays["moves"].shape == (len(SIGMAS), R, T)


@pytest.mark.parametrize("args,message", [
    (["--last-n", "-5"], "--last-n must be an integer >= 1, got -5"),
    (["--n-boot", "0"], "--n-boot must be an integer >= 1, got 0"),
    (["--n-boot", "many"], "--n-boot must be an integer >= 1, got 'many'"),
])
def test_cli_rejects_bad_numbers(jobs, capsys, args, message):
    root, _ = jobs
    with pytest.raises(SystemExit) as e:
        report.main([root, *args])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_build_rejects_bad_numbers(jobs, tmp_path):
    root, _ = jobs
    with pytest.raises(report.ReportError, match="n_boot must be >= 1"):
        report.build([root], str(tmp_path / "r"), n_boot=0)
    with pytest.raises(report.ReportError, match="last_n must be >= 1"):
        report.build([root], str(tmp_path / "r"), last_n=0)
    assert not os.path.exists(tmp_path / "r")


def _fixed_job(root, label, moves, seed=0, sigmas=SIGMAS[:1], labels=LABELS[:1], sweep="test",
               method=None):
    """A reaching job with the given movements (S, R, T) (every target reached)."""
    moves = np.asarray(moves, np.int32)
    S_, R_, T_ = moves.shape
    arrays = {"moves": moves, "error": np.zeros(moves.shape), "true_error": np.zeros(moves.shape),
              "reached": np.ones(moves.shape, bool), "n_updates": np.cumsum(moves, -1),
              "n_rfs": np.full(moves.shape, 5, np.int32), "targets": np.zeros(moves.shape + (2,)),
              "cluster": np.broadcast_to(np.arange(T_) % C, moves.shape).astype(np.int32),
              "n_overflow": np.zeros((S_, R_), np.int32)}
    meta = {"experiment": "reach", "sweep_name": sweep, "label": label, "tag": "",
            "method": method or label, "jacobian": "hybrid", "sigmas": list(sigmas),
            "noise_labels": list(labels), "run_ids": list(range(R_)), "seed": seed,
            "max_moves": 100, "tol": 0.15, "n_targets": T_, "precision": "float64",
            "wrap": "all", "max_rfs": 128}
    d = os.path.join(root, sweep, f"method={label}")
    os.makedirs(d, exist_ok=True)
    results.save(os.path.join(d, results.RESULTS_FILE), arrays, meta)
    return d


def _welch_only(root):
    """naive vs integrated where pooled Welch is significant and the paired tests are not:
    each of 10 runs differs by a large, sign-alternating amount, the mean difference small."""
    rng = np.random.default_rng(7)
    R_, T_ = 10, 200
    d = np.array([4, -3, 4, -3, 4, -3, 4, -3, 4, -3])  # mean 0.5
    naive = 8 + rng.integers(0, 2, (1, R_, T_))
    integ = naive - d[None, :, None] + rng.integers(0, 2, (1, R_, T_)) - rng.integers(0, 2, (1, R_, T_))
    _fixed_job(root, "naive", naive)
    _fixed_job(root, "integrated", integ)


def test_the_verdict_is_the_runs_test_not_welch_on_pooled_targets(tmp_path):
    _welch_only(str(tmp_path))
    (r,) = report.tables(report.load_cells([str(tmp_path)]), n_boot=200)["tests"]
    assert r["welch_p"] < 1e-3 and r["paired_p"] > 0.1 and r["wilcoxon_p"] > 0.1 and r["diff"] > 0
    (line,) = report.verdicts([r])
    assert "**no significant difference**" in line
    assert "paired t and Wilcoxon on 10 seeds" in line
    assert f"Welch on pooled targets: p = {r['welch_p']:.2g}" in line
    assert line.endswith("Not reproduced.")  # the chapter's level: the runs do not show it
    # both run tests significant: the verdict follows them
    sig = dict(r, paired_p=0.001, wilcoxon_p=0.002)
    assert "**integrated needs fewer movements, significant**" in report.verdicts([sig])[0]
    assert report.verdicts([sig])[0].endswith(" Reproduced.")
    more = dict(sig, diff=-1.0)
    assert "integrated needs MORE movements" in report.verdicts([more])[0]
    # one of the two: not significant, and the line says they disagree
    half = dict(r, paired_p=0.001)
    assert "**no significant difference**" in report.verdicts([half])[0]
    assert "(the two disagree)" in report.verdicts([half])[0]
    # the learners' verdicts decide the same way
    lr = dict(r, method="naive", other="mlp", mean_lwpr=1.0, mean_other=2.0, reached_lwpr=1.0,
              reached_other=1.0)
    assert "**no significant difference**" in report.learner_verdicts([lr])[0]
    assert "**mlp needs fewer movements, significant**" in report.learner_verdicts(
        [dict(lr, paired_p=0.001, wilcoxon_p=0.002)])[0]
    md = open(report.build([str(tmp_path)], str(tmp_path / "rep"), n_boot=200,
                           plots=False)["report.md"]).read()
    claim = md.split("## The chapter's claim, tested (per run)")[1]
    assert "significant (Welch)" not in md and "**no significant difference**" in claim


def _tex_rows(text):
    body = [ln for ln in text.splitlines() if ln.endswith("\\\\")]
    un = [("$<$", "<"), ("$>$", ">"), ("\\_", "_"), ("\\%", "%"), ("\\&", "&"), ("\\#", "#")]
    rows = []
    for ln in body:
        cells = ln[:-len(" \\\\")].split(" & ")
        for a, b in un:
            cells = [c.replace(a, b) for c in cells]
        rows.append(cells)
    return rows


def _md_rows(text):
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split(" | ")] for ln in lines if not ln.startswith("|---")]


def test_latex_tables_hold_the_markdown_and_csv_numbers(built):
    out, _ = built
    for name in ("tp", "last", "tests"):
        tex = _tex_rows(open(os.path.join(out, f"{name}.tex")).read())
        md = _md_rows(open(os.path.join(out, f"{name}.md")).read())
        with open(os.path.join(out, f"{name}.csv")) as f:
            rows = list(csv.reader(f))
        assert tex == md and len(tex) == len(rows) > 1, name
        assert tex[0] == rows[0]
        for t_row, c_row in zip(tex[1:], rows[1:]):
            for key, t, c in zip(rows[0], t_row, c_row):
                try:
                    cv = float(c)
                except ValueError:
                    assert t == c, (name, key)
                    continue
                if np.isnan(cv):
                    assert t == "n/a", (name, key)
                    continue
                tv = float(t)  # as printed: its last digit is the precision
                digits = len(t.split("e")[0].split(".")[1]) if "." in t.split("e")[0] else 0
                exp = int(t.split("e")[1]) if "e" in t else 0
                assert abs(tv - cv) <= 0.5 * 10.0 ** (exp - digits) * (1 + 1e-9), (name, key, t, c)
    tests = _tex_rows(open(os.path.join(out, "tests.tex")).read())
    assert "welch_p" in tests[0] and "paired_p" in tests[0] and "wilcoxon_p" in tests[0]


def _job_folder(tmp_path):
    d = tmp_path / "job"
    d.mkdir()
    _fixed_job(str(tmp_path / "src"), "naive", np.full((1, 3, 8), 2))
    src = tmp_path / "src" / "test" / "method=naive"
    for f in os.listdir(src):
        shutil.copy(src / f, d / f)
    (d / "config.yaml").write_text("method: naive\n")
    return src, d


def test_out_never_replaces_what_the_report_did_not_write(tmp_path, capsys):
    src, job = _job_folder(tmp_path)
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    (user / "report.md").write_text("my own report")
    afile = tmp_path / "paper.tex"
    afile.write_text("a file")
    for out, why in ((job, "exists and is not a report of jlearn-report (it holds config.yaml, results.npz"),
                     (user, "exists and is not a report of jlearn-report (it holds notes.txt, report.md)"),
                     (afile, "exists and is not a folder")):
        before = {p.name: p.read_bytes() for p in (out.iterdir() if out.is_dir() else [out])}
        assert report.main([str(src), "--out", str(out), "--no-plots", "--n-boot", "20"]) == 2
        err = capsys.readouterr().err
        assert f"--out {out}: {why}" in err and "Traceback" not in err
        assert {p.name: p.read_bytes() for p in (out.iterdir() if out.is_dir() else [out])} == before
    # an empty folder takes a report; a report is replaced by the next one
    empty = tmp_path / "empty"
    empty.mkdir()
    assert report.main([str(src), "--out", str(empty), "--no-plots", "--n-boot", "20"]) == 0
    assert (empty / "report.md").exists() and (empty / report.MARKER).exists()
    (empty / "tp.csv").write_text("stale")
    assert report.main([str(src), "--out", str(empty), "--no-plots", "--n-boot", "20"]) == 0
    assert (empty / "tp.csv").read_text() != "stale"
    # a file added to a report is the user's: the folder is no longer replaced
    (empty / "my_notes.txt").write_text("mine")
    assert report.main([str(src), "--out", str(empty), "--no-plots", "--n-boot", "20"]) == 2
    assert "my_notes.txt" in capsys.readouterr().err and (empty / "my_notes.txt").exists()


def test_an_earlier_report_without_its_marker_is_replaced(tmp_path):
    src, _ = _job_folder(tmp_path)
    out = tmp_path / "old"
    report.build([str(src)], str(out), n_boot=20, plots=False)
    (out / report.MARKER).unlink()
    (out / "moves_low.png").write_bytes(b"old figure")
    report.build([str(src)], str(out), n_boot=20, plots=False)
    assert not (out / "moves_low.png").exists() and (out / report.MARKER).exists()


def test_default_out_is_under_outputs_never_beside_the_results(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _fixed_job("results/reach", "naive", np.full((1, 3, 8), 2), sweep="paper")
    before = sorted(str(p) for p in (tmp_path / "results").rglob("*"))
    assert report.main(["results/reach/paper", "--no-plots", "--n-boot", "20"]) == 0
    assert (tmp_path / "outputs" / "reports" / "reach" / "paper" / "report.md").exists()
    assert sorted(str(p) for p in (tmp_path / "results").rglob("*")) == before
    assert report.default_out(str(tmp_path.parent)) == os.path.join(
        "outputs", "reports", tmp_path.parent.name)


def test_figures_of_one_label_at_two_levels_are_not_overwritten(tmp_path):
    m = np.full((2, 3, 8), 2)
    _fixed_job(str(tmp_path), "naive", m, sigmas=[0.01, 0.02], labels=["low", "low"])
    written = report.build([str(tmp_path)], str(tmp_path / "rep"), n_boot=20)
    assert "moves_low.png" in written and "moves_low_2.png" in written
    md = open(written["report.md"]).read()
    assert "](moves_low.png)" in md and "](moves_low_2.png)" in md
    assert report.unique_names(["a", "a", "a_2", "b"]) == ["a", "a_2", "a_2_2", "b"]


def test_errors_name_what_the_report_reads(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert report.main([str(tmp_path / "empty")]) == 2
    assert "no results.npz, drive_raw.npz or summary.npz at or below this folder" in \
        capsys.readouterr().err
    d = tmp_path / "other"
    d.mkdir()
    results.save(str(d / results.RESULTS_FILE), {"x": np.zeros(2)}, {"experiment": "juggle"})
    assert report.main([str(d), "--out", str(tmp_path / "r")]) == 2
    assert "experiment 'juggle' in its metadata; jlearn-report reads reach, reach_pose, drive" \
        in capsys.readouterr().err


def _pose_job(root, label, rate, singular=False, R_=4, T_=16):
    """A pose results file (jlearn.report.pose.check passes) of Poisson movements."""
    from jlearn.report import pose

    rng = np.random.default_rng(zlib.crc32(label.encode()))
    shape = (1, R_, T_)
    moves = np.minimum(rng.poisson(rate, shape) + 1, 30).astype(np.int32)
    pos = rng.uniform(0, 0.003, shape)  # every target reached: fewer than 30 movements
    ang = rng.uniform(0, 0.015, shape)
    a = {"moves": moves, "probes": moves // 2, "pos_error": pos, "ang_error": ang,
         "true_pos_error": pos * 0.9, "true_ang_error": ang * 0.9,
         "reached": (pos <= 0.003) & (ang <= 0.015), "n_updates": np.cumsum(moves, -1),
         "n_rfs": np.full(shape, 4, np.int32),
         "cluster": np.broadcast_to(np.arange(T_) % 4, shape).astype(np.int32),
         "oracle_iters": np.full(shape, 7, np.int32), "oracle_reached": np.ones(shape, bool),
         "oracle_pos_error": pos * 0.1, "oracle_ang_error": ang * 0.1,
         "q_final": rng.normal(size=shape + (7,)), "targets": np.zeros(shape + (6,)),
         "q_targets": np.zeros(shape + (7,)), "n_overflow": np.zeros((1, R_), np.int32)}
    cfg = {"arm": "kuka_lwr", "cluster_angles": [0, 1, 2, 3], "max_moves": 30, "tol": 0.003,
           "tol_angle": 0.015, "rot_scale": 0.5, "precision": "float64", "change_at": -1,
           "singular": singular}
    meta = {"experiment": "reach_pose", "sweep_name": "p", "label": label, "tag": "",
            "method": label, "jacobian": "hybrid", "precision": "float64", "sigmas": [0.004],
            "noise_labels": ["medium"], "run_ids": list(range(R_)), "seed": 0, "n_targets": T_,
            "n_joints": 7, "max_moves": 30, "tol": 0.003, "tol_angle": 0.015,
            "oracle_iterations": 100, "config": cfg}
    assert pose.check(a, pose._expect_meta(meta)) == []
    d = os.path.join(root, f"method={label}")
    os.makedirs(d, exist_ok=True)
    results.save(os.path.join(d, results.RESULTS_FILE), a, meta)
    return d


def test_jlearn_report_reads_pose_output_full_or_summary(tmp_path, capsys):
    root = tmp_path / "pose"
    for label, rate in (("lm", 6.0), ("naive", 4.0), ("integrated", 3.0)):
        _pose_job(str(root), label, rate, singular=True)
    assert report.main([str(root), "--out", str(tmp_path / "a"), "--n-boot", "50"]) == 0
    md = open(tmp_path / "a" / "report.md").read()
    assert md.startswith("# Pose reaching results") and "## Near-singular desired poses" in md
    assert (tmp_path / "a" / "moves_medium.png").exists()
    assert report.write_summaries([str(root)])
    only = tmp_path / "only"
    shutil.copytree(root, only)
    for p in only.rglob(results.RESULTS_FILE):
        p.unlink()
    assert report.main([str(only), "--out", str(tmp_path / "b"), "--n-boot", "50"]) == 0
    for name in ("tp.csv", "precision.csv", "tests.csv", "singular.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text(), name
    # the pose jobs beside planar ones: one experiment at a time, each named
    _fixed_job(str(tmp_path / "mixed"), "naive", np.full((1, 3, 8), 2))
    shutil.copytree(root, tmp_path / "mixed" / "pose")
    capsys.readouterr()
    assert report.main([str(tmp_path / "mixed"), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "the paths hold jobs of 2 experiments (" in err and "reach: 1 job(s), e.g." in err
    assert "reach_pose: 3 job(s), e.g." in err and not (tmp_path / "c").exists()
