# jlearn's primary config. `jlearn` with no arguments runs the chapter's reaching
# reproduction: methods lm, naive, integrated (hybrid Jacobian), integrated_once (the earlier
# hybrid rule) and integrated_model (the chapter as written) are the sweep axis; inside each
# job 3 noise levels x 10 runs are batched in one compiled program (lanes: jlearn.runner.lanes).
# Jobs and the report go under `out` (outputs/, git-ignored); `out=results/reach/paper`
# rewrites the committed copy. The named sweeps (sweeps/, `jlearn -cn NAME`) extend this file.
# _self_ comes before the groups so that a group (experiment=drive) may set hydra.* itself;
# experiment comes last so that it may override another group (experiment=drive: lwpr=drive).
# learner picks the learnt model (lwpr | mlp); lwpr and mlp hold each one's settings, their
# defaults the experiment's (mlp: the generated schema, as lwpr=reach).
defaults:
  - jlearn_schema
  - _self_
  - arm: planar3
  - method: integrated
  - noise: paper
  - learner: lwpr
  - lwpr: reach
  - mlp: reach_schema
  - experiment: reach
  - override hydra/job_logging: stdout  # a job's log on the console only: no <job>/app.log

hydra:
  mode: MULTIRUN
  job_logging:
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
  sweeper:
    params:
      method: lm,naive,integrated,integrated_once,integrated_model
  sweep:
    dir: ${out}
    subdir: ${jlearn_job:${hydra.job.override_dirname}}
  run:
    dir: ${out}/${jlearn_job:${hydra.job.override_dirname}}
  job:
    config:
      override_dirname:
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
  callbacks:
    jlearn:
      _target_: jlearn.app.JLearnCallback
  help:
    app_name: jlearn
    template: |-
      jlearn: online perception-action learning experiments in JAX (the chapter of
      Ofjall & Felsberg 2015, reproduced and extended).

      What `jlearn` with no arguments does: the chapter's reaching sweep (section 4.1),
      methods lm, naive, integrated, integrated_once and integrated_model, each a job of
      3 noise levels x 10 runs x 200 targets batched in one compiled program (see Lanes),
      then a report (tables, tests, figures) of exactly that sweep's jobs. On a CPU the
      four learning methods share one program, and compiled programs are kept beside the
      compilation cache (jax.cache_dir), so that a later run loads them.

      Where outputs go: `out` (default outputs/<experiment>/<sweep_name>/, git-ignored);
      each job in a folder named by its overrides (e.g. experiment.tol=0.1,method=naive;
      `default` when it has none), the report in <out>/report/. `out=DIR` writes
      elsewhere (the committed references: the commands in results/*/README.md).

      Named sweeps: `jlearn -cn NAME` runs the sweep NAME from any folder (e.g. seeds_100,
      learners_reach, ablation_wrap, pose_precision; sweeps/README.md lists every one, and
      an installed package holds it in its sweeps folder); in a checkout `-cd sweeps -cn
      NAME` is the same. `-cd DIR -cn NAME` runs DIR/NAME.yaml, a sweep of your own
      (`defaults: [config, _self_]` extends this config, as the named sweeps do).

      Lanes: inside a job the runs x noise levels advance in lockstep (lanes=vmap) or each
      in its own loop (lanes=loop); lanes=auto (default) loops for the learning methods on
      a CPU, the loops split over its cores (one host thread each), and runs lockstep
      elsewhere (jlearn.runner.lanes).

      Kernel: the LWPR learner learns, predicts and differentiates through the fused
      per-sample kernel (kernel=fused, default: C++ on a CPU, Pallas on a GPU, lwpr's XLA
      path where neither builds) or lwpr's XLA path (kernel=xla); the numbers agree up to
      rounding, which a closed loop can amplify, so kernel is part of a job's identity.

      Progress bars (jobs, targets) are drawn where stderr is a terminal, unless
      progress=false; a redirected log gets none.

      Resume: rerun the same command and jobs whose results pass their checks (same
      config and code, shapes, value sanity) are skipped; a failing file is redone and
      the log says why (resume=false redoes all). A job folder is locked while a process
      writes it; another process waits (lock_timeout=S: gives up after S seconds).

      Config groups (choose with GROUP=OPTION, set values with GROUP.KEY=VALUE):
        experiment     reach (default) | reach_pose (7-DoF arm, 6-DoF poses) | drive (PCA 32) | drive_chapter (PCA 256) | drive_fast (= drive)
        method         lm | naive | integrated | integrated_once | integrated_model | integrated_broyden | integrated_true
        arm            planar3 | planar3_limited        (arm.wrap=all|first); kuka_lwr (experiment=reach_pose)
        world          chapter (default) | random       (experiment=drive: the chapter's track, or one world drawn per seed)
        noise          paper | low | medium | high
        learner        lwpr (default) | mlp              (the learnt model; docs/learners.md)
        lwpr           reach | narrow | wide | drive     (e.g. lwpr.init_D=800, lwpr.max_rfs=256; experiment=drive picks drive)
        mlp            the MLP's settings                (e.g. mlp.hidden=[64,64], mlp.steps_per_sample=4, mlp.window=1024)
        hydra/launcher basic | joblib | local_processes | submitit_local | submitit_slurm | slurm_gpu | ray

      Examples:
        jlearn                                         the chapter's sweep
        jlearn -cn seeds_100                           a named sweep (sweeps/README.md)
        jlearn method=naive experiment.runs=5 hydra.mode=RUN   one job
        jlearn learner=mlp                             the chapter's sweep with the online MLP
        jlearn experiment.precision=float32 arm.wrap=first      other settings
        jlearn experiment=drive                        the driving scenario
        jlearn experiment=drive world=random experiment.seeds=4   driving over randomised worlds
        jlearn experiment=drive experiment.laps_scale=0.5   a quick look: every driving phase half as long
        jlearn -cn drive_seeds_100                     the 100-world driving study in 5 seed blocks, one report
        jlearn experiment=reach_pose arm=kuka_lwr      6-DoF pose reaching with the 7-DoF arm
        jlearn-report outputs/reach/paper              rebuild a report

      The composed config (every value; `--cfg job` prints it alone):

      $CONFIG
