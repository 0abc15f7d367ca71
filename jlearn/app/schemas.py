"""The app's config schemas and their checks.

One config source: the node schemas are generated from `reach.ReachConfig`,
`reach_pose.PoseConfig` and `scenario.DriveConfig` (types and defaults read from their
fields). The user's groups show them as `experiment.*`, `method.*`, `arm.*` and, for the
nested learner configs, `lwpr.*` and `mlp.*`; a typo or a wrong type fails at composition, a
bad value when the dataclass is built, before anything compiles. The app's own nodes
(noise, report, jax) are the dataclasses below; the noise levels are declared in
configs/noise/ only.
"""

import dataclasses
import re
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf

from jlearn import plain
from jlearn.app.paths import job_dir_name
from jlearn.report import stats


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
    """Measurement noise levels, batched inside one job: the `noise` group (configs/noise/,
    paper.yaml the chapter's three levels) declares them; this schema only checks them."""

    levels: Optional[List[float]]  # null: the experiment's own (the pose experiment: from its arm)
    labels: List[str]

    def __post_init__(self):
        if self.levels is None:
            return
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
        _check(1 <= self.n_boot <= stats.MAX_BOOT, "report.n_boot", self.n_boot,
               f"in [1, {stats.MAX_BOOT}] (stats.MAX_BOOT)")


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
        from jlearn.app import backend

        if self.cpu_fusion_emitters is False and not backend.cpu_fusion_flag_known():
            _check(False, "jax.cpu_fusion_emitters", False,
                   f"true or null with jaxlib {backend.jaxlib_version_text()} (XLA's flag that "
                   f"turns the emitters off, {backend.NO_CPU_FUSION_EMITTERS.split('=')[0]}, is "
                   f"gone since jaxlib {'.'.join(map(str, backend.CPU_FUSION_FLAG_REMOVED_IN))})")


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
    "arm": ("arm", "limits", "wrap", "tip_site"),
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
                              ("seed", int, 0, 0), ("first_seed", int, 0, 0)),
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
    """Make a generated schema importable as jlearn.app.schemas.<name> (configs are pickled)."""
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
            lt = List[et]
            if type(None) in typing.get_args(hints.get(f.name)):  # e.g. tuple | None
                lt = Optional[lt]
            specs.append((key, lt, field(default_factory=lambda v=v: list(v))))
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
    from jlearn.protocols import drive as scenario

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
    noise: NoiseConf = MISSING  # the noise group (configs/noise/)
    report: ReportConf = field(default_factory=ReportConf)
    jax: JaxConf = field(default_factory=JaxConf)
    sweep_name: str = "paper"
    out: str = "outputs/${experiment.name}/${sweep_name}"  # where the jobs and report go
    progress: bool = True  # progress bars, drawn only where stderr is a terminal
    lanes: str = "auto"  # how a job's runs advance: auto | vmap | loop (jlearn.runner.lanes)
    kernel: str = "fused"  # the LWPR learner's execution: fused (per-sample kernel) | xla
    resume: bool = True  # skip a job whose results (same config and code) pass the checks
    lock_timeout: float = -1.0  # seconds to wait for a job folder another process holds; -1: wait



# The LWPR learner's execution (the `kernel` key): the fused per-sample kernel or lwpr's XLA
# path (jlearn.runner.EXECUTION, XLA_EXECUTION); equal up to rounding.
KERNELS = ("fused", "xla")


def register_configs() -> None:
    """ConfigStore: the primary schema and each group's generated schema option (`*_schema`:
    internal, not for the command line)."""
    if not OmegaConf.has_resolver("jlearn_job"):
        OmegaConf.register_new_resolver("jlearn_job", job_dir_name)
    cs = ConfigStore.instance()
    cs.store(name="jlearn_schema", node=JLearnConf)
    for kind, schemas in (("reach", reach_schemas()), ("drive", drive_schemas()),
                          ("reach_pose", pose_schemas())):
        for node, schema in schemas.items():
            cs.store(group=node, name=f"{kind}_schema", node=schema)


register_configs()

# --------------------------------------------------------------------------- conversion


def experiment_kind(cfg: DictConfig) -> str:
    """The composed config's experiment: reach, reach_pose or drive (ConfigError else)."""
    name = cfg.experiment.name
    if name not in ("reach", "drive", "reach_pose"):
        raise ConfigError(f"experiment.name must be reach, reach_pose or drive, got {name!r}")
    return name


