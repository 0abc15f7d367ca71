"""End to end: `python -m jlearn` multiruns on a tiny protocol (2 clusters x 3 targets, 10
movements, 2 runs) under the basic, joblib, submitit_local and Ray launchers, and the
resume rule. Every run shares one persistent compilation cache, so each method compiles
once per session."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from jlearn import app

ROOT = os.path.dirname(app.CONFIG_DIR)
TINY = ["method=lm,naive", "experiment.cluster_angles=[100,190]",
        "experiment.n_per_cluster=3", "experiment.max_moves=10", "experiment.runs=2",
        "report.n_boot=200", "progress=false"]
FIELDS = ("moves", "error", "true_error", "reached", "n_updates", "n_rfs", "targets", "cluster",
          "n_overflow", "keys")

pytest.importorskip("jlearn.reach")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("jax_cache"))


def run_cli(sweep_dir, cache, *extra, timeout=500):
    args = [sys.executable, "-m", "jlearn", f"hydra.sweep.dir={sweep_dir}", *TINY,
            f"jax.cache_dir={cache}", *extra]
    r = subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return r


def results(sweep_dir):
    """label -> (arrays, meta, path) of every job under the sweep dir."""
    out = {}
    for root, _, files in os.walk(sweep_dir):
        if app.RESULTS_FILE in files:
            p = os.path.join(root, app.RESULTS_FILE)
            arrays, meta = app.load_npz(p)
            out[meta["label"]] = (arrays, meta, p)
    return out


@pytest.fixture(scope="module")
def basic(tmp_path_factory, cache):
    d = tmp_path_factory.mktemp("basic") / "sweep"
    r = run_cli(d, cache)
    return d, r


def check_jobs(d):
    res = results(d)
    assert set(res) == {"lm", "naive"}
    for label, (arrays, meta, p) in res.items():
        assert set(FIELDS) <= set(arrays)
        assert arrays["moves"].shape == (3, 2, 6) and arrays["n_overflow"].shape == (3, 2)
        assert np.all((arrays["moves"] >= 1) & (arrays["moves"] <= 10))
        np.testing.assert_array_equal(arrays["cluster"][0, 0], [0, 1, 0, 1, 0, 1])
        assert meta["max_moves"] == 10 and meta["sigmas"] == [0.005, 0.03, 0.06]
        assert meta["method"] == label and meta["run_ids"] == [0, 1]
        # the resolved config sits beside the arrays
        cfg = open(os.path.join(os.path.dirname(p), app.CONFIG_FILE)).read()
        assert f"name: {label}" in cfg and "max_moves: 10" in cfg
    # common random numbers: both methods of a run see the same targets
    np.testing.assert_array_equal(res["naive"][0]["targets"], res["lm"][0]["targets"])
    return res


def test_basic_two_job_multirun(basic):
    d, r = basic
    res = check_jobs(d)
    rep = os.path.join(d, "report")
    md = open(os.path.join(rep, "report.md")).read()
    assert "max_moves = 10" in md and "| lm [" in md and "| naive [" in md
    # the report names the command that was run, every argument included
    assert f"- Command: `jlearn hydra.sweep.dir={d} " in md and "jax.cache_dir=" in md
    for f in ("tp.csv", "last.csv", "box_last.png", "moves_medium.png", "lwpr_size.png"):
        assert os.path.getsize(os.path.join(rep, f)) > 0
    assert os.path.exists(os.path.join(rep, "tests.csv"))  # no integrated job: no tests
    # the Tp table is the per-cluster sum of the mean over runs of the stored arrays
    import csv

    rows = list(csv.DictReader(open(os.path.join(rep, "tp.csv"))))
    assert len(rows) == 6
    for row in rows:
        s = [0.005, 0.03, 0.06].index(float(row["sigma"]))
        m = res[row["method"].split(" ")[0]][0]["moves"][s]
        assert float(row["Tp1"]) == pytest.approx(m[:, 0::2].mean(0).sum())
    last = list(csv.DictReader(open(os.path.join(rep, "last.csv"))))
    for row in last:
        s = [0.005, 0.03, 0.06].index(float(row["sigma"]))
        m = res[row["method"].split(" ")[0]][0]["moves"][s]
        assert float(row["mean"]) == pytest.approx(m[:, 3:].mean())  # last half of 6 targets


def test_joblib_two_job_multirun(basic, cache, tmp_path):
    d = tmp_path / "sweep"
    run_cli(d, cache, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "report.enabled=false")
    res = check_jobs(d)
    ref = results(basic[0])
    # worker processes do not preallocate accelerator memory (the basic launcher's job keeps
    # the environment's setting); both use the session's compilation cache
    assert {m["xla_preallocate"] for _, m, _ in res.values()} == {"false"}
    assert {m["xla_preallocate"] for _, m, _ in ref.values()} == {
        os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE")}
    assert {m["compilation_cache"] for _, m, _ in res.values()} == {cache}
    # same config and keys, same (cached) program: the basic launcher's numbers
    for label in res:
        np.testing.assert_array_equal(res[label][0]["keys"], ref[label][0]["keys"])
        np.testing.assert_allclose(res[label][0]["targets"], ref[label][0]["targets"], atol=1e-6)
        np.testing.assert_array_equal(res[label][0]["moves"], ref[label][0]["moves"])


def test_resume_skips_finished_and_redoes_partial(basic, cache, tmp_path):
    d = tmp_path / "sweep"
    shutil.copytree(basic[0], d)
    res = results(d)
    done_path, part_path = res["lm"][2], res["naive"][2]
    # the signature holds a hash of the experiment code: restamp it in case a file of the
    # working tree changed since the basic sweep ran
    arrays, meta = res["lm"][0], res["lm"][1]
    meta["signature"]["code"] = app.code_hash()
    app.save_npz(done_path, arrays, meta)
    done_bytes, done_mtime = open(done_path, "rb").read(), os.stat(done_path).st_mtime_ns
    with open(part_path, "r+b") as f:  # a job killed mid-write: a half file
        f.truncate(os.path.getsize(part_path) // 2)
    open(part_path + ".tmp4242", "wb").write(b"partial")
    assert not app.is_complete(part_path, res["naive"][1]["signature"])
    r = run_cli(d, cache, "report.enabled=false")
    assert "lm: complete results" in r.stdout and "skipped" in r.stdout
    assert "naive: complete results" not in r.stdout
    assert os.stat(done_path).st_mtime_ns == done_mtime
    assert open(done_path, "rb").read() == done_bytes
    new = results(d)
    assert app.is_complete(part_path, new["naive"][1]["signature"], FIELDS)
    check_jobs(d)


def test_submitit_local(basic, cache, tmp_path):
    """The Slurm launcher's local twin (one job: each job is a fresh process)."""
    d = tmp_path / "sweep"
    run_cli(d, cache, "method=naive", "hydra/launcher=submitit_local",
            "hydra.launcher.timeout_min=10", "report.enabled=false")
    res = results(d)
    assert set(res) == {"naive"}
    np.testing.assert_array_equal(res["naive"][0]["moves"], results(basic[0])["naive"][0]["moves"])


@pytest.mark.slow
def test_ray_local(basic, cache, tmp_path):
    pytest.importorskip("hydra_plugins.hydra_ray_launcher.ray_launcher")
    d = tmp_path / "sweep"
    run_cli(d, cache, "hydra/launcher=ray", "+hydra.launcher.ray.init.num_cpus=2",
            "report.enabled=false")
    check_jobs(d)
