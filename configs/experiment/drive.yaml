# @package _global_
# The driving-by-demonstration scenario (section 4.2; drive-design.md), PCA to 32 dimensions:
# one Hydra run, seeds vmapped. Every DriveConfig field is experiment.<field> (nested:
# experiment.car.speed=0.8, experiment.operator.w_cut=0.2, experiment.phases=[...]) with its
# default there; its LWPRConfig is lwpr.* (norm_in and init_D are set from the data), the learner
# group picks lwpr (default) or mlp, the network's MLPConfig is mlp.* (n_in and n_out from the task,
# norm_in and radius from the data: scenario.drive_mlp). The world
# group: chapter (default) | random (one world drawn per seed, experiment.world.* its ranges).
# Run: jlearn experiment=drive; jlearn experiment=drive world=random experiment.seeds=100 sweep_name=seeds_100
defaults:
  - /experiment/drive_schema@experiment
  - /world: chapter
  - override /lwpr: drive
  - override /mlp: drive_schema
  - _self_

sweep_name: scenario

hydra:
  mode: RUN
  sweeper:
    params: null  # not the reaching methods of config.yaml: a drive sweep names its own axes
