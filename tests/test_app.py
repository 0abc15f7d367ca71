"""The Hydra app: every config group and sweep composes and validates, the schemas stay in
sync with ReachConfig, and bad overrides fail with a clear one-line message."""

import dataclasses
import itertools
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser

from jlearn import app

ROOT = os.path.dirname(app.CONFIG_DIR)
SWEEPS = os.path.join(ROOT, "sweeps")
GROUPS = ("experiment", "arm", "method", "noise", "lwpr")


def _options(group):
    d = os.path.join(app.CONFIG_DIR, group)
    return sorted(f[:-5] for f in os.listdir(d) if f.endswith(".yaml"))


def _compose(overrides=(), name="config", hydra=False):
    with initialize_config_dir(config_dir=app.CONFIG_DIR, version_base="1.3"):
        return compose(name, overrides=list(overrides), return_hydra_config=hydra)


def _compose_sweep(name, overrides=()):
    with initialize_config_dir(config_dir=SWEEPS, version_base="1.3"):
        return compose(name, overrides=[f"hydra.searchpath=[file://{app.CONFIG_DIR}]",
                                        *overrides], return_hydra_config=True)


def _sweep_jobs(params):
    """The override lists of every job of a basic-sweeper params dict (cartesian product)."""
    parser = OverridesParser.create()
    axes = []
    for o in parser.parse_overrides([f"{k}={v}" for k, v in params.items()]):
        vals = list(o.sweep_string_iterator()) if o.is_sweep_override() else [o.value()]
        axes.append([f"{o.key_or_group}={v}" for v in vals])
    return list(itertools.product(*axes))


def test_default_config_is_the_chapters_sweep():
    c = _compose(hydra=True)
    assert c.hydra.mode.name == "MULTIRUN"
    methods = c.hydra.sweeper.params["method"].split(",")
    assert methods == ["lm", "naive", "integrated", "integrated_model"]
    assert list(c.noise.levels) == [0.005, 0.03, 0.06]
    assert c.experiment.runs == 10 and c.experiment.max_moves == 100
    assert c.jax.platforms == "cpu"
    assert c.hydra.callbacks.jlearn._target_ == "jlearn.app.JLearnCallback"


@pytest.mark.parametrize("group", GROUPS)
def test_every_group_option_composes_and_validates(group):
    opts = [o for o in _options(group) if not o.endswith("_schema")]
    assert opts
    for opt in opts:
        c = _compose([f"{group}={opt}"])
        obj = app.validate(c)
        assert isinstance(obj, app.JLearnConf) and getattr(obj, group) is not None


@pytest.mark.parametrize("launcher,target", [
    ("basic", "BasicLauncher"), ("joblib", "JoblibLauncher"),
    ("local_processes", "JoblibLauncher"), ("submitit_local", "LocalLauncher"),
    ("submitit_slurm", "SlurmLauncher"), ("slurm_gpu", "SlurmLauncher"), ("ray", "RayLauncher")])
def test_launchers_compose(launcher, target):
    if launcher == "ray":
        pytest.importorskip("hydra_plugins.hydra_ray_launcher.ray_launcher")
    c = _compose([f"hydra/launcher={launcher}"], hydra=True)
    assert c.hydra.launcher._target_.endswith(target)
    if launcher == "slurm_gpu":
        assert c.hydra.launcher.gpus_per_node == 1
        assert "export XLA_PYTHON_CLIENT_PREALLOCATE=false" in c.hydra.launcher.setup


@pytest.mark.parametrize("sweep", sorted(f[:-5] for f in os.listdir(SWEEPS)
                                         if f.endswith(".yaml")))
def test_every_sweep_file_composes_every_job(sweep):
    """Each job of each named sweep composes, validates and converts to a ReachConfig."""
    c = _compose_sweep(sweep)
    assert c.sweep_name == sweep.replace("paper_reach", "paper")
    jobs = _sweep_jobs(dict(c.hydra.sweeper.params))
    assert len(jobs) >= 2
    for job in jobs:
        cj = _compose_sweep(sweep, job)
        rc = app.to_reach_config(cj)
        for o in job:
            key, val = o.split("=", 1)
            if key == "method":
                assert cj.method.name == val and rc.method == cj.method.method
            else:
                assert str(getattr(rc, key.split(".")[-1])) == str(float(val))


def test_sweep_sizes():
    assert _compose_sweep("seeds_100").experiment.runs == 100
    c = _compose_sweep("seeds_1000")
    assert c.experiment.runs == 1000 and c.jax.platforms is None
    assert len(_sweep_jobs(dict(_compose_sweep("ablation_tol").hydra.sweeper.params))) == 8


