"""The Hydra application `jlearn`: structured-config schemas, one job, resume and the report hook.

`jlearn` with no arguments runs the chapter's reaching reproduction (section 4.1): methods
lm, naive, integrated (hybrid Jacobian) and integrated_model, each a Hydra job, and inside
each job 3 noise levels x 10 runs vmapped into one compiled `reach.run_batch` call. When the
multirun ends, `JLearnCallback` writes the report (tables and plots) over the sweep dir.

Schemas are dataclasses registered in Hydra's ConfigStore, so a typo or a wrong type fails
at composition; `__post_init__` range-checks every value before anything imports JAX.
"""

import dataclasses
import json
import os
import shlex
import sys
import time
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import hydra
import numpy as np
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import MISSING, DictConfig, OmegaConf, open_dict

CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
RESULTS_FILE = "results.npz"
CONFIG_FILE = "config.yaml"
BASIC_LAUNCHER = "hydra._internal.core_plugins.basic_launcher.BasicLauncher"
# Overrides that change neither the numbers nor the job's identity (left out of dir names/tags).
NEUTRAL_KEYS = ("hydra", "progress", "report", "jax", "resume")


class ConfigError(ValueError):
    """A config value out of range (raised before anything compiles)."""


def _check(ok: bool, name: str, value: Any, want: str) -> None:
    if not ok:
        raise ConfigError(f"{name} must be {want}, got {value!r}")


# --------------------------------------------------------------------------- schemas


@dataclass
class ArmConf:
    """The arm (reach-protocol.md, "The arm"): an MJCF model shipped in jlearn/models."""

    name: str = "planar3"  # -> ReachConfig.arm
    limits: Optional[float] = None  # null: joints 2.. unlimited; else clipped to +-limits rad

    def __post_init__(self):
        _check(bool(self.name), "arm.name", self.name, "a model name")
        _check(self.limits is None or self.limits > 0, "arm.limits", self.limits, "> 0 or null")


@dataclass
class MethodConf:
    """One reaching method and its LM settings (reach-protocol.md, "The methods")."""

    name: str = "integrated"  # label of the job in the report
    method: str = "integrated"  # lm | naive | integrated
    jacobian: str = "hybrid"  # hybrid | model | broyden | true (integrated only)
    damping: str = "diag"  # diag (eq. 5) | levenberg
    lam0: float = 1.0  # initial LM damping of every target
    fd_h: float = 0.2  # forward-difference probe step (rad)
    w_cut: float = 0.2  # activation the model must reach to predict (eq. 7)
    fd_lam_reset: bool = False  # hybrid: restart lambda at lam0 with the FD estimate
    ascent_steps: int = 8  # bounded gradient-ascent steps of eq. 6-7
    bisect_steps: int = 8  # bisection steps onto the w_cut level set

    def __post_init__(self):
        _check(bool(self.name), "method.name", self.name, "a label")
        _check(self.method in ("lm", "naive", "integrated"), "method.method", self.method,
               "one of lm, naive, integrated")
        _check(self.jacobian in ("hybrid", "model", "broyden", "true"), "method.jacobian",
               self.jacobian, "one of hybrid, model, broyden, true")
        _check(self.damping in ("diag", "levenberg"), "method.damping", self.damping,
               "one of diag, levenberg")
        _check(self.lam0 > 0, "method.lam0", self.lam0, "> 0")
        _check(self.fd_h > 0, "method.fd_h", self.fd_h, "> 0")
        _check(0 < self.w_cut < 1, "method.w_cut", self.w_cut, "in (0, 1)")
        _check(self.ascent_steps >= 0, "method.ascent_steps", self.ascent_steps, ">= 0")
        _check(self.bisect_steps >= 0, "method.bisect_steps", self.bisect_steps, ">= 0")


@dataclass
class NoiseConf:
    """Measurement noise levels, vmapped inside one job (reach-protocol.md: 0.005/0.03/0.06)."""

    levels: List[float] = field(default_factory=lambda: [0.005, 0.03, 0.06])
    labels: List[str] = field(default_factory=lambda: ["low", "medium", "high"])

    def __post_init__(self):
        _check(len(self.levels) >= 1, "noise.levels", self.levels, "a non-empty list")
        _check(all(s >= 0 for s in self.levels), "noise.levels", self.levels, ">= 0 each")
        _check(len(self.labels) == len(self.levels), "noise.labels", self.labels,
               f"a list of {len(self.levels)} labels (one per level)")


