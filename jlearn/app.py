"""The Hydra application `jlearn`: schemas generated from the experiments' dataclasses, jobs,
resume, locks and the report hook.

`jlearn` with no arguments runs the chapter's reaching reproduction (section 4.1): methods
lm, naive, integrated, integrated_once and integrated_model, each a Hydra job, and inside
each job 3 noise levels x 10 runs batched in one `reach.run_batch` call (in lockstep or a
loop per run: jlearn.lanes). Every job writes under `out` (default
`outputs/<experiment>/<sweep_name>/`, git-ignored), in a folder named by its overrides;
rerunning a command resumes there. When the sweep ends, `JLearnCallback` writes the report
of exactly that sweep's jobs. `jlearn -cn NAME` runs the named sweep sweeps/NAME.yaml.

One config source: the node schemas are generated from `reach.ReachConfig` and
`scenario.DriveConfig` (types and defaults read from their fields). The user's groups show
them as `experiment.*`, `method.*`, `arm.*` and, for the nested LWPRConfig of either
experiment, `lwpr.*`; a typo or a wrong type fails at composition, a bad value when the
dataclass is built, before anything compiles.
"""

import contextlib
import dataclasses
import functools
import json
import os
import re
import shlex
import sys
import time
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import hydra
import numpy as np
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.experimental.callback import Callback
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from jlearn import plain, results, stats


def packaged(name: str, pkg: str = os.path.dirname(os.path.abspath(__file__))) -> str:
    """The folder `name` (configs, sweeps) of package folder `pkg`: pkg/<name> in an installed
    wheel (pyproject.toml maps the top-level folders there), else the checkout's <name>/."""
    inside = os.path.join(pkg, name)
    return inside if os.path.isdir(inside) else os.path.join(os.path.dirname(pkg), name)


CONFIG_DIR = packaged("configs")  # the config groups and config.yaml
SWEEPS_DIR = packaged("sweeps")  # the named sweeps: `jlearn -cn NAME` from any folder
RESULTS_FILE = results.RESULTS_FILE
CONFIG_FILE = results.CONFIG_FILE
LOCK_FILE = ".jlearn.lock"
DEFAULT_JOB = "default"  # folder of a job without overrides
BASIC_LAUNCHER = "hydra._internal.core_plugins.basic_launcher.BasicLauncher"
# Nodes that change neither the numbers nor the job's identity (not in the signature).
NEUTRAL_KEYS = ("hydra", "progress", "report", "jax", "resume", "out", "sweep_name",
                "lock_timeout", "lanes")


class ConfigError(ValueError):
    """A config value out of range (raised before anything compiles)."""


def _check(ok: bool, name: str, value: Any, want: str) -> None:
    if not ok:
        raise ConfigError(f"{name} must be {want}, got {value!r}")


# What the programs can hold: counts, sizes and indices are int32 inside a program; a PRNG
# seed is a uint32 (jax.random.PRNGKey(2**32) is PRNGKey(0)); a float a user sets is finite
# and below FLOAT_MAX in magnitude, so that its square (a cost, a variance) stays finite in
# float32 as well.
INT32_MIN, INT32_MAX = -2**31, 2**31 - 1
UINT32_MAX = 2**32 - 1
FLOAT_MAX = 1e15
SEED_KEYS = ("experiment.seed", "experiment.texture_seed")


