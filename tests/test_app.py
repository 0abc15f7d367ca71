"""The Hydra app: every config group and sweep composes and converts to the experiment's
dataclass (the one config source), job folders are named by their overrides under outputs/,
the lock, the resume checks and the report's failure exit. Jobs here run in-process on a
stand-in for `reach.run_batch` (arrays of the right shapes), so nothing compiles."""

import dataclasses
import itertools
import os
import re
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from jlearn import app, reach, results, source
from jlearn.runner import programs

ROOT = os.path.dirname(app.CONFIG_DIR)
SWEEPS = app.SWEEPS_DIR
GROUPS = ("experiment", "arm", "method", "noise", "lwpr", "learner", "world")
TINY = ["experiment.cluster_angles=[100,190]", "experiment.n_per_cluster=2",
        "experiment.max_moves=10", "experiment.runs=2", "progress=false"]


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


METHODS = ["lm", "naive", "integrated", "integrated_once", "integrated_model"]


def test_default_config_is_the_chapters_sweep_under_outputs():
    c = _compose(hydra=True)
    assert c.hydra.mode.name == "MULTIRUN"
    assert c.hydra.sweeper.params["method"].split(",") == METHODS
    assert list(c.noise.levels) == [0.005, 0.03, 0.06]
    assert c.experiment.runs == 10 and c.experiment.max_moves == 100
    assert c.experiment.precision == "float64" and c.arm.wrap == "all"
    assert c.hydra.sweep.dir == "outputs/reach/paper"
    assert c.hydra.callbacks.jlearn._target_ == "jlearn.app.JLearnCallback"
    # an explicit output option writes the committed references
    assert _compose(["out=results/reach/paper"], hydra=True).hydra.sweep.dir == \
        "results/reach/paper"


def test_single_jobs_get_a_folder_named_by_their_overrides():
    c = _compose(["method=naive", "experiment.runs=5", "hydra.mode=RUN", "progress=false"],
                 hydra=True)
    assert c.hydra.run.dir == "outputs/reach/paper/experiment.runs=5,method=naive"
    c2 = _compose(["method=naive", "experiment.runs=6", "hydra.mode=RUN"], hydra=True)
    assert c2.hydra.run.dir != c.hydra.run.dir
    assert _compose(["hydra.mode=RUN"], hydra=True).hydra.run.dir == \
        "outputs/reach/paper/default"
    d = _compose(["experiment=drive"], hydra=True)
    assert d.hydra.mode.name == "RUN" and d.hydra.run.dir == \
        "outputs/drive/scenario/experiment=drive"


def test_sweep_job_dirs_are_the_launched_folders():
    c = _compose(["out=/x", "experiment.tol=0.1", "progress=false"], hydra=True)
    dirs = app.sweep_job_dirs(c)
    assert dirs == [f"/x/experiment.tol=0.1,method={m}" for m in METHODS]
    assert app.count_jobs(c) == 5
    s = _compose_sweep("ablation_wrap", ["out=/y"])
    assert sorted(app.sweep_job_dirs(s)) == sorted(
        f"/y/arm.wrap={w},method={m}" for m in ("naive", "integrated") for w in ("first", "all"))


@pytest.mark.parametrize("group", GROUPS)
def test_every_group_option_composes_and_converts(group):
    opts = [o for o in _options(group) if not o.endswith("_schema")]
    assert opts
    for opt in opts:
        # lwpr=drive is the driving experiment's (experiment=drive selects it)
        # and arm=kuka_lwr the pose experiment's
        extra = {("lwpr", "drive"): ["experiment=drive"], ("world", "chapter"): ["experiment=drive"],
                 ("world", "random"): ["experiment=drive"],
                 ("arm", "kuka_lwr"): ["experiment=reach_pose"]}.get((group, opt), [])
        cfg = app.experiment_config(_compose([*extra, f"{group}={opt}"]))
        assert dataclasses.is_dataclass(cfg)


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


def _field(rc, key, cfg=None):
    if key == "learner":
        return rc.learner
    node, name = key.split(".", 1)
    if node in ("lwpr", "mlp"):
        return getattr(getattr(rc, node), name)
    if cfg is not None and node == "experiment" and not hasattr(rc, name):
        return cfg.experiment[name]  # the app's own values (app.EXTRAS: seeds, first_seed)
    return getattr(rc, {"arm.name": "arm"}.get(key, name))


@pytest.mark.parametrize("sweep", sorted(f[:-5] for f in os.listdir(SWEEPS)
                                         if f.endswith(".yaml")))
