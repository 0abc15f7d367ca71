# jlearn's primary config. `jlearn` with no arguments runs the chapter's reaching
# reproduction: methods lm, naive, integrated (hybrid Jacobian) and integrated_model
# (the chapter as written) are the sweep axis; inside each job 3 noise levels x 10 runs
# are vmapped into one compiled program. The report is written over the sweep dir.
# _self_ comes before the groups so that a group (experiment=drive) may set hydra.* itself.
defaults:
  - jlearn_schema
  - _self_
  - experiment: reach
  - arm: planar3
  - method: integrated
  - noise: paper
  - lwpr: reach

sweep_name: paper

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      method: lm,naive,integrated,integrated_model
  sweep:
    dir: results/${experiment.name}/${sweep_name}
    subdir: ${hydra.job.override_dirname}
  run:
    dir: results/${experiment.name}/${sweep_name}/run_${method.name}
  job:
    config:
      override_dirname:
        exclude_keys:
          - hydra/launcher
          - hydra.launcher.n_jobs
          - progress
          - resume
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