def _number_problem(key: str, v: Any) -> Optional[str]:
    """Why the scalar v of `key` cannot be held (None if it can)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    if isinstance(v, int):
        lo, hi, what = ((0, UINT32_MAX, "a PRNG seed (uint32)") if key in SEED_KEYS
                        else (INT32_MIN, INT32_MAX, "an int32 (what the programs count in)"))
        return None if lo <= v <= hi else f"an integer in [{lo}, {hi}], {what}"
    if not np.isfinite(v) or abs(v) > FLOAT_MAX:
        return f"a finite number of magnitude <= {FLOAT_MAX:g}"
    return None


def check_ranges(values: Any, key: str = "") -> None:
    """Every number of a config tree (nested dicts and lists, as OmegaConf.to_container
    gives them) within what the programs hold; ConfigError naming the key and its value."""
    if isinstance(values, dict):
        for k, v in values.items():
            if k != "hydra":
                check_ranges(v, f"{key}.{k}" if key else str(k))
    elif isinstance(values, (list, tuple)):
        for i, v in enumerate(values):
            if isinstance(v, (dict, list, tuple)):
                check_ranges(v, f"{key}[{i}]")
            else:
                why = _number_problem(key, v)
                _check(why is None, key, list(values), f"a list of numbers each {why}")
    else:
        why = _number_problem(key, values)
        _check(why is None, key, values, why)


# --------------------------------------------------------------------------- app settings


@dataclass
class NoiseConf:
    """Measurement noise levels, batched inside one job (reach-protocol.md: 0.005/0.03/0.06)."""

    levels: List[float] = field(default_factory=lambda: [0.005, 0.03, 0.06])
    labels: List[str] = field(default_factory=lambda: ["low", "medium", "high"])

    def __post_init__(self):
        _check(len(self.levels) >= 1, "noise.levels", self.levels, "a non-empty list")
        _check(all(s >= 0 for s in self.levels), "noise.levels", self.levels, ">= 0 each")
        _check(len(self.labels) == len(self.levels), "noise.labels", self.labels,
               f"a list of {len(self.levels)} labels (one per level)")
        _check(len(set(self.labels)) == len(self.labels), "noise.labels", self.labels,
               "distinct labels (each names its level's figures and table rows)")


@dataclass
class ReportConf:
    """What the report computes (stats.py) and whether the sweep writes it."""

    enabled: bool = True
    last_n: int = stats.LAST_N
    n_boot: int = stats.N_BOOT
    plots: bool = True

    def __post_init__(self):
        _check(self.last_n >= 1, "report.last_n", self.last_n, ">= 1")
        _check(self.n_boot >= 1, "report.n_boot", self.n_boot, ">= 1")


@dataclass
class JaxConf:
    """JAX process settings, applied before JAX initialises a backend."""

    platforms: Optional[str] = "cpu"  # null: JAX picks (GPU if present)
    cache_dir: Optional[str] = "~/.cache/jlearn/jax"  # compilation cache + kept programs; null: off
    preallocate: Optional[bool] = None  # null: false under multi-process launchers
    x64: bool = False  # the driving scenario's float64 (reaching: experiment.precision)
    # XLA's CPU fusion emitters; null: off for experiment=reach_pose where this jaxlib can
    # turn them off (with them one kinematics pass of the 7-DoF arm took 33 ms on the 2-core
    # VM, without 0.37 ms: results/bench/reach_pose_sweep_cpu.md), on (XLA's default) for the
    # others, whose committed arrays were made with them. false needs a jaxlib that has the
    # flag (cpu_fusion_flag_known).
    cpu_fusion_emitters: Optional[bool] = None

    def __post_init__(self):
        _check(self.platforms is None or bool(self.platforms), "jax.platforms", self.platforms,
               "a platform list such as cpu or cuda, or null")
        _check(self.cpu_fusion_emitters in (None, True, False), "jax.cpu_fusion_emitters",
               self.cpu_fusion_emitters, "true, false or null")
        if self.cpu_fusion_emitters is False and not cpu_fusion_flag_known():
            _check(False, "jax.cpu_fusion_emitters", False,
                   f"true or null with jaxlib {_jaxlib_version_text()} (XLA's flag that turns "
                   f"the emitters off, {NO_CPU_FUSION_EMITTERS.split('=')[0]}, is gone since "
                   f"jaxlib {'.'.join(map(str, CPU_FUSION_FLAG_REMOVED_IN))})")


# --------------------------------------------------------------------------- generated schemas

_PRIMITIVES = (bool, int, float, str)
# Nested dataclass fields of an experiment shown as top-level nodes (`lwpr.init_D=800`,
# `mlp.hidden=[64,64]`), where the experiment has them.
HOISTED = ("lwpr", "mlp")
# Learner config fields an experiment sets from its task (inputs, outputs): not config values.
DERIVED = {"lwpr": ("n_in", "n_out"), "mlp": ("n_in", "n_out")}
# Reaching fields shown in the method and arm groups (every other field: experiment.*).
# The arm's model name is `arm.name` (ReachConfig.arm).
REACH_GROUPS = {
    "method": ("method", "jacobian", "damping", "lam0", "fd_h", "w_cut", "fd_lam_reset",
               "ascent_steps", "bisect_steps"),
    "arm": ("arm", "limits", "wrap"),
    "learner": ("learner",),
}
REACH_KEYS = {("arm", "arm"): "name", ("learner", "learner"): "name"}
# Values of the app's own in each node: (name, type, default, lowest allowed).
EXTRAS = {
    ("reach", "experiment"): (("name", str, "reach", None), ("runs", int, 10, 1),
                              ("seed", int, 0, 0), ("first_run", int, 0, 0)),
    ("reach", "method"): (("name", str, "integrated", None),),
    ("reach_pose", "experiment"): (("name", str, "reach_pose", None), ("runs", int, 10, 1),
                                   ("seed", int, 0, 0), ("first_run", int, 0, 0)),
    ("reach_pose", "method"): (("name", str, "integrated", None),),
    ("drive", "experiment"): (("name", str, "drive", None), ("seeds", int, 1, 1),
                              ("seed", int, 0, 0)),
}


def _hydra_type(hint: Any, value: Any) -> Any:
    """The Hydra type of a field: its annotation when primitive (or Optional of one), else the
    type of its default (Any when that is not primitive either)."""
    if hint in _PRIMITIVES:
        return Optional[hint] if value is None else hint
    args = typing.get_args(hint)
    if len(args) == 2 and type(None) in args:
        other = args[0] if args[1] is type(None) else args[1]
        if other in _PRIMITIVES:
            return Optional[other]
    t = type(value) if isinstance(value, _PRIMITIVES) else Any
    return Optional[t] if value is None and t is not Any else t


def _export(cls: type) -> type:
    """Make a generated schema importable as jlearn.app.<name> (configs are pickled)."""
    cls.__module__ = __name__
    cls.__qualname__ = cls.__name__
    globals()[cls.__name__] = cls
    return cls


def field_default(cls: type, name: str, default: Any = None) -> Any:
    """The value of field `name` in instance `default`, else the class's declared default
    (omegaconf's MISSING when it has none)."""
    return plain.field_default(cls, name, default, MISSING)


def _hints(cls: type) -> Dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:
        return {}


def schema_of(cls: type, name: str, default: Any = None, only: Optional[Sequence[str]] = None,
              skip: Sequence[str] = (), keys: Optional[Dict[str, str]] = None,
              extra: Sequence[Tuple[str, type, Any, Any]] = ()) -> type:
    """A structured-config dataclass mirroring dataclass `cls` (defaults from instance
    `default` or the fields' own); nested dataclasses become nested nodes, tuples of
    dataclasses lists of nodes. only/skip select fields, keys renames them (field -> key),
    extra adds the app's own values."""
    hints = _hints(cls)
    keys = keys or {}
    specs = [(n, t, field(default=d)) for n, t, d, _ in extra]
    for f in dataclasses.fields(cls):
        if not f.init or f.name in skip or (only is not None and f.name not in only):
            continue
        key = keys.get(f.name, f.name)
        v = field_default(cls, f.name, default)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            sub = schema_of(type(v), f"{name}_{key}", v)
            specs.append((key, sub, field(default_factory=sub)))
        elif isinstance(v, (tuple, list)) and v and all(
                dataclasses.is_dataclass(e) and not isinstance(e, type) for e in v):
            sub = schema_of(type(v[0]), f"{name}_{key}_item")
            items = [{g.name: getattr(e, g.name) for g in dataclasses.fields(e) if g.init}
                     for e in v]
            specs.append((key, List[sub], field(default_factory=lambda sub=sub, items=items:
                                                [sub(**d) for d in items])))
        elif isinstance(v, (tuple, list)):
            kinds = {type(e) for e in v}
            et = kinds.pop() if len(kinds) == 1 and next(iter(kinds)) in _PRIMITIVES else Any
            specs.append((key, List[et], field(default_factory=lambda v=v: list(v))))
        else:
            specs.append((key, _hydra_type(hints.get(f.name), None if v is MISSING else v),
                          field(default=v)))
    return _export(dataclasses.make_dataclass(name, specs))


build_dataclass = plain.build


def _experiment_class(kind: str) -> type:
    if kind == "reach":
        from jlearn import reach

        return reach.ReachConfig
    if kind == "reach_pose":
        from jlearn import reach_pose

        return reach_pose.PoseConfig
    from jlearn.drive import scenario

    return scenario.DriveConfig


def _hoisted_schema(cls: type, kind: str, node: str) -> type:
    v = field_default(cls, node)
    return schema_of(type(v), f"{kind.capitalize()}{node.capitalize()}Schema", v,
                     skip=DERIVED.get(node, ()))


def reach_schemas() -> Dict[str, type]:
    """Node schemas of the reaching experiment: experiment, method, arm, lwpr."""
    cls = _experiment_class("reach")
    names = {f.name for f in dataclasses.fields(cls)}
    placed = {n for fs in REACH_GROUPS.values() for n in fs}
    unknown = sorted(placed - names)
    if unknown:
        raise ConfigError(f"REACH_GROUPS names {unknown}, which are not ReachConfig fields")
    out = {"experiment": schema_of(cls, "ReachExperimentSchema", skip=sorted(placed) + list(
        HOISTED), extra=EXTRAS[("reach", "experiment")])}
    for node, fs in REACH_GROUPS.items():
        out[node] = schema_of(cls, f"Reach{node.capitalize()}Schema", only=fs,
                              keys={f: k for (g, f), k in REACH_KEYS.items() if g == node},
                              extra=EXTRAS.get(("reach", node), ()))
    for node in HOISTED:
        out[node] = _hoisted_schema(cls, "reach", node)
    return out


def pose_schemas() -> Dict[str, type]:
    """Node schemas of the pose experiment (reach_pose.PoseConfig), in reaching's groups:
    experiment, method, arm, lwpr."""
    cls = _experiment_class("reach_pose")
    names = {f.name for f in dataclasses.fields(cls)}
    placed = sorted({n for fs in REACH_GROUPS.values() for n in fs})
    hoisted = [n for n in HOISTED if n in names]
    out = {"experiment": schema_of(cls, "PoseExperimentSchema", skip=placed + hoisted,
                                   extra=EXTRAS[("reach_pose", "experiment")])}
    for node, fs in REACH_GROUPS.items():
        out[node] = schema_of(cls, f"Pose{node.capitalize()}Schema", only=fs,
                              keys={f: k for (g, f), k in REACH_KEYS.items() if g == node},
                              extra=EXTRAS.get(("reach_pose", node), ()))
    for node in hoisted:
        out[node] = schema_of(type(field_default(cls, node)), f"Pose{node.capitalize()}Schema",
                              field_default(cls, node), skip=DERIVED.get(node, ()))
    return out


def drive_schemas() -> Dict[str, type]:
    """Node schemas of the driving experiment: experiment, lwpr."""
    cls = _experiment_class("drive")
    out = {"experiment": schema_of(cls, "DriveExperimentSchema", skip=HOISTED + ("learner",),
                                   extra=EXTRAS[("drive", "experiment")])}
    for node in (n for n in HOISTED if n in {f.name for f in dataclasses.fields(cls)}):
        out[node] = _hoisted_schema(cls, "drive", node)
    return out


@dataclass
class JLearnConf:
    """The primary config. The experiment's nodes are typed by their groups' schemas."""

    experiment: Any = MISSING
    arm: Any = None
    method: Any = None
    learner: Any = None
    lwpr: Any = MISSING
    mlp: Any = None
    noise: NoiseConf = field(default_factory=NoiseConf)
    report: ReportConf = field(default_factory=ReportConf)
    jax: JaxConf = field(default_factory=JaxConf)
    sweep_name: str = "paper"
    out: str = "outputs/${experiment.name}/${sweep_name}"  # where the jobs and report go
    progress: bool = True  # progress bars, drawn only where stderr is a terminal
    lanes: str = "auto"  # how a job's runs advance: auto | vmap | loop (jlearn.lanes)
    resume: bool = True  # skip a job whose results (same config and code) pass the checks
    lock_timeout: float = -1.0  # seconds to wait for a job folder another process holds; -1: wait


def _job_dir_name(override_dirname: str) -> str:
    return override_dirname or DEFAULT_JOB


def register_configs() -> None:
    """ConfigStore: the primary schema and each group's generated schema option (`*_schema`:
    internal, not for the command line)."""
    if not OmegaConf.has_resolver("jlearn_job"):
        OmegaConf.register_new_resolver("jlearn_job", _job_dir_name)
    cs = ConfigStore.instance()
    cs.store(name="jlearn_schema", node=JLearnConf)
    for kind, schemas in (("reach", reach_schemas()), ("drive", drive_schemas()),
                          ("reach_pose", pose_schemas())):
        for node, schema in schemas.items():
            cs.store(group=node, name=f"{kind}_schema", node=schema)


register_configs()


# --------------------------------------------------------------------------- conversion


def _kind(cfg: DictConfig) -> str:
    name = cfg.experiment.name
    if name not in ("reach", "drive", "reach_pose"):
        raise ConfigError(f"experiment.name must be reach, reach_pose or drive, got {name!r}")
    return name


def _plain(node) -> Dict[str, Any]:
    return OmegaConf.to_container(node, resolve=True) if node is not None else {}


def no_key(where: str, name: str, keys) -> str:
    """The message for a key `name` that node `where` ('' the top) lacks: the keys it has."""
    return (f"{where or 'the config'} has no key {name!r}; "
            f"its keys: {', '.join(map(str, keys))}")


def check_keys(node: Any, path: str = "") -> None:
    """ConfigError for a key that a `+KEY=VALUE` override added to a schema node (the
    experiments' dataclasses would drop it unread)."""
    if isinstance(node, ListConfig):
        for i, v in enumerate(node):
            check_keys(v, f"{path}[{i}]")
        return
    if not isinstance(node, DictConfig):
        return
    cls = OmegaConf.get_type(node)
    known = [f.name for f in dataclasses.fields(cls)] if dataclasses.is_dataclass(cls) else None
    for k, v in node.items_ex(resolve=False):
        if not path and k == "hydra":
            continue
        if known is not None and k not in known:
            raise ConfigError(f"{path}{'.' if path else ''}{k}: {no_key(path, k, known)}")
        check_keys(v, f"{path}{'.' if path else ''}{k}")


def validate(cfg: DictConfig) -> None:
    """Check the app's own values (noise, report, jax, the extras), that every key is a
    schema's and that every number fits what the programs hold (check_ranges); raises
    ConfigError."""
    check_keys(cfg)
    kind = _kind(cfg)
    check_ranges({k: _plain(cfg[k]) if OmegaConf.is_config(cfg[k]) else cfg[k]
                  for k in cfg if k != "hydra"})
    NoiseConf(**_plain(cfg.noise))
    ReportConf(**_plain(cfg.report))
    JaxConf(**_plain(cfg.jax))
    from jlearn import lanes as lanes_lib

    _check(cfg.lanes in lanes_lib.LANES, "lanes", cfg.lanes, f"one of {lanes_lib.LANES}")
    for (k, node), extras in EXTRAS.items():
        if k != kind:
            continue
        for name, _, _, lo in extras:
            v = cfg[node][name]
            if lo is not None:
                _check(v >= lo, f"{node}.{name}", v, f">= {lo}")
            else:
                _check(bool(v), f"{node}.{name}", v, "a non-empty label")
    if kind != "drive":
        e = cfg.experiment
        _check(e.first_run + e.runs - 1 <= INT32_MAX, "experiment.first_run", e.first_run,
               f"at most {INT32_MAX - e.runs + 1} with experiment.runs={e.runs} (run ids are int32)")


def _check_counts(kind: str, ecfg) -> None:
    """Counts the built config derives that a program holds in int32: a reaching run's
    movement counter reaches n_targets * max_moves."""
    if kind in ("reach", "reach_pose"):
        total = ecfg.n_targets * ecfg.max_moves + ecfg.n_init
        _check(total <= INT32_MAX, "experiment.max_moves", ecfg.max_moves,
               f"at most {(INT32_MAX - ecfg.n_init) // ecfg.n_targets} with {ecfg.n_targets} "
               f"targets (a run counts up to n_targets * max_moves movements in int32)")


def _node_of(kind: str, fname: str) -> str:
    """The user's key of an experiment field (for error messages)."""
    if kind in ("reach", "reach_pose"):
        for node, fs in REACH_GROUPS.items():
            if fname in fs:
                return f"{node}.{REACH_KEYS.get((node, fname), fname)}"
    return f"{fname if fname in HOISTED else 'experiment.' + fname}"


def _config_error(kind: str, e: Exception) -> ConfigError:
    msg = str(e)
    m = re.search(r"(?:ReachConfig|DriveConfig|PoseConfig)\.(\w+)", msg)
    where = _node_of(kind, m.group(1)) if m else ("experiment" if kind == "drive" else "config")
    m2 = re.search(r"(LWPRConfig|MLPConfig)\.(\w+)", msg)
    if m2 and (not m or m.group(1) in HOISTED):
        where = f"{'lwpr' if m2.group(1) == 'LWPRConfig' else 'mlp'}.{m2.group(2)}"
    return ConfigError(f"{where}: {msg}")


def experiment_data(cfg: DictConfig) -> Dict[str, Any]:
    """The experiment dataclass's fields as the config holds them (nested: dicts)."""
    kind = _kind(cfg)
    drop = {n for (k, node), ex in EXTRAS.items() if k == kind and node == "experiment"
            for n, _, _, _ in ex}
    data = {k: v for k, v in _plain(cfg.experiment).items() if k not in drop}
    if kind in ("reach", "reach_pose"):
        for node, fs in REACH_GROUPS.items():
            got = _plain(cfg[node])
            for fname in fs:
                data[fname] = got[REACH_KEYS.get((node, fname), fname)]
    if kind == "drive" and cfg.get("learner") is not None:
        data["learner"] = cfg.learner.name  # the learner group, as for reaching
    for node in HOISTED:
        data[node] = _plain(cfg[node])
    return data


def experiment_config(cfg: DictConfig):
    """The static ReachConfig or DriveConfig of a composed config (ConfigError if invalid)."""
    validate(cfg)
    kind = _kind(cfg)
    cls = _experiment_class(kind)
    try:
        ecfg = build_dataclass(cls, experiment_data(cfg))
    except (ValueError, TypeError) as e:
        raise _config_error(kind, e) from None
    _check_counts(kind, ecfg)
    return ecfg


def to_reach_config(cfg: DictConfig):
    """The static `reach.ReachConfig` of a composed experiment=reach config."""
    if _kind(cfg) != "reach":
        raise ConfigError(f"experiment.name is {cfg.experiment.name!r}, not reach")
    return experiment_config(cfg)


def to_drive_config(cfg: DictConfig):
    """The static `scenario.DriveConfig` of a composed experiment=drive config."""
    if _kind(cfg) != "drive":
        raise ConfigError(f"experiment.name is {cfg.experiment.name!r}, not drive")
    return experiment_config(cfg)


def lanes_mode(lanes: str, learns: bool) -> str:
    """The lanes mode a job ran with ("auto" resolved for this backend; jlearn.lanes)."""
    from jlearn import lanes as lanes_lib

    return lanes_lib.resolve(lanes, learns)


def run_keys(seed: int, first_run: int, runs: int):
    """Run i's key is fold_in(PRNGKey(seed), i): a run does not depend on how many ran."""
    import jax

    ids = np.arange(first_run, first_run + runs)
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(ids), ids


# --------------------------------------------------------------------------- identity


# Modules that only read or write results: editing them does not invalidate finished jobs.
_OUTSIDE = ("app.py", "results.py", "stats.py", "plots.py", "__main__.py", "report",
            os.path.join("drive", "plots.py"), os.path.join("drive", "metrics.py"))
# The module that computes each experiment's numbers; its code is what it imports of jlearn.
_ENTRY = {"reach": "reach.py", "drive": os.path.join("drive", "scenario.py"),
          "reach_pose": "reach_pose.py"}


def _jlearn_imports(root: str, rel: str) -> list:
    """The jlearn source files that the file `rel` (relative to the package root) imports."""
    import ast

    pkg = rel.replace(os.sep, ".")[:-3].split(".")[:-1]  # the file's package, below jlearn
    if rel.endswith("__init__.py"):
        pkg = rel.replace(os.sep, ".").split(".")[:-2]
    with open(os.path.join(root, rel), "rb") as fh:
        tree = ast.parse(fh.read(), filename=rel)
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name.split(".")[1:] for a in node.names if a.name.split(".")[0] == "jlearn"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[:len(pkg) - node.level + 1] + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "jlearn":
                base = node.module.split(".")[1:]
            else:
                continue
            names.append(base)
            names += [base + [a.name] for a in node.names]
    found = []
    for parts in names:
        for cand in (os.path.join(*parts, "__init__.py") if parts else "__init__.py",
                     os.path.join(*parts) + ".py" if parts else None):
            if cand and os.path.isfile(os.path.join(root, cand)):
                found.append(cand)
        for i in range(1, len(parts)):  # a package's __init__ runs on import of its module
            init = os.path.join(*parts[:i], "__init__.py")
            if os.path.isfile(os.path.join(root, init)):
                found.append(init)
    return found


def code_files(kind: str, arm: str | None = None) -> list:
    """The files of jlearn that determine experiment `kind`'s numbers: its module, what it
    imports of jlearn (transitively, results I/O and reports left out), and, where the arm
    module is among them, the MJCF model of `arm` (every packaged model for None). The
    import graph is read once per process (parsing it cost 0.2-0.3 s a job); code_hash
    reads the files' contents at each call."""
    return list(_code_files(kind, arm))


@functools.lru_cache(maxsize=None)
def _code_files(kind: str, arm: str | None) -> tuple:
    root = os.path.dirname(os.path.abspath(__file__))
    if kind not in _ENTRY:
        raise ValueError(f"experiment {kind!r}: no entry module (known: {sorted(_ENTRY)})")
    seen, todo = set(), [_ENTRY[kind], "__init__.py"]
    while todo:
        rel = todo.pop()
        if rel in seen or rel in _OUTSIDE or rel.split(os.sep)[0] in _OUTSIDE:
            continue
        seen.add(rel)
        todo += _jlearn_imports(root, rel)
    if "arm.py" in seen:
        models = os.path.join(root, "models")
        seen |= {os.path.join("models", f) for f in os.listdir(models)
                 if f.endswith(".xml") and (arm is None or f == f"{arm}.xml")}
    return tuple(sorted(seen))


def code_hash(kind: str, arm: str | None = None) -> str:
    """sha256 of the code that determines experiment `kind`'s numbers (`code_files`)."""
    import hashlib

    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for rel in code_files(kind, arm):
        h.update(rel.encode())
        with open(os.path.join(root, rel), "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()[:16]


def signature(cfg: DictConfig) -> Dict[str, Any]:
    """What determines a job's numbers: its experiment's config nodes and the code."""
    c = OmegaConf.to_container(cfg, resolve=False)
    nodes = ("experiment", "learner", "lwpr", "mlp") if c.get("experiment", {}).get(
        "name") == "drive" else (
        "experiment", "method", "arm", "learner", "lwpr", "mlp", "noise")
    sig = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in nodes if k in c}
    arm = c.get("arm", {}).get("name") if isinstance(c.get("arm"), dict) else None
    sig["code"] = code_hash(_kind(cfg), arm)
    return json.loads(json.dumps(sig, default=str))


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
        if key in ("method", "experiment") or key.split(".")[0].split("/")[0] in NEUTRAL_KEYS:
            continue
        keep.append(o)
    return ",".join(sorted(keep))


NO_CPU_FUSION_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
# The first jaxlib whose XLA does not know that flag (tried: 0.10.2 and 0.11.0 know it, 0.11.1
# and 0.11.2 do not; a removed flag does not return). An unknown flag in XLA_FLAGS aborts the
# process when the first backend starts, so the flag is set only where it is known.
CPU_FUSION_FLAG_REMOVED_IN = (0, 11, 1)


def _jaxlib_version() -> tuple:
    from jaxlib.version import __version_info__  # the version only: no backend, no XLA_FLAGS

    return tuple(__version_info__)


def _jaxlib_version_text() -> str:
    return ".".join(map(str, _jaxlib_version()))


def cpu_fusion_flag_known(version: Optional[tuple] = None) -> bool:
    """Whether XLA in jaxlib `version` (default: the installed one) knows
    --xla_cpu_use_fusion_emitters (CPU_FUSION_FLAG_REMOVED_IN)."""
    v = _jaxlib_version() if version is None else version
    return tuple(int(p) for p in v[:3]) < CPU_FUSION_FLAG_REMOVED_IN


def cpu_fusion_flag(enabled: Optional[bool], kind: Optional[str]) -> None:
    """Turn XLA's CPU fusion emitters off through XLA_FLAGS where `enabled` is false, or
    null for the pose experiment (JaxConf.cpu_fusion_emitters), if this jaxlib knows the flag
    (null on one that does not: the emitters stay on); acts before a backend starts, and a
    flag already in XLA_FLAGS wins, unless this jaxlib does not know it: then a ConfigError
    names it instead of XLA aborting the process."""
    off = enabled is False or (enabled is None and kind == "reach_pose")
    flags = os.environ.get("XLA_FLAGS", "")
    known = cpu_fusion_flag_known()
    name = NO_CPU_FUSION_EMITTERS.split("=")[0]
    if name in flags and not known:
        raise ConfigError(f"XLA_FLAGS holds {name}, which jaxlib {_jaxlib_version_text()} does "
                          f"not know (XLA would abort at its first backend): remove it, and set "
                          f"jax.cpu_fusion_emitters instead, got XLA_FLAGS={flags!r}")
    if off and known and name not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {NO_CPU_FUSION_EMITTERS}".strip()


def setup_jax(jc: JaxConf, launcher: Optional[str] = None, kind: Optional[str] = None) -> None:
    """Memory, platform, CPU code generation and persistent-cache settings; the env vars
    only act before a backend starts.

    Under a multi-process launcher (anything but the basic one) XLA does not preallocate
    GPU memory unless jax.preallocate says so. The cache dir is left alone if already set.
    kind: the experiment (reach | reach_pose | drive), for jax.cpu_fusion_emitters.
    """
    cpu_fusion_flag(jc.cpu_fusion_emitters, kind)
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


def show_progress(enabled: bool) -> bool:
    """Whether to draw progress bars: `progress` is on and stderr, where tqdm draws, is a
    terminal (a redirected log gets no escape codes)."""
    return bool(enabled) and sys.stderr.isatty()


def _progress_bar(desc: str, enabled: bool):
    from tqdm.auto import tqdm

    bar = tqdm(desc=desc, unit="target", leave=False, disable=not enabled, dynamic_ncols=True)

    def progress(done, total):
        bar.total = int(total)
        bar.n = int(done)
        bar.refresh()

    return bar, progress


def log(msg: str) -> None:
    print(f"[jlearn] {msg}", flush=True)


def finished(path: str, sig: Dict[str, Any], expect: Dict[str, Any], label: str) -> bool:
    """Whether `path` holds this job's results and they pass every check; says why not."""
    if not os.path.exists(path):
        return False
    try:
        results.validate(path, sig, expect)
        job_files_current(path, sig)
    except results.ResultsError as e:
        log(f"{label}: redoing the job: {e}")
        return False
    return True


def job_files_current(path: str, sig: Dict[str, Any]) -> None:
    """ResultsError where the job's other files do not go with its results file `path`:
    its config.yaml missing or not holding the signature's config nodes."""
    problems = results.check_config_file(os.path.dirname(path), sig)
    if problems:
        raise results.ResultsError("; ".join(problems))


class LockTimeout(TimeoutError):
    """A job folder's lock was still held by another process when lock_timeout ran out."""


def _lock_file(path: str) -> Optional[int]:
    """A descriptor holding the exclusive flock of the file at `path` (created if absent), or
    None while another process holds it. A holder removes the file before it unlocks
    (job_lock), so a descriptor locked after that is of a file no longer at `path`: it is
    dropped and the file there now is tried."""
    import fcntl

    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        try:
            here = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            here = False
        if here:
            return fd
        os.close(fd)


@contextlib.contextmanager
def job_lock(out_dir: str, timeout: float = -1.0, poll: float = 0.05):
    """Hold the job folder's lock file (LOCK_FILE) while the block runs and remove it after; a
    second process waits (timeout s, -1: for ever) and says so.

    Raises LockTimeout when the wait runs out."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, LOCK_FILE)
    fd = _lock_file(path)
    if fd is None:
        log(f"{out_dir} is being written by another process; waiting for it")
        deadline = None if timeout < 0 else time.monotonic() + timeout
        while fd is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise LockTimeout(f"{out_dir}: another process still holds it after {timeout} s")
            time.sleep(poll)
            fd = _lock_file(path)
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # before unlocking (_lock_file)
        os.close(fd)  # unlocks


def reach_expect(cfg: DictConfig, rcfg) -> Dict[str, Any]:
    """Shapes and bounds of a reaching job's arrays, from its config."""
    return {"S": len(cfg.noise.levels), "R": int(cfg.experiment.runs),
            "T": int(rcfg.n_targets), "max_moves": int(rcfg.max_moves),
            "tol": float(rcfg.tol), "sigmas": list(cfg.noise.levels)}


def _asdict(obj) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _asdict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_asdict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _asdict(v) for k, v in obj.items()}
    return obj