@dataclass
class LWPRConf:
    """LWPR settings of the reaching experiment (reach-protocol.md, "LWPR settings")."""

    init_D: float = 400.0  # initial distance metric, times I (normalised units)
    init_alpha: float = 50.0
    w_gen: float = 0.2
    norm_in: float = 15.0  # dm: the reach diameter
    norm_out: float = 1.0
    diag_only: bool = True
    meta: bool = False
    update_D: bool = True
    max_rfs: int = 128
    cutoff: float = 0.001  # prediction / Jacobian cutoff

    def __post_init__(self):
        _check(self.init_D > 0, "lwpr.init_D", self.init_D, "> 0")
        _check(self.init_alpha > 0, "lwpr.init_alpha", self.init_alpha, "> 0")
        _check(0 < self.w_gen < 1, "lwpr.w_gen", self.w_gen, "in (0, 1)")
        _check(self.norm_in > 0, "lwpr.norm_in", self.norm_in, "> 0")
        _check(self.norm_out > 0, "lwpr.norm_out", self.norm_out, "> 0")
        _check(self.max_rfs >= 1, "lwpr.max_rfs", self.max_rfs, ">= 1")
        _check(self.cutoff >= 0, "lwpr.cutoff", self.cutoff, ">= 0")


@dataclass
class ReachExperimentConf:
    """The reaching protocol (reach-protocol.md, "Protocol of one run") and the run axis."""

    name: str = "reach"
    tol: float = 0.15  # reached when the measured error <= tol (dm)
    max_moves: int = 100  # movement cap per target (shapes the means: report it)
    n_init: int = 15  # initial training set, uniform in a box of joint space (not counted)
    init_center: List[float] = field(default_factory=lambda: [0.3, 0.9, 0.9])
    init_halfwidth: float = 0.15
    cluster_angles: List[float] = field(default_factory=lambda: [100.0, 190.0, 280.0, 10.0])
    cluster_radius: List[float] = field(default_factory=lambda: [4.0, 6.0])
    cluster_jitter: float = 10.0  # +- degrees per run
    disc_radius: float = 0.6
    n_per_cluster: int = 50
    runs: int = 10  # runs per (method, noise level), vmapped
    seed: int = 0  # run i uses fold_in(PRNGKey(seed), first_run + i): same targets for all methods
    first_run: int = 0

    def __post_init__(self):
        _check(self.tol > 0, "experiment.tol", self.tol, "> 0")
        _check(self.max_moves >= 1, "experiment.max_moves", self.max_moves, ">= 1")
        _check(self.n_init >= 0, "experiment.n_init", self.n_init, ">= 0")
        _check(self.init_halfwidth >= 0, "experiment.init_halfwidth", self.init_halfwidth, ">= 0")
        _check(len(self.cluster_angles) >= 1, "experiment.cluster_angles", self.cluster_angles,
               "a non-empty list")
        _check(len(self.cluster_radius) == 2 and 0 <= self.cluster_radius[0]
               <= self.cluster_radius[1], "experiment.cluster_radius", self.cluster_radius,
               "[min, max] with 0 <= min <= max")
        _check(self.cluster_jitter >= 0, "experiment.cluster_jitter", self.cluster_jitter, ">= 0")
        _check(self.disc_radius >= 0, "experiment.disc_radius", self.disc_radius, ">= 0")
        _check(self.n_per_cluster >= 1, "experiment.n_per_cluster", self.n_per_cluster, ">= 1")
        _check(self.runs >= 1, "experiment.runs", self.runs, ">= 1")
        _check(self.seed >= 0, "experiment.seed", self.seed, ">= 0")
        _check(self.first_run >= 0, "experiment.first_run", self.first_run, ">= 0")


