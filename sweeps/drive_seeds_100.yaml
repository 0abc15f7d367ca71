# The 100-world driving study (world=random; results/drive/seeds_100/): 5 blocks of 20 seeds,
# one job each (experiment.first_seed, experiment.seeds), so that any launcher can spread them
# and a finished block is kept; the report at the end of the sweep combines the blocks into one
# claims table (jlearn.report.drive.combine). Run: jlearn -cn drive_seeds_100
# (hydra/launcher=joblib: the blocks as parallel processes; experiment.laps_scale=0.2: a look)
defaults:
  - config
  - override experiment: drive
  - override world: random
  - _self_

sweep_name: drive_seeds_100
experiment:
  seeds: 20

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      experiment.first_seed: 0,20,40,60,80