def _save_job(cfg: DictConfig, out_dir: str, path: str, arrays, meta, problems, label: str,
              rows=None):
    """A job's files: fail on the arrays' check problems, else config.yaml, the results
    file and its summary (results.save_summary; rows: a driving job's metric rows) in
    out_dir, each atomic."""
    if problems:
        raise RuntimeError(f"{label}: the run's arrays fail their checks: {'; '.join(problems)}")
    os.makedirs(out_dir, exist_ok=True)
    results.save_text(os.path.join(out_dir, CONFIG_FILE), OmegaConf.to_yaml(cfg, resolve=True))
    results.save(path, arrays, meta)
    results.save_summary(out_dir, arrays, meta, rows)


def _keep_summary(out_dir: str, arrays, meta, rows_of=None) -> None:
    """A finished job's summary, written again where it is missing or not of its full file
    (rows_of: a driving job's metric rows, computed only then)."""
    if not results.summary_current(out_dir, meta):
        results.save_summary(out_dir, arrays, meta, rows_of() if rows_of else None)


def _run_batched(run_batch, cfg: DictConfig, ecfg, label: str):
    """A reaching job's runs: (keys, run ids, sigmas, arrays, seconds) of
    run_batch(ecfg, keys, sigmas) with the job's keys, noise levels, progress bar and lanes."""
    e = cfg.experiment
    keys, ids = run_keys(e.seed, e.first_run, e.runs)
    sigmas = np.asarray(cfg.noise.levels, dtype=float)
    shown = show_progress(cfg.progress)
    bar, progress = _progress_bar(f"{label} targets", shown)
    t0 = time.time()
    res = run_batch(ecfg, keys, sigmas, progress=progress if shown else None,
                    lanes=cfg.lanes)
    arrays = {k: np.asarray(v) for k, v in res._asdict().items()}
    elapsed = time.time() - t0
    bar.close()
    return keys, ids, sigmas, arrays, elapsed


