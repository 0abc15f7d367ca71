# @package _global_
# The driving-by-demonstration scenario (section 4.2; drive-design.md): one Hydra run, seeds
# vmapped. Every DriveConfig field is experiment.<field> (nested: experiment.car.speed=0.8,
# experiment.operator.w_cut=0.2, experiment.phases=[...]). Run: jlearn experiment=drive
defaults:
  - /experiment/drive_schema@experiment
  - _self_

experiment:
  name: drive
  seeds: 1
  seed: 0
sweep_name: chapter

hydra:
  mode: RUN
  run:
    dir: results/drive/${sweep_name}
