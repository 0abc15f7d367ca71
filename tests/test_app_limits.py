"""jlearn.app: every number a user sets fits what the programs hold, checked before anything
compiles; a failing job shows its own error, not the report's.

The walk sets each integer of every experiment's composed config to 2^31 and each float to
1e300 (one at a time) and expects a ConfigError naming that key; the named cases are the
ones that once ran wrongly (max_moves 2^31 ran as 1, seed 2^32 as seed 0).
"""

import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from jlearn import app

EXPERIMENTS = ("reach", "reach_pose", "drive")


def _compose(overrides=()):
    with initialize_config_dir(config_dir=app.CONFIG_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _check(overrides):
    return app.experiment_config(_compose(overrides))


def _numbers(d, key=""):
    """(key, value, index in its list or None) of every int and float leaf."""
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _numbers(v, f"{key}.{k}" if key else k)
    elif isinstance(d, list):
        for i, v in enumerate(d):
            if isinstance(v, (dict, list)):
                yield from _numbers(v, f"{key}[{i}]")
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                yield key, v, i
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        yield key, d, None


def _leaves(exp):
    d = OmegaConf.to_container(_compose([f"experiment={exp}"]), resolve=True)
    return list(_numbers(d))


@pytest.mark.parametrize("exp", EXPERIMENTS)
def test_every_number_out_of_range_is_named_before_compiling(exp):
    c = _compose([f"experiment={exp}"])
    leaves = list(_numbers(OmegaConf.to_container(c, resolve=True)))
    assert len(leaves) > 40
    for key, v, i in leaves:
        if "[" in key:  # a list of nodes (the driving phases): test_the_drive_phases...
            continue
        if isinstance(v, float):
            bads = (1e300, float("-inf"))
        else:
            bads = (2**32, -1) if key in app.SEED_KEYS else (2**31, -2**31 - 1)
        old = OmegaConf.select(c, key)
        old = OmegaConf.to_container(old) if OmegaConf.is_config(old) else old
        for bad in bads:
            if i is None:
                value = bad
            else:
                value = list(old)
                value[i] = bad
            OmegaConf.update(c, key, value)
            with pytest.raises(app.ConfigError, match=f"^{key.replace('.', '[.]')} must be") as e:
                app.experiment_config(c)
            assert repr(bad) in str(e.value), (key, str(e.value))
        OmegaConf.update(c, key, old)
    app.experiment_config(c)  # restored: valid


def test_the_drive_phases_numbers_are_checked():
    with pytest.raises(app.ConfigError, match=r"experiment.phases\[0\].laps must be a finite"):
        _check(["experiment=drive", "experiment.phases.0.laps=1e300"])
    with pytest.raises(app.ConfigError, match=r"experiment.phases\[1\].demo_corners must be an "
                       r"integer in \[-2147483648, 2147483647\]"):
        _check(["experiment=drive", "experiment.phases.1.demo_corners=4294967296"])


@pytest.mark.parametrize("overrides, match", [
    (["experiment.max_moves=2147483648"], r"experiment.max_moves must be an integer in "
     r"\[-2147483648, 2147483647\], an int32 .*got 2147483648"),
    (["experiment.seed=4294967296"], r"experiment.seed must be an integer in \[0, 4294967295\], "
     r"a PRNG seed \(uint32\), got 4294967296"),
    (["experiment.seed=18446744073709551616"], r"experiment.seed .* got 18446744073709551616"),
    (["experiment.seed=-1"], r"experiment.seed .*got -1"),
    (["mlp.seed=2147483648"], r"mlp.seed .*got 2147483648"),
    (["experiment=drive", "experiment.seed=4294967296"], r"experiment.seed .*uint32"),
    (["experiment=drive", "experiment.texture_seed=-3"], r"experiment.texture_seed .*got -3"),
    (["noise.levels=[0.01,1e300]"], r"noise.levels must be a list of numbers each a finite "
     r"number of magnitude <= 1e\+15, got \[0.01, 1e\+300\]"),
    (["noise.levels=[nan]"], r"noise.levels .*got \[nan\]"),
    (["lwpr.init_D=inf"], r"lwpr.init_D must be a finite number"),
    (["lock_timeout=inf"], r"lock_timeout must be a finite number"),
    (["experiment.max_moves=100000000"], r"experiment.max_moves must be at most 10737418 with "
     r"200 targets .*got 100000000"),
    (["experiment=reach_pose", "experiment.max_moves=100000000"],
     r"experiment.max_moves must be at most 21474836 with 100 targets"),
    (["lock_timeout=-5"], r"lock_timeout must be -1 \(wait for the lock\) or seconds >= 0"),
    (["experiment=drive", "experiment.camera.size=-4"],
     r"^experiment.camera.size: CameraConfig.size must be an int >= 8, got -4"),
    (["experiment=drive", "experiment.car.dt=0"], r"^experiment.car.dt: CarConfig.dt"),
    (["experiment.first_run=2147483640"], r"experiment.first_run must be at most 2147483638 "
     r"with experiment.runs=10 .*got 2147483640"),
])
def test_named_cases(overrides, match):
    with pytest.raises(app.ConfigError, match=match):
        _check(overrides)


def test_the_largest_values_that_fit_pass():
    _check(["experiment.seed=4294967295", "mlp.seed=2147483647",
            "experiment.first_run=2147483638", "experiment.max_moves=10737418",
            "noise.levels=[0.0,0.5,1e15]"])


def test_a_failing_job_shows_its_own_error_not_the_reports(tmp_path):
    """hydra.mode=RUN with the report on: the job's error (here a platform that does not
    start, named as jax.platforms) and no report of the failed job."""
    env = dict(os.environ, PYTHONPATH=os.path.dirname(app.paths.PACKAGE))
    env.pop("JAX_PLATFORMS", None)
    p = subprocess.run([sys.executable, "-m", "jlearn", "hydra.mode=RUN", "jax.platforms=bogus",
                        f"out={tmp_path}", "progress=false"], capture_output=True, text=True,
                       env=env, timeout=300)
    assert p.returncode != 0
    assert "jax.platforms='bogus': no backend starts" in p.stderr
    assert "report failed" not in p.stderr + p.stdout
    assert not (tmp_path / "default" / "report").exists()


def test_a_folder_where_a_job_writes_stops_it_before_it_runs(tmp_path):
    (tmp_path / app.RESULTS_FILE).mkdir()
    with pytest.raises(RuntimeError, match="results.npz is not a file jlearn wrote"):
        app.check_job_files(str(tmp_path))
    app.check_job_files(str(tmp_path / "empty"))  # nothing there: fine


def test_a_job_folder_name_too_long_for_the_file_system_is_named(tmp_path):
    from jlearn.app import paths

    long = tmp_path / "out" / ("experiment.tol=0.1," * 20)
    msg = paths.folder_name_problem([str(tmp_path / "short"), str(long)], "hydra.run.dir")
    assert msg.startswith("the job folder name 'experiment.tol=0.1,") and "380 bytes" in msg
    assert "set hydra.run.dir to a shorter name" in msg
    assert paths.folder_name_problem([str(tmp_path / "short")], "hydra.run.dir") is None


def test_bootstrap_resamples_are_bounded_everywhere(capsys):
    from jlearn import report
    from jlearn.report import stats

    with pytest.raises(app.ConfigError, match=r"report.n_boot must be in \[1, 10000000\]"):
        _check(["report.n_boot=20000000"])
    with pytest.raises(ValueError, match="n_boot must be at most 10000000"):
        stats.bootstrap_ci([1.0, 2.0, 3.0], n_boot=2**32)
    with pytest.raises(SystemExit):
        report.main(["nowhere", "--n-boot", "4294967296"])
    assert "--n-boot must be at most 10000000, got 4294967296" in capsys.readouterr().err