@dataclass
class ReportConf:
    """What the report computes (stats.py) and whether the multirun writes it."""

    enabled: bool = True
    last_n: int = 100  # the chapter's "last 100 evaluation points"
    n_boot: int = 10000
    plots: bool = True

    def __post_init__(self):
        _check(self.last_n >= 1, "report.last_n", self.last_n, ">= 1")
        _check(self.n_boot >= 100, "report.n_boot", self.n_boot, ">= 100")


@dataclass
class JaxConf:
    """JAX process settings, applied before JAX is imported."""

    platforms: Optional[str] = "cpu"  # null: JAX picks (GPU if present)
    cache_dir: Optional[str] = "~/.cache/jlearn/jax"  # persistent compilation cache; null: off
    preallocate: Optional[bool] = None  # null: false under multi-process launchers
    x64: bool = False

    def __post_init__(self):
        _check(self.platforms is None or bool(self.platforms), "jax.platforms", self.platforms,
               "a platform list such as cpu or cuda, or null")


@dataclass
class JLearnConf:
    """The primary config. `experiment` is typed by its group's own schema."""

    experiment: Any = MISSING
    arm: ArmConf = field(default_factory=ArmConf)
    method: MethodConf = field(default_factory=MethodConf)
    noise: NoiseConf = field(default_factory=NoiseConf)
    lwpr: LWPRConf = field(default_factory=LWPRConf)
    report: ReportConf = field(default_factory=ReportConf)
    jax: JaxConf = field(default_factory=JaxConf)
    sweep_name: str = "paper"
    progress: bool = True
    resume: bool = True  # skip a job whose complete results (same config) are on disk


# --------------------------------------------------------------------------- drive schema
# The driving scenario's DriveConfig nests frozen dataclasses (car, camera, teacher, gist,
# operator) and a tuple of Phase; its schema is generated from it, field by field, so that
# every DriveConfig field is an `experiment.<field>` (nested: experiment.car.speed).

_PRIMITIVES = (bool, int, float, str)
DRIVE_EXTRA = (("name", str, "drive"), ("seeds", int, 1), ("seed", int, 0))


def _hydra_type(hint: Any, value: Any) -> Any:
    """The Hydra type of a field: its annotation when primitive (or Optional of one),
    else the type of its default."""
    t = None
    if hint in _PRIMITIVES:
        t = hint
    else:
        args = typing.get_args(hint)
        if len(args) == 2 and type(None) in args:
            other = args[0] if args[1] is type(None) else args[1]
            if other in _PRIMITIVES:
                return Optional[other]
    if t is None:
        t = type(value) if isinstance(value, _PRIMITIVES) else Any
    return Optional[t] if value is None and t is not Any else t


def _export(cls: type) -> type:
    """Make a generated schema importable as jlearn.app.<name> (configs are pickled)."""
    cls.__module__ = __name__
    cls.__qualname__ = cls.__name__
    globals()[cls.__name__] = cls
    return cls


