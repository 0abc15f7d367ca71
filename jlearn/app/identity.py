"""A job's identity: its signature (the config nodes and the code that determine its
numbers; a finished job whose file holds the same signature is skipped on resume) and its
tag (the overrides that name it beside its method).

The code is jlearn.source's identity, the one the kept programs use too: the files the
experiment's module imports of jlearn, transitively, the outside left out, so that editing a
report never invalidates a result.
"""

import json
import os
from typing import Any, Dict

from omegaconf import DictConfig, OmegaConf

from jlearn import source
from jlearn.app.paths import hydra_config
from jlearn.app.schemas import experiment_kind

# Nodes that change neither the numbers nor the job's identity (not in the signature).
NEUTRAL_KEYS = ("hydra", "progress", "report", "jax", "resume", "out", "sweep_name",
                "lock_timeout", "lanes")
# The module that computes each experiment's numbers; its code is what it imports of jlearn.
ENTRY = {"reach": "reach.py", "drive": os.path.join("protocols", "drive.py"),
         "reach_pose": "reach_pose.py"}


def _entry(kind: str) -> str:
    if kind not in ENTRY:
        raise ValueError(f"experiment {kind!r}: no entry module (known: {sorted(ENTRY)})")
    return ENTRY[kind]


def code_files(kind: str, arm: str | None = None) -> list:
    """The files of jlearn that determine experiment `kind`'s numbers (jlearn.source.files of
    its module): what it imports of jlearn, transitively, and, where the arm module is among
    them, the MJCF model of `arm` (every packaged model for None)."""
    return list(source.files(_entry(kind), arm))


def code_hash(kind: str, arm: str | None = None) -> str:
    """sha256 of the code that determines experiment `kind`'s numbers (`code_files`), read
    at each call."""
    return source.digest(_entry(kind), arm)


def signature(cfg: DictConfig) -> Dict[str, Any]:
    """What determines a job's numbers: its experiment's config nodes and the code."""
    c = OmegaConf.to_container(cfg, resolve=False)
    nodes = ("experiment", "learner", "lwpr", "mlp") if c.get("experiment", {}).get(
        "name") == "drive" else (
        "experiment", "method", "arm", "learner", "lwpr", "mlp", "noise")
    sig = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in nodes if k in c}
    sig["kernel"] = c.get("kernel", "fused")  # the LWPR execution: the same numbers up to rounding
    arm = c.get("arm", {}).get("name") if isinstance(c.get("arm"), dict) else None
    sig["code"] = code_hash(experiment_kind(cfg), arm)
    return json.loads(json.dumps(sig, default=str))


def job_tag() -> str:
    """The job's overrides that identify it beside its method (e.g. 'experiment.tol=0.1')."""
    hc = hydra_config()
    if hc is None:
        return ""
    keep = []
    for o in hc.overrides.task:
        key = o.split("=", 1)[0].lstrip("+~")
        if key in ("method", "experiment") or key.split(".")[0].split("/")[0] in NEUTRAL_KEYS:
            continue
        keep.append(o)
    return ",".join(sorted(keep))
