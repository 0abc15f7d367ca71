"""experiment=drive: the generated schema reaches every DriveConfig field (its LWPRConfig as
lwpr.*), converts back to DriveConfig, runs the scenario (a stand-in here) into the job
folder, writes the outputs from the results file and resumes only on a file that passes."""

import csv
import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from jlearn import app, results
from jlearn.protocols import drive as scenario

ROOT = os.path.dirname(app.CONFIG_DIR)


def _compose(overrides=(), hydra=False):
    with initialize_config_dir(config_dir=app.CONFIG_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=hydra)


def _paths(obj, prefix=""):
    """Dotted paths of every (nested) dataclass field of obj."""
    out = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out += _paths(v, f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


def test_defaults_and_variants_convert_to_driveconfig():
    c = _compose(["experiment=drive"], hydra=True)
    assert c.hydra.mode.name == "RUN" and c.hydra.run.dir == \
        "outputs/drive/scenario/experiment=drive"
    assert app.to_drive_config(c) == scenario.DriveConfig()
    assert app.to_drive_config(c).pca_dim == 32
    ch = _compose(["experiment=drive_chapter"], hydra=True)
    assert app.to_drive_config(ch) == scenario.DriveConfig.chapter()
    assert ch.hydra.run.dir == "outputs/drive/scenario/experiment=drive_chapter"
    # drive_fast is an alias of drive: the same config, folder and signature
    fast = _compose(["experiment=drive_fast"], hydra=True)
    assert app.to_drive_config(fast) == scenario.DriveConfig()
    assert app.signature(_compose(["experiment=drive_fast"])) == app.signature(
        _compose(["experiment=drive"]))


def test_every_driveconfig_field_is_reachable():
    c = _compose(["experiment=drive"])
    d = scenario.DriveConfig()
    for path in _paths(d):
        top = path.split(".", 1)[0]
        if top in ("lwpr", "mlp"):
            node, part = c[top], path.split(".", 1)[1]
            if part in app.DERIVED[top]:
                assert part not in node
                continue
            assert part in node, f"{top}.{part} missing"
            continue
        if path == "learner":
            assert c.learner.name == d.learner
            continue
        node = c.experiment
        for part in path.split("."):
            assert part in node, f"experiment.{path} missing from the drive schema"
            node = node[part]
    over = ["experiment=drive", "experiment.car.speed=0.8", "experiment.operator.w_cut=0.2",
            "experiment.pca_dim=16", "lwpr.max_proj=4", "lwpr.max_rfs=300",
            "experiment.phases=[{name: a, laps: 1.5, demo_corners: 2}, {name: b, laps: 1}]"]
    dc = app.to_drive_config(_compose(over))
    assert dc.car.speed == 0.8 and dc.operator.w_cut == 0.2 and dc.pca_dim == 16
    assert (dc.lwpr.max_proj, dc.lwpr.max_rfs, dc.lwpr.n_in) == (4, 300, 16)
    assert dc.phases == (scenario.Phase("a", 1.5, demo_corners=2), scenario.Phase("b", 1.0))


def test_bad_drive_values():
    with pytest.raises(app.ConfigError, match="experiment.pca_dim"):
        app.to_drive_config(_compose(["experiment=drive", "experiment.pca_dim=0"]))
    with pytest.raises(app.ConfigError, match="lwpr.w_gen"):
        app.to_drive_config(_compose(["experiment=drive", "lwpr.w_gen=2"]))
    with pytest.raises(Exception, match="speedy"):
        _compose(["experiment=drive", "experiment.car.speedy=1"])
    with pytest.raises(Exception, match="Error merging override lwpr.max_rfs=many"):
        _compose(["experiment=drive", "lwpr.max_rfs=many"])


def test_world_and_learner_choices_convert():
    r = app.to_drive_config(_compose(["experiment=drive", "world=random"]))
    assert r.random_worlds and r.world == scenario.DriveConfig(
        world=scenario._worlds.WorldRanges(world="random")).world
    assert not app.to_drive_config(_compose(["experiment=drive", "world=chapter"])).random_worlds
    c = _compose(["experiment=drive", "world=random", "experiment.world.lane_width=[0.45,0.5]",
                  "experiment.seeds=4"])
    assert app.to_drive_config(c).world.lane_width == (0.45, 0.5) and c.experiment.seeds == 4
    study = _compose(["experiment=drive", "world=random", "experiment.seeds=100",
                      "sweep_name=seeds_100"], hydra=True)
    assert app.to_drive_config(study).random_worlds and study.experiment.seeds == 100
    assert study.hydra.mode.name == "RUN" and study.hydra.run.dir.startswith(
        "outputs/drive/seeds_100/")
    m = app.to_drive_config(_compose(["experiment=drive", "learner=mlp", "mlp.hidden=[32]"]))
    assert m.learner == "mlp" and m.mlp.hidden == (32,) and m.mlp.n_in == m.pca_dim
    assert m.mlp == dataclasses.replace(scenario.drive_mlp(), hidden=(32,))
    assert app.to_drive_config(_compose(["experiment=drive"])).learner == "lwpr"
    assert app.signature(_compose(["experiment=drive", "learner=mlp"])) != app.signature(
        _compose(["experiment=drive"]))


def test_bad_world_learner_and_seed_values():
    with pytest.raises(Exception, match="world/moon"):
        _compose(["experiment=drive", "world=moon"])
    with pytest.raises(app.ConfigError, match="WorldRanges.world='moon'"):
        app.to_drive_config(_compose(["experiment=drive", "experiment.world.world=moon"]))
    with pytest.raises(Exception, match="learner/gp"):
        _compose(["experiment=drive", "learner=gp"])
    with pytest.raises(app.ConfigError, match="DriveConfig.learner='gp'"):
        app.to_drive_config(_compose(["experiment=drive", "learner.name=gp"]))
    with pytest.raises(app.ConfigError, match="experiment.seeds"):
        app.validate(_compose(["experiment=drive", "world=random", "experiment.seeds=0"]))


def _fake_records(cfg, seeds):
    frames = scenario.phase_frames(cfg)
    recs = {}
    for ph, n in frames.items():
        rec = {f: np.zeros((seeds, n)) for f in results.DRIVE_FIELDS}
        for f in ("mode", "corners", "n_rfs"):
            rec[f] = np.zeros((seeds, n), np.int32)
        for f in ("released", "ready", "trained"):
            rec[f] = np.zeros((seeds, n), bool)
        rec["pred_valid"] = np.ones((seeds, n), bool)  # conf 0 < 1e19
        rec["progress"] = np.tile(np.linspace(0, 1, n), (seeds, 1))
        recs[ph] = rec
    return recs, frames


SHORT = ["experiment=drive", "experiment.layout=small",
         "experiment.phases=[{name: demo, laps: 0.3, demo_corners: 1}]", "progress=false"]


def _fake_experiment(calls, spread=False):
    """A stand-in for scenario.run_experiment on _fake_records (spread: each seed its own
    path and cross-track)."""
    def fake_run_experiment(cfg, seeds=1, key=None, log=print, first_seed=0, lanes="auto",
                            fused=True):
        calls.append((cfg, seeds, fused))
        recs, frames = _fake_records(cfg, seeds)
        if spread:
            for rec in recs.values():
                rec["x"] = np.arange(seeds)[:, None] + rec["progress"]
                rec["cross_track"] = 0.05 * np.arange(1, seeds + 1)[:, None] * rec["progress"]
        rows = scenario.phase_tables(cfg, recs, {"demo": 0.5})
        return dict(records=recs, rows=rows, mean_rows=scenario.mean_rows(rows, cfg),
                    lane_widths={"demo": 0.5}, lwpr_cfg=cfg.lwpr,
                    learner_cfg=scenario.learner_config(cfg, cfg.lwpr, fused),
                    info={"init_D": 1.0}, timing={"total": 0.0}, seeds=seeds, frames=frames,
                    seed_ids=list(range(seeds)), world_facts=None)

    return fake_run_experiment


def test_run_drive_writes_checks_and_resumes(tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(scenario, "run_experiment", _fake_experiment(calls))
    c = _compose([*SHORT, "experiment.seeds=2"])
    out = str(tmp_path / "drive")
    r = app.run_drive(c, out)
    assert not r["skipped"] and calls[0][1] == 2 and calls[0][0].pca_dim == 32
    for f in ("drive_raw.npz", "metrics.md", "metrics.csv", "run.json", "trajectories.png",
              "steering.png", "distributions.png", "claims.md", "claims.csv", app.CONFIG_FILE):
        assert os.path.getsize(os.path.join(out, f)) > 0, f
    arrays, meta = results.validate(os.path.join(out, results.DRIVE_FILE))
    assert meta["signature"]["experiment"]["pca_dim"] == 32 and meta["seeds"] == 2
    assert "| mean |" in open(os.path.join(out, "metrics.md")).read()
    sarr, smeta = results.load_summary(os.path.join(out, results.SUMMARY_FILE))
    assert len(smeta["rows"]) == 2 * len(meta["frames"])
    np.testing.assert_array_equal(sarr["demo/x"], arrays["demo/x"][:1])
    assert app.run_drive(c, out)["skipped"] and len(calls) == 1
    os.remove(os.path.join(out, results.SUMMARY_FILE))  # a finished job writes a missing summary
    assert app.run_drive(c, out)["skipped"] and results.summary_current(out, meta)
    # a file with impossible values is redone, and the log says why
    arrays["demo/mode"][0, 0] = 7
    results.save(os.path.join(out, results.DRIVE_FILE), arrays, meta)
    capsys.readouterr()
    assert not app.run_drive(c, out)["skipped"] and len(calls) == 2
    assert "demo/mode has values outside" in capsys.readouterr().out
    c2 = _compose([*SHORT, "experiment.seeds=1"])
    assert not app.run_drive(c2, out)["skipped"] and len(calls) == 3


def test_kernel_reaches_the_scenario(tmp_path, monkeypatch):
    """kernel=xla runs the scenario with fused=False (the default kernel=fused with True),
    recorded in the job's file and its identity (another kernel is another job)."""
    calls = []
    monkeypatch.setattr(scenario, "run_experiment", _fake_experiment(calls))
    out = str(tmp_path / "drive")
    for kernel, fused in (("fused", True), ("xla", False)):
        r = app.run_drive(_compose([*SHORT, f"kernel={kernel}"]), out)
        assert not r["skipped"] and calls[-1][2] is fused
        _, meta = results.load(os.path.join(out, results.DRIVE_FILE))
        assert meta["kernel"] == kernel and meta["signature"]["kernel"] == kernel
        assert meta["learner_config"]["execution"]["fused"] is fused
    assert len(calls) == 2


def test_jlearn_report_reads_drive_output_full_or_summary(tmp_path, monkeypatch, capsys):
    import shutil

    from jlearn import report

    monkeypatch.setattr(scenario, "run_experiment", _fake_experiment([], spread=True))
    job = tmp_path / "runs" / "a"
    app.run_drive(_compose([*SHORT, "experiment.seeds=3"]), str(job))
    assert report.main([str(job), "--out", str(tmp_path / "full")]) == 0
    full = tmp_path / "full"
    for f in ("metrics.md", "metrics.csv", "claims.md", "claims.csv"):
        assert (full / f).read_text() == (job / f).read_text(), f
    for f in ("trajectories.png", "steering.png", "distributions.png"):
        assert (full / f).stat().st_size > 0, f
    md = (full / "report.md").read_text()
    assert md.startswith("# Driving results") and (job / "metrics.md").read_text() in md
    # the summary alone gives the same tables
    only = tmp_path / "only" / "a"
    shutil.copytree(job, only)
    (only / results.DRIVE_FILE).unlink()
    assert report.main([str(only), "--out", str(tmp_path / "sum")]) == 0
    for f in ("metrics.md", "metrics.csv", "claims.md", "claims.csv"):
        assert (tmp_path / "sum" / f).read_text() == (full / f).read_text(), f
    # two jobs: one folder each
    shutil.copytree(job, tmp_path / "runs" / "b")
    assert report.main([str(tmp_path / "runs"), "--out", str(tmp_path / "two"), "--no-plots"]) == 0
    assert (tmp_path / "two" / "a" / "metrics.md").exists()
    assert (tmp_path / "two" / "b" / "claims.md").exists()
    assert "## b: 3 seed(s)" in (tmp_path / "two" / "report.md").read_text()


def test_cli_rejects_bad_drive_config(tmp_path):
    r = subprocess.run([sys.executable, "-m", "jlearn", "experiment=drive",
                        "experiment.w_ref=1.5", f"out={tmp_path}"],
                       capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert r.returncode != 0 and "experiment.w_ref" in r.stderr
    assert "Traceback" not in r.stderr
    assert not list(tmp_path.rglob(results.DRIVE_FILE))


@pytest.mark.slow
def test_cli_runs_the_small_scenario(tmp_path):
    """`jlearn experiment=drive` end to end on the 3 x 3 m track (minutes on 2 cores)."""
    out = tmp_path / "drive"
    args = [sys.executable, "-m", "jlearn", "experiment=drive", "experiment.layout=small",
            "experiment.phases=[{name: demo, laps: 2.5, demo_corners: 6},"
            " {name: alone, laps: 1.2, learn: false}]", f"out={out}", "progress=false"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=1800, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    (job,) = [p.parent for p in out.rglob(results.DRIVE_FILE)]
    for f in ("drive_raw.npz", "metrics.md", "run.json", "trajectories.png", app.CONFIG_FILE):
        assert os.path.getsize(job / f) > 0, f
    r = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0 and "skipped" in r.stdout


TINY_DRIVE = ["experiment=drive", "experiment.layout=small",
              "experiment.phases=[{name: demo, laps: 0.5, demo_corners: 2},"
              " {name: alone, laps: 0.3, learn: false}]", "experiment.camera.size=32",
              "experiment.gist.image_size=32", "experiment.gist.pad=8", "experiment.gist.n_blocks=4",
              "experiment.pca_dim=8", "lwpr.max_rfs=16", "progress=false", "hydra.mode=RUN"]


def test_cli_runs_a_tiny_scenario_end_to_end(tmp_path):
    """`jlearn experiment=drive` end to end on tiny phases (a 32-pixel camera, PCA 8): the
    job's files, the car's motion (speed x dt per frame, on the lane), each phase's modes
    and training, the metrics table recomputed from the frames, and resume."""
    from jlearn.worlds.drive import operator

    job = tmp_path / "job"
    args = [sys.executable, "-m", "jlearn", *TINY_DRIVE, f"hydra.run.dir={job}"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    for f in ("drive_raw.npz", "summary.npz", "metrics.md", "metrics.csv", "claims.md",
              "run.json", "trajectories.png", app.CONFIG_FILE):
        assert os.path.getsize(job / f) > 0, f
    a, meta = results.validate(str(job / results.DRIVE_FILE))
    assert meta["frames"] == {"demo": 300, "alone": 150}
    cfg = meta["config"]
    step = cfg["car"]["speed"] * cfg["car"]["dt"]
    for ph in ("demo", "alone"):
        xy = np.stack([a[f"{ph}/x"][0], a[f"{ph}/y"][0]], -1).astype(float)
        np.testing.assert_allclose(np.linalg.norm(np.diff(xy, axis=0), axis=1), step, rtol=1e-3)
        lw = meta["lane_widths"][ph]
        assert np.all(np.abs(a[f"{ph}/cross_track"]) < lw / 2)
        mode = a[f"{ph}/mode"][0]
        auto = mode == operator.AUTONOMOUS
        np.testing.assert_array_equal(a[f"{ph}/u_exec"][0][auto], a[f"{ph}/u_pred"][0][auto])
        np.testing.assert_array_equal(a[f"{ph}/u_exec"][0][~auto], a[f"{ph}/u_teacher"][0][~auto])
    assert a["demo/mode"][0][0] == operator.MANUAL and a["demo/trained"].any()
    assert np.all(a["alone/mode"] == operator.AUTONOMOUS) and not a["alone/trained"].any()
    rows = {row["phase"]: row for row in csv.DictReader(open(job / "metrics.csv"))}
    for ph in ("demo", "alone"):
        ct = a[f"{ph}/cross_track"][0].astype(float)
        lw = meta["lane_widths"][ph]
        assert float(rows[ph]["ct_max_lw"]) == pytest.approx(np.abs(ct).max() / lw, rel=1e-5)
        assert int(rows[ph]["n_rfs"]) == int(a[f"{ph}/n_rfs"][0, -1])
    r = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0 and "skipped" in r.stdout


# --------------------------------------------------------------------------
# A study in seed blocks


BLOCK_PHASES = ("experiment.phases=[{name: cw, laps: 0.3, demo_corners: 1}, "
                "{name: markers, laps: 0.2, learn: false, markers: b}]")


def _seed_records(cfg, seed_ids):
    """Frame records in which each seed's frames depend on its id alone: seed s is released
    after 10 + 7 (s mod 5) frames; a correction starts in the markers phase of every third."""
    recs, frames = _fake_records(cfg, len(seed_ids))
    for ph, n in frames.items():
        rec = recs[ph]
        for i, s in enumerate(seed_ids):
            r = 10 + 7 * (s % 5) if ph == "cw" else 0
            rec["mode"][i, r:] = 1
            rec["released"][i, r:] = True
            if ph == "markers" and s % 3 == 0:
                rec["mode"][i, 20:40] = 2
            rec["progress"][i] = np.linspace(0, 0.3 + 0.01 * s, n)
            rec["corners"][i] = np.minimum(np.arange(n) // 8, 4)
            rec["cross_track"][i] = 0.01 * np.sin(np.arange(n) / (3.0 + s))
    return recs, frames


def test_seed_blocks_combine_into_the_one_job_table(tmp_path, monkeypatch):
    """Seeds 0-4 as blocks (0-1, 2-4: experiment.first_seed, experiment.seeds) through
    run_drive, combined by report.drive.combine, give the claims and metric tables of the
    same seeds in one job; the block jobs' folders name their seeds."""
    from jlearn.report import drive as drive_report

    def fake_run_experiment(cfg, seeds=1, key=None, log=print, first_seed=0, lanes="auto",
                            fused=True):
        ids = list(range(first_seed, first_seed + seeds))
        recs, frames = _seed_records(cfg, ids)
        widths = {"cw": 0.5, "markers": 0.5}
        rows = scenario.phase_tables(cfg, recs, widths, ids)
        return dict(records=recs, rows=rows, mean_rows=scenario.mean_rows(rows, cfg),
                    lane_widths=widths, lwpr_cfg=cfg.lwpr,
                    learner_cfg=scenario.learner_config(cfg, cfg.lwpr), info={"init_D": 1.0},
                    timing={"total": 1.0}, seeds=seeds, frames=frames, seed_ids=ids,
                    world_facts=[{"seed": i, "corners": 4 + i % 3} for i in ids])

    monkeypatch.setattr(scenario, "run_experiment", fake_run_experiment)
    base = ["experiment=drive", "experiment.layout=small", BLOCK_PHASES, "progress=false"]
    one = str(tmp_path / "one")
    app.run_drive(_compose([*base, "experiment.seeds=5"]), one)
    blocks = []
    for first, n in ((2, 3), (0, 2)):
        over = [*base, f"experiment.first_seed={first}", f"experiment.seeds={n}"]
        name = os.path.basename(_compose(over, hydra=True).hydra.run.dir)
        assert f"experiment.first_seed={first}" in name and f"experiment.seeds={n}" in name
        blocks.append(str(tmp_path / "sweep" / name))
        app.run_drive(_compose(over), blocks[-1])
    drive_report.combine([str(tmp_path / "sweep")], str(tmp_path / "report"), n_boot=500)
    drive_report.combine([one], str(tmp_path / "report_one"), n_boot=500)
    for f in ("claims.md", "claims.csv", "metrics.md", "metrics.csv", "worlds.csv"):
        a = (tmp_path / "report" / f).read_text()
        b = (tmp_path / "report_one" / f).read_text()
        assert a.split("\n", 1)[1] == b.split("\n", 1)[1] if f == "claims.md" else a == b, f
    assert "| markers: no intervention" not in a  # the table, not a stand-in
    claims = (tmp_path / "report" / "claims.csv").read_text()
    assert "0.6" in claims  # markers: seeds 0 and 3 of 0-4 intervene, 3 of 5 clean
    blk = (tmp_path / "report" / "blocks.md").read_text()
    assert "| 0-1 |" in blk and "| 2-4 |" in blk
    # jlearn-report on the sweep folder combines its blocks the same way
    from jlearn import report as jreport
    jreport.main([str(tmp_path / "sweep"), "--out", str(tmp_path / "cli"), "--n-boot", "500"])
    for f in ("claims.csv", "metrics.csv", "worlds.csv"):
        assert (tmp_path / "cli" / f).read_text() == (tmp_path / "report" / f).read_text(), f
    claims_table = (tmp_path / "report" / "claims.md").read_text().split("\n", 1)[1].strip()
    assert claims_table in (tmp_path / "cli" / "report.md").read_text()
    # a block of another config, or a seed in two blocks, is refused by name
    other = str(tmp_path / "sweep" / "other")
    app.run_drive(_compose([*base, "experiment.first_seed=4", "experiment.seeds=1"]), other)
    with pytest.raises(results.ResultsError, match="seed 4 is in both"):
        drive_report.combine([str(tmp_path / "sweep")], str(tmp_path / "bad"))
    app.run_drive(_compose([*base, "experiment.first_seed=5", "experiment.w_ref=0.05"]), other)
    with pytest.raises(results.ResultsError, match="different configs"):
        drive_report.combine([str(tmp_path / "sweep")], str(tmp_path / "bad"))


def test_drive_sweep_of_seed_blocks_and_laps_scale():
    """The named study sweeps experiment.first_seed only (not config.yaml's reaching
    methods); experiment.laps_scale shrinks every phase; bad values are named."""
    from hydra import compose as hcompose

    with initialize_config_dir(config_dir=app.SWEEPS_DIR, version_base="1.3"):
        c = hcompose("drive_seeds_100", overrides=[f"hydra.searchpath=[file://{app.CONFIG_DIR}]"],
                     return_hydra_config=True)
    assert dict(c.hydra.sweeper.params) == {"experiment.first_seed": "0,20,40,60,80"}
    assert c.experiment.seeds == 20 and c.experiment.world.world == "random"
    plain = _compose(["experiment=drive"], hydra=True)
    assert plain.hydra.sweeper.params is None
    full = scenario.phase_frames(app.to_drive_config(_compose(["experiment=drive"])))
    half = scenario.phase_frames(app.to_drive_config(_compose(["experiment=drive",
                                                                "experiment.laps_scale=0.5"])))
    for ph, n in full.items():
        assert half[ph] < n and abs(half[ph] - n / 2) <= 150, ph
    every_pixel = app.to_drive_config(_compose(["experiment=drive",
                                                "experiment.gist.sample_steps=null"]))
    assert every_pixel.gist.sample_steps is None and scenario.DriveConfig().gist.sample_steps \
        == scenario.GIST_STEPS
    with pytest.raises(app.ConfigError, match="experiment.laps_scale"):
        app.to_drive_config(_compose(["experiment=drive", "experiment.laps_scale=0"]))
    with pytest.raises(app.ConfigError, match="experiment.first_seed"):
        app.to_drive_config(_compose(["experiment=drive", "experiment.first_seed=-1"]))