def _field_default(f: dataclasses.Field, default, missing):
    """A dataclass field's value in `default` (an instance) or its declared default."""
    if default is not None:
        return getattr(default, f.name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return missing


def schema_of(cls: type, default: Any = None, name: Optional[str] = None) -> type:
    """A structured-config dataclass mirroring dataclass `cls` (defaults from `default`)."""
    try:
        hints = typing.get_type_hints(cls)
    except Exception:
        hints = {}
    specs = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        v = _field_default(f, default, MISSING)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            sub = schema_of(type(v), v)
            specs.append((f.name, sub, field(default_factory=sub)))
        elif isinstance(v, (tuple, list)) and v and all(
                dataclasses.is_dataclass(e) and not isinstance(e, type) for e in v):
            sub = schema_of(type(v[0]))
            items = [{g.name: getattr(e, g.name) for g in dataclasses.fields(e) if g.init}
                     for e in v]
            specs.append((f.name, List[sub],
                          field(default_factory=lambda sub=sub, items=items:
                                [sub(**d) for d in items])))
        elif isinstance(v, (tuple, list)):
            kinds = {type(e) for e in v}
            et = kinds.pop() if len(kinds) == 1 and next(iter(kinds)) in _PRIMITIVES else Any
            specs.append((f.name, List[et], field(default_factory=lambda v=v: list(v))))
        elif v is MISSING:
            specs.append((f.name, _hydra_type(hints.get(f.name), None) if hints.get(f.name)
                          in _PRIMITIVES else Any, field(default=MISSING)))
        else:
            specs.append((f.name, _hydra_type(hints.get(f.name), v), field(default=v)))
    return _export(dataclasses.make_dataclass(name or f"{cls.__name__}Schema", specs))


def build_dataclass(cls: type, data: Dict[str, Any], default: Any = None) -> Any:
    """Instantiate `cls` (nested dataclasses, tuples of dataclasses) from plain `data`."""
    kw = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.name not in data:
            continue
        v = data[f.name]
        dv = _field_default(f, default, None)
        if dataclasses.is_dataclass(dv) and isinstance(v, dict):
            v = build_dataclass(type(dv), v, dv)
        elif isinstance(dv, tuple) and dv and dataclasses.is_dataclass(dv[0]) and isinstance(
                v, list):
            v = tuple(build_dataclass(type(dv[0]), e) for e in v)
        else:
            v = _tuples(v)
        kw[f.name] = v
    return cls(**kw)


def drive_schema() -> Optional[type]:
    """The experiment=drive schema: DriveConfig's fields plus name, seeds, seed."""
    try:
        from jlearn.drive import scenario
    except ImportError:
        return None
    base = schema_of(scenario.DriveConfig, scenario.DriveConfig(), "DriveConfigSchema")
    names = {f.name for f in dataclasses.fields(base)}
    clash = names & {n for n, _, _ in DRIVE_EXTRA}
    if clash:
        raise ConfigError(f"DriveConfig fields {sorted(clash)} clash with the experiment's own")
    return _export(dataclasses.make_dataclass(
        "DriveExperimentConf", [(n, t, field(default=d)) for n, t, d in DRIVE_EXTRA],
        bases=(base,)))


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="jlearn_schema", node=JLearnConf)
    cs.store(group="experiment", name="reach_schema", node=ReachExperimentConf)
    schema = drive_schema()
    if schema is not None:
        cs.store(group="experiment", name="drive_schema", node=schema)


register_configs()


# --------------------------------------------------------------------------- conversion


def validate(cfg: DictConfig) -> "JLearnConf":
    """Instantiate every schema (runs each `__post_init__` range check); raises ConfigError."""
    node = cfg
    if "hydra" in cfg:
        node = cfg.copy()
        with open_dict(node):
            del node["hydra"]
    try:
        return OmegaConf.to_object(node)
    except ConfigError:
        raise
    except ValueError as e:  # OmegaConf wraps the error raised by __post_init__
        cause = e.__cause__ if isinstance(e.__cause__, ConfigError) else None
        raise ConfigError(str(cause or e)) from None


def _tuples(x: Any) -> Any:
    if isinstance(x, (list, tuple)):
        return tuple(_tuples(v) for v in x)
    return x


# Where each ReachConfig field lives in the Hydra config: (group, key) -> field name.
_REACH_SKIP = {("method", "name"), ("experiment", "name"), ("experiment", "runs"),
               ("experiment", "seed"), ("experiment", "first_run")}
_REACH_RENAME = {("arm", "name"): "arm"}
_REACH_GROUPS = ("experiment", "arm", "method", "lwpr")


def reach_kwargs(cfg: DictConfig) -> Dict[str, Any]:
    """The ReachConfig keyword arguments that the Hydra config holds (lists become tuples)."""
    kw = {}
    for group in _REACH_GROUPS:
        for key, value in OmegaConf.to_container(cfg[group], resolve=True).items():
            if (group, key) in _REACH_SKIP:
                continue
            name = _REACH_RENAME.get((group, key), key)
            if name in kw:
                raise ConfigError(f"{group}.{key} duplicates ReachConfig field {name!r}")
            kw[name] = _tuples(value)
    return kw


