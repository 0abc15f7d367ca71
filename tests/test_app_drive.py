"""experiment=drive: the generated schema reaches every DriveConfig field, converts back to
DriveConfig, dispatches to scenario.run_experiment and resumes."""

import dataclasses
import json
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

from jlearn import app

scenario = pytest.importorskip("jlearn.drive.scenario")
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


def test_defaults_and_fast_variant_convert_to_driveconfig():
    c = _compose(["experiment=drive"], hydra=True)
    assert c.hydra.mode.name == "RUN" and c.hydra.run.dir == "results/drive/chapter"
    assert app.to_drive_config(c) == scenario.DriveConfig()
    assert app.to_drive_config(_compose(["experiment=drive_fast"])) == scenario.DriveConfig.fast()


def test_every_driveconfig_field_is_reachable():
    c = _compose(["experiment=drive"])
    d = scenario.DriveConfig()
    for path in _paths(d):
        node = c.experiment
        for part in path.split("."):
            assert part in node, f"experiment.{path} missing from the drive schema"
            node = node[part]
    over = ["experiment=drive", "experiment.car.speed=0.8", "experiment.operator.w_cut=0.2",
            "experiment.pca_dim=16", "experiment.max_proj=4",
            "experiment.phases=[{name: a, laps: 1.5, demo_corners: 2}, {name: b, laps: 1}]"]
    dc = app.to_drive_config(_compose(over))
    assert dc.car.speed == 0.8 and dc.operator.w_cut == 0.2 and dc.pca_dim == 16
    assert dc.phases == (scenario.Phase("a", 1.5, demo_corners=2), scenario.Phase("b", 1.0))


def test_bad_drive_values():
    with pytest.raises(app.ConfigError, match="pca_dim"):
        app.to_drive_config(_compose(["experiment=drive", "experiment.pca_dim=0"]))
    with pytest.raises(Exception, match="speedy"):
        _compose(["experiment=drive", "experiment.car.speedy=1"])
    with pytest.raises(Exception, match="Error merging override experiment.max_rfs=many"):
        _compose(["experiment=drive", "experiment.max_rfs=many"])


def test_run_drive_dispatches_and_resumes(tmp_path, monkeypatch):
    calls = []

    def fake_run_experiment(cfg, out_dir, seeds=1, key=None, log=print):
        calls.append((cfg, out_dir, seeds))
        return {"table": "| phase |"}

    monkeypatch.setattr(scenario, "run_experiment", fake_run_experiment)
    c = _compose(["experiment=drive_fast", "experiment.seeds=3", "progress=false"])
    out = str(tmp_path / "drive")
    r = app.run_drive(c, out)
    assert not r["skipped"] and calls == [(scenario.DriveConfig.fast(), out, 3)]
    done = json.load(open(os.path.join(out, app.DRIVE_DONE)))
    assert done["signature"]["experiment"]["pca_dim"] == 32
    assert app.run_drive(c, out)["skipped"] and len(calls) == 1
    c2 = _compose(["experiment=drive_fast", "experiment.seeds=2"])
    assert not app.run_drive(c2, out)["skipped"] and len(calls) == 2


def test_cli_rejects_bad_drive_config(tmp_path):
    r = subprocess.run([sys.executable, "-m", "jlearn", "experiment=drive",
                        "experiment.w_ref=1.5", f"hydra.run.dir={tmp_path}"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode != 0 and "w_ref" in r.stderr
    assert not os.path.exists(os.path.join(tmp_path, app.DRIVE_DONE))


@pytest.mark.slow
def test_cli_runs_the_small_scenario(tmp_path):
    """`jlearn experiment=drive_fast` end to end on the 3 x 3 m track (minutes on 2 cores)."""
    out = tmp_path / "drive"
    args = [sys.executable, "-m", "jlearn", "experiment=drive_fast", "experiment.layout=small",
            "experiment.phases=[{name: demo, laps: 2.5, demo_corners: 6},"
            " {name: alone, laps: 1.2, learn: false}]", f"hydra.run.dir={out}", "progress=false"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=1800, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    for f in ("drive_raw.npz", "metrics.md", "run.json", app.DRIVE_DONE, app.CONFIG_FILE):
        assert os.path.getsize(out / f) > 0, f
    r = subprocess.run(args, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0 and "skipped" in r.stdout