def test_every_reach_field_is_reachable_and_defaults_agree():
    reach = pytest.importorskip("jlearn.reach")
    fields = {f.name for f in dataclasses.fields(reach.ReachConfig)}
    c = _compose()
    assert set(app.reach_kwargs(c)) == fields
    # the integrated default of every schema equals ReachConfig's own defaults
    assert app.to_reach_config(c) == reach.ReachConfig()
    # and each field can be set from the command line
    rc = app.to_reach_config(_compose(["experiment.tol=0.2", "lwpr.init_D=200",
                                       "method.fd_h=0.1", "method.w_cut=0.3",
                                       "experiment.cluster_angles=[10,100]", "arm.limits=2.6"]))
    assert (rc.tol, rc.init_D, rc.fd_h, rc.w_cut) == (0.2, 200.0, 0.1, 0.3)
    assert rc.cluster_angles == (10.0, 100.0) and rc.n_clusters == 2 and rc.limits == 2.6


@pytest.mark.parametrize("method,kind,jac", [
    ("lm", "lm", None), ("naive", "naive", None), ("integrated", "integrated", "hybrid"),
    ("integrated_model", "integrated", "model"), ("integrated_broyden", "integrated", "broyden"),
    ("integrated_true", "integrated", "true")])
def test_method_options(method, kind, jac):
    reach = pytest.importorskip("jlearn.reach")
    rc = app.to_reach_config(_compose([f"method={method}"]))
    assert isinstance(rc, reach.ReachConfig) and rc.method == kind
    if jac:
        assert rc.jacobian == jac


@pytest.mark.parametrize("override,field", [
    ("experiment.tol=-1", "experiment.tol"), ("experiment.max_moves=0", "experiment.max_moves"),
    ("experiment.runs=0", "experiment.runs"), ("method.method=newton", "method.method"),
    ("method.jacobian=exact", "method.jacobian"), ("method.w_cut=1.5", "method.w_cut"),
    ("noise.levels=[-0.1]", "noise.levels"), ("noise.labels=[a,b]", "noise.labels"),
    ("lwpr.init_D=0", "lwpr.init_D"), ("report.n_boot=1", "report.n_boot"),
    ("experiment.cluster_radius=[6,4]", "experiment.cluster_radius")])
def test_range_checks_name_the_field(override, field):
    with pytest.raises(app.ConfigError, match=field.replace(".", r"\.")):
        app.validate(_compose([override]))


def test_reachconfig_errors_surface_as_config_errors():
    pytest.importorskip("jlearn.reach")
    with pytest.raises(app.ConfigError, match="cluster_radius"):
        app.to_reach_config(_compose(["experiment.cluster_radius=[4,9]"]))


def _cli(*args, timeout=120):
    env = dict(os.environ, HYDRA_FULL_ERROR="")
    env.pop("HYDRA_FULL_ERROR")
    return subprocess.run([sys.executable, "-m", "jlearn", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.parametrize("override,message", [
    ("experiment.tool=1", "Key 'tool' not in 'ReachExperimentConf'"),
    ("experiment.runs=abc", "Value 'abc' of type 'str' could not be converted to Integer"),
    ("method=newton", "Could not find 'method/newton'"),
    ("experiment.tol=-1", "jlearn: invalid config: experiment.tol must be > 0, got -1.0"),
])
def test_bad_overrides_give_a_clear_message(tmp_path, override, message):
    r = _cli(override, f"hydra.sweep.dir={tmp_path}")
    assert r.returncode != 0
    assert message in r.stderr
    assert "Traceback" not in r.stderr
    assert not any(tmp_path.glob("*/results.npz"))


def test_is_complete_checks_config_and_fields(tmp_path):
    import numpy as np

    p = str(tmp_path / "results.npz")
    sig = {"experiment": {"tol": 0.15}}
    assert not app.is_complete(p, sig)
    app.save_npz(p, {"moves": np.ones((1, 2, 3))}, {"signature": sig})
    assert app.is_complete(p, sig, ("moves",))
    assert not app.is_complete(p, sig, ("moves", "reached"))
    assert not app.is_complete(p, {"experiment": {"tol": 0.1}}, ("moves",))
    with open(p, "r+b") as f:  # a half-written file never counts as done
        f.truncate(os.path.getsize(p) // 2)
    assert not app.is_complete(p, sig, ("moves",))
    assert not list(tmp_path.glob("*.tmp*"))


def test_run_keys_do_not_depend_on_the_run_count():
    import numpy as np

    k10, ids10 = app.run_keys(0, 0, 10)
    k3, ids3 = app.run_keys(0, 4, 3)
    assert np.array_equal(np.asarray(k10)[4:7], np.asarray(k3))
    assert list(ids3) == [4, 5, 6]
    assert np.asarray(k10).shape == (10, 2)


def test_signature_is_config_and_code(monkeypatch):
    s = app.signature(_compose())
    # settings that do not change the numbers do not change the signature
    assert app.signature(_compose(["progress=false", "report.n_boot=500", "resume=false",
                                   "jax.cache_dir=/elsewhere", "sweep_name=other"])) == s
    assert app.signature(_compose(["experiment.tol=0.2"])) != s
    assert app.signature(_compose(["method=naive"])) != s
    monkeypatch.setattr(app, "code_hash", lambda: "edited")
    assert app.signature(_compose()) != s