def to_reach_config(cfg: DictConfig):
    """The static `reach.ReachConfig` of a composed config (validated by both schemas)."""
    from jlearn import reach

    validate(cfg)
    kw = reach_kwargs(cfg)
    known = {f.name for f in dataclasses.fields(reach.ReachConfig)}
    unknown = sorted(set(kw) - known)
    if unknown:
        raise ConfigError(f"config keys {unknown} are not ReachConfig fields")
    try:
        return reach.ReachConfig(**kw)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def run_keys(seed: int, first_run: int, runs: int):
    """Run i's key is fold_in(PRNGKey(seed), i): a run does not depend on how many ran."""
    import jax

    ids = np.arange(first_run, first_run + runs)
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(ids), ids


# --------------------------------------------------------------------------- results files


def save_npz(path: str, arrays: Dict[str, np.ndarray], meta: Dict[str, Any]) -> None:
    """Write arrays + JSON metadata atomically (tmp file + os.replace)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, __meta__=np.array(json.dumps(meta)), **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_text(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def load_npz(path: str):
    """(arrays, meta) of a results file written by `save_npz`."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        arrays = {k: z[k] for k in z.files if k != "__meta__"}
    return arrays, meta


# Modules that only read results: editing them does not invalidate finished jobs.
_OUTSIDE = {"app.py", "report.py", "stats.py", "plots.py", "__main__.py"}


def code_hash() -> str:
    """sha256 of jlearn's experiment code (every other .py, and the MJCF models)."""
    import hashlib

    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for d, _, files in sorted(os.walk(root)):
        for f in sorted(files):
            if (f.endswith(".py") and f not in _OUTSIDE) or f.endswith(".xml"):
                p = os.path.join(d, f)
                h.update(os.path.relpath(p, root).encode())
                with open(p, "rb") as fh:
                    h.update(fh.read())
    return h.hexdigest()[:16]


def signature(cfg: DictConfig) -> Dict[str, Any]:
    """What determines a job's numbers: its config and the experiment code."""
    c = OmegaConf.to_container(cfg, resolve=True)
    if c.get("experiment", {}).get("name") == "drive":
        sig = {"experiment": c["experiment"]}
    else:
        sig = {k: v for k, v in sorted(c.items()) if k not in NEUTRAL_KEYS and k != "sweep_name"}
    sig["code"] = code_hash()
    return sig


def is_complete(path: str, sig: Dict[str, Any], fields=()) -> bool:
    """True when `path` holds readable results made by the same config, with every field."""
    try:
        arrays, meta = load_npz(path)
    except Exception:
        return False
    return meta.get("signature") == json.loads(json.dumps(sig)) and all(f in arrays for f in fields)


# --------------------------------------------------------------------------- the job


def _hydra_cfg():
    return HydraConfig.get() if HydraConfig.initialized() else None


def job_dir(cfg: DictConfig) -> str:
    hc = _hydra_cfg()
    return hc.runtime.output_dir if hc is not None else os.getcwd()


def job_tag() -> str:
    """The job's overrides that identify it beside its method (e.g. 'experiment.tol=0.1')."""
    hc = _hydra_cfg()
    if hc is None:
        return ""
    keep = []
    for o in hc.overrides.task:
        key = o.split("=", 1)[0].lstrip("+~")
        if key == "method" or key.split(".")[0].split("/")[0] in NEUTRAL_KEYS:
            continue
        keep.append(o)
    return ",".join(sorted(keep))


def setup_jax(jc: JaxConf, launcher: Optional[str] = None) -> None:
    """Memory, platform and persistent-cache settings; the env vars only act before import.

    Under a multi-process launcher (anything but the basic one) XLA does not preallocate
    GPU memory unless jax.preallocate says so. The cache dir is left alone if already set.
    """
    if launcher is None:
        hc = _hydra_cfg()
        launcher = hc.launcher.get("_target_", BASIC_LAUNCHER) if hc is not None else None
    multi = launcher is not None and launcher != BASIC_LAUNCHER
    if jc.preallocate is not None or multi:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE",
                              "true" if jc.preallocate else "false")
    import jax

    if jc.platforms and not jax.config.jax_platforms:  # JAX_PLATFORMS in the env wins
        try:
            jax.config.update("jax_platforms", jc.platforms)
        except Exception:  # backends already initialised: keep them
            pass
    if jc.cache_dir and not jax.config.jax_compilation_cache_dir:
        path = os.path.expanduser(jc.cache_dir)
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)