def run_reach(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """One reaching job: all runs x noise levels of one method in one `run_batch` call."""
    from jlearn import reach

    rcfg = to_reach_config(cfg)
    sig = signature(cfg)
    path = os.path.join(out_dir, RESULTS_FILE)
    expect = reach_expect(cfg, rcfg)
    label = cfg.method.name
    if cfg.resume and finished(path, sig, expect, label):
        _keep_summary(out_dir, *results.load(path))
        log(f"{label}: finished results in {path}, skipped")
        return {"skipped": True, "path": path}
    import jax

    e = cfg.experiment
    keys, ids, sigmas, arrays, elapsed = _run_batched(reach.run_batch, cfg, rcfg, label)
    meta = {
        "experiment": "reach", "sweep_name": cfg.sweep_name, "label": label, "tag": job_tag(),
        "method": rcfg.method, "jacobian": rcfg.jacobian, "precision": rcfg.precision,
        "wrap": rcfg.wrap, "sigmas": sigmas.tolist(), "noise_labels": list(cfg.noise.labels),
        "run_ids": ids.tolist(), "seed": int(e.seed), "max_moves": int(rcfg.max_moves),
        "tol": float(rcfg.tol), "n_targets": expect["T"], "max_rfs": int(rcfg.lwpr.max_rfs),
        "signature": sig, "config": _asdict(rcfg), "elapsed_s": elapsed,
        "lanes": lanes_mode(cfg.lanes, rcfg.learns),
        "jax_version": jax.__version__, "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "xla_preallocate": os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE"),
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "compilation_cache": jax.config.jax_compilation_cache_dir,
    }
    arrays["keys"] = np.asarray(jax.random.key_data(keys) if jax.dtypes.issubdtype(
        keys.dtype, jax.dtypes.prng_key) else keys)
    _save_job(cfg, out_dir, path, arrays, meta, results.check_reach(arrays, expect), label)
    moves = arrays["moves"]
    log(f"{label}: {moves.shape[1]} runs x {len(sigmas)} noise levels ({rcfg.precision}), "
        f"mean movements per target {moves.mean():.2f}, {elapsed:.1f} s -> {path}")
    return {"skipped": False, "path": path, "elapsed_s": elapsed}