def test_every_sweep_file_composes_every_job(sweep):
    """Each job of each named sweep composes and converts to its experiment's config."""
    c = _compose_sweep(sweep)
    kind = c.experiment.name
    assert c.sweep_name == sweep.replace("paper_reach", "paper")
    assert c.hydra.sweep.dir == f"outputs/{kind}/{c.sweep_name}"
    jobs = _sweep_jobs(dict(c.hydra.sweeper.params))
    assert len(jobs) >= 2
    for job in jobs:
        cj = _compose_sweep(sweep, job)
        rc = app.to_reach_config(cj) if kind == "reach" else app.experiment_config(cj)
        for o in job:
            key, val = o.split("=", 1)
            if key == "method":
                assert cj.method.name == val and rc.method == cj.method.method
            else:
                assert str(_field(rc, key, cj)) in (val, str(float(val)) if val[0].isdigit()
                                                    else val)


def test_sweep_sizes_and_methods():
    for name in ("paper_reach", "seeds_100", "seeds_1000"):
        assert _compose_sweep(name).hydra.sweeper.params["method"].split(",") == METHODS
    assert _compose_sweep("seeds_100").experiment.runs == 100
    c = _compose_sweep("seeds_1000")
    assert c.experiment.runs == 1000 and c.jax.platforms is None
    w = _compose_sweep("ablation_wrap")
    assert w.experiment.runs == 100 and len(_sweep_jobs(dict(w.hydra.sweeper.params))) == 4
    assert len(_sweep_jobs(dict(_compose_sweep("ablation_tol").hydra.sweeper.params))) == 8