def _progress_bar(desc: str, enabled: bool):
    from tqdm.auto import tqdm

    bar = tqdm(desc=desc, unit="target", leave=False, disable=not enabled, dynamic_ncols=True)

    def progress(done, total):
        bar.total = int(total)
        bar.n = int(done)
        bar.refresh()

    return bar, progress


def run_reach(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """One reaching job: all runs x noise levels of one method in one `run_batch` call."""
    from jlearn import reach

    rcfg = to_reach_config(cfg)
    sig = signature(cfg)
    path = os.path.join(out_dir, RESULTS_FILE)
    if cfg.resume and is_complete(path, sig, reach.ReachResult._fields):
        print(f"[jlearn] {cfg.method.name}: complete results in {path}, skipped")
        return {"skipped": True, "path": path}
    os.makedirs(out_dir, exist_ok=True)
    import jax

    e = cfg.experiment
    keys, ids = run_keys(e.seed, e.first_run, e.runs)
    sigmas = np.asarray(cfg.noise.levels, dtype=float)
    # The bar over targets is a host callback inside the compiled program, and JAX does not
    # write programs with host callbacks to the persistent cache: progress=false caches.
    bar, progress = _progress_bar(f"{cfg.method.name} targets", cfg.progress)
    t0 = time.time()
    with jax.enable_x64(cfg.jax.x64):
        res = reach.run_batch(rcfg, keys, jax.numpy.asarray(sigmas),
                              progress=progress if cfg.progress else None)
        arrays = {k: np.asarray(v) for k, v in res._asdict().items()}
    elapsed = time.time() - t0
    bar.close()
    meta = {
        "experiment": "reach", "sweep_name": cfg.sweep_name, "label": cfg.method.name,
        "tag": job_tag(),
        "method": cfg.method.method, "jacobian": cfg.method.jacobian,
        "sigmas": sigmas.tolist(), "noise_labels": list(cfg.noise.labels),
        "run_ids": ids.tolist(), "seed": int(e.seed), "max_moves": int(e.max_moves),
        "tol": float(e.tol), "signature": sig, "reach_config": repr(rcfg),
        "elapsed_s": elapsed, "jax_version": jax.__version__, "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "xla_preallocate": os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE"),
        "compilation_cache": jax.config.jax_compilation_cache_dir,
    }
    arrays["keys"] = np.asarray(keys)
    save_text(os.path.join(out_dir, CONFIG_FILE), OmegaConf.to_yaml(cfg, resolve=True))
    save_npz(path, arrays, meta)
    moves = arrays["moves"]
    print(f"[jlearn] {cfg.method.name}: {moves.shape[1]} runs x {len(sigmas)} noise levels, "
          f"mean movements per target {moves.mean():.2f}, {elapsed:.1f} s -> {path}")
    return {"skipped": False, "path": path, "elapsed_s": elapsed}


def run_job(cfg: DictConfig) -> Dict[str, Any]:
    """Validate, then dispatch on the experiment."""
    validate(cfg)
    setup_jax(JaxConf(**OmegaConf.to_container(cfg.jax)))  # before anything compiles
    out_dir = job_dir(cfg)
    name = cfg.experiment.name
    if name == "reach":
        return run_reach(cfg, out_dir)
    if name == "drive":
        return run_drive(cfg, out_dir)
    raise ConfigError(f"experiment.name must be reach or drive, got {name!r}")


