"""The Hydra application `jlearn`: the chapter's experiments as Hydra jobs and sweeps.

`jlearn` with no arguments runs the chapter's reaching reproduction (section 4.1): methods
lm, naive, integrated, integrated_once and integrated_model, each a Hydra job, and inside
each job 3 noise levels x 10 runs batched in one `reach.run_batch` call (in lockstep or a
loop per run: jlearn.runner.lanes). Every job writes under `out` (default
`outputs/<experiment>/<sweep_name>/`, git-ignored), in a folder named by its overrides;
rerunning a command resumes there. When the sweep ends, `JLearnCallback` writes the report
of exactly that sweep's jobs. `jlearn -cn NAME` runs the named sweep sweeps/NAME.yaml.

Its modules (docs/architecture.md):

- `schemas`: the config schemas generated from the experiments' dataclasses, the app's own
  nodes (noise, report, jax) and every check of a composed config;
- `identity`: a job's signature (its config nodes and code, jlearn.source) and tag;
- `jobs`: one job: its locked folder, resume, runs, progress and files;
- `backend`: the JAX process settings applied before a backend starts;
- `sweeps`: a multirun's jobs and the callback that reports them;
- `paths`: the packaged configs and sweeps, a job's file and folder names;
- `cli`: the entry point `main` (`jlearn`, `jlearn --help`).

The names below are the app's public API, importable as jlearn.app.NAME.
"""

from jlearn.app.paths import (CONFIG_DIR, CONFIG_FILE, DEFAULT_JOB, LOCK_FILE, RESULTS_FILE,
                              SWEEPS_ARGS, SWEEPS_DIR, job_dir, job_dir_name, packaged)
from jlearn.app.schemas import (DERIVED, EXTRAS, FLOAT_MAX, HOISTED, INT32_MAX, INT32_MIN,
                                REACH_GROUPS, REACH_KEYS, SEED_KEYS, UINT32_MAX, ConfigError,
                                JaxConf, JLearnConf, NoiseConf, ReportConf,
                                build_dataclass, check_keys, check_ranges, drive_schemas,
                                experiment_config, experiment_data, field_default, no_key,
                                pose_schemas, reach_schemas, register_configs, schema_of,
                                to_drive_config, to_reach_config, validate)
from jlearn.app.backend import (BASIC_LAUNCHER, CPU_FUSION_FLAG_REMOVED_IN,
                                NO_CPU_FUSION_EMITTERS, cpu_fusion_flag,
                                cpu_fusion_flag_known, setup_jax, start_backend)
from jlearn.app.identity import NEUTRAL_KEYS, code_files, code_hash, job_tag, signature
from jlearn.app.jobs import (LockTimeout, check_job_files, derive_pose_values, finished,
                             job_files_current,
                             job_lock, lanes_mode, log, reach_expect, run_drive, run_job,
                             run_keys, run_reach, run_reach_pose, show_progress)
from jlearn.app.sweeps import JLearnCallback, _command, count_jobs, sweep_job_dirs
from jlearn.app.cli import hydra_main, main, unknown_key_message, unknown_keys_named