def run_reach_pose(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """One pose job: all runs x noise levels of one method in one `reach_pose.run_batch` call;
    its arrays are checked by jlearn.report.pose."""
    from jlearn import reach_pose
    from jlearn.report import pose as pose_report

    pcfg = experiment_config(cfg)
    sig = signature(cfg)
    path = os.path.join(out_dir, RESULTS_FILE)
    e = cfg.experiment
    expect = pose_report.expect_of(pcfg, len(cfg.noise.levels), int(e.runs))
    label = cfg.method.name
    if cfg.resume and os.path.exists(path):
        try:
            done = pose_report.validate(path, sig, expect)
            job_files_current(path, sig)
            _keep_summary(out_dir, *done)
            log(f"{label}: finished results in {path}, skipped")
            return {"skipped": True, "path": path}
        except results.ResultsError as err:
            log(f"{label}: redoing the job: {err}")
    import jax

    keys, ids, sigmas, arrays, elapsed = _run_batched(reach_pose.run_batch, cfg, pcfg, label)
    meta = {
        "experiment": "reach_pose", "sweep_name": cfg.sweep_name, "label": label,
        "tag": job_tag(), "method": pcfg.method, "jacobian": pcfg.jacobian,
        "precision": pcfg.precision, "sigmas": sigmas.tolist(),
        "noise_labels": list(cfg.noise.labels), "run_ids": ids.tolist(), "seed": int(e.seed),
        "n_targets": expect["T"], "n_joints": expect["n"], "max_moves": expect["max_moves"],
        "tol": expect["tol"], "tol_angle": expect["tol_angle"],
        "oracle_iterations": expect["oracle_iterations"], "signature": sig,
        "config": _asdict(pcfg), "elapsed_s": elapsed, "lanes": lanes_mode(cfg.lanes, pcfg.learns),
        "xla_flags": os.environ.get("XLA_FLAGS"), "jax_version": jax.__version__,
        "backend": jax.default_backend(), "device": str(jax.devices()[0].device_kind),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    _save_job(cfg, out_dir, path, arrays, meta, pose_report.check(arrays, expect), label)
    log(f"{label}: {arrays['moves'].shape[1]} runs x {len(sigmas)} noise levels, mean movements "
        f"per target {arrays['moves'].mean():.2f}, {elapsed:.1f} s -> {path}")
    return {"skipped": False, "path": path, "elapsed_s": elapsed}


def run_drive(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """The driving scenario, seeds vmapped: frame records -> drive_raw.npz, then its tables
    and figures (jlearn.report.drive)."""
    from jlearn.drive import scenario
    from jlearn.report import drive as drive_report

    dcfg = to_drive_config(cfg)
    sig = signature(cfg)
    path = os.path.join(out_dir, results.DRIVE_FILE)
    e = cfg.experiment
    import jax

    with jax.enable_x64(cfg.jax.x64):
        expect = {"seeds": int(e.seeds), "frames": scenario.phase_frames(dcfg)}
    if cfg.resume and finished(path, sig, expect, "drive"):
        arrays, meta = results.load(path)
        _keep_summary(out_dir, arrays, meta, lambda: scenario.phase_tables(
            dcfg, drive_report.records_of(arrays), meta["lane_widths"], meta.get("seed_ids")))
        table = drive_report.write(dcfg, arrays, meta, out_dir)
        log(f"drive: finished results in {path}, skipped (tables and figures redrawn)")
        return {"skipped": True, "path": path, "table": table}

    t0 = time.time()
    with jax.enable_x64(cfg.jax.x64):
        res = scenario.run_experiment(dcfg, seeds=int(e.seeds),
                                      key=jax.random.PRNGKey(int(e.seed)), log=log)
    elapsed = time.time() - t0
    arrays = {f"{ph}/{k}": np.asarray(v) for ph, rec in res["records"].items()
              for k, v in rec.items()}
    meta = {
        "experiment": "drive", "sweep_name": cfg.sweep_name, "signature": sig,
        "seeds": int(e.seeds), "seed": int(e.seed), "frames": res["frames"],
        "config": _asdict(dcfg), "lwpr_config": _asdict(res["lwpr_cfg"]), "info": res["info"],
        "learner_config": _asdict(res["learner_cfg"]), "seed_ids": res["seed_ids"],
        "world_facts": res["world_facts"],
        "timing": res["timing"], "lane_widths": res["lane_widths"], "elapsed_s": elapsed,
        "jax_version": jax.__version__, "backend": jax.default_backend(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    _save_job(cfg, out_dir, path, arrays, meta, results.check_drive(arrays, expect), "drive",
              res["rows"])
    table = drive_report.write(dcfg, arrays, meta, out_dir)
    log(f"drive: {e.seeds} seed(s), {elapsed:.1f} s -> {out_dir}")
    return {"skipped": False, "path": path, "elapsed_s": elapsed, "table": table}


def check_job_files(out_dir: str) -> None:
    """Stop a job before it runs where one of the files it writes is something else (a
    folder, a link): jlearn does not replace what it did not write."""
    for name in (RESULTS_FILE, results.DRIVE_FILE, results.SUMMARY_FILE, CONFIG_FILE):
        p = os.path.join(out_dir, name)
        if os.path.lexists(p) and (os.path.islink(p) or not os.path.isfile(p)):
            raise RuntimeError(f"{p} is not a file jlearn wrote (a folder or a link); move it "
                               "away and rerun")


def start_backend(platforms: Optional[str]) -> None:
    """Start JAX's backend now, so that a platform that cannot start is named as the
    setting it came from (ConfigError) before anything else runs."""
    import jax

    try:
        jax.devices()
    except RuntimeError as e:
        env = os.environ.get("JAX_PLATFORMS")
        where = f"JAX_PLATFORMS={env!r} (environment)" if env else f"jax.platforms={platforms!r}"
        raise ConfigError(f"{where}: no backend starts: {e}") from None


def run_job(cfg: DictConfig) -> Dict[str, Any]:
    """Validate, then run the experiment in its locked job folder."""
    kind = _kind(cfg)
    validate(cfg)
    setup_jax(JaxConf(**_plain(cfg.jax)), kind=kind)  # before anything starts a backend
    start_backend(cfg.jax.platforms)
    out_dir = job_dir(cfg)
    try:
        with job_lock(out_dir, float(cfg.lock_timeout)):
            check_job_files(out_dir)
            if kind == "reach_pose":
                return run_reach_pose(cfg, out_dir)
            return run_reach(cfg, out_dir) if kind == "reach" else run_drive(cfg, out_dir)
    except LockTimeout:
        log(f"{out_dir}: another process still holds it after {cfg.lock_timeout} s; skipped")
        return {"skipped": True, "path": out_dir, "locked": True}


# --------------------------------------------------------------------------- sweeps


def _sweep_overrides(config: DictConfig) -> List[List[str]]:
    """The override list of every job of a basic-sweeper multirun (as Hydra splits them)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    params = dict(config.hydra.sweeper.get("params") or {})
    items = [f"{k}={v}" for k, v in params.items()] + list(config.hydra.overrides.task)
    parser = OverridesParser.create()
    batches = BasicSweeper.split_arguments(parser.parse_overrides(items), None)
    return [job for batch in batches for job in batch]


def sweep_job_dirs(config: DictConfig) -> List[str]:
    """The folder of every job of this multirun (Hydra's override_dirname rule)."""
    from hydra._internal.config_loader_impl import get_overrides_dirname
    from hydra.core.override_parser.overrides_parser import OverridesParser

    od = config.hydra.job.config.override_dirname
    parser = OverridesParser.create()
    out = []
    for job in _sweep_overrides(config):
        name = get_overrides_dirname(parser.parse_overrides(job), list(od.exclude_keys),
                                     od.item_sep, od.kv_sep)
        out.append(os.path.join(config.hydra.sweep.dir, _job_dir_name(name)))
    return out


def count_jobs(config: DictConfig) -> Optional[int]:
    """Number of jobs of a basic-sweeper multirun (sweeper params merged with the command line)."""
    try:
        return len(_sweep_overrides(config))
    except Exception:
        return None


def _command() -> str:
    """What the user typed, e.g. `jlearn -cn seeds_100 progress=false`."""
    args = sys.argv[1:]
    if args[:len(SWEEPS_ARGS)] == SWEEPS_ARGS:  # put there by main
        args = args[len(SWEEPS_ARGS):]
    return " ".join(["jlearn"] + [shlex.quote(a) for a in args])


class JLearnCallback(Callback):
    """Checks the config before any job, counts finished jobs, writes the report at the end.

    Hydra turns a callback's exceptions into warnings; a failure here exits with an error."""

    def __init__(self) -> None:
        self._bar = None

    def __getstate__(self):
        return {"_bar": None}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            setup_jax(JaxConf(**_plain(config.jax)), config.hydra.launcher.get("_target_"),
                      _kind(config))
            experiment_config(config)
        except ConfigError as e:
            raise SystemExit(f"jlearn: invalid config: {e}") from None
        if config.hydra.launcher.get("_target_") == BASIC_LAUNCHER and show_progress(
                config.progress):
            from tqdm.auto import tqdm

            self._bar = tqdm(total=count_jobs(config), desc="jobs", unit="job", position=0)

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            setup_jax(JaxConf(**_plain(config.jax)), BASIC_LAUNCHER, _kind(config))
            experiment_config(config)
        except ConfigError as e:
            raise SystemExit(f"jlearn: invalid config: {e}") from None

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        if self._bar is not None:
            self._bar.update(1)

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        try:
            dirs = sweep_job_dirs(config)
        except Exception as e:
            raise SystemExit(f"jlearn: cannot list the sweep's jobs ({e}); "
                             f"run jlearn-report on {config.hydra.sweep.dir}") from None
        self._report(config, config.hydra.sweep.dir, dirs)

    def on_run_end(self, config: DictConfig, job_return: Any = None, **kwargs: Any) -> None:
        from hydra.core.utils import JobStatus

        if job_return is not None and job_return.status != JobStatus.COMPLETED:
            return  # no report of a failed job: Hydra shows the job's own error next
        self._report(config, config.hydra.run.dir, [config.hydra.run.dir])

    @staticmethod
    def _report(config: DictConfig, root: str, job_dirs: List[str]) -> None:
        if not config.report.enabled or config.experiment.name not in ("reach", "reach_pose"):
            return
        if config.experiment.name == "reach_pose":
            from jlearn.report import pose as pose_report

            out = os.path.join(root, "report")
            try:
                pose_report.build([os.path.join(d, RESULTS_FILE) for d in job_dirs], out,
                                  last_n=config.report.last_n, n_boot=config.report.n_boot,
                                  plots=config.report.plots, command=_command())
            except Exception as e:
                raise SystemExit(f"jlearn: report failed: {e}") from None
            log(f"report of {len(job_dirs)} job(s): {os.path.join(out, 'report.md')}")
            return
        from jlearn import report

        out = os.path.join(root, "report")
        files = [os.path.join(d, RESULTS_FILE) for d in job_dirs]
        try:
            report.build(files, out, last_n=config.report.last_n, n_boot=config.report.n_boot,
                         plots=config.report.plots, command=_command())
        except Exception as e:
            raise SystemExit(f"jlearn: report failed: {e}") from None
        log(f"report of {len(files)} job(s): {os.path.join(out, 'report.md')}")


@hydra.main(version_base="1.3", config_path=CONFIG_DIR, config_name="config")
def hydra_main(cfg: DictConfig) -> Dict[str, Any]:
    """The Hydra application: one job of a composed config."""
    try:
        return run_job(cfg)
    except ConfigError as e:
        raise ConfigError(str(e)) from None


def unknown_key_message(cfg: DictConfig, key: str, override: str) -> str:
    """What an override of `key`, which the composed `cfg` lacks, gets told: the keys that
    exist where it points."""
    parent, _, name = key.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    return f"jlearn: {override}: {no_key(parent, name, node.keys() if isinstance(node, DictConfig) else ())}"


@contextlib.contextmanager
def unknown_keys_named():
    """Within it, a command-line override of a key the config lacks fails naming the keys
    that exist there (Hydra's own message suggests `+KEY=VALUE`, which the schemas reject
    too)."""
    from hydra._internal.config_loader_impl import ConfigLoaderImpl
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    apply = getattr(ConfigLoaderImpl, "_apply_overrides_to_config", None)
    if apply is None:  # another Hydra: its own message
        yield
        return

    def named(overrides, cfg):
        try:
            apply(overrides, cfg)
        except ConfigCompositionException as e:
            key = getattr(e.__cause__, "full_key", None)
            if not isinstance(e.__cause__, (ConfigAttributeError, ConfigKeyError)) or not key:
                raise
            line = next((o.input_line for o in overrides if o.key_or_group == key
                         or o.key_or_group.startswith(key + ".")), key)
            raise ConfigCompositionException(unknown_key_message(cfg, key, line)) from None

    ConfigLoaderImpl._apply_overrides_to_config = staticmethod(named)
    try:
        yield
    finally:
        ConfigLoaderImpl._apply_overrides_to_config = staticmethod(apply)


# The named sweeps' folder on the config search path (Hydra's --config-dir); a -cd of the
# user's, later on the command line, replaces it.
SWEEPS_ARGS = ["--config-dir", SWEEPS_DIR]


def main() -> None:
    """`jlearn` and `python -m jlearn`: `hydra_main` with SWEEPS_DIR on the search path, so
    that `jlearn -cn NAME` runs the sweep NAME from any folder (in a checkout `-cd sweeps -cn
    NAME` too)."""
    sys.argv[1:1] = SWEEPS_ARGS
    with unknown_keys_named():
        hydra_main()


if __name__ == "__main__":
    main()