def to_drive_config(cfg: DictConfig):
    """The static `scenario.DriveConfig` of a composed experiment=drive config."""
    from jlearn.drive import scenario

    data = OmegaConf.to_container(cfg.experiment, resolve=True)
    for n, _, _ in DRIVE_EXTRA:
        data.pop(n, None)
    try:
        return build_dataclass(scenario.DriveConfig, data, scenario.DriveConfig())
    except (ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None


DRIVE_DONE = "done.json"


def run_drive(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """The driving scenario: `scenario.run_experiment` into the job dir, seeds vmapped.

    done.json (written atomically last) marks a complete run; a rerun with the same config
    skips it."""
    from jlearn.drive import scenario
    import jax

    dcfg = to_drive_config(cfg)
    sig = signature(cfg)
    done = os.path.join(out_dir, DRIVE_DONE)
    if cfg.resume and os.path.exists(done):
        try:
            if json.load(open(done)).get("signature") == json.loads(json.dumps(sig)):
                print(f"[jlearn] drive: complete results in {out_dir}, skipped")
                return {"skipped": True, "path": out_dir}
        except (OSError, ValueError):
            pass
    os.makedirs(out_dir, exist_ok=True)
    e = cfg.experiment
    t0 = time.time()
    with jax.enable_x64(cfg.jax.x64):
        summary = scenario.run_experiment(dcfg, out_dir, seeds=int(e.seeds),
                                          key=jax.random.PRNGKey(int(e.seed)))
    elapsed = time.time() - t0
    save_text(os.path.join(out_dir, CONFIG_FILE), OmegaConf.to_yaml(cfg, resolve=True))
    save_text(done, json.dumps({"signature": sig, "elapsed_s": elapsed,
                                "date": time.strftime("%Y-%m-%d %H:%M:%S")}, indent=1))
    print(f"[jlearn] drive: {e.seeds} seed(s), {elapsed:.1f} s -> {out_dir}")
    return {"skipped": False, "path": out_dir, "elapsed_s": elapsed,
            "table": summary.get("table")}


# --------------------------------------------------------------------------- callback


def count_jobs(config: DictConfig) -> Optional[int]:
    """Number of jobs of a basic-sweeper multirun (sweeper params merged with the command line)."""
    try:
        from hydra.core.override_parser.overrides_parser import OverridesParser

        params = dict(config.hydra.sweeper.get("params") or {})
        items = [f"{k}={v}" for k, v in params.items()]
        parser = OverridesParser.create()
        by_key = {o.key_or_group: o for o in parser.parse_overrides(items)}
        by_key.update({o.key_or_group: o for o in parser.parse_overrides(
            list(config.hydra.overrides.task))})
        n = 1
        for o in by_key.values():
            if o.is_sweep_override():
                n *= len(list(o.sweep_string_iterator()))
        return n
    except Exception:
        return None


class JLearnCallback(Callback):
    """Checks the config before any job, counts finished jobs, writes the report at the end."""

    def __init__(self) -> None:
        self._bar = None

    def __getstate__(self):
        return {"_bar": None}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            validate(config)
            if config.experiment.name == "reach":  # ReachConfig's own checks, before any job
                setup_jax(JaxConf(**OmegaConf.to_container(config.jax)),
                          config.hydra.launcher.get("_target_"))
                to_reach_config(config)
            elif config.experiment.name == "drive":
                to_drive_config(config)
        except ConfigError as e:  # Hydra turns callback exceptions into warnings: stop here
            raise SystemExit(f"jlearn: invalid config: {e}") from None
        if config.hydra.launcher.get("_target_") == BASIC_LAUNCHER and config.progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=count_jobs(config), desc="jobs", unit="job", position=0)

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        if self._bar is not None:
            self._bar.update(1)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        self._report(config, config.hydra.sweep.dir)

    def on_run_end(self, config: DictConfig, **kwargs: Any) -> None:
        self._report(config, config.hydra.run.dir)

    @staticmethod
    def _report(config: DictConfig, root: str) -> None:
        if not config.report.enabled or config.experiment.name != "reach":
            return
        from jlearn import report

        out = os.path.join(root, "report")
        # What the user typed (config dir and name included), e.g.
        # `jlearn -cd sweeps -cn seeds_100 progress=false`.
        command = " ".join(["jlearn"] + [shlex.quote(a) for a in sys.argv[1:]])
        try:
            report.build([root], out, last_n=config.report.last_n, n_boot=config.report.n_boot,
                         plots=config.report.plots, command=command)
        except FileNotFoundError as e:
            print(f"[jlearn] no report: {e}")
            return
        print(f"[jlearn] report: {os.path.join(out, 'report.md')}")


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="config")
def main(cfg: DictConfig) -> Dict[str, Any]:
    try:
        return run_job(cfg)
    except ConfigError as e:
        raise ConfigError(str(e)) from None


if __name__ == "__main__":
    main()
