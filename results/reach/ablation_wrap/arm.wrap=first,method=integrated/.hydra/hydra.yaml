hydra:
  run:
    dir: ${out}/${jlearn_job:${hydra.job.override_dirname}}
  sweep:
    dir: ${out}
    subdir: ${jlearn_job:${hydra.job.override_dirname}}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      method: naive,integrated
      arm.wrap: first,all
  help:
    app_name: jlearn
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: "jlearn: online perception-action learning experiments in JAX (the chapter\
      \ of\nOfjall & Felsberg 2015, reproduced and extended).\n\nWhat `jlearn` with\
      \ no arguments does: the chapter's reaching sweep (section 4.1),\nmethods lm,\
      \ naive, integrated, integrated_once and integrated_model, each a job of\n3\
      \ noise levels x 10 runs x 200 targets batched in one compiled program (see\
      \ Lanes),\nthen a report (tables, tests, figures) of exactly that sweep's jobs.\
      \ On a CPU the\nfour learning methods share one program, and compiled programs\
      \ are kept beside the\ncompilation cache (jax.cache_dir), so that a later run\
      \ loads them.\n\nWhere outputs go: `out` (default outputs/<experiment>/<sweep_name>/,\
      \ git-ignored);\neach job in a folder named by its overrides (e.g. experiment.tol=0.1,method=naive;\n\
      `default` when it has none), the report in <out>/report/. `out=DIR` writes\n\
      elsewhere (the committed references: the commands in results/*/README.md).\n\
      \nNamed sweeps: `jlearn -cn NAME` runs the sweep NAME from any folder (e.g.\
      \ seeds_100,\nlearners_reach, ablation_wrap, pose_precision; sweeps/README.md\
      \ lists every one, and\nan installed package holds it in its sweeps folder);\
      \ in a checkout `-cd sweeps -cn\nNAME` is the same. `-cd DIR -cn NAME` runs\
      \ DIR/NAME.yaml, a sweep of your own\n(`defaults: [config, _self_]` extends\
      \ this config, as the named sweeps do).\n\nLanes: inside a job the runs x noise\
      \ levels advance in lockstep (lanes=vmap) or each\nin its own loop (lanes=loop);\
      \ lanes=auto (default) loops for the learning methods on\na CPU, the loops split\
      \ over its cores (one host thread each), and runs lockstep\nelsewhere (jlearn.runner.lanes).\n\
      \nKernel: the LWPR learner learns, predicts and differentiates through the fused\n\
      per-sample kernel (kernel=fused, default: C++ on a CPU, Pallas on a GPU, lwpr's\
      \ XLA\npath where neither builds) or lwpr's XLA path (kernel=xla); the numbers\
      \ agree up to\nrounding, which a closed loop can amplify, so kernel is part\
      \ of a job's identity.\n\nProgress bars (jobs, targets) are drawn where stderr\
      \ is a terminal, unless\nprogress=false; a redirected log gets none.\n\nResume:\
      \ rerun the same command and jobs whose results pass their checks (same\nconfig\
      \ and code, shapes, value sanity) are skipped; a failing file is redone and\n\
      the log says why (resume=false redoes all). A job folder is locked while a process\n\
      writes it; another process waits (lock_timeout=S: gives up after S seconds).\n\
      \nConfig groups (choose with GROUP=OPTION, set values with GROUP.KEY=VALUE):\n\
      \  experiment     reach (default) | reach_pose (7-DoF arm, 6-DoF poses) | drive\
      \ (PCA 32) | drive_chapter (PCA 256) | drive_fast (= drive)\n  method      \
      \   lm | naive | integrated | integrated_once | integrated_model | integrated_broyden\
      \ | integrated_true\n  arm            planar3 | planar3_limited        (arm.wrap=all|first);\
      \ kuka_lwr (experiment=reach_pose)\n  world          chapter (default) | random\
      \       (experiment=drive: the chapter's track, or one world drawn per seed)\n\
      \  noise          paper | low | medium | high\n  learner        lwpr (default)\
      \ | mlp              (the learnt model; docs/learners.md)\n  lwpr          \
      \ reach | narrow | wide | drive     (e.g. lwpr.init_D=800, lwpr.max_rfs=256;\
      \ experiment=drive picks drive)\n  mlp            the MLP's settings       \
      \         (e.g. mlp.hidden=[64,64], mlp.steps_per_sample=4, mlp.window=1024)\n\
      \  hydra/launcher basic | joblib | local_processes | submitit_local | submitit_slurm\
      \ | slurm_gpu | ray\n\nExamples:\n  jlearn                                 \
      \        the chapter's sweep\n  jlearn -cn seeds_100                       \
      \    a named sweep (sweeps/README.md)\n  jlearn method=naive experiment.runs=5\
      \ hydra.mode=RUN   one job\n  jlearn learner=mlp                           \
      \  the chapter's sweep with the online MLP\n  jlearn experiment.precision=float32\
      \ arm.wrap=first      other settings\n  jlearn experiment=drive            \
      \            the driving scenario\n  jlearn experiment=drive world=random experiment.seeds=4\
      \   driving over randomised worlds\n  jlearn experiment=drive experiment.laps_scale=0.5\
      \   a quick look: every driving phase half as long\n  jlearn -cn drive_seeds_100\
      \                     the 100-world driving study in 5 seed blocks, one report\n\
      \  jlearn experiment=reach_pose arm=kuka_lwr      6-DoF pose reaching with the\
      \ 7-DoF arm\n  jlearn-report outputs/reach/paper              rebuild a report\n\
      \nThe composed config (every value; `--cfg job` prints it alone):\n\n$CONFIG"
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    jlearn:
      _target_: jlearn.app.JLearnCallback
  output_subdir: .hydra
  overrides:
    hydra: []
    task:
    - method=integrated
    - arm.wrap=first
    - out=results/reach/ablation_wrap
    - progress=False
  job:
    name: cli
    chdir: null
    override_dirname: arm.wrap=first,method=integrated
    id: '2'
    num: 2
    config_name: ablation_wrap
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys:
        - out
        - sweep_name
        - hydra/launcher
        - hydra.launcher.n_jobs
        - progress
        - lanes
        - resume
        - lock_timeout
        - report.enabled
        - report.plots
        - report.n_boot
        - report.last_n
        - jax.platforms
        - jax.cache_dir
        - jax.preallocate
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/wt/fix34
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/wt/fix34/configs
      schema: file
      provider: main
    - path: /work/wt/fix34/sweeps
      schema: file
      provider: command-line
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/wt/fix34/results/reach/ablation_wrap/arm.wrap=first,method=integrated
    choices:
      experiment: reach
      mlp: reach_schema
      lwpr: reach
      learner: lwpr
      noise: paper
      method: integrated
      arm: planar3
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: stdout
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
