"""Job summaries (results.summary_of / save_summary / load_summary): what they keep, their
checks, reports from them equal to reports from the full files, the committed summaries, and
the size of the tracked results/."""

import os
import shutil
import subprocess

import numpy as np
import pytest

from jlearn import report, results

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
S, R, T = 2, 5, 40


def _reach(rng, max_moves=100):
    moves = np.minimum(rng.poisson(4.0, (S, R, T)) + 1, max_moves).astype(np.int32)
    error = np.where(moves < max_moves, 0.1 * rng.random(moves.shape), 0.5)
    arrays = {"moves": moves, "error": error, "true_error": error, "reached": moves < max_moves,
              "n_updates": np.cumsum(moves, -1).astype(np.int32),
              "n_rfs": (3 + np.cumsum(moves, -1) // 9).astype(np.int32),
              "targets": np.repeat(rng.normal(size=(1, R, T, 2)), S, axis=0),
              "cluster": np.broadcast_to(np.arange(T) % 4, (S, R, T)).astype(np.int32),
              "n_overflow": np.zeros((S, R), np.int32)}
    meta = {"experiment": "reach", "sweep_name": "t", "label": "naive", "tag": "",
            "method": "naive", "jacobian": "hybrid", "sigmas": [0.005, 0.03][:S],
            "noise_labels": ["low", "medium"][:S], "run_ids": list(range(R)), "seed": 0,
            "max_moves": max_moves, "tol": 0.15, "n_targets": T, "precision": "float64",
            "wrap": "all", "max_rfs": 64}
    return arrays, meta


def test_reach_summary_keeps_the_reports_arrays_exactly_in_small_types():
    arrays, meta = _reach(np.random.default_rng(0))
    sarr, smeta = results.summary_of(arrays, meta)
    assert sorted(sarr) == sorted(results.SUMMARY_FIELDS["reach"] + ("n_overflow",))
    assert sarr["moves"].dtype == np.uint8 and sarr["n_rfs"].dtype == np.uint8
    for f in sarr:
        np.testing.assert_array_equal(sarr[f], arrays[f])
    assert smeta["summary"] == {"version": results.SUMMARY_VERSION, "of": "results.npz",
                                "fields": sorted(sarr)}
    assert {k: smeta[k] for k in meta} == meta and results.check_summary(sarr, smeta) == []


def test_pose_summary_keeps_joint_6_only_for_near_singular_jobs():
    rng = np.random.default_rng(1)
    a = {f: rng.integers(0, 5, (S, R, T)).astype(np.int32)
         for f in results.SUMMARY_FIELDS["reach_pose"]}
    a["probes"] = np.minimum(a["probes"], a["moves"])
    for f in ("reached", "oracle_reached"):
        a[f] = a[f] > 2
    for f in results.SUMMARY_FLOATS[:4]:
        a[f] = rng.random((S, R, T))
    a["q_final"] = rng.normal(size=(S, R, T, 7))
    a["n_overflow"] = np.zeros((S, R), np.int32)
    meta = {"experiment": "reach_pose", "sigmas": [0.0, 0.1], "run_ids": list(range(R)),
            "n_targets": T, "max_moves": 10, "config": {"singular": False}}
    sarr, smeta = results.summary_of(a, meta)
    assert "q6_final" not in sarr and sarr["true_pos_error"].dtype == np.float32
    assert results.check_summary(sarr, smeta) == []
    meta["config"]["singular"] = True
    sarr, smeta = results.summary_of(a, meta)
    np.testing.assert_array_equal(sarr["q6_final"], np.abs(a["q_final"][..., 5]).astype(np.float32))
    assert results.check_summary(sarr, smeta) == []


def test_drive_summary_keeps_the_first_seeds_figure_fields_and_every_seeds_rows():
    frames = {"cw": 6, "ccw": 4}
    arrays = {f"{ph}/{f}": np.zeros((3, n), np.float32) for ph, n in frames.items()
              for f in results.DRIVE_FIELDS}
    for ph, n in frames.items():
        arrays[f"{ph}/mode"] = np.ones((3, n), np.int32)
        arrays[f"{ph}/x"] = np.arange(3 * n, dtype=np.float32).reshape(3, n)
    meta = {"experiment": "drive", "seeds": 3, "seed_ids": [0, 1, 2], "frames": frames}
    with pytest.raises(ValueError, match="needs the metric rows"):
        results.summary_of(arrays, meta)
    rows = [{"phase": ph, "seed": sd, "laps": np.float64(1.5)} for ph in frames for sd in range(3)]
    sarr, smeta = results.summary_of(arrays, meta, rows)
    assert sorted(sarr) == sorted(f"{ph}/{f}" for ph in frames for f in results.DRIVE_SUMMARY_FIELDS)
    np.testing.assert_array_equal(sarr["cw/x"], arrays["cw/x"][:1])
    assert sarr["cw/mode"].dtype == np.uint8 and smeta["summary"]["of"] == results.DRIVE_FILE
    assert results.check_summary(sarr, smeta) == []
    assert "rows are not one per phase and seed" in results.check_summary(
        sarr, {**smeta, "rows": rows[:-1]})[0]


@pytest.mark.parametrize("edit,why", [
    (lambda a, m: a["moves"].__setitem__((0, 0, 0), 101), "moves exceed max_moves=100"),
    (lambda a, m: a.__setitem__("moves", a["moves"].astype(float)), "moves has dtype float64"),
    (lambda a, m: a.__setitem__("reached", a["reached"].astype(np.uint8)), "reached has dtype"),
    (lambda a, m: a.__setitem__("n_rfs", a["n_rfs"][:, :1]), "n_rfs has shape (2, 1, 40)"),
    (lambda a, m: a.__setitem__("n_rfs", -a["n_rfs"].astype(np.int32)), "n_rfs has negative"),
    (lambda a, m: a.pop("cluster"), "missing arrays ['cluster']"),
    (lambda a, m: m.pop("summary"), "not a summary of version"),
    (lambda a, m: m.pop("n_targets"), "metadata incomplete"),
])
def test_a_bad_summary_is_refused_naming_the_file_and_the_problem(tmp_path, edit, why):
    sarr, smeta = results.summary_of(*_reach(np.random.default_rng(2)))
    edit(sarr, smeta)
    p = str(tmp_path / results.SUMMARY_FILE)
    results.save(p, sarr, smeta)
    with pytest.raises(results.ResultsError, match=f"{p}: .*{__import__('re').escape(why)}"):
        results.load_summary(p)


def test_save_summary_refuses_arrays_that_fail_its_checks(tmp_path):
    arrays, meta = _reach(np.random.default_rng(3))
    arrays["n_rfs"][0, 0, 0] = -1
    with pytest.raises(results.ResultsError, match="n_rfs has negative values"):
        results.save_summary(str(tmp_path), arrays, meta)
    assert not os.listdir(tmp_path)


def test_a_report_from_summaries_equals_the_report_from_full_files(tmp_path):
    rng = np.random.default_rng(4)
    full = tmp_path / "full"
    for label, rate in (("naive", 5.0), ("integrated", 3.0)):
        arrays, meta = _reach(rng)
        arrays["moves"] = np.minimum(rng.poisson(rate, (S, R, T)) + 1, 100).astype(np.int32)
        arrays["reached"] = arrays["moves"] < 100
        arrays["n_updates"] = np.cumsum(arrays["moves"], -1).astype(np.int32)
        meta.update(label=label, method=label)
        d = full / f"method={label}"
        d.mkdir(parents=True)
        results.save(str(d / results.RESULTS_FILE), arrays, meta)
    assert len(report.write_summaries([str(full)])) == 2
    only = tmp_path / "summaries"
    shutil.copytree(full, only)
    for p in only.rglob(results.RESULTS_FILE):
        p.unlink()
    assert [os.path.basename(f) for f in report.find_results([str(only)])] == \
        [results.SUMMARY_FILE] * 2
    a = report.build([str(full)], str(tmp_path / "ra"), last_n=20, n_boot=200, plots=False)
    b = report.build([str(only)], str(tmp_path / "rb"), last_n=20, n_boot=200, plots=False)
    for name in ("tp.csv", "last.csv", "tests.csv", "tests.tex"):
        assert open(a[name]).read() == open(b[name]).read(), name


def _tracked(under):
    try:
        out = subprocess.run(["git", "-C", ROOT, "ls-files", "-z", under], capture_output=True,
                             check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [f for f in out.decode().split("\0") if f]


def test_committed_job_folders_hold_summaries_not_full_arrays():
    files = _tracked("results")
    assert files
    full = [f for f in files if os.path.basename(f) in (results.RESULTS_FILE, results.DRIVE_FILE)]
    assert not full, full
    jobs = {os.path.dirname(f) for f in files if os.path.basename(f) == "config.yaml"
            and "/.hydra/" not in f}
    summaries = {os.path.dirname(f) for f in files if os.path.basename(f) == results.SUMMARY_FILE}
    assert jobs and jobs == summaries
    for d in sorted(summaries):
        results.load_summary(os.path.join(ROOT, d, results.SUMMARY_FILE))


def test_the_committed_paper_tables_rebuild_from_the_summaries(tmp_path):
    src = os.path.join(ROOT, "results", "reach", "paper")
    if not os.path.isdir(src):
        pytest.skip("no committed results")
    out = report.build([src], str(tmp_path / "r"), plots=False)
    for name in ("tp.csv", "last.csv", "tests.csv"):
        assert open(out[name]).read() == open(os.path.join(src, "report", name)).read(), name


def test_tracked_results_stay_small():
    """Tables, figures and summaries only: at most 8 MB in all (6.4 MB now), no file over
    1 MB; every figure a palette PNG (plots.savefig) of at most 200 kB (108 kB now)."""
    from PIL import Image

    sizes = {f: os.path.getsize(os.path.join(ROOT, f)) for f in _tracked("results")
             if os.path.exists(os.path.join(ROOT, f))}
    big = {f: s for f, s in sizes.items() if s > 1_000_000}
    assert not big, big
    assert sum(sizes.values()) <= 8_000_000, sum(sizes.values())
    figures = [f for f in sizes if f.endswith(".png")]
    assert figures
    for f in figures:
        assert sizes[f] <= 200_000 and Image.open(os.path.join(ROOT, f)).mode == "P", f


def test_figures_are_saved_as_small_palette_pngs_that_keep_their_colours(tmp_path):
    """plots.savefig: a palette PNG of at most PALETTE colours, several times smaller than
    matplotlib's own, in which each drawn line's colour is still there."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb
    from PIL import Image

    from jlearn.report import plots

    def figure():
        fig, ax = plt.subplots(figsize=(6, 4))
        x = np.linspace(0, 10, 400)
        for k, c in enumerate(("tab:red", "tab:blue", "tab:green")):
            ax.plot(x, np.sin(x + k), color=c, lw=2)
        ax.fill_between(x, -0.5, 0.5, color="tab:gray", alpha=0.2)
        ax.imshow(np.random.default_rng(0).random((64, 64)), extent=(0, 3, -1, 1), cmap="gray")
        return fig

    path = plots.savefig(figure(), str(tmp_path / "f.png"))
    full = tmp_path / "full.png"
    figure().savefig(full, dpi=plots.DPI, bbox_inches="tight")
    img = Image.open(path)
    assert img.format == "PNG" and img.mode == "P"
    assert len(img.getcolors()) <= plots.PALETTE
    assert os.path.getsize(path) < 0.5 * os.path.getsize(full)
    rgb = np.asarray(img.convert("RGB")).reshape(-1, 3).astype(int)
    for c in ("tab:red", "tab:blue", "tab:green"):
        want = np.round(np.array(to_rgb(c)) * 255)
        assert np.abs(rgb - want).sum(axis=1).min() <= 24, c


def test_summary_current_is_of_the_full_files_signature_and_date(tmp_path):
    arrays, meta = _reach(np.random.default_rng(5))
    meta.update(signature={"code": "a"}, date="2026-01-01 00:00:00")
    assert not results.summary_current(str(tmp_path), meta)
    results.save_summary(str(tmp_path), arrays, meta)
    assert results.summary_current(str(tmp_path), meta)
    assert not results.summary_current(str(tmp_path), {**meta, "date": "2026-01-02 00:00:00"})
    assert not results.summary_current(str(tmp_path), {**meta, "signature": {"code": "b"}})
