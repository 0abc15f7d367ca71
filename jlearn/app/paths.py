"""Where the app's files are: the packaged configs and sweeps, the names of a job's files
and folder, and the folder of the running Hydra job."""

import os
from typing import Any, Optional, Sequence

from hydra.core.hydra_config import HydraConfig

from jlearn import results

# The jlearn package folder (this module is jlearn/app/paths.py).
PACKAGE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def packaged(name: str, pkg: str = PACKAGE) -> str:
    """The folder `name` (configs, sweeps) of package folder `pkg`: pkg/<name> in an installed
    wheel (pyproject.toml maps the top-level folders there), else the checkout's <name>/."""
    inside = os.path.join(pkg, name)
    return inside if os.path.isdir(inside) else os.path.join(os.path.dirname(pkg), name)


CONFIG_DIR = packaged("configs")  # the config groups and config.yaml
SWEEPS_DIR = packaged("sweeps")  # the named sweeps: `jlearn -cn NAME` from any folder
# The named sweeps' folder on the config search path (Hydra's --config-dir); a -cd of the
# user's, later on the command line, replaces it.
SWEEPS_ARGS = ["--config-dir", SWEEPS_DIR]
RESULTS_FILE = results.RESULTS_FILE
CONFIG_FILE = results.CONFIG_FILE
LOCK_FILE = ".jlearn.lock"
DEFAULT_JOB = "default"  # folder of a job without overrides


def job_dir_name(override_dirname: str) -> str:
    """A job's folder name: its overrides (Hydra's override_dirname), DEFAULT_JOB without."""
    return override_dirname or DEFAULT_JOB


def hydra_config() -> Optional[Any]:
    """The running job's Hydra config, None outside a Hydra job."""
    return HydraConfig.get() if HydraConfig.initialized() else None


def job_dir(cfg=None) -> str:
    """The running job's output folder (the working folder outside a Hydra job)."""
    hc = hydra_config()
    return hc.runtime.output_dir if hc is not None else os.getcwd()


def folder_name_problem(dirs: Sequence[str], setting: str) -> Optional[str]:
    """Why a job folder cannot be made (its name, from its overrides, is longer than the
    file system takes: NAME_MAX bytes), None if every one can; found before any job starts."""
    for d in dirs:
        path = os.path.abspath(str(d))
        parent = os.path.dirname(path)
        while parent and not os.path.isdir(parent):
            parent = os.path.dirname(parent)
        try:
            limit = os.pathconf(parent or "/", "PC_NAME_MAX")
        except (OSError, ValueError):
            limit = 255
        for part in path.split(os.sep):
            if len(part.encode()) > limit:
                return (f"the job folder name {part[:48]!r}... is {len(part.encode())} bytes, "
                        f"more than the {limit} this file system takes; set {setting} to a "
                        "shorter name")
    return None
