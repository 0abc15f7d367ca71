"""End to end: `python -m jlearn` multiruns on a tiny protocol (2 clusters x 2 targets, 10
movements, 2 runs) under the basic launcher (and, in the slow suite, joblib, submitit_local
and Ray), and a rerun that resumes. Every run shares one persistent compilation cache, so
each method compiles once per test run."""

import os
import subprocess
import sys

import numpy as np
import pytest

from jlearn import app, results

ROOT = os.path.dirname(app.CONFIG_DIR)
TINY = ["method=lm,naive", "experiment.cluster_angles=[100,190]",
        "experiment.n_per_cluster=2", "experiment.max_moves=10", "experiment.runs=2",
        "report.n_boot=200", "progress=false"]
JOB = "experiment.cluster_angles=[100,190],experiment.max_moves=10,experiment.n_per_cluster=2," \
      "experiment.runs=2,method={}"
FIELDS = results.REACH_FIELDS + ("keys",)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("jax_cache"))


def run_cli(out, cache, *extra, timeout=900):
    args = [sys.executable, "-m", "jlearn", f"out={out}", *TINY, f"jax.cache_dir={cache}",
            *extra]
    r = subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return r


def jobs_of(out):
    """label -> (arrays, meta, path) of every job under out."""
    found = {}
    for root, _, files in os.walk(out):
        if results.RESULTS_FILE in files:
            p = os.path.join(root, results.RESULTS_FILE)
            arrays, meta = results.validate(p)
            found[meta["label"]] = (arrays, meta, p)
    return found


@pytest.fixture(scope="module")
def basic(tmp_path_factory, cache):
    d = tmp_path_factory.mktemp("basic") / "sweep"
    r = run_cli(d, cache)
    return d, r


def check_jobs(d):
    res = jobs_of(d)
    assert set(res) == {"lm", "naive"}
    for label, (arrays, meta, p) in res.items():
        assert os.path.dirname(p) == os.path.join(str(d), JOB.format(label))
        assert set(FIELDS) <= set(arrays)
        assert arrays["moves"].shape == (3, 2, 4) and arrays["n_overflow"].shape == (3, 2)
        assert np.all((arrays["moves"] >= 1) & (arrays["moves"] <= 10))
        np.testing.assert_array_equal(arrays["cluster"][0, 0], [0, 1, 0, 1])
        assert meta["max_moves"] == 10 and meta["sigmas"] == [0.005, 0.03, 0.06]
        assert meta["method"] == label and meta["run_ids"] == [0, 1]
        assert meta["precision"] == "float64"
        assert not {app.LOCK_FILE, "app.log"} & set(os.listdir(os.path.dirname(p)))
        cfg = open(os.path.join(os.path.dirname(p), app.CONFIG_FILE)).read()
        assert f"name: {label}" in cfg and "max_moves: 10" in cfg
    # common random numbers: both methods of a run see the same targets
    np.testing.assert_array_equal(res["naive"][0]["targets"], res["lm"][0]["targets"])
    return res


def test_basic_two_job_multirun(basic):
    d, r = basic
    res = check_jobs(d)
    assert "Failed to import warp" not in r.stdout + r.stderr
    rep = os.path.join(d, "report")
    md = open(os.path.join(rep, "report.md")).read()
    assert "max_moves = 10" in md and "| lm [" in md and "| naive [" in md
    assert "from 2 job(s)" in md
    # the report names the command that was run, every argument included
    assert f"- Command: `jlearn out={d} " in md and "jax.cache_dir=" in md
    for f in ("tp.csv", "last.csv", "run_means.png", "moves_medium.png", "lwpr_size.png"):
        assert os.path.getsize(os.path.join(rep, f)) > 0
    assert os.path.exists(os.path.join(rep, "tests.csv"))  # no integrated job: no tests
    import csv

    rows = list(csv.DictReader(open(os.path.join(rep, "tp.csv"))))
    assert len(rows) == 6
    for row in rows:
        s = [0.005, 0.03, 0.06].index(float(row["sigma"]))
        m = res[row["method"].split(" ")[0]][0]["moves"][s]
        assert float(row["Tp1"]) == pytest.approx(m[:, 0::2].mean(0).sum())


def test_rerun_resumes_and_reports_again(basic, cache):
    d, _ = basic
    # the signature holds a hash of the experiment code: restamp it in case a file of the
    # working tree changed since the sweep ran
    for arrays, meta, p in jobs_of(d).values():
        meta["signature"]["code"] = app.code_hash("reach", "planar3")
        results.save(p, arrays, meta)
    before = {k: os.stat(v[2]).st_mtime_ns for k, v in jobs_of(d).items()}
    r = run_cli(d, cache)
    assert r.stdout.count("finished results in") == 2 and "skipped" in r.stdout, r.stdout
    assert {k: os.stat(v[2]).st_mtime_ns for k, v in jobs_of(d).items()} == before
    assert "from 2 job(s)" in open(os.path.join(d, "report", "report.md")).read()


@pytest.mark.slow
def test_joblib_two_job_multirun(basic, cache, tmp_path):
    d = tmp_path / "sweep"
    run_cli(d, cache, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "report.enabled=false")
    res = check_jobs(d)
    ref = jobs_of(basic[0])
    # worker processes do not preallocate accelerator memory (the basic launcher's job keeps
    # the environment's setting); both use the shared compilation cache
    assert {m["xla_preallocate"] for _, m, _ in res.values()} == {"false"}
    assert {m["xla_preallocate"] for _, m, _ in ref.values()} == {
        os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE")}
    assert {m["compilation_cache"] for _, m, _ in res.values()} == {cache}
    # same config and keys, same (cached) program: the basic launcher's numbers
    for label in res:
        np.testing.assert_array_equal(res[label][0]["keys"], ref[label][0]["keys"])
        np.testing.assert_allclose(res[label][0]["targets"], ref[label][0]["targets"], atol=1e-6)
        np.testing.assert_array_equal(res[label][0]["moves"], ref[label][0]["moves"])


@pytest.mark.slow
def test_submitit_local(basic, cache, tmp_path):
    """The Slurm launcher's local twin (one job: each job is a fresh process)."""
    d = tmp_path / "sweep"
    run_cli(d, cache, "method=naive", "hydra/launcher=submitit_local",
            "hydra.launcher.timeout_min=10", "report.enabled=false")
    res = jobs_of(d)
    assert set(res) == {"naive"}
    np.testing.assert_array_equal(res["naive"][0]["moves"], jobs_of(basic[0])["naive"][0]["moves"])


@pytest.mark.slow
def test_ray_local(basic, cache, tmp_path):
    pytest.importorskip("hydra_plugins.hydra_ray_launcher.ray_launcher")
    d = tmp_path / "sweep"
    run_cli(d, cache, "hydra/launcher=ray", "+hydra.launcher.ray.init.num_cpus=2",
            "report.enabled=false")
    check_jobs(d)