def _leaves(obj, prefix=""):
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out.update(_leaves(v, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = v
    return out


def test_one_config_source_every_reach_field_reachable():
    """The nodes are generated from ReachConfig: every field (nested LWPRConfig included,
    but n_in/n_out, which the task sets) has a key, and the defaults are ReachConfig's."""
    c = _compose()
    assert app.to_reach_config(c) == reach.ReachConfig()
    data = app.experiment_data(c)
    for path in _leaves(reach.ReachConfig()):
        node = data
        for part in path.split("."):
            if path in ("lwpr.n_in", "lwpr.n_out", "mlp.n_in", "mlp.n_out"):
                break
            assert part in node, f"{path} has no config key"
            node = node[part]
    assert "n_in" not in c.lwpr and "n_out" not in c.lwpr
    rc = app.to_reach_config(_compose([
        "experiment.tol=0.2", "lwpr.init_D=200", "method.fd_h=0.1", "method.w_cut=0.3",
        "experiment.cluster_angles=[10,100]", "arm.limits=2.6", "arm.wrap=first",
        "experiment.precision=float32", "lwpr.max_rfs=64"]))
    assert (rc.tol, rc.lwpr.init_D, rc.fd_h, rc.w_cut) == (0.2, 200.0, 0.1, 0.3)
    assert rc.cluster_angles == (10.0, 100.0) and rc.n_clusters == 2 and rc.limits == 2.6
    assert (rc.wrap, rc.precision, rc.lwpr.max_rfs, rc.lwpr.n_out) == ("first", "float32", 64, 3)


def test_schema_generator_on_nested_dataclasses():
    """Generic: nested dataclasses become nested nodes, tuples of them lists of nodes."""

    @dataclasses.dataclass(frozen=True)
    class Inner:
        a: float = 1.0
        b: str = "x"

    @dataclasses.dataclass(frozen=True)
    class Outer:
        n: int = 3
        inner: Inner = dataclasses.field(default_factory=Inner)
        parts: tuple = (Inner(2.0), Inner(3.0, "y"))
        v: tuple = (1.0, 2.0)

    schema = app.schema_of(Outer, "OuterSchemaForTest")
    node = OmegaConf.structured(schema)
    assert node.inner.a == 1.0 and node.parts[1].b == "y" and list(node.v) == [1.0, 2.0]
    with pytest.raises(Exception):
        node.inner.c = 1  # structured: unknown keys fail
    data = OmegaConf.to_container(node)
    data["inner"]["a"] = 5.0
    got = app.build_dataclass(Outer, data)
    assert got == Outer(inner=Inner(5.0), parts=(Inner(2.0), Inner(3.0, "y")))


@pytest.mark.parametrize("method,kind,jac", [
    ("lm", "lm", None), ("naive", "naive", None), ("integrated", "integrated", "hybrid"),
    ("integrated_once", "integrated", "hybrid_once"),
    ("integrated_model", "integrated", "model"), ("integrated_broyden", "integrated", "broyden"),
    ("integrated_true", "integrated", "true")])
def test_method_options(method, kind, jac):
    rc = app.to_reach_config(_compose([f"method={method}"]))
    assert rc.method == kind and (jac is None or rc.jacobian == jac)


@pytest.mark.parametrize("override,where", [
    ("experiment.tol=-1", "experiment.tol"), ("experiment.max_moves=0", "experiment.max_moves"),
    ("experiment.runs=0", "experiment.runs"), ("method.method=newton", "method.method"),
    ("method.jacobian=exact", "method.jacobian"), ("method.w_cut=1.5", "method.w_cut"),
    ("noise.levels=[-0.1]", "noise.levels"), ("noise.labels=[a,b]", "noise.labels"),
    ("lwpr.init_D=0", "lwpr.init_D"), ("report.n_boot=0", "report.n_boot"),
    ("arm.wrap=some", "arm.wrap"), ("experiment.precision=float16", "experiment.precision"),
    ("experiment.cluster_radius=[6,4]", "experiment.cluster_radius"),
    ("learner.name=svm", "learner.name"), ("mlp.hidden=[0]", "mlp.hidden"),
    ("mlp.optimizer=lbfgs", "mlp.optimizer"), ("mlp.learning_rate=0", "mlp.learning_rate")])
def test_range_checks_name_the_key(override, where):
    with pytest.raises(app.ConfigError, match=where.replace(".", r"\.")):
        app.experiment_config(_compose([override]))


def test_learner_group_picks_the_model_and_mlp_holds_its_settings():
    """learner=lwpr|mlp chooses ReachConfig.learner; mlp.* are MLPConfig's fields over the
    experiment's defaults (n_in, n_out from the task); both are in the job's signature."""
    c = _compose()
    assert c.learner.name == "lwpr" and "n_in" not in c.mlp and "n_out" not in c.mlp
    rc = app.to_reach_config(c)
    assert rc.learner == "lwpr" and rc.mlp == reach.experiment_mlp(3)
    rc = app.to_reach_config(_compose(["learner=mlp", "mlp.hidden=[16,8]", "mlp.window=256",
                                       "method=integrated", "noise=high", "experiment.runs=5"]))
    assert rc.learner == "mlp" and rc.mlp.hidden == (16, 8) and rc.mlp.window == 256
    assert (rc.mlp.n_in, rc.mlp.n_out) == (2, 3) and rc.learner_config() is rc.mlp
    s = app.signature(c)
    assert s["learner"] == {"name": "lwpr"} and s["mlp"]["window"] == reach.experiment_mlp().window
    assert app.signature(_compose(["learner=mlp"])) != s
    assert app.signature(_compose(["mlp.steps_per_sample=2"])) != s
    with pytest.raises(Exception, match="learner/svm"):
        _compose(["learner=svm"])
    with pytest.raises(Exception, match="mlp.n_in"):
        _compose(["mlp.n_in=3"])


def test_learners_sweep_is_methods_by_learners_at_100_runs():
    c = _compose_sweep("learners_reach")
    jobs = _sweep_jobs(dict(c.hydra.sweeper.params))
    assert sorted(jobs) == sorted((f"method={m}", f"learner={ln}") for m in ("naive", "integrated")
                                  for ln in ("lwpr", "mlp"))
    assert c.experiment.runs == 100 and list(c.noise.levels) == [0.005, 0.03, 0.06]
    rcs = [app.to_reach_config(_compose_sweep("learners_reach", list(j))) for j in jobs]
    assert {(r.method, r.learner) for r in rcs} == {(m, ln) for m in ("naive", "integrated")
                                                    for ln in ("lwpr", "mlp")}


def _cli(*args, timeout=180):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run([sys.executable, "-m", "jlearn", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


@pytest.mark.parametrize("override,message", [
    ("experiment.n_targets=5", "jlearn: experiment.n_targets=5: experiment has no key "
     "'n_targets'; its keys: name, runs, seed, first_run, precision, tol,"),
    ("method=newton", "Could not find 'method/newton'"),
    ("experiment.tol=-1", "jlearn: invalid config: experiment.tol: ReachConfig.tol=-1.0"),
])
def test_bad_overrides_give_a_clear_message(tmp_path, override, message):
    r = _cli(override, f"out={tmp_path}")
    assert r.returncode != 0
    assert message in r.stderr
    assert "Traceback" not in r.stderr and "To append to your config" not in r.stderr
    assert not list(tmp_path.rglob(results.RESULTS_FILE))


def test_an_unknown_key_is_told_the_keys_there():
    """Set or added (`+`), a key that its node lacks fails naming the node's keys, before
    anything runs."""
    from hydra.errors import ConfigCompositionException

    with app.unknown_keys_named():
        with pytest.raises(ConfigCompositionException,
                           match=r"lwpr.init_d=1: lwpr has no key 'init_d'; its keys: max_rfs, "):
            _compose(["lwpr.init_d=1"])
        with pytest.raises(ConfigCompositionException, match=r"the config has no key 'runs'"):
            _compose(["runs=2"])
    for added, msg in (("+experiment.n_targets=5", "experiment.n_targets: experiment has no "
                        "key 'n_targets'; its keys: name, runs, seed, first_run, precision"),
                       ("+noise.level=0.1", "noise.level: noise has no key 'level'; its keys: "
                        "levels, labels"),
                       ("+zzz=1", "zzz: the config has no key 'zzz'; its keys: experiment,")):
        with pytest.raises(app.ConfigError, match=re.escape(msg)):
            app.experiment_config(_compose([added]))


def test_help_describes_jlearn_and_hides_schemas():
    r = _cli("--help")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for want in ("What `jlearn` with no arguments does", "outputs/", "Resume",
                 "hydra/launcher", "integrated_once", "drive_chapter", "arm.wrap"):
        assert want in out, want
    assert "_schema" not in out.split("The composed config")[0]
    assert "Failed to import warp" not in out + r.stderr
    for group in GROUPS:  # every option a user can pick is named
        for opt in _options(group):
            if not opt.endswith("_schema"):
                assert opt in out, (group, opt)
    assert "jlearn -cn NAME" in out and "sweeps/README.md" in out  # which lists every sweep
    listed = open(os.path.join(SWEEPS, "README.md")).read()
    for sweep in (f for f in os.listdir(SWEEPS) if f.endswith(".yaml")):
        assert f"`{sweep}`" in listed, sweep


def test_signature_is_config_and_code(monkeypatch):
    s = app.signature(_compose())
    assert app.signature(_compose(["progress=false", "report.n_boot=500", "resume=false",
                                   "jax.cache_dir=/elsewhere", "sweep_name=other",
                                   "out=/tmp/x"])) == s
    for o in ("experiment.tol=0.2", "method=naive", "arm.wrap=first", "lwpr.init_D=800",
              "experiment.precision=float32", "kernel=xla"):
        assert app.signature(_compose([o])) != s, o
    monkeypatch.setattr(app.identity, "code_hash", lambda kind, arm=None: "edited")
    assert app.signature(_compose()) != s


def test_run_keys_do_not_depend_on_the_run_count():
    k10, ids10 = app.run_keys(0, 0, 10)
    k3, ids3 = app.run_keys(0, 4, 3)
    assert np.array_equal(np.asarray(k10)[4:7], np.asarray(k3))
    assert list(ids3) == [4, 5, 6]


# --------------------------------------------------------------------------- jobs, in-process


def fake_arrays(S, R, T, max_moves, tol, seed=0):
    """Arrays with a reaching job's shapes and consistent values (results.check_protocol:
    a target not reached takes max_moves, targets the same at every noise level)."""
    rng = np.random.default_rng(seed)
    error = rng.uniform(0, 2 * tol, (S, R, T))
    reached = error <= tol
    moves = np.where(reached, rng.integers(1, max_moves + 1, (S, R, T)), max_moves).astype(np.int32)
    targets = np.broadcast_to(rng.normal(size=(1, R, T, 2)), (S, R, T, 2))
    return dict(moves=moves, error=error, true_error=error * 0.9, reached=reached,
                n_updates=np.cumsum(moves, axis=-1).astype(np.int32),
                n_rfs=np.full((S, R, T), 7, np.int32), targets=targets,
                cluster=np.broadcast_to(np.arange(T) % 2, (S, R, T)).astype(np.int32),
                n_overflow=np.zeros((S, R), np.int32))


@pytest.fixture
def fake_batch(monkeypatch):
    calls = []

    def run_batch(cfg, keys, sigmas, progress=None, lanes="auto", fused=True):
        calls.append(cfg)
        a = fake_arrays(len(sigmas), len(keys), cfg.n_targets, cfg.max_moves, cfg.tol,
                        seed=len(calls))
        return reach.ReachResult(**a)

    monkeypatch.setattr(reach, "run_batch", run_batch)
    return calls


@pytest.mark.parametrize("tty,progress,drawn", [(False, True, False), (True, True, True),
                                                 (True, False, False)])
def test_progress_bars_only_on_a_terminal(tmp_path, monkeypatch, tty, progress, drawn):
    """progress=true draws the bar only where stderr is a terminal (no escape codes in a
    redirected log); progress=false never."""
    import io

    callbacks = []

    def run_batch(cfg, keys, sigmas, progress=None, lanes="auto", fused=True):
        callbacks.append(progress)
        if progress is not None:
            progress(1, cfg.n_targets)
        return reach.ReachResult(**fake_arrays(len(sigmas), len(keys), cfg.n_targets,
                                               cfg.max_moves, cfg.tol))

    monkeypatch.setattr(reach, "run_batch", run_batch)
    err = io.StringIO()
    err.isatty = lambda: tty
    monkeypatch.setattr(sys, "stderr", err)
    cfg = _compose([*(o for o in TINY if not o.startswith("progress=")), "method=naive",
                    f"progress={str(progress).lower()}"])
    app.run_reach(cfg, str(tmp_path / "job"))
    assert (callbacks[0] is not None) == drawn
    assert ("naive targets" in err.getvalue()) == drawn


def _job(tmp_path, extra=()):
    cfg = _compose([*TINY, "method=naive", *extra])
    return cfg, str(tmp_path / "job")


def test_resume_skips_a_finished_job(tmp_path, fake_batch, capsys):
    cfg, d = _job(tmp_path)
    assert not app.run_reach(cfg, d)["skipped"] and len(fake_batch) == 1
    arrays, meta = results.validate(os.path.join(d, results.RESULTS_FILE))
    assert arrays["moves"].shape == (3, 2, 4)
    assert meta["precision"] == "float64" and meta["config"]["precision"] == "float64"
    assert meta["config"]["lwpr"]["init_D"] == 400.0 and meta["wrap"] == "all"
    sarr, smeta = results.load_summary(os.path.join(d, results.SUMMARY_FILE))
    np.testing.assert_array_equal(sarr["moves"], arrays["moves"])
    assert smeta["signature"] == meta["signature"]
    assert app.run_reach(cfg, d)["skipped"] and len(fake_batch) == 1
    assert "finished results" in capsys.readouterr().out
    os.remove(os.path.join(d, results.SUMMARY_FILE))  # a finished job writes a missing summary
    assert app.run_reach(cfg, d)["skipped"] and len(fake_batch) == 1
    assert results.summary_current(d, meta)
    # another config in the same folder is redone, and the log says why
    cfg2, _ = _job(tmp_path, ["experiment.tol=0.2"])
    assert not app.run_reach(cfg2, d)["skipped"] and len(fake_batch) == 2
    assert "signature differs" in capsys.readouterr().out


@pytest.mark.parametrize("edit,why", [
    (lambda a: a["moves"].__setitem__((0, 0, 0), -1), "moves has negative values"),
    (lambda a: a["moves"].__setitem__((0, 0, 0), 11), "moves exceed max_moves=10"),
    (lambda a: a["reached"].__setitem__((0, 0, 0), ~a["reached"][0, 0, 0]),
     "reached disagrees with error <= tol"),
    (lambda a: a.__setitem__("moves", a["moves"][:, :1]), "moves has shape (3, 1, 4)"),
    (lambda a: a.__setitem__("n_rfs", -a["n_rfs"]), "n_rfs has negative values"),
    (lambda a: a.pop("cluster"), "missing arrays ['cluster']"),
])
def test_resume_redoes_a_file_that_fails_its_checks(tmp_path, fake_batch, capsys, edit, why):
    cfg, d = _job(tmp_path)
    app.run_reach(cfg, d)
    p = os.path.join(d, results.RESULTS_FILE)
    arrays, meta = results.load(p)
    edit(arrays)
    results.save(p, arrays, meta)
    capsys.readouterr()
    assert not app.run_reach(cfg, d)["skipped"] and len(fake_batch) == 2
    out = capsys.readouterr().out
    assert "redoing the job" in out and why in out and p in out
    results.validate(p)  # the redone file passes


def test_resume_redoes_a_truncated_file(tmp_path, fake_batch, capsys):
    cfg, d = _job(tmp_path)
    app.run_reach(cfg, d)
    p = os.path.join(d, results.RESULTS_FILE)
    with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) // 2)
    assert not app.run_reach(cfg, d)["skipped"]
    assert "unreadable results file" in capsys.readouterr().out
    assert not [f for f in os.listdir(d) if ".tmp" in f]


def test_a_locked_job_folder_waits_then_resumes(tmp_path, fake_batch, capsys):
    """Two writers of one folder never interleave: the second waits for the lock, then finds
    the first one's finished results and skips."""
    cfg, d = _job(tmp_path)
    events = []
    entered = threading.Event()

    def first():
        with app.job_lock(d):
            entered.set()
            events.append("first in")
            time.sleep(0.5)
            app.run_reach(cfg, d)
            events.append("first out")

    t = threading.Thread(target=first)
    t.start()
    entered.wait(5)
    with app.job_lock(d):
        events.append("second in")
        r = app.run_reach(cfg, d)
    t.join()
    assert events == ["first in", "first out", "second in"]
    assert r["skipped"] and len(fake_batch) == 1
    assert "being written by another process; waiting" in capsys.readouterr().out


def test_a_job_lock_excludes_and_leaves_no_file(tmp_path):
    """Writers contending for one folder hold it one at a time (each removes the lock file
    before unlocking, and a waiter that locked a removed file tries again), and the folder
    keeps no lock file after them."""
    d = str(tmp_path / "job")
    inside, overlaps = [], []

    def writer():
        for _ in range(8):
            with app.job_lock(d, poll=0.001):
                inside.append(1)
                overlaps.append(len(inside))
                time.sleep(0.002)
                inside.pop()

    threads = [threading.Thread(target=writer) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(overlaps) == 32 and max(overlaps) == 1
    assert os.listdir(d) == []


def test_a_lock_timeout_gives_up_with_a_message(tmp_path):
    d = str(tmp_path / "job")
    entered, release = threading.Event(), threading.Event()

    def hold():
        with app.job_lock(d):
            entered.set()
            release.wait(5)

    t = threading.Thread(target=hold)
    t.start()
    entered.wait(5)
    try:
        with pytest.raises(app.LockTimeout):
            with app.job_lock(d, timeout=0.2):
                pass
    finally:
        release.set()
        t.join()


def _sweep(tmp_path, fake_batch, methods=("lm", "naive")):
    """Run the jobs of a tiny sweep in-process; returns (hydra config, job dirs)."""
    cfg = _compose([*TINY, f"out={tmp_path}", f"hydra.sweeper.params.method='{','.join(methods)}'",
                    "report.n_boot=50", "report.plots=false"], hydra=True)
    dirs = app.sweep_job_dirs(cfg)
    for m, d in zip(methods, dirs):
        app.run_reach(_compose([*TINY, f"method={m}"]), d)
    return cfg, dirs


def test_a_sweeps_report_covers_exactly_its_jobs(tmp_path, fake_batch):
    cfg, dirs = _sweep(tmp_path, fake_batch)
    stray = tmp_path / "experiment.runs=5,method=naive"  # a single job in the same folder
    app.run_reach(_compose([*TINY, "method=naive", "experiment.runs=3"]), str(stray))
    app.JLearnCallback().on_multirun_end(cfg)
    md = open(tmp_path / "report" / "report.md").read()
    assert "from 2 job(s)" in md and "runs=5" not in md.split("## ")[0]
    assert oct(os.stat(tmp_path / "report").st_mode & 0o777) == "0o755"


def test_a_failing_report_is_an_error_naming_the_file(tmp_path, fake_batch):
    cfg, dirs = _sweep(tmp_path, fake_batch)
    cb = app.JLearnCallback()
    cb.on_multirun_end(cfg)
    before = open(tmp_path / "report" / "report.md").read()
    p = os.path.join(dirs[1], results.RESULTS_FILE)
    with open(p, "r+b") as f:
        f.truncate(100)
    with pytest.raises(SystemExit) as e:
        cb.on_multirun_end(cfg)
    assert "report failed" in str(e.value) and p in str(e.value)
    # the previous report stands whole, and no temporary folder is left
    assert open(tmp_path / "report" / "report.md").read() == before
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".report")]
    os.remove(p)  # a job of the sweep without results is an error too
    with pytest.raises(SystemExit, match="results.npz: no such file"):
        cb.on_multirun_end(cfg)


def test_run_mode_report_is_the_jobs_own(tmp_path, fake_batch):
    over = [*TINY, f"out={tmp_path}", "method=naive", "report.n_boot=50", "report.plots=false"]
    cfg = _compose([*over, "hydra.mode=RUN"], hydra=True)
    assert cfg.hydra.run.dir.startswith(str(tmp_path))
    app.run_reach(_compose(over), cfg.hydra.run.dir)
    app.JLearnCallback().on_run_end(cfg)
    md = open(os.path.join(cfg.hydra.run.dir, "report", "report.md")).read()
    assert "from 1 job(s)" in md


def _imports(path):
    import ast

    tree = ast.parse(open(path).read())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_layers_nothing_imports_app():
    """app -> experiments -> kernels: no module imports app; report and results are the
    outside's shared code; drive plots do not import the scenario."""
    pkg = os.path.join(ROOT, "jlearn")
    for d, _, files in os.walk(pkg):
        for f in files:
            p = os.path.join(d, f)
            rel = os.path.relpath(p, pkg)
            if not f.endswith(".py") or rel.split(os.sep)[0] == "app" or rel == "__main__.py":
                continue
            assert "jlearn.app" not in _imports(p), rel
    assert not any("protocols" in m for m in _imports(os.path.join(pkg, "report", "drive",
                                                                   "plots.py")))
    assert "jlearn.results" in _imports(os.path.join(pkg, "report", "__init__.py"))
    for proto in (os.path.join(pkg, "reach.py"), os.path.join(pkg, "protocols", "drive.py")):
        src = open(proto).read()
        assert "savefig" not in src and "np.savez" not in src and "open(" not in src, proto


def test_code_files_follow_each_experiments_imports():
    reach, drive = app.code_files("reach"), app.code_files("drive")
    for f in ("reach.py", "control/lm.py", "worlds/arm.py", "learners/lwpr/rule.py",
              "learners/lwpr/engine.py", "worlds/models/planar3.xml"):
        assert f in reach, f
    for f in ("protocols/drive.py", "worlds/drive/camera.py", "worlds/gist.py", "worlds/pca.py",
              "learners/lwpr/rule.py"):
        assert f in drive, f
    assert "reach.py" not in drive and "protocols/drive.py" not in reach
    assert not any(f.startswith(("report", "app/")) or f == "results.py" for f in reach + drive)
    assert app.code_hash("reach") != app.code_hash("drive")
    assert app.code_files("reach", "planar3") == [f for f in reach if not f.endswith(
        ".xml") or f == "worlds/models/planar3.xml"]
    with pytest.raises(ValueError, match="'nope'"):
        app.code_files("nope")


def test_one_code_identity_for_results_and_kept_programs(tmp_path, monkeypatch):
    """A job's signature and the kept programs' keys read one code identity (jlearn.source):
    every experiment's files are among the programs' files; editing a report or the app
    keeps both, editing the protocol changes both."""
    assert programs.source_hash() == source.digest()
    pkg = tmp_path / "jlearn"
    shutil.copytree(source.ROOT, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(source, "ROOT", str(pkg))
    source.files.cache_clear()
    try:
        every = set(source.files())
        assert not any(f.startswith(("app/", "report/")) or f == "results.py" for f in every)
        for kind in app.identity.ENTRY:
            assert set(app.code_files(kind)) <= every, kind
        before = source.digest(), app.code_hash("reach"), app.code_hash("drive")
        for rel in ("report/__init__.py", "app/jobs.py", "report/stats.py",
                    "report/drive/metrics.py"):
            with open(pkg / rel, "a") as fh:
                fh.write("\n# edited\n")
        assert (source.digest(), app.code_hash("reach"), app.code_hash("drive")) == before
        with open(pkg / "reach.py", "a") as fh:
            fh.write("\n# edited\n")
        after = source.digest(), app.code_hash("reach"), app.code_hash("drive")
        assert after[0] != before[0] and after[1] != before[1] and after[2] == before[2]
    finally:
        source.files.cache_clear()


def test_noise_levels_are_declared_once_in_the_noise_group():
    """NoiseConf declares no levels of its own: the noise group's files do (paper: the
    chapter's three levels, the default)."""
    assert all(f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
               for f in dataclasses.fields(app.NoiseConf))
    for option in _options("noise"):
        want = OmegaConf.load(os.path.join(app.CONFIG_DIR, "noise", f"{option}.yaml"))
        got = _compose([f"noise={option}"]).noise
        assert OmegaConf.to_container(got) == OmegaConf.to_container(want), option
    assert list(_compose().noise.levels) == list(OmegaConf.load(
        os.path.join(app.CONFIG_DIR, "noise", "paper.yaml")).levels)


@pytest.mark.parametrize("version", [(0, 10, 2), (0, 11, 2)])
def test_cpu_fusion_flag_follows_the_experiment(monkeypatch, version):
    """jax.cpu_fusion_emitters: null turns XLA's CPU fusion emitters off for the pose
    experiment only; false turns them off anywhere; a setting already in XLA_FLAGS wins.
    With a jaxlib whose XLA has no such flag (0.11.1 on) nothing is set, false is a config
    error and the flag in XLA_FLAGS is named instead of XLA aborting."""
    monkeypatch.setattr(app.backend, "_jaxlib_version", lambda: version)
    known = version < (0, 11, 1)
    assert app.cpu_fusion_flag_known() == known
    for enabled, kind, want_off in ((None, "reach_pose", True), (None, "reach", False),
                                    (None, "drive", False), (False, "reach", True),
                                    (True, "reach_pose", False)):
        monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
        app.cpu_fusion_flag(enabled, kind)
        flags = os.environ["XLA_FLAGS"]
        assert flags.startswith("--xla_dump_to=/tmp/x")
        assert (app.NO_CPU_FUSION_EMITTERS in flags) == (want_off and known), (enabled, kind)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    if known:
        app.cpu_fusion_flag(None, "reach_pose")
        assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
        assert app.JaxConf(cpu_fusion_emitters=False).cpu_fusion_emitters is False
    else:
        with pytest.raises(app.ConfigError, match="XLA_FLAGS holds --xla_cpu_use_fusion"):
            app.cpu_fusion_flag(None, "reach")
        with pytest.raises(app.ConfigError, match=r"jax.cpu_fusion_emitters must be true or "
                                                  r"null with jaxlib 0.11.2 .*got False"):
            app.JaxConf(cpu_fusion_emitters=False)
    with pytest.raises(app.ConfigError, match="jax.cpu_fusion_emitters"):
        app.JaxConf(cpu_fusion_emitters="off")


def test_cpu_fusion_flag_table_matches_the_installed_xla():
    """CPU_FUSION_FLAG_REMOVED_IN against the installed XLA: a process given the flag starts a
    CPU backend exactly where the table says the flag is known (else XLA aborts it), and the
    pose experiment's setup starts one on either."""
    code = "import jax.numpy as jnp; print(float(jnp.ones(3).sum()))"
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": app.NO_CPU_FUSION_EMITTERS}
    raw = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert (raw.returncode == 0) == app.cpu_fusion_flag_known(), raw.stderr[-500:]
    if raw.returncode:
        assert "Unknown flag in XLA_FLAGS" in raw.stderr
    setup = ("import os; from jlearn import app; "
             "app.setup_jax(app.JaxConf(cache_dir=None), app.BASIC_LAUNCHER, 'reach_pose'); "
             "print(os.environ.get('XLA_FLAGS', '')); " + code)
    env.pop("XLA_FLAGS")
    run = subprocess.run([sys.executable, "-c", setup], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-500:]
    assert run.stdout.split("\n")[:2] == [
        app.NO_CPU_FUSION_EMITTERS if app.cpu_fusion_flag_known() else "", "3.0"]


def test_lanes_value_is_checked_with_the_config():
    app.validate(_compose(["lanes=loop"]))
    with pytest.raises(app.ConfigError, match="lanes must be one of"):
        app.validate(_compose(["lanes=lockstep"]))


def test_kernel_value_is_checked_and_reaches_the_runner(tmp_path, monkeypatch):
    """kernel=xla reaches run_batch as fused=False (the default kernel=fused as True) and is
    recorded in the job's metadata; another value is a config error."""
    with pytest.raises(app.ConfigError, match="kernel must be one of.*'cxx'"):
        app.validate(_compose(["kernel=cxx"]))
    seen = []

    def run_batch(cfg, keys, sigmas, progress=None, lanes="auto", fused=True):
        seen.append(fused)
        return reach.ReachResult(**fake_arrays(len(sigmas), len(keys), cfg.n_targets,
                                               cfg.max_moves, cfg.tol))

    monkeypatch.setattr(reach, "run_batch", run_batch)
    for kernel, fused in (("xla", False), ("fused", True)):
        out = tmp_path / kernel
        app.run_reach(_compose([*TINY, "method=naive", f"kernel={kernel}"]), str(out))
        assert seen[-1] is fused
        _, meta = results.load(str(out / "results.npz"))
        assert meta["kernel"] == kernel


def test_duplicate_noise_labels_are_rejected_before_anything_runs():
    with pytest.raises(app.ConfigError, match=r"noise.labels must be distinct labels .*got "
                                              r"\['low', 'low', 'low'\]"):
        app.validate(_compose(["noise.labels=[low,low,low]"]))
    app.validate(_compose(["noise.labels=[a,b,c]"]))