def to_plain(node) -> Dict[str, Any]:
    """A config node as plain dicts and lists, interpolations resolved ({} for None)."""
    return OmegaConf.to_container(node, resolve=True) if node is not None else {}


def no_key(where: str, name: str, keys) -> str:
    """The message for a key `name` that node `where` ('' the top) lacks: the keys it has."""
    return (f"{where or 'the config'} has no key {name!r}; "
            f"its keys: {', '.join(map(str, keys))}")


def check_keys(node: Any, path: str = "") -> None:
    """ConfigError for a key that a `+KEY=VALUE` override added to a schema node (the
    experiments' dataclasses would drop it unread)."""
    if isinstance(node, ListConfig):
        if node._is_none():  # a null list (the pose experiment's derived noise.levels)
            return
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
    kind = experiment_kind(cfg)
    check_ranges({k: to_plain(cfg[k]) if OmegaConf.is_config(cfg[k]) else cfg[k]
                  for k in cfg if k != "hydra"})
    NoiseConf(**to_plain(cfg.noise))
    _check(cfg.noise.levels is not None or kind == "reach_pose", "noise.levels", None,
           "a list of levels (only the pose experiment derives its own)")
    ReportConf(**to_plain(cfg.report))
    JaxConf(**to_plain(cfg.jax))
    from jlearn.runner import lanes as lanes_lib

    _check(cfg.lanes in lanes_lib.LANES, "lanes", cfg.lanes, f"one of {lanes_lib.LANES}")
    _check(cfg.kernel in KERNELS, "kernel", cfg.kernel, f"one of {KERNELS}")
    _check(cfg.lock_timeout == -1 or cfg.lock_timeout >= 0, "lock_timeout", cfg.lock_timeout,
           "-1 (wait for the lock) or seconds >= 0")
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
    m3 = re.search(r"\b(\w+Config)\.(\w+)", msg)
    if not m and not m2 and m3:  # a nested config of the experiment (camera, car, ...)
        node = nested_node(kind, m3.group(1))
        where = f"experiment.{node}.{m3.group(2)}" if node else where
    return ConfigError(f"{where}: {msg}")


def nested_node(kind: str, class_name: str) -> Optional[str]:
    """The experiment field whose default is a `class_name` dataclass (None if none)."""
    cls = _experiment_class(kind)
    for f in dataclasses.fields(cls):
        if type(field_default(cls, f.name)).__name__ == class_name:
            return f.name
    return None


def experiment_data(cfg: DictConfig) -> Dict[str, Any]:
    """The experiment dataclass's fields as the config holds them (nested: dicts)."""
    kind = experiment_kind(cfg)
    drop = {n for (k, node), ex in EXTRAS.items() if k == kind and node == "experiment"
            for n, _, _, _ in ex}
    data = {k: v for k, v in to_plain(cfg.experiment).items() if k not in drop}
    if kind in ("reach", "reach_pose"):
        for node, fs in REACH_GROUPS.items():
            got = to_plain(cfg[node])
            for fname in fs:
                data[fname] = got[REACH_KEYS.get((node, fname), fname)]
    if kind == "drive" and cfg.get("learner") is not None:
        data["learner"] = cfg.learner.name  # the learner group, as for reaching
    for node in HOISTED:
        data[node] = to_plain(cfg[node])
    return data


def experiment_config(cfg: DictConfig):
    """The static ReachConfig or DriveConfig of a composed config (ConfigError if invalid)."""
    validate(cfg)
    kind = experiment_kind(cfg)
    cls = _experiment_class(kind)
    try:
        ecfg = build_dataclass(cls, experiment_data(cfg))
    except (ValueError, TypeError) as e:
        raise _config_error(kind, e) from None
    _check_counts(kind, ecfg)
    return ecfg


def to_reach_config(cfg: DictConfig):
    """The static `reach.ReachConfig` of a composed experiment=reach config."""
    if experiment_kind(cfg) != "reach":
        raise ConfigError(f"experiment.name is {cfg.experiment.name!r}, not reach")
    return experiment_config(cfg)


def to_drive_config(cfg: DictConfig):
    """The static `scenario.DriveConfig` of a composed experiment=drive config."""
    if experiment_kind(cfg) != "drive":
        raise ConfigError(f"experiment.name is {cfg.experiment.name!r}, not drive")
    return experiment_config(cfg)

