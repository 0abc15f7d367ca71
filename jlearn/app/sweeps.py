"""Sweeps: the jobs of a multirun (their folders, as Hydra names them), and the callback
that checks the config before any job, counts finished jobs on a progress bar and writes
the report of exactly that sweep's jobs when it ends (jlearn.report)."""

import os
import shlex
import sys
from typing import Any, List, Optional

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from jlearn.app.backend import BASIC_LAUNCHER, setup_jax
from jlearn.app.jobs import log, show_progress
from jlearn.app.paths import RESULTS_FILE, SWEEPS_ARGS, folder_name_problem, job_dir_name
from jlearn.app.schemas import ConfigError, JaxConf, experiment_config, experiment_kind, to_plain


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
        out.append(os.path.join(config.hydra.sweep.dir, job_dir_name(name)))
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
            setup_jax(JaxConf(**to_plain(config.jax)), config.hydra.launcher.get("_target_"),
                      experiment_kind(config))
            experiment_config(config)
            bad = folder_name_problem(sweep_job_dirs(config), "hydra.sweep.subdir")
        except ConfigError as e:
            raise SystemExit(f"jlearn: invalid config: {e}") from None
        if bad:
            raise SystemExit(f"jlearn: invalid config: {bad}")
        if config.hydra.launcher.get("_target_") == BASIC_LAUNCHER and show_progress(
                config.progress):
            from tqdm.auto import tqdm

            self._bar = tqdm(total=count_jobs(config), desc="jobs", unit="job", position=0)

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        try:
            setup_jax(JaxConf(**to_plain(config.jax)), BASIC_LAUNCHER, experiment_kind(config))
            experiment_config(config)
        except ConfigError as e:
            raise SystemExit(f"jlearn: invalid config: {e}") from None
        bad = folder_name_problem([config.hydra.run.dir], "hydra.run.dir")
        if bad:
            raise SystemExit(f"jlearn: invalid config: {bad}")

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
        if config.report.enabled and config.experiment.name == "drive" and len(job_dirs) > 1:
            from jlearn.report import drive as drive_report

            out = os.path.join(root, "report")
            try:
                drive_report.combine(job_dirs, out, n_boot=config.report.n_boot,
                                     command=_command())
            except Exception as e:
                raise SystemExit(f"jlearn: report failed: {e}") from None
            log(f"report of {len(job_dirs)} seed block(s): {os.path.join(out, 'claims.md')}")
            return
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

